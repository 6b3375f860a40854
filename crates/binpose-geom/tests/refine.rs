#![allow(clippy::unwrap_used)]
//! Refinement against synthetic point sets: a bin's rim, walls, floor and clutter sampled
//! analytically, seen by a camera looking down.

use binpose_geom::refine::{
    outline_in_view, refine_pose, rim_noise_mm, score_at_sigma, score_pose, BinBox, FitQuality,
    RefineConfig,
};
use binpose_geom::topsize::{refine_pose_free_size, top_guess_from_segments};
use binpose_geom::{BinDimensions, GeomError, Pose};
use nalgebra::{Point3, Rotation3, Vector2, Vector3};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Points (camera mm) of a bin of `bin` size at `pose`: rim top face (wall 6 mm), the walls'
/// upper parts inside and out, the bin floor, a clutter box, and the floor around.
fn scene(bin: &BinBox, pose: &Pose, spacing: f64, clutter: bool, seed: u64) -> Vec<[f32; 3]> {
    scene_walls(bin, pose, spacing, clutter, seed, false)
}

/// [`scene`], the walls' heights on the grid (`jitter` false) or jittered within a grid step
/// (a scan of a wall has no preferred heights; the grid's rows stack like ledges).
fn scene_walls(
    bin: &BinBox,
    pose: &Pose,
    spacing: f64,
    clutter: bool,
    seed: u64,
    jitter: bool,
) -> Vec<[f32; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (l, w, h) = (bin.length_mm / 2.0, bin.width_mm / 2.0, bin.height_mm / 2.0);
    let t = 6.0;
    let mut local: Vec<Point3<f64>> = Vec::new();
    let grid = |a0: f64, a1: f64| {
        let n = ((a1 - a0) / spacing).ceil() as usize;
        (0..=n).map(move |i| a0 + (a1 - a0) * i as f64 / n.max(1) as f64)
    };
    // Rim top face.
    for x in grid(-l, l) {
        for y in grid(-w, w) {
            if x.abs() > l - t || y.abs() > w - t {
                local.push(Point3::new(x, y, h));
            }
        }
    }
    // Outer walls of the +x and +y sides, inner walls of the -x and -y sides (upper half).
    for z in grid(0.0, h - spacing) {
        let mut zj = || {
            if jitter {
                (z + spacing * (rng.random::<f64>() - 0.5)).min(h - spacing)
            } else {
                z
            }
        };
        for y in grid(-w, w) {
            local.push(Point3::new(l, y, zj()));
            local.push(Point3::new(-l + t, y.clamp(-w + t, w - t), zj()));
        }
        for x in grid(-l, l) {
            local.push(Point3::new(x, w, zj()));
            local.push(Point3::new(x.clamp(-l + t, l - t), -w + t, zj()));
        }
    }
    // Bin floor and scene floor.
    for x in grid(-l + t, l - t) {
        for y in grid(-w + t, w - t) {
            local.push(Point3::new(x, y, -h + 8.0));
        }
    }
    for x in grid(-l - 200.0, l + 200.0) {
        for y in grid(-w - 200.0, w + 200.0) {
            if x.abs() > l || y.abs() > w {
                local.push(Point3::new(x, y, -h));
            }
        }
    }
    if clutter {
        // A box close to the +x wall, its top 30 mm below the rim; and one reaching above it.
        for x in grid(l - 80.0, l - 12.0) {
            for y in grid(-60.0, 60.0) {
                local.push(Point3::new(x, y, h - 30.0));
            }
        }
        for x in grid(-60.0, 0.0) {
            for y in grid(-40.0, 40.0) {
                local.push(Point3::new(x, y, h + 40.0));
            }
        }
    }
    to_camera(&local, pose, &mut rng)
}

/// Bin-frame points to the camera's frame at `pose`, with +-0.4 mm of depth noise.
fn to_camera(local: &[Point3<f64>], pose: &Pose, rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
    local
        .iter()
        .map(|p| {
            let c = pose.transform_bin_to_camera(p);
            let n = 0.4 * (rng.random::<f64>() - 0.5) * 2.0;
            [c.x as f32, c.y as f32, (c.z + n) as f32]
        })
        .collect()
}

fn truth() -> Pose {
    // Camera looking down at the bin, slightly tilted.
    let r = Rotation3::from_euler_angles(std::f64::consts::PI - 0.15, 0.1, 0.6);
    Pose::new(r, Vector3::new(40.0, -25.0, 1250.0))
}

fn perturb(p: &Pose, t_mm: f64, r_deg: f64, rng: &mut ChaCha8Rng) -> Pose {
    let mut unit = || {
        let v = Vector3::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        );
        v.normalize()
    };
    let axis = unit();
    let dir = unit();
    let rot = Rotation3::new(axis * r_deg.to_radians());
    Pose::new(p.rotation * rot, p.translation_mm + dir * t_mm)
}

/// (e_TE mm, e_RE deg) with the bin's 180 degree symmetry.
fn errors(gt: &Pose, p: &Pose) -> (f64, f64) {
    let angle = |a: &Pose| (a.rotation.inverse() * p.rotation).angle().to_degrees();
    (
        (gt.translation_mm - p.translation_mm).norm(),
        angle(gt).min(angle(&gt.symmetric_twin())),
    )
}

fn bin() -> BinBox {
    BinDimensions::new(600.0, 400.0, 250.0).unwrap()
}

#[test]
fn converges_from_network_sized_errors() {
    let gt = truth();
    let pts = scene(&bin(), &gt, 3.0, true, 1);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let cfg = RefineConfig::default();
    for trial in 0..6 {
        let (t, r) = if trial % 2 == 0 {
            (50.0, 12.0)
        } else {
            (20.0, 5.0)
        };
        let start = perturb(&gt, t, r, &mut rng);
        let out = refine_pose(&pts, &start, &bin(), &cfg).unwrap();
        let (et, er) = errors(&gt, &out.pose);
        assert!(out.improved, "trial {trial}: not improved");
        assert!(et < 3.0 && er < 0.5, "trial {trial}: {et} mm, {er} deg");
        assert!(out.fit.score > out.start_fit.score);
        assert!(out.fit.coverage > 0.9, "coverage {}", out.fit.coverage);
    }
}

#[test]
fn clutter_and_floor_do_not_pull_the_fit() {
    // Starting at the truth, refinement stays there despite the clutter and floor points.
    let gt = truth();
    let pts = scene(&bin(), &gt, 3.0, true, 2);
    let out = refine_pose(&pts, &gt, &bin(), &RefineConfig::default()).unwrap();
    let (et, er) = errors(&gt, &out.pose);
    assert!(et < 1.5 && er < 0.2, "{et} mm {er} deg");
}

/// The points `fit_points` takes give the refinement of the whole scan, to the bit (a
/// subsampled scan with missing points, a near-square bin, every round of the weak fit's
/// offsets); and the hypotheses refined on one thread or on four give the same result.
#[test]
fn fit_points_and_thread_counts_do_not_change_the_refinement() {
    use binpose_geom::refine::fit_points;
    let sq = BinDimensions::new(420.0, 380.0, 200.0).unwrap();
    let gt = truth();
    let mut pts = scene(&sq, &gt, 3.0, true, 5);
    for p in pts.iter_mut().step_by(7) {
        *p = [0.0; 3];
    }
    // (A score no fit reaches: every fit is weak, so every round of offsets runs.)
    let cfg = RefineConfig {
        fine_max_points: pts.len() / 5,
        min_score: 0.99,
        ..RefineConfig::default()
    };
    let start = Pose::new(
        gt.rotation,
        gt.translation_mm + Vector3::new(70.0, -40.0, 10.0),
    );
    let on = |threads: usize, points: &[[f32; 3]]| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| refine_pose(points, &start, &sq, &cfg).unwrap())
    };
    let whole = on(1, &pts);
    assert!(cfg.is_weak(&whole.fit), "{whole:?}");
    let fit = fit_points(&pts, &cfg);
    assert!(fit.len() <= cfg.fine_max_points && fit.len() > cfg.fine_max_points / 2);
    assert_eq!(on(1, &fit), whole);
    assert_eq!(on(4, &pts), whole);
}

#[test]
fn near_square_bin_recovers_from_a_quarter_turn() {
    let sq = BinDimensions::new(420.0, 380.0, 200.0).unwrap();
    let gt = truth();
    let pts = scene(&sq, &gt, 3.0, false, 3);
    let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
    let start = Pose::new(
        gt.rotation * rz,
        gt.translation_mm + Vector3::new(10.0, 5.0, 0.0),
    );
    let out = refine_pose(&pts, &start, &sq, &RefineConfig::default()).unwrap();
    let (et, er) = errors(&gt, &out.pose);
    assert_eq!(out.hypothesis, 1);
    assert!(et < 3.0 && er < 0.5, "{et} mm {er} deg");
}

#[test]
fn degenerate_inputs_give_typed_errors() {
    let cfg = RefineConfig::default();
    let gt = truth();
    // No points at all.
    assert!(matches!(
        refine_pose(&[], &gt, &bin(), &cfg),
        Err(GeomError::NoPlane { .. })
    ));
    // Only missing points.
    assert!(matches!(
        refine_pose(&vec![[0.0; 3]; 1000], &gt, &bin(), &cfg),
        Err(GeomError::NoPlane { .. })
    ));
    // Points far from the posed bin.
    let far: Vec<[f32; 3]> = (0..2000)
        .map(|i| [5000.0 + i as f32, 0.0, 9000.0])
        .collect();
    assert!(matches!(
        refine_pose(&far, &gt, &bin(), &cfg),
        Err(GeomError::NoPlane { .. })
    ));
    // A bad bin.
    let bad = BinBox {
        length_mm: -1.0,
        width_mm: 400.0,
        height_mm: 100.0,
    };
    assert!(matches!(
        refine_pose(&far, &gt, &bad, &cfg),
        Err(GeomError::NonPositiveBinSize { .. })
    ));
    // A non-finite start.
    let nan = Pose::new(gt.rotation, Vector3::new(f64::NAN, 0.0, 0.0));
    assert!(matches!(
        refine_pose(&far, &nan, &bin(), &cfg),
        Err(GeomError::NonFinite { .. })
    ));
}

#[test]
fn score_ranks_truth_above_shifted_poses() {
    let gt = truth();
    let pts = scene(&bin(), &gt, 3.0, true, 4);
    let cfg = RefineConfig::default();
    let at_truth = score_pose(&pts, &gt, &bin(), &cfg).unwrap();
    let (x, _, _) = gt.axes();
    let shifted = Pose::new(gt.rotation, gt.translation_mm + 8.0 * x);
    let off = score_pose(&pts, &shifted, &bin(), &cfg).unwrap();
    assert!(at_truth.score > off.score, "{at_truth:?} vs {off:?}");
    assert!(at_truth.coverage > 0.95);
    assert!(at_truth.rim_inliers > 1000 && at_truth.wall_inliers > 100);
}

proptest! {
    // Fixed seed: the same cases every run (the bound below is a measurement over them).
    #![proptest_config(ProptestConfig {
        cases: 12,
        rng_seed: proptest::test_runner::RngSeed::Fixed(20261217),
        ..ProptestConfig::default()
    })]

    /// From any start within the network's error range (up to 60 mm and 12 degrees off), the
    /// refinement succeeds and lands on the bin: an error, a wrong local optimum or a start
    /// returned unimproved all fail.
    #[test]
    fn converges_from_any_start_in_range(seed in 0u64..1000, t in 0.0f64..60.0, r in 0.0f64..12.0) {
        let gt = truth();
        let pts = scene(&bin(), &gt, 6.0, true, seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let start = perturb(&gt, t, r, &mut rng);
        let out = refine_pose(&pts, &start, &bin(), &RefineConfig::default());
        prop_assert!(out.is_ok(), "{:?}", out.err());
        let out = out.unwrap();
        let (et, er) = errors(&gt, &out.pose);
        // Within one point spacing (6 mm) and 1 degree.
        prop_assert!(et < 6.0 && er < 1.0, "{} mm, {} deg from {} mm / {} deg", et, er, t, r);
        prop_assert!(out.fit.score >= out.start_fit.score);
    }
}

/// Height only: from a top guessed 40 mm short and 30 mm long, the free-size refinement finds
/// the true top (both axes measured) and the pose.
#[test]
fn free_size_recovers_the_top_from_a_wrong_guess() {
    let gt = truth();
    let pts = scene(&bin(), &gt, 3.0, true, 11);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let cfg = RefineConfig::default();
    for (trial, guess) in [[560.0, 430.0], [640.0, 370.0], [600.0, 400.0]]
        .into_iter()
        .enumerate()
    {
        let start = perturb(&gt, 20.0, 4.0, &mut rng);
        let bin_guess = BinDimensions::new(guess[0], guess[1], 250.0).unwrap();
        let out = refine_pose_free_size(&pts, 0, &start, &bin_guess, &cfg).unwrap();
        let (et, er) = errors(&gt, &out.refinement.pose);
        assert_eq!(out.top.measured, [true, true], "trial {trial}");
        assert!(
            (out.top.length_mm - 600.0).abs() < 3.0 && (out.top.width_mm - 400.0).abs() < 3.0,
            "trial {trial}: {:?}",
            out.top
        );
        assert!(et < 3.0 && er < 0.5, "trial {trial}: {et} mm, {er} deg");
    }
}

/// Renders camera-frame points into a row-major structured cloud (pinhole, focal `f` px,
/// centre of the `w x h` image, nearest point per pixel), keeping columns `cols` and rows
/// `rows` only: the frame of a camera that sees part of the scene. Returns the cloud and its
/// width.
fn structured(
    pts: &[[f32; 3]],
    f: f64,
    (w, h): (usize, usize),
    cols: std::ops::Range<usize>,
    rows: std::ops::Range<usize>,
) -> (Vec<[f32; 3]>, usize) {
    let cw = cols.end - cols.start;
    let mut img = vec![[0f32; 3]; cw * (rows.end - rows.start)];
    for p in pts {
        let z = f64::from(p[2]);
        if z <= 0.0 {
            continue;
        }
        let u = (f * f64::from(p[0]) / z + w as f64 / 2.0).floor();
        let v = (f * f64::from(p[1]) / z + h as f64 / 2.0).floor();
        if u < 0.0 || v < 0.0 {
            continue;
        }
        let (u, v) = (u as usize, v as usize);
        if !cols.contains(&u) || !rows.contains(&v) {
            continue;
        }
        let k = (v - rows.start) * cw + (u - cols.start);
        if img[k][2] == 0.0 || img[k][2] > p[2] {
            img[k] = *p;
        }
    }
    (img, cw)
}

/// The frame cuts the bin's +x side: with the image layout that axis is not measured; its
/// cut side lies between the end of the rim in view and the guess where the guess reaches
/// past the rim in view, and is pushed out to the end of the rim in view where it does not;
/// the other axis is measured, and the pose is still right.
#[test]
fn free_size_keeps_the_guess_for_an_axis_cut_by_the_frame() {
    let gt = truth();
    let pts = scene(&bin(), &gt, 1.5, false, 12);
    let (w, h, f) = (800usize, 600usize, 700.0);
    let project = |x: f64| {
        let c = gt.transform_bin_to_camera(&Point3::new(x, 0.0, 125.0));
        (
            f * c.x / c.z + w as f64 / 2.0,
            f * c.y / c.z + h as f64 / 2.0,
        )
    };
    // Cut where the bin's x = +180 mm projects, on the image axis +x runs along most.
    let ((u0, v0), (u1, v1)) = (project(180.0), project(300.0));
    let (cols, rows) = if (u1 - u0).abs() > (v1 - v0).abs() {
        if u1 > u0 {
            (0..u0 as usize, 0..h)
        } else {
            (u0 as usize..w, 0..h)
        }
    } else if v1 > v0 {
        (0..w, 0..v0 as usize)
    } else {
        (0..w, v0 as usize..h)
    };
    let (cloud, width) = structured(&pts, f, (w, h), cols, rows);
    let cfg = RefineConfig::default();
    // A guess of length `length`: the x axis not measured, its length strictly between `lo`
    // and `hi`, the rotation right.
    let run = |length: f64, lo: f64, hi: f64| {
        let guess = BinDimensions::new(length, 380.0, 250.0).unwrap();
        let out = refine_pose_free_size(&cloud, width, &gt, &guess, &cfg).unwrap();
        assert_eq!(out.top.measured, [false, true], "{:?}", out.top);
        assert!(
            out.top.length_mm > lo && out.top.length_mm < hi,
            "{:?}",
            out.top
        );
        let (_, er) = errors(&gt, &out.refinement.pose);
        assert!(er < 1.0, "{er} deg");
        out
    };
    // The guess (620: +-310) reaches past the rim in view (x = -300 to +180, farther out on
    // some rows): the cut side stays between the end of the rim in view and the guess (the
    // rounds' refinements can move it in to the rim's end in view: 600 here).
    let out = run(620.0, 595.0, 621.0);
    assert!((out.top.width_mm - 400.0).abs() < 4.0, "{:?}", out.top);
    // A guess shorter than the rim in view (420: +-210; the frame cuts the rim from x = +180
    // on, farther out on some rows): the cut side is pushed out to where the rim leaves the
    // image, at least 480 mm from the seen side, and not past the true 600.
    run(420.0, 475.0, 605.0);
}

/// Points (camera mm) of a bin seen from inside its outline: the rim's top face (wall 6 mm),
/// the four walls' inner faces from the rim down to the floor, the bin's floor and the floor
/// around; with `box_face`, a box standing on the bin's floor, its face towards the centre at
/// x = +250 and its top 120 mm above the floor.
fn scene_inside(bin: &BinBox, pose: &Pose, spacing: f64, box_face: bool) -> Vec<[f32; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let (l, w, h) = (bin.length_mm / 2.0, bin.width_mm / 2.0, bin.height_mm / 2.0);
    let t = 6.0;
    let grid = |a0: f64, a1: f64| {
        let n = ((a1 - a0) / spacing).ceil() as usize;
        (0..=n).map(move |i| a0 + (a1 - a0) * i as f64 / n.max(1) as f64)
    };
    let mut local: Vec<Point3<f64>> = Vec::new();
    for x in grid(-l, l) {
        for y in grid(-w, w) {
            if x.abs() > l - t || y.abs() > w - t {
                local.push(Point3::new(x, y, h));
            }
        }
    }
    for z in grid(-h + 8.0, h - spacing) {
        for y in grid(-w + t, w - t) {
            local.push(Point3::new(l - t, y, z));
            local.push(Point3::new(-l + t, y, z));
        }
        for x in grid(-l + t, l - t) {
            local.push(Point3::new(x, w - t, z));
            local.push(Point3::new(x, -w + t, z));
        }
    }
    let (bx, by, bz) = (250.0, 80.0, -h + 8.0 + 120.0);
    for x in grid(-l + t, l - t) {
        for y in grid(-w + t, w - t) {
            if !(box_face && x >= bx && y.abs() <= by) {
                local.push(Point3::new(x, y, -h + 8.0));
            }
        }
    }
    if box_face {
        for x in grid(bx, l - t) {
            for y in grid(-by, by) {
                local.push(Point3::new(x, y, bz));
            }
        }
        for z in grid(-h + 8.0, bz) {
            for y in grid(-by, by) {
                local.push(Point3::new(bx, y, z));
            }
        }
    }
    for x in grid(-l - 200.0, l + 200.0) {
        for y in grid(-w - 200.0, w + 200.0) {
            if x.abs() > l || y.abs() > w {
                local.push(Point3::new(x, y, -h));
            }
        }
    }
    to_camera(&local, pose, &mut rng)
}

/// A close view: the frame cuts the bin's +x rim at x = +250 (of +300), but deeper in the bin
/// the +x wall's inner face is in view (deeper points lie nearer the optical axis). The cut
/// side is placed by that face and the walls' thickness behind the measured edges: the
/// length is the true one (the rim in view alone gives about 550 mm), also with a box
/// standing inside in front of the wall (its face has its own top beyond it: not the wall).
#[test]
fn free_size_places_a_side_cut_by_the_frame_by_its_inner_wall() {
    // Looking down on the bin from 575 mm above its rim, the optical axis near its centre.
    let r = Rotation3::from_euler_angles(std::f64::consts::PI - 0.03, 0.02, 0.04);
    let gt = Pose::new(r, Vector3::new(20.0, -15.0, 700.0));
    let (w, h, f) = (800usize, 600usize, 500.0);
    let project = |x: f64, y: f64| {
        let c = gt.transform_bin_to_camera(&Point3::new(x, y, 125.0));
        Vector2::new(
            f * c.x / c.z + w as f64 / 2.0,
            f * c.y / c.z + h as f64 / 2.0,
        )
    };
    // Cut on the image axis +x runs along most, where the rim's x = +250 is nearest the
    // centre: the whole +x side is out of view.
    let along = project(300.0, 0.0) - project(0.0, 0.0);
    let (a, b) = (project(250.0, -200.0), project(250.0, 200.0));
    let (cols, rows) = if along.x.abs() > along.y.abs() {
        if along.x > 0.0 {
            (0..a.x.min(b.x) as usize, 0..h)
        } else {
            (a.x.max(b.x) as usize..w, 0..h)
        }
    } else if along.y > 0.0 {
        (0..w, 0..a.y.min(b.y) as usize)
    } else {
        (0..w, a.y.max(b.y) as usize..h)
    };
    let cfg = RefineConfig::default();
    for box_face in [false, true] {
        let pts = scene_inside(&bin(), &gt, 2.0, box_face);
        let (cloud, width) = structured(&pts, f, (w, h), cols.clone(), rows.clone());
        // The rim in view reaches x = +250 and the image's frame.
        let guess = BinDimensions::new(500.0, 380.0, 250.0).unwrap();
        let out = refine_pose_free_size(&cloud, width, &gt, &guess, &cfg).unwrap();
        assert_eq!(out.top.measured, [false, true], "{:?}", out.top);
        assert!(
            (out.top.length_mm - 600.0).abs() < 5.0,
            "{box_face}: {:?}",
            out.top
        );
        assert!((out.top.width_mm - 400.0).abs() < 4.0, "{:?}", out.top);
        let (et, er) = errors(&gt, &out.refinement.pose);
        assert!(et < 3.0 && er < 0.5, "{box_face}: {et} mm, {er} deg");
    }
}

/// The guess from the segments of a perfect detection is the true top.
#[test]
fn top_guess_from_exact_segments() {
    let gt = truth();
    let edges = bin().top_edges_camera_mm(&gt);
    let g = top_guess_from_segments(&gt, &edges, &[0.9, 0.8, 0.7, 0.6]).unwrap();
    assert!(
        (g[0] - 600.0).abs() < 1e-6 && (g[1] - 400.0).abs() < 1e-6,
        "{g:?}"
    );
    // Degenerate: every segment at the centre.
    let c = Point3::from(gt.translation_mm);
    let tiny = [binpose_geom::Segment3::new(c, c); 4];
    assert!(top_guess_from_segments(&gt, &tiny, &[0.9; 4]).is_none());
}

/// A rectangle of the bin's size lying on a flat floor has rim-level points all around it
/// (full coverage, a perfect plane) but nothing drops at its outline: it must score far below
/// the true bin, and the refinement must not move onto it.
#[test]
fn rectangle_on_open_floor_scores_low() {
    let gt = truth();
    let mut pts = scene(&bin(), &gt, 4.0, false, 5);
    let (x, _, z) = gt.axes();
    // A wide floor beside the bin (at the scene floor's height), 1 m along the bin's x axis.
    let h = bin().height_mm;
    for i in 0..250 {
        for j in 0..200 {
            let p = gt.translation_mm
                + x * (900.0 + 4.0 * i as f64)
                + gt.axes().1 * (-400.0 + 4.0 * j as f64)
                - z * (h / 2.0);
            pts.push([p.x as f32, p.y as f32, p.z as f32]);
        }
    }
    let cfg = RefineConfig::default();
    let on_floor = Pose::new(gt.rotation, gt.translation_mm + x * 1400.0 - z * h);
    let fake = score_pose(&pts, &on_floor, &bin(), &cfg).unwrap();
    let real = score_pose(&pts, &gt, &bin(), &cfg).unwrap();
    assert!(fake.coverage > 0.9, "{fake:?}");
    assert!(fake.edge_drop < 0.1, "{fake:?}");
    assert!(fake.score < 0.1 && real.score > 0.6, "{fake:?} vs {real:?}");
    assert!(real.edge_drop > 0.9, "{real:?}");
}

/// Part of the bin out of view (its -x end cut off), the start slid 160 mm along the length
/// and turned a little: the far shifts find the rim again.
#[test]
fn recovers_a_start_slid_along_a_partly_visible_bin() {
    let gt = truth();
    let b = bin();
    let (x, _, _) = gt.axes();
    let cut = -b.length_mm / 2.0 + 150.0;
    let pts: Vec<[f32; 3]> = scene(&b, &gt, 4.0, true, 6)
        .into_iter()
        .filter(|p| {
            let v = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - gt.translation_mm;
            v.dot(&x) > cut
        })
        .collect();
    let start = Pose::new(
        gt.rotation * Rotation3::from_axis_angle(&Vector3::z_axis(), 4f64.to_radians()),
        gt.translation_mm + x * 160.0,
    );
    let out = refine_pose(&pts, &start, &b, &RefineConfig::default()).unwrap();
    let (e_t, e_r) = errors(&gt, &out.pose);
    assert!(e_t < 5.0 && e_r < 0.5, "{e_t} mm {e_r} deg, {:?}", out.fit);
}

/// The scene's points plus a flange around the outside: its upper face `width` wide, `drop`
/// below the rim (and more points on it than on the rim's 6 mm top face).
fn scene_with_flange(bin: &BinBox, pose: &Pose, width: f64, drop: f64, seed: u64) -> Vec<[f32; 3]> {
    let mut pts = scene_walls(bin, pose, 3.0, true, seed, true);
    let (l, w, h) = (bin.length_mm / 2.0, bin.width_mm / 2.0, bin.height_mm / 2.0);
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 1);
    let (lx, ly) = (l + width, w + width);
    let outside = |x: f64, y: f64| x.abs() > l || y.abs() > w;
    pts.extend(flat_patch(
        pose,
        [-lx, lx],
        [-ly, ly],
        h - drop,
        outside,
        &mut rng,
    ));
    pts
}

/// A flat patch (camera mm) at bin height `z` over `xs` x `ys` (bin frame) on a 3 mm grid, the
/// points `keep` accepts, with +-0.4 mm of depth noise.
fn flat_patch(
    pose: &Pose,
    xs: [f64; 2],
    ys: [f64; 2],
    z: f64,
    keep: impl Fn(f64, f64) -> bool,
    rng: &mut ChaCha8Rng,
) -> Vec<[f32; 3]> {
    let n = |a: [f64; 2]| ((a[1] - a[0]) / 3.0).ceil().max(1.0) as usize;
    let (nx, ny) = (n(xs), n(ys));
    let mut out = Vec::new();
    for i in 0..=nx {
        for j in 0..=ny {
            let x = xs[0] + (xs[1] - xs[0]) * i as f64 / nx as f64;
            let y = ys[0] + (ys[1] - ys[0]) * j as f64 / ny as f64;
            if keep(x, y) {
                let c = pose.transform_bin_to_camera(&Point3::new(x, y, z));
                let e = 0.4 * (rng.random::<f64>() - 0.5) * 2.0;
                out.push([c.x as f32, c.y as f32, (c.z + e) as f32]);
            }
        }
    }
    out
}

/// A flange 20 mm wide, 4.5 mm below the rim: the top face is the rim's, not the flange's,
/// whether the size is given or measured (the flange, with more points, took the known-size
/// plane 2.8 mm down and 6 mm off before the levels; on the generator's scans it widened a
/// measured top by twice its width). Not covered: a start whose guessed top is as wide as the
/// flange and that sits on it can stay there (a third seed of this test: 3 mm off, docs/refinement.md).
#[test]
fn a_flange_below_the_rim_is_not_the_top() {
    let gt = truth();
    let b = bin();
    let pts = scene_with_flange(&b, &gt, 20.0, 4.5, 21);
    let cfg = RefineConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let z = gt.axes().2;
    for trial in 0..2 {
        let start = perturb(&gt, 20.0, 4.0, &mut rng);
        let known = refine_pose(&pts, &start, &b, &cfg).unwrap();
        let (et, er) = errors(&gt, &known.pose);
        let dz = (known.pose.translation_mm - gt.translation_mm).dot(&z);
        assert!(
            et < 1.5 && er < 0.3 && dz.abs() < 1.0,
            "trial {trial}: {et} mm {er} deg, dz {dz}"
        );
        assert!(
            known.fit.inlier_rms_mm < 1.0,
            "trial {trial}: {:?}",
            known.fit
        );
        let guess = BinDimensions::new(620.0, 415.0, 250.0).unwrap();
        let free = refine_pose_free_size(&pts, 0, &start, &guess, &cfg).unwrap();
        let (et, er) = errors(&gt, &free.refinement.pose);
        let dz = (free.refinement.pose.translation_mm - gt.translation_mm).dot(&z);
        assert!(
            (free.top.length_mm - 600.0).abs() < 3.0 && (free.top.width_mm - 400.0).abs() < 3.0,
            "trial {trial}: {:?}",
            free.top
        );
        assert!(
            et < 1.5 && er < 0.3 && dz.abs() < 1.0,
            "trial {trial}: {et} mm {er} deg, dz {dz}"
        );
    }
}

/// A flange 40 (or 70) mm wide, 4 mm below the rim (within the plane band), reaches into the band
/// 25-60 mm outside the outline where `edge_drop` looks for the surface going on at rim
/// height: it is a level of its own below the rim, so the true pose's outline still drops
/// there (counted as the rim going on, it took the true pose's score from 0.98 to 0.47 on a
/// generator's flanged bin), while a surface at the rim's own level still counts
/// (`rectangle_on_open_floor_scores_low`).
#[test]
fn a_wide_flange_below_the_rim_drops_at_the_outline() {
    let gt = truth();
    let b = bin();
    let cfg = RefineConfig::default();
    // (The 70 mm flange fills the band 25-60 mm outside the outline.)
    for (seed, width, drop) in [(23, 40.0, 4.0), (24, 40.0, 3.5), (25, 70.0, 4.0)] {
        let pts = scene_with_flange(&b, &gt, width, drop, seed);
        let fit = score_pose(&pts, &gt, &b, &cfg).unwrap();
        assert!(
            fit.edge_drop > 0.9 && fit.score > 0.6,
            "width {width}, drop {drop}: {fit:?}"
        );
    }
}

/// A bin whose contents stand above its rim: two boxes' tops 25 mm above it, 60 mm inside the
/// walls, covering most of the inner area (the tall-clutter stress set).
fn scene_with_contents_above(bin: &BinBox, pose: &Pose, seed: u64) -> Vec<[f32; 3]> {
    let mut pts = scene_walls(bin, pose, 3.0, false, seed, true);
    let (l, w, h) = (bin.length_mm / 2.0, bin.width_mm / 2.0, bin.height_mm / 2.0);
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 1);
    let inset = 60.0;
    let ys = [-(w - inset), w - inset];
    for xs in [[-l + inset, -15.0], [15.0, l - inset]] {
        pts.extend(flat_patch(pose, xs, ys, h + 25.0, |_, _| true, &mut rng));
    }
    pts
}

/// Contents standing above the rim are not the rim: the first plane search counts only points
/// near the outline (before, from 15 mm / 3 deg off, it took the contents' tops and the fit
/// stayed on them, 25 mm up).
#[test]
fn contents_above_the_rim_are_not_the_top() {
    let gt = truth();
    let b = bin();
    let pts = scene_with_contents_above(&b, &gt, 31);
    let cfg = RefineConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    for trial in 0..3 {
        let start = perturb(&gt, 15.0, 3.0, &mut rng);
        let out = refine_pose(&pts, &start, &b, &cfg).unwrap();
        let (et, er) = errors(&gt, &out.pose);
        assert!(et < 2.0 && er < 0.3, "trial {trial}: {et} mm {er} deg");
        assert!(out.fit.coverage > 0.9, "trial {trial}: {:?}", out.fit);
    }
}

/// A guess near the largest or the smallest plausible side: the retries of a weak fit scale
/// it (the grown or the shrunk guess past the limit), and a scaled guess that is no bin is
/// skipped, not an error that throws away the fit found.
#[test]
fn a_guess_near_the_plausible_limits_still_gives_a_fit() {
    let gt = truth();
    let pts = scene(&bin(), &gt, 3.0, true, 5);
    let cfg = RefineConfig::default();
    for guess in [[600.0, 10.5], [600.0, 4900.0], [4800.0, 400.0]] {
        let g = BinDimensions::new(guess[0], guess[1], 250.0).unwrap();
        let out = refine_pose_free_size(&pts, 0, &gt, &g, &cfg);
        assert!(out.is_ok(), "{guess:?}: {out:?}");
    }
}

/// [`scene`] rendered on an 800 x 600 grid (focal 700 px), with Gaussian depth noise of
/// `sigma` mm along each pixel's ray.
fn noisy_grid(sigma: f64, seed: u64) -> (Vec<[f32; 3]>, usize) {
    let pts = scene(&bin(), &truth(), 1.0, false, seed);
    let (mut cloud, width) = structured(&pts, 700.0, (800, 600), 0..800, 0..600);
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 1);
    for p in cloud.iter_mut().filter(|p| p[2] > 0.0) {
        // Box-Muller.
        let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
        let n = sigma * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
        let s = (1.0 + n / f64::from(p[2])) as f32;
        *p = [p[0] * s, p[1] * s, p[2] * s];
    }
    (cloud, width)
}

/// The rim's noise from the grid's second differences: near the depth noise added, at the
/// true pose and at one 30 mm and 2 degrees off alike (the estimate does not need the pose
/// to be right), near 0 without noise; `None` off a grid.
#[test]
fn rim_noise_measures_the_depth_noise_whatever_the_pose() {
    let cfg = RefineConfig::default();
    let gt = truth();
    let off = perturb(&gt, 30.0, 2.0, &mut ChaCha8Rng::seed_from_u64(4));
    let (clean, width) = noisy_grid(0.0, 21);
    let n0 = rim_noise_mm(&clean, width, &gt, &bin(), &cfg)
        .unwrap()
        .unwrap();
    // (The scene's own +-0.4 mm, thinned by the nearest point per pixel.)
    assert!(n0 < 0.4, "noiseless: {n0}");
    for sigma in [1.0, 2.5] {
        let (cloud, width) = noisy_grid(sigma, 22);
        for pose in [gt, off] {
            let n = rim_noise_mm(&cloud, width, &pose, &bin(), &cfg)
                .unwrap()
                .unwrap();
            // Along the bin's axis, about 10 degrees off the rays.
            assert!(
                (n - sigma).abs() < 0.15 * sigma + 0.1,
                "sigma {sigma}: {n} mm"
            );
        }
    }
    // Not a grid of that width; a grid too small.
    assert_eq!(
        rim_noise_mm(&clean, width + 1, &gt, &bin(), &cfg).unwrap(),
        None
    );
    assert_eq!(
        rim_noise_mm(&clean[..2 * width], width, &gt, &bin(), &cfg).unwrap(),
        None
    );
}

/// The score at a wider scale: the residual term's, and only it, recomputed; never narrowed.
#[test]
fn score_at_a_wider_sigma_rescales_the_residual_term() {
    let cfg = RefineConfig::default();
    let s = cfg.score_sigma_mm;
    let (rest, inlier, boundary) = (0.9, 2.4, 2.0);
    let r2: f64 = inlier * inlier + boundary * boundary;
    let fit = FitQuality {
        inlier_rms_mm: inlier,
        boundary_rms_mm: boundary,
        rim_inliers: 1000,
        wall_inliers: 0,
        coverage: 0.95,
        edge_drop: 1.0,
        score: rest * (-r2 / (2.0 * s * s)).exp(),
    };
    let wide = score_at_sigma(&fit, &cfg, 2.0 * s);
    let want = rest * (-r2 / (8.0 * s * s)).exp();
    assert!((wide - want).abs() < 1e-12, "{wide} vs {want}");
    assert!(wide > fit.score);
    for narrow in [s, 0.5 * s, 0.0, f64::NAN] {
        assert_eq!(score_at_sigma(&fit, &cfg, narrow), fit.score);
    }
    let zero = FitQuality { score: 0.0, ..fit };
    assert_eq!(score_at_sigma(&zero, &cfg, 10.0 * s), 0.0);
}

/// The outline's part inside the frame: all of it on the whole grid, about half with the frame
/// cut through the rim's centre (any line through a rectangle's centre halves its outline),
/// none of a pose moved 2 m aside; `None` off a grid.
#[test]
fn outline_in_view_is_the_part_the_frame_holds() {
    let cfg = RefineConfig::default();
    let gt = truth();
    let pts = scene(&bin(), &gt, 1.0, false, 31);
    let (full, width) = structured(&pts, 700.0, (800, 600), 0..800, 0..600);
    let in_view = |cloud: &[[f32; 3]], width: usize, pose: &Pose| {
        outline_in_view(cloud, width, pose, &bin(), &cfg).unwrap()
    };
    assert_eq!(in_view(&full, width, &gt), Some(1.0));
    let c = gt.rotation * Vector3::new(0.0, 0.0, 125.0) + gt.translation_mm;
    let u0 = (700.0 * c.x / c.z + 400.0).round() as usize;
    let (cut, cut_width) = structured(&pts, 700.0, (800, 600), 0..u0, 0..600);
    let half = in_view(&cut, cut_width, &gt).unwrap();
    assert!((half - 0.5).abs() < 0.08, "cut at column {u0}: {half}");
    let aside = Pose::new(
        gt.rotation,
        gt.translation_mm + Vector3::new(2000.0, 0.0, 0.0),
    );
    assert_eq!(in_view(&full, width, &aside), Some(0.0));
    assert_eq!(in_view(&full, width + 1, &gt), None);
}
