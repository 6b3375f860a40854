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
