//! Synthetic bins and error measures shared by the integration tests.
#![allow(dead_code)]

use binpose_geom::{BinDimensions, Pose, Segment3};
use nalgebra::{Point3, Rotation3, Unit, Vector3};

/// A pose whose bin top faces the camera: the bin's z axis tilted at most `max_tilt` (rad)
/// from pointing straight at the camera, any spin about it, at `depth_mm`.
pub fn facing_pose(
    spin: f64,
    tilt: f64,
    tilt_dir: f64,
    offset_mm: [f64; 2],
    depth_mm: f64,
) -> Pose {
    // Bin z = camera -z (toward the camera) when untilted.
    let base = Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let spin_r = Rotation3::from_axis_angle(&Vector3::z_axis(), spin);
    let axis = Unit::new_normalize(Vector3::new(tilt_dir.cos(), tilt_dir.sin(), 0.0));
    let tilt_r = Rotation3::from_axis_angle(&axis, tilt);
    Pose::new(
        tilt_r * base * spin_r,
        Vector3::new(offset_mm[0], offset_mm[1], depth_mm),
    )
}

/// Translation error (mm) and rotation error (deg), minimum over the two symmetric twins.
pub fn pose_error(a: &Pose, gt: &Pose) -> (f64, f64) {
    let t = (a.translation_mm - gt.translation_mm).norm();
    // 2 asin(|R_a - R_g|_F / sqrt(8)) is the relative rotation angle, accurate near zero
    // (acos of the trace loses half the digits there).
    let ang = |g: &Pose| {
        let f = (a.rotation.matrix() - g.rotation.matrix()).norm();
        (2.0 * (f / 8f64.sqrt()).min(1.0).asin()).to_degrees()
    };
    (t, ang(gt).min(ang(&gt.symmetric_twin())))
}

/// Offsets both endpoints of every segment by the given vectors.
pub fn perturb(segs: &[Segment3], noise: &[[f64; 6]]) -> Vec<Segment3> {
    segs.iter()
        .zip(noise)
        .map(|(s, n)| {
            Segment3::new(
                s.p1 + Vector3::new(n[0], n[1], n[2]),
                s.p2 + Vector3::new(n[3], n[4], n[5]),
            )
        })
        .collect()
}

/// Max abs difference of rotation entries, for the orthonormality checks.
pub fn orthonormality_defect(p: &Pose) -> f64 {
    let m = p.rotation.matrix();
    (m.transpose() * m - nalgebra::Matrix3::identity())
        .abs()
        .max()
}

pub fn dims(l: f64, w: f64, h: f64) -> BinDimensions {
    BinDimensions::new(l, w, h).expect("valid dims")
}

pub fn pt(x: f64, y: f64, z: f64) -> Point3<f64> {
    Point3::new(x, y, z)
}

/// The scenarios of the paper-vs-robust comparison.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scenario {
    /// The 4 true edges with endpoint noise.
    Clean,
    /// True edges plus bottom edges and random segments, some scored above true edges.
    Distractors,
    /// True edges plus near-copies of one or two sides scored above the other sides.
    Duplicates,
    /// Three true edges plus low-scored distractors (one of which the paper must take).
    MissingSide,
}

impl Scenario {
    pub const ALL: [Scenario; 4] = [
        Scenario::Clean,
        Scenario::Distractors,
        Scenario::Duplicates,
        Scenario::MissingSide,
    ];
    pub fn name(&self) -> &'static str {
        match self {
            Scenario::Clean => "clean",
            Scenario::Distractors => "distractors",
            Scenario::Duplicates => "duplicates",
            Scenario::MissingSide => "missing side",
        }
    }
}

/// One synthetic prediction set with its ground truth.
#[derive(Debug, Clone)]
pub struct Trial {
    pub pose: Pose,
    pub dims: BinDimensions,
    pub segments: Vec<Segment3>,
    pub scores: Vec<f64>,
}

/// A random trial of `scenario` with endpoint noise uniform in +-`noise_mm` per coordinate.
pub fn make_trial<R: rand::Rng>(rng: &mut R, scenario: Scenario, noise_mm: f64) -> Trial {
    use std::f64::consts::TAU;
    let pose = facing_pose(
        rng.random_range(0.0..TAU),
        rng.random_range(0.0..0.9),
        rng.random_range(0.0..TAU),
        [
            rng.random_range(-400.0..400.0),
            rng.random_range(-300.0..300.0),
        ],
        rng.random_range(800.0..2500.0),
    );
    let l = rng.random_range(300.0..750.0);
    let d = dims(
        l,
        l * rng.random_range(0.5..0.9),
        rng.random_range(100.0..350.0),
    );
    let jitter = |rng: &mut R, s: &Segment3, amp: f64| {
        let mut n = [0.0; 6];
        for v in &mut n {
            *v = rng.random_range(-amp..=amp);
        }
        perturb(&[*s], &[n])[0]
    };
    let edges = d.top_edges_camera_mm(&pose);
    let mut segments: Vec<Segment3> = edges.iter().map(|e| jitter(rng, e, noise_mm)).collect();
    let mut scores: Vec<f64> = (0..4).map(|_| rng.random_range(0.6..1.0)).collect();
    let (_, _, z) = pose.axes();
    match scenario {
        Scenario::Clean => {}
        Scenario::Distractors => {
            for _ in 0..rng.random_range(3..9) {
                let s = if rng.random::<f64>() < 0.5 {
                    // A bottom edge: straight below a top edge.
                    let e = edges[rng.random_range(0..4)];
                    let down = -z * d.height_mm;
                    jitter(rng, &Segment3::new(e.p1 + down, e.p2 + down), 3.0)
                } else {
                    let c = pose.translation_mm
                        + Vector3::new(
                            rng.random_range(-600.0..600.0),
                            rng.random_range(-600.0..600.0),
                            rng.random_range(-300.0..300.0),
                        );
                    let dir = Vector3::new(
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-0.5..0.5),
                    ) * rng.random_range(100.0..500.0);
                    Segment3::new(Point3::from(c - dir / 2.0), Point3::from(c + dir / 2.0))
                };
                segments.push(s);
                scores.push(rng.random_range(0.3..0.95));
            }
        }
        Scenario::Duplicates => {
            let weakest = scores.iter().copied().fold(f64::INFINITY, f64::min);
            for _ in 0..rng.random_range(2..5) {
                let k = rng.random_range(0..2);
                // A shortened, jittered copy of a long side, scored above the weakest true side.
                let e = edges[k * 2];
                let a = rng.random_range(0.0..0.2);
                let b = rng.random_range(0.8..1.0);
                let p = |t: f64| Point3::from(e.p1.coords * (1.0 - t) + e.p2.coords * t);
                segments.push(jitter(rng, &Segment3::new(p(a), p(b)), noise_mm + 3.0));
                scores.push(rng.random_range(weakest..1.0));
            }
        }
        Scenario::MissingSide => {
            let k = rng.random_range(0..4);
            segments.remove(k);
            scores.remove(k);
            for _ in 0..rng.random_range(1..4) {
                let c = pose.translation_mm
                    + Vector3::new(
                        rng.random_range(-500.0..500.0),
                        rng.random_range(-500.0..500.0),
                        rng.random_range(-300.0..300.0),
                    );
                let dir = Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.5..0.5),
                ) * rng.random_range(50.0..300.0);
                segments.push(Segment3::new(
                    Point3::from(c - dir / 2.0),
                    Point3::from(c + dir / 2.0),
                ));
                scores.push(rng.random_range(0.05..0.5));
            }
        }
    }
    // Shuffle together.
    for i in (1..segments.len()).rev() {
        let j = rng.random_range(0..=i);
        segments.swap(i, j);
        scores.swap(i, j);
    }
    Trial {
        pose,
        dims: d,
        segments,
        scores,
    }
}

/// Per-solver statistics over trials: (mean e_TE mm, median e_TE mm, mean e_RE deg,
/// median e_RE deg, fraction within 10 mm and 1 deg, failures).
#[derive(Debug, Clone, Copy, Default)]
pub struct Tally {
    pub mean_te_mm: f64,
    pub median_te_mm: f64,
    pub mean_re_deg: f64,
    pub median_re_deg: f64,
    pub within_1cm_1deg: f64,
    pub failures: usize,
}

pub fn tally(errors: &[Option<(f64, f64)>]) -> Tally {
    let ok: Vec<(f64, f64)> = errors.iter().flatten().copied().collect();
    let med = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        if v.is_empty() {
            f64::NAN
        } else if v.len() % 2 == 1 {
            v[v.len() / 2]
        } else {
            (v[v.len() / 2 - 1] + v[v.len() / 2]) / 2.0
        }
    };
    let n = ok.len().max(1) as f64;
    Tally {
        mean_te_mm: ok.iter().map(|e| e.0).sum::<f64>() / n,
        median_te_mm: med(ok.iter().map(|e| e.0).collect()),
        mean_re_deg: ok.iter().map(|e| e.1).sum::<f64>() / n,
        median_re_deg: med(ok.iter().map(|e| e.1).collect()),
        within_1cm_1deg: ok.iter().filter(|e| e.0 < 10.0 && e.1 < 1.0).count() as f64
            / errors.len().max(1) as f64,
        failures: errors.len() - ok.len(),
    }
}
