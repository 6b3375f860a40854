//! The paper's procedure: hand-checked cases, degenerate input and properties.

mod common;

use binpose_geom::{
    merge_closest, pose_from_segments, top_k_by_score, GeomError, Normalization, Segment3,
};
use common::*;
use nalgebra::{Point3, Vector3};
use proptest::prelude::*;

/// Axis-aligned 600 x 400 top at depth 1000 mm, seen from straight above.
fn flat_rectangle() -> Vec<Segment3> {
    let c = [
        pt(300.0, 200.0, 1000.0),
        pt(-300.0, 200.0, 1000.0),
        pt(-300.0, -200.0, 1000.0),
        pt(300.0, -200.0, 1000.0),
    ];
    vec![
        Segment3::new(c[0], c[1]),
        Segment3::new(c[1], c[2]),
        Segment3::new(c[2], c[3]),
        Segment3::new(c[3], c[0]),
    ]
}

#[test]
fn hand_checked_flat_rectangle() {
    let segs = flat_rectangle();
    let pose = pose_from_segments(&segs, &[0.9, 0.8, 0.7, 0.6], 200.0).unwrap();
    let (x, y, z) = pose.axes();
    // Normal points at the camera; the two long sides are (-600,0,0) (d2, longest by index
    // order) and (600,0,0) (d1): antiparallel, so x = (d1 - d2)/2 ~ +x.
    assert!((z - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12, "{z}");
    assert!((x - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12, "{x}");
    assert!((y - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12, "{y}");
    // Centre of the top (0,0,1000) minus z * 100.
    assert!((pose.translation_mm - Vector3::new(0.0, 0.0, 1100.0)).norm() < 1e-9);
}

#[test]
fn only_four_best_segments_are_used() {
    let mut segs = flat_rectangle();
    // A far-away distractor with a low score changes nothing.
    segs.push(Segment3::new(pt(5000.0, 0.0, 0.0), pt(5000.0, 900.0, 50.0)));
    let with = pose_from_segments(&segs, &[0.9, 0.8, 0.7, 0.6, 0.1], 200.0).unwrap();
    let without = pose_from_segments(&segs[..4], &[0.9, 0.8, 0.7, 0.6], 200.0).unwrap();
    assert_eq!(with, without);
    // With a high score it replaces the weakest side and the pose moves.
    let moved = pose_from_segments(&segs, &[0.9, 0.8, 0.7, 0.6, 0.95], 200.0).unwrap();
    assert!((moved.translation_mm - without.translation_mm).norm() > 100.0);
}

#[test]
fn ties_keep_the_higher_index_first() {
    assert_eq!(
        top_k_by_score(&[0.5, 0.5, 0.5, 0.5, 0.5], 4),
        vec![4, 3, 2, 1]
    );
    assert_eq!(
        top_k_by_score(&[0.1, 0.9, 0.5, 0.9, 0.5], 4),
        vec![3, 1, 4, 2]
    );
    assert_eq!(top_k_by_score(&[0.3, 0.2], 4), vec![0, 1]);
}

#[test]
fn merge_follows_the_reference_order() {
    // Pairs (0,1) and (2,3) are the closest; the merged means go to the end in merge order.
    let pts = [
        pt(0.0, 0.0, 0.0),
        pt(0.1, 0.0, 0.0),
        pt(10.0, 0.0, 0.0),
        pt(10.0, 0.2, 0.0),
        pt(0.0, 10.0, 0.0),
        pt(10.0, 10.0, 0.0),
    ];
    let m = merge_closest(&pts, 4);
    assert_eq!(
        m,
        vec![
            pt(0.0, 10.0, 0.0),
            pt(10.0, 10.0, 0.0),
            pt(0.05, 0.0, 0.0),
            pt(10.0, 0.1, 0.0)
        ]
    );
    // A merged point can merge again.
    let three = [pt(0.0, 0.0, 0.0), pt(1.0, 0.0, 0.0), pt(0.5, 0.1, 0.0)];
    // d(0,2) == d(1,2) exactly: the first in row-major order, (0,2), merges first.
    assert_eq!(merge_closest(&three, 1), vec![pt(0.625, 0.025, 0.0)]);
}

#[test]
fn degenerate_input_is_a_typed_error() {
    let segs = flat_rectangle();
    let s4 = [0.9, 0.8, 0.7, 0.6];
    assert!(matches!(
        pose_from_segments(&segs[..1], &s4[..1], 200.0),
        Err(GeomError::TooFewSegments { got: 1, .. })
    ));
    assert!(matches!(
        pose_from_segments(&[], &[], 200.0),
        Err(GeomError::TooFewSegments { got: 0, .. })
    ));
    assert!(matches!(
        pose_from_segments(&segs, &s4[..3], 200.0),
        Err(GeomError::ScoreCountMismatch {
            segments: 4,
            scores: 3
        })
    ));
    for h in [0.0, -5.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            pose_from_segments(&segs, &s4, h),
            Err(GeomError::NonPositiveBinHeight { .. })
        ));
    }
    let mut nan = segs.clone();
    nan[2].p1.y = f64::NAN;
    assert!(matches!(
        pose_from_segments(&nan, &s4, 200.0),
        Err(GeomError::NonFinite { .. })
    ));
    assert!(matches!(
        pose_from_segments(&segs, &[0.9, f64::NAN, 0.7, 0.6], 200.0),
        Err(GeomError::NonFinite { .. })
    ));
    let mut zero = segs.clone();
    zero[1].p2 = zero[1].p1;
    assert!(matches!(
        pose_from_segments(&zero, &s4, 200.0),
        Err(GeomError::ZeroLengthSegment { index: 1, .. })
    ));
    let line: Vec<Segment3> = (0..4)
        .map(|i| {
            Segment3::new(
                pt(i as f64 * 100.0, 0.0, 1000.0),
                pt(i as f64 * 100.0 + 50.0, 0.0, 1000.0),
            )
        })
        .collect();
    assert!(matches!(
        pose_from_segments(&line, &s4, 200.0),
        Err(GeomError::Collinear { .. })
    ));
}

#[test]
fn direction_parallel_to_normal_is_an_error() {
    // Endpoints spread in x and y (plane normal z); the two longest segments point along z
    // with a tiny extent compared to the spread, so they are parallel to the normal.
    let segs = vec![
        Segment3::new(pt(0.0, 0.0, 1000.0), pt(0.0, 0.0, 1003.0)),
        Segment3::new(pt(500.0, 0.0, 1003.0), pt(500.0, 0.0, 1000.0)),
        Segment3::new(pt(0.0, 500.0, 1001.5), pt(1.0, 500.0, 1001.5)),
        Segment3::new(pt(500.0, 500.0, 1001.5), pt(501.0, 500.0, 1001.5)),
    ];
    // SVD normal: the 3 mm z extent is the smallest spread, so the normal is ~z; the longest
    // segments (3 mm) are along z: their in-plane part vanishes exactly for a normal of exactly z.
    let r = pose_from_segments(&segs, &[0.9, 0.8, 0.7, 0.6], 200.0);
    match r {
        Err(GeomError::DirectionParallelToNormal) => {}
        Ok(p) => {
            // The fitted normal is not exactly z (points are not symmetric), so Gram-Schmidt
            // still succeeds; the result must then be a proper rotation.
            assert!(orthonormality_defect(&p) < 1e-12);
        }
        Err(e) => panic!("unexpected {e}"),
    }
    // Exactly parallel: a symmetric layout whose normal is exactly z.
    let exact = vec![
        Segment3::new(pt(0.0, 0.0, 999.0), pt(0.0, 0.0, 1001.0)),
        Segment3::new(pt(500.0, 500.0, 999.0), pt(500.0, 500.0, 1001.0)),
        Segment3::new(pt(0.0, 500.0, 1000.0), pt(1.0, 500.0, 1000.0)),
        Segment3::new(pt(500.0, 0.0, 1000.0), pt(499.0, 0.0, 1000.0)),
    ];
    assert_eq!(
        pose_from_segments(&exact, &[0.9, 0.8, 0.7, 0.6], 200.0),
        Err(GeomError::DirectionParallelToNormal)
    );
}

#[test]
fn two_or_three_segments_are_accepted() {
    let segs = flat_rectangle();
    // The two long sides alone give the full pose.
    let two = [segs[0], segs[2]];
    let p = pose_from_segments(&two, &[0.9, 0.8], 200.0).unwrap();
    assert!((p.translation_mm - Vector3::new(0.0, 0.0, 1100.0)).norm() < 1e-9);
    let three = [segs[0], segs[1], segs[2]];
    let p3 = pose_from_segments(&three, &[0.9, 0.8, 0.7], 200.0).unwrap();
    assert!(orthonormality_defect(&p3) < 1e-12);
}

#[test]
fn normalization_maps_back_to_mm() {
    let n = Normalization::from_slices(&[10.0, -20.0, 1000.0], &[100.0, 50.0, 200.0]).unwrap();
    let mm = n.denormalize_line(&[1.0, 2.0, -0.5, 0.0, -1.0, 0.25]);
    assert_eq!(mm, [110.0, 80.0, 900.0, 10.0, -70.0, 1050.0]);
    assert!(Normalization::from_slices(&[1.0, 2.0], &[1.0, 1.0, 1.0]).is_err());
    assert!(Normalization::from_slices(&[1.0, 2.0, 3.0], &[1.0, f64::NAN, 1.0]).is_err());
}

fn arb_pose() -> impl Strategy<Value = binpose_geom::Pose> {
    (
        0.0..std::f64::consts::TAU,
        0.0..1.0f64,
        0.0..std::f64::consts::TAU,
        -500.0..500.0f64,
        -500.0..500.0f64,
        600.0..3000.0f64,
    )
        .prop_map(|(spin, tilt, dir, x, y, z)| facing_pose(spin, tilt, dir, [x, y], z))
}

fn arb_dims() -> impl Strategy<Value = binpose_geom::BinDimensions> {
    (250.0..800.0f64, 0.5..0.9f64, 80.0..400.0f64).prop_map(|(l, ratio, h)| dims(l, l * ratio, h))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn exact_recovery_from_noise_free_edges(pose in arb_pose(), d in arb_dims(), perm in Just(()).prop_perturb(|_, mut rng| {
        let mut p = [0usize, 1, 2, 3];
        for i in (1..4).rev() { p.swap(i, (rng.random::<u32>() as usize) % (i + 1)); }
        p
    }), flips in any::<[bool; 4]>(), scores in prop::array::uniform4(0.5..1.0f64)) {
        let edges = d.top_edges_camera_mm(&pose);
        let segs: Vec<Segment3> = perm.iter().zip(flips).map(|(&i, f)| if f { edges[i].reversed() } else { edges[i] }).collect();
        let est = pose_from_segments(&segs, &scores, d.height_mm).unwrap();
        let (te, re) = pose_error(&est, &pose);
        prop_assert!(te < 1e-6, "translation error {te} mm");
        prop_assert!(re < 1e-5, "rotation error {re} deg");
        prop_assert!(orthonormality_defect(&est) < 1e-12);
        prop_assert!((est.rotation.matrix().determinant() - 1.0).abs() < 1e-12);
        prop_assert!(est.axes().2.z <= 0.0);
    }

    #[test]
    fn invariant_to_segment_order_and_endpoint_order(pose in arb_pose(), d in arb_dims(),
        noise in prop::array::uniform4(prop::array::uniform6(-3.0..3.0f64)),
        flips in any::<[bool; 4]>(), rot in 0usize..4) {
        let edges = d.top_edges_camera_mm(&pose);
        let noisy = perturb(&edges, &noise);
        let scores = [0.9, 0.8, 0.7, 0.6];
        let base = pose_from_segments(&noisy, &scores, d.height_mm).unwrap();
        // Reorder segments together with their scores, and swap endpoints.
        let idx: Vec<usize> = (0..4).map(|k| (k + rot) % 4).collect();
        let segs2: Vec<Segment3> = idx.iter().zip(flips).map(|(&i, f)| if f { noisy[i].reversed() } else { noisy[i] }).collect();
        let scores2: Vec<f64> = idx.iter().map(|&i| scores[i]).collect();
        let other = pose_from_segments(&segs2, &scores2, d.height_mm).unwrap();
        // Same bin pose up to the symmetric twin (the sign of x follows segment directions).
        let (te, re) = pose_error(&other, &base);
        prop_assert!(te < 1e-6, "translation differs by {te} mm");
        prop_assert!(re < 1e-6, "rotation differs by {re} deg");
    }

    #[test]
    fn bounded_error_under_bounded_noise(pose in arb_pose(), d in arb_dims(),
        noise in prop::array::uniform4(prop::array::uniform6(-2.0..2.0f64))) {
        let edges = d.top_edges_camera_mm(&pose);
        let noisy = perturb(&edges, &noise);
        let est = pose_from_segments(&noisy, &[0.9, 0.8, 0.7, 0.6], d.height_mm).unwrap();
        let (te, re) = pose_error(&est, &pose);
        // 2 mm endpoint noise on a top at least 125 mm wide.
        prop_assert!(te < 12.0, "translation error {te} mm");
        prop_assert!(re < 3.0, "rotation error {re} deg");
        prop_assert!(orthonormality_defect(&est) < 1e-12);
    }

    #[test]
    fn never_panics_on_arbitrary_input(lines in prop::collection::vec(prop::array::uniform6(-1e3..1e3f64), 0..8),
        scores in prop::collection::vec(0.0..1.0f64, 0..8), h in -10.0..300.0f64) {
        let segs: Vec<Segment3> = lines.iter().map(|l| Segment3::from_array(*l)).collect();
        if let Ok(p) = pose_from_segments(&segs, &scores, h) {
            prop_assert!(orthonormality_defect(&p) < 1e-9);
        }
    }
}

#[test]
fn translation_uses_half_the_height() {
    let segs = flat_rectangle();
    let a = pose_from_segments(&segs, &[0.9, 0.8, 0.7, 0.6], 100.0).unwrap();
    let b = pose_from_segments(&segs, &[0.9, 0.8, 0.7, 0.6], 300.0).unwrap();
    assert!(((b.translation_mm - a.translation_mm) - Vector3::new(0.0, 0.0, 100.0)).norm() < 1e-9);
    let _ = Point3::<f64>::origin();
}

proptest! {
    /// The one-pass selection equals a full stable sort, ties included.
    #[test]
    fn top_k_matches_a_stable_sort(scores in prop::collection::vec(prop::sample::select(vec![0.1f64, 0.5, 0.5, 0.9, 0.25]), 0..30), k in 0usize..8) {
        let mut idx: Vec<usize> = (0..scores.len()).collect();
        idx.sort_by(|&a, &b| scores[a].total_cmp(&scores[b])); // stable ascending
        idx.reverse();
        idx.truncate(k);
        prop_assert_eq!(top_k_by_score(&scores, k), idx);
    }
}
