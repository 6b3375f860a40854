//! The robust solver: properties and the comparison with the paper's procedure.

mod common;

use binpose_geom::robust::{robust_pose_from_segments, robust_pose_with_dimensions};
use binpose_geom::{pose_from_segments, GeomError, RobustConfig, Segment3};
use common::*;
use nalgebra::Point3;
use proptest::prelude::*;
use rand::Rng;
use rand::SeedableRng;

fn trial_strategy(scenario: Scenario) -> impl Strategy<Value = Trial> {
    (any::<u64>(), 0.0..2.5f64).prop_map(move |(seed, noise)| {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        make_trial(&mut rng, scenario, noise)
    })
}

proptest! {
    // Fixed seed: the comparison is a measurement, so CI sees the same cases every run.
    #![proptest_config(ProptestConfig {
        cases: 64,
        rng_seed: proptest::test_runner::RngSeed::Fixed(20240607),
        ..ProptestConfig::default()
    })]

    /// On clean input the robust solver is close to the paper's procedure on every case (within
    /// 1 mm and 0.3 deg; on average it is as accurate in translation and better in rotation, see
    /// `robust_beats_paper_on_corrupted_input`) and returns a proper rotation.
    #[test]
    fn clean_input_as_accurate_as_the_paper(t in trial_strategy(Scenario::Clean)) {
        let cfg = RobustConfig::default();
        let fit = robust_pose_with_dimensions(&t.segments, &t.scores, &t.dims, &cfg).unwrap();
        let paper = pose_from_segments(&t.segments, &t.scores, t.dims.height_mm).unwrap();
        let (rt, rr) = pose_error(&fit.pose, &t.pose);
        let (pt_, pr) = pose_error(&paper, &t.pose);
        prop_assert!(rt <= pt_ + 1.0, "robust {rt} mm vs paper {pt_} mm");
        prop_assert!(rr <= pr + 0.3, "robust {rr} deg vs paper {pr} deg");
        prop_assert!(orthonormality_defect(&fit.pose) < 1e-12);
        prop_assert!((fit.pose.rotation.matrix().determinant() - 1.0).abs() < 1e-12);
        prop_assert_eq!(fit.inliers.len(), 4);
        prop_assert!(fit.residual_mm < 5.0);
    }

    /// Distractors, duplicates and a missing side: per case, the robust pose is within 2 cm and
    /// 3 degrees, or else no worse than the paper's (both failing). How often
    /// each happens is measured by `robust_beats_paper_on_corrupted_input` and the table in
    /// docs/robust-solver.md.
    #[test]
    fn corrupted_input_robust_accurate_or_no_worse(t in prop_oneof![
        trial_strategy(Scenario::Distractors),
        trial_strategy(Scenario::Duplicates),
        trial_strategy(Scenario::MissingSide)
    ]) {
        let fit = robust_pose_with_dimensions(&t.segments, &t.scores, &t.dims, &RobustConfig::default()).unwrap();
        let (rt, rr) = pose_error(&fit.pose, &t.pose);
        let paper = pose_from_segments(&t.segments, &t.scores, t.dims.height_mm).ok().map(|p| pose_error(&p, &t.pose));
        let accurate = rt < 20.0 && rr < 3.0;
        let no_worse = paper.is_none_or(|(pt_, pr)| rt <= pt_ + 1.0 && rr <= pr + 0.2);
        prop_assert!(accurate || no_worse, "robust {rt} mm {rr} deg, paper {paper:?}");
    }

    /// Invariant to the order of the segments and of their endpoints.
    #[test]
    fn order_invariant(t in trial_strategy(Scenario::Distractors), flips in prop::collection::vec(any::<bool>(), 16), rot in 0usize..16) {
        let cfg = RobustConfig::default();
        let a = robust_pose_with_dimensions(&t.segments, &t.scores, &t.dims, &cfg).unwrap();
        let n = t.segments.len();
        let idx: Vec<usize> = (0..n).map(|k| (k + rot) % n).collect();
        let segs: Vec<Segment3> = idx.iter().zip(&flips).map(|(&i, &f)| if f { t.segments[i].reversed() } else { t.segments[i] }).collect();
        let scores: Vec<f64> = idx.iter().map(|&i| t.scores[i]).collect();
        let b = robust_pose_with_dimensions(&segs, &scores, &t.dims, &cfg).unwrap();
        let (dt, dr) = pose_error(&b.pose, &a.pose);
        prop_assert!(dt < 1e-6 && dr < 1e-6, "{dt} mm {dr} deg");
    }

    /// Exact recovery from noise-free edges, with or without the size given.
    #[test]
    fn exact_recovery(seed in any::<u64>()) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let t = make_trial(&mut rng, Scenario::Clean, 0.0);
        for top in [Some([t.dims.length_mm, t.dims.width_mm]), None] {
            let fit = robust_pose_from_segments(&t.segments, &t.scores, t.dims.height_mm, top, &RobustConfig::default()).unwrap();
            let (te, re) = pose_error(&fit.pose, &t.pose);
            prop_assert!(te < 1e-6 && re < 1e-6, "{top:?}: {te} mm {re} deg");
            prop_assert!((fit.top_size_mm[0] - t.dims.length_mm).abs() < 1e-6);
            prop_assert!(fit.residual_mm < 1e-6);
        }
    }
}

/// The comparison on fixed seeds: the robust solver is clearly better with distractors,
/// duplicates and a missing side, and no worse on clean input.
#[test]
fn robust_beats_paper_on_corrupted_input() {
    let cfg = RobustConfig::default();
    for sc in Scenario::ALL {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (mut paper, mut robust) = (Vec::new(), Vec::new());
        for _ in 0..150 {
            let t = make_trial(&mut rng, sc, 2.0);
            paper.push(
                pose_from_segments(&t.segments, &t.scores, t.dims.height_mm)
                    .ok()
                    .map(|p| pose_error(&p, &t.pose)),
            );
            robust.push(
                robust_pose_with_dimensions(&t.segments, &t.scores, &t.dims, &cfg)
                    .ok()
                    .map(|f| pose_error(&f.pose, &t.pose)),
            );
        }
        let (p, r) = (tally(&paper), tally(&robust));
        match sc {
            Scenario::Clean => {
                assert!(
                    r.mean_te_mm <= p.mean_te_mm * 1.02 && r.mean_re_deg <= p.mean_re_deg * 1.02,
                    "{sc:?}: {r:?} vs {p:?}"
                );
                assert_eq!(r.failures, 0);
            }
            _ => {
                assert!(
                    r.within_1cm_1deg >= 0.95,
                    "{sc:?}: robust within {}",
                    r.within_1cm_1deg
                );
                assert!(
                    r.within_1cm_1deg > p.within_1cm_1deg + 0.3,
                    "{sc:?}: {r:?} vs {p:?}"
                );
                assert!(
                    r.median_te_mm * 3.0 < p.median_te_mm,
                    "{sc:?}: {r:?} vs {p:?}"
                );
            }
        }
    }
}

#[test]
fn degenerate_input_is_a_typed_error() {
    let cfg = RobustConfig::default();
    let s = Segment3::from_array([0.0, 0.0, 1000.0, 100.0, 0.0, 1000.0]);
    assert!(matches!(
        robust_pose_from_segments(&[s], &[1.0], 100.0, None, &cfg),
        Err(GeomError::TooFewSegments { .. })
    ));
    assert!(matches!(
        robust_pose_from_segments(&[s, s], &[1.0], 100.0, None, &cfg),
        Err(GeomError::ScoreCountMismatch { .. })
    ));
    assert!(matches!(
        robust_pose_from_segments(&[s, s], &[1.0, 1.0], 0.0, None, &cfg),
        Err(GeomError::NonPositiveBinHeight { .. })
    ));
    assert!(matches!(
        robust_pose_from_segments(&[s, s], &[1.0, 1.0], 100.0, Some([0.0, 10.0]), &cfg),
        Err(GeomError::NonPositiveBinSize { .. })
    ));
    // Two copies of one segment span no plane.
    assert!(matches!(
        robust_pose_from_segments(&[s, s], &[1.0, 1.0], 100.0, None, &cfg),
        Err(GeomError::NoPlane { .. })
    ));
}

/// Sides along one axis only (here the two long sides of a 600 x 400 top) leave the rectangle
/// free to slide along them: a pose still comes back (the start's position along them), with
/// the plane, the direction and the position across them right.
#[test]
fn parallel_sides_only_give_the_constrained_part() {
    let cfg = RobustConfig::default();
    let a = Segment3::from_array([-300.0, -200.0, 1000.0, 300.0, -200.0, 1000.0]);
    let b = Segment3::from_array([-250.0, 200.0, 1000.0, 250.0, 200.0, 1000.0]);
    let fit =
        robust_pose_from_segments(&[a, b], &[1.0, 1.0], 200.0, Some([600.0, 400.0]), &cfg).unwrap();
    let (x, _, z) = fit.pose.axes();
    assert!(x.x.abs() > 0.999 && z.z < -0.999, "{:?}", fit.pose);
    let t = fit.pose.translation_mm;
    assert!(t.y.abs() < 1.0 && (t.z - 1100.0).abs() < 1.0, "{t:?}");
    // With a short side too the position is fixed.
    let c = Segment3::from_array([300.0, -200.0, 1000.0, 300.0, 200.0, 1000.0]);
    let fit = robust_pose_from_segments(&[a, b, c], &[1.0; 3], 200.0, Some([600.0, 400.0]), &cfg)
        .unwrap();
    assert!((fit.pose.translation_mm.x).abs() < 1.0, "{:?}", fit.pose);
}

/// The network's kind of error: every endpoint up to 30 mm off (uniform, per coordinate).
fn jitter(t: &Trial, mm: f64, rng: &mut impl rand::Rng) -> Vec<Segment3> {
    t.segments
        .iter()
        .take(4)
        .map(|s| {
            let mut v = s.to_array();
            for x in &mut v {
                *x += rng.random_range(-mm..mm);
            }
            Segment3::from_array(v)
        })
        .collect()
}

/// The paper's procedure and the robust solver (size given) on `trials` clean trials of
/// `seed`, each trial's segments and scores made by `corrupt`: their tallies.
fn paper_and_robust(
    seed: u64,
    trials: usize,
    mut corrupt: impl FnMut(&Trial, &mut rand_chacha::ChaCha8Rng) -> (Vec<Segment3>, Vec<f64>),
) -> (Tally, Tally) {
    let cfg = RobustConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut paper, mut robust) = (Vec::new(), Vec::new());
    for _ in 0..trials {
        let t = make_trial(&mut rng, Scenario::Clean, 0.0);
        let (segs, scores) = corrupt(&t, &mut rng);
        let (pe, re) = errors_of(&t, &segs, &scores, &cfg);
        paper.push(pe);
        robust.push(re);
    }
    (tally(&paper), tally(&robust))
}

/// Errors (mm, deg) of a solver on one trial; `None` for a failure.
type Errors = Option<(f64, f64)>;

/// The paper's and the robust solver's errors on `segs` against trial `t`'s pose, the robust
/// one given `t`'s size.
fn errors_of(t: &Trial, segs: &[Segment3], scores: &[f64], cfg: &RobustConfig) -> (Errors, Errors) {
    (
        pose_from_segments(segs, scores, t.dims.height_mm)
            .ok()
            .map(|p| pose_error(&p, &t.pose)),
        robust_pose_with_dimensions(segs, scores, &t.dims, cfg)
            .ok()
            .map(|f| pose_error(&f.pose, &t.pose)),
    )
}

/// The four top edges of trial `t` with its sides at `[+x, -x, +y, -y]` (bin frame, mm) at
/// height `z`, each corner jittered by up to `noise` mm per coordinate, in the camera frame.
fn sides_at(
    t: &Trial,
    [xp, xm, yp, ym]: [f64; 4],
    z: f64,
    noise: f64,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Vec<Segment3> {
    let iso = t.pose.isometry();
    let mut corner = |x: f64, y: f64| {
        let mut q = Point3::new(x, y, z);
        for v in q.coords.iter_mut() {
            *v += rng.random_range(-noise..noise);
        }
        iso * q
    };
    vec![
        Segment3::new(corner(xp, ym), corner(xp, yp)),
        Segment3::new(corner(xm, ym), corner(xm, yp)),
        Segment3::new(corner(xm, yp), corner(xp, yp)),
        Segment3::new(corner(xm, ym), corner(xp, ym)),
    ]
}

/// Four edges each 30 mm off (the consensus gates reject most such sets): never a failure,
/// the mean rotation error no worse than the paper's procedure and the mean translation error
/// within 5% of it (measured: 10.65 mm against 10.58, 3.21 deg against 3.61).
#[test]
fn noisy_edges_never_fail_and_match_the_paper() {
    let (p, r) = paper_and_robust(21, 150, |t, rng| {
        (jitter(t, 30.0, rng), vec![0.9, 0.85, 0.8, 0.75])
    });
    assert_eq!(r.failures, 0);
    assert!(
        r.mean_te_mm <= 1.05 * p.mean_te_mm && r.mean_re_deg <= p.mean_re_deg,
        "robust {r:?} vs paper {p:?}"
    );
}

/// The top's four side lines each moved across by up to 25 mm (a weak detector's edges are
/// whole lines off, not jittered ends), the segments running between the moved lines'
/// corners: the consensus gates (15 mm) keep two to four sides, and a consensus of three
/// would place the centre along the fourth side's axis from the opposite side alone. With the
/// fourth side near its place the hypotheses decide, using both: the mean translation error
/// within 3% of the paper's procedure (which averages the corners) and the median rotation
/// error no worse (measured: 13.73 mm against 13.49, 0.159 deg against 0.178; with every
/// consensus of three standing, as before, 15.52 mm: this test fails).
#[test]
fn sides_off_as_a_whole_use_all_four() {
    let (p, r) = paper_and_robust(23, 200, |t, rng| {
        let (hl, hw, z) = (
            t.dims.length_mm / 2.0,
            t.dims.width_mm / 2.0,
            t.dims.height_mm / 2.0,
        );
        let off: Vec<f64> = (0..4).map(|_| rng.random_range(-25.0..25.0)).collect();
        let sides = [hl + off[0], -(hl + off[1]), hw + off[2], -(hw + off[3])];
        (sides_at(t, sides, z, 2.0, rng), t.scores.clone())
    });
    assert_eq!(r.failures, 0);
    assert!(
        r.mean_te_mm <= 1.03 * p.mean_te_mm && r.median_re_deg <= p.median_re_deg,
        "robust {r:?} vs paper {p:?}"
    );
}

/// The four sides seen inset alike (the rectangle they make 10-20% short along the length,
/// centred on the bin's): the given size cannot fit both short sides, and the result is centred
/// between them, not snapped onto one (the paper's closed form averages them the same way).
#[test]
fn sides_seen_inset_alike_centre_between_them() {
    let (p, r) = paper_and_robust(29, 100, |t, rng| {
        let (hl, hw, z) = (
            t.dims.length_mm / 2.0,
            t.dims.width_mm / 2.0,
            t.dims.height_mm / 2.0,
        );
        let inset = rng.random_range(0.1..0.2) * t.dims.length_mm / 2.0;
        let sides = [hl - inset, -(hl - inset), hw, -hw];
        (sides_at(t, sides, z, 1.0, rng), t.scores.clone())
    });
    assert_eq!(r.failures, 0);
    // Snapped onto one short side, the centre would be 15-40 mm off.
    assert!(
        r.mean_te_mm <= 5.0 && r.mean_te_mm <= p.mean_te_mm + 1.0,
        "robust {r:?} vs paper {p:?}"
    );
}

/// The network's outline commonly comes out a few percent small on every side alike. On a
/// top whose sides differ by 7-12% a given size fitted to such an outline can lie turned by 90
/// degrees (one pair of sides snapped onto its segments, the other pair left as outliers costs
/// less than both pairs a few centimetres off; seen on validation scans of a 472 x 422 mm bin,
/// each side about 8% short). The layout follows the outline's proportions, as the paper's
/// closed form does: no trial turned, the rotation error no worse than the paper's.
#[test]
fn an_outline_short_alike_keeps_its_layout() {
    let cfg = RobustConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(41);
    let (mut paper, mut robust) = (Vec::new(), Vec::new());
    for _ in 0..150 {
        let t0 = make_trial(&mut rng, Scenario::Clean, 0.0);
        let l = t0.dims.length_mm;
        let t = Trial {
            dims: dims(l, l * rng.random_range(0.88..0.93), t0.dims.height_mm),
            ..t0
        };
        let shrink = rng.random_range(0.88..0.94);
        let (hl, hw) = (
            shrink * t.dims.length_mm / 2.0,
            shrink * t.dims.width_mm / 2.0,
        );
        let segs = sides_at(
            &t,
            [hl, -hl, hw, -hw],
            t.dims.height_mm / 2.0,
            3.0,
            &mut rng,
        );
        let scores = [0.9, 0.85, 0.8, 0.75];
        let (pe, re) = errors_of(&t, &segs, &scores, &cfg);
        paper.push(pe);
        robust.push(re);
    }
    let turned = robust.iter().flatten().filter(|e| e.1 > 45.0).count();
    let (p, r) = (tally(&paper), tally(&robust));
    assert_eq!(r.failures, 0);
    assert_eq!(turned, 0, "robust {r:?} vs paper {p:?}");
    assert!(
        r.mean_re_deg <= p.mean_re_deg && r.mean_te_mm <= p.mean_te_mm + 1.0,
        "robust {r:?} vs paper {p:?}"
    );
}

/// One of four edges replaced by a random segment: the robust error at most a third of the
/// paper's (means over 150 trials).
#[test]
fn one_outlier_of_four_costs_a_third_of_the_paper_error() {
    let cfg = RobustConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(22);
    let (mut paper, mut robust) = (Vec::new(), Vec::new());
    for k in 0..150 {
        let t = make_trial(&mut rng, Scenario::Clean, 0.0);
        let mut segs = jitter(&t, 5.0, &mut rng);
        let c = t.pose.translation_mm;
        let mut end = || {
            Point3::new(
                c.x + rng.random_range(-500.0..500.0),
                c.y + rng.random_range(-500.0..500.0),
                c.z + rng.random_range(-300.0..300.0),
            )
        };
        segs[k % 4] = Segment3::new(end(), end());
        let scores = [0.9, 0.85, 0.8, 0.75];
        let (pe, re) = errors_of(&t, &segs, &scores, &cfg);
        paper.push(pe);
        robust.push(re);
    }
    let (p, r) = (tally(&paper), tally(&robust));
    assert_eq!(r.failures, 0);
    assert!(
        r.mean_te_mm * 3.0 <= p.mean_te_mm && r.mean_re_deg * 3.0 <= p.mean_re_deg,
        "robust {r:?} vs paper {p:?}"
    );
}

proptest! {
    #[test]
    fn never_panics(lines in prop::collection::vec(prop::array::uniform6(-1e3..1e3f64), 0..10),
        scores in prop::collection::vec(0.0..1.0f64, 0..10), h in -10.0..300.0f64) {
        let segs: Vec<Segment3> = lines.iter().map(|l| Segment3::from_array(*l)).collect();
        if let Ok(f) = robust_pose_from_segments(&segs, &scores, h, None, &RobustConfig::default()) {
            prop_assert!(orthonormality_defect(&f.pose) < 1e-9);
        }
    }
}

/// The network's four segments on a validation scan (`synth_val_0000` view 17, bin 570 x 395 x
/// 220 mm): the long sides about 35 mm too long. The consensus fit once counted both long
/// segments as on their sides' lines while the rectangle had slid a whole length along them
/// (60 cm off, residual 0.9 mm); an inlier must lie within its side's extent.
#[test]
fn segments_beyond_the_corners_do_not_slide_the_rectangle() {
    let s = |a: [f64; 3], b: [f64; 3]| Segment3::new(Point3::from(a), Point3::from(b));
    let segments = [
        s([331.79, 15.05, 1237.17], [-1.30, 191.22, 1335.12]),
        s([336.46, 19.73, 1234.60], [74.10, -526.54, 1268.05]),
        s([-4.13, 190.65, 1336.55], [-263.23, -350.60, 1368.31]),
        s([72.19, -522.86, 1267.18], [-258.74, -357.67, 1367.23]),
    ];
    let truth = nalgebra::Vector3::new(65.71, -158.55, 1403.29);
    let dims = binpose_geom::BinDimensions::new(570.0, 395.0, 220.0).unwrap();
    let fit =
        robust_pose_with_dimensions(&segments, &[1.0; 4], &dims, &RobustConfig::default()).unwrap();
    let paper = pose_from_segments(&segments, &[1.0; 4], 220.0).unwrap();
    let off = (fit.pose.translation_mm - truth).norm();
    let paper_off = (paper.translation_mm - truth).norm();
    assert!(
        off < 40.0,
        "robust {off:.1} mm off (paper {paper_off:.1} mm)"
    );
}
