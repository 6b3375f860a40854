//! Ground-truth targets and the pose from predicted axes.
//!
//! The network regresses the bin's z axis (the third column of `R`, bin -> camera), its y axis
//! (the second column) and the translation (the bin frame's origin in the camera frame, in the
//! input's normalised units). The pose's origin is the point the dataset's transform maps the
//! bin frame's origin to: the same origin `binpose_geom::Pose` and `pose_metrics` use.
//!
//! A rectangular bin looks the same turned by 180 degrees about its z axis, so a regressor
//! needs one of the two equivalent rotations: as the 2022 `dataset.py`, when `R[0][1] < 0` the
//! x and y columns are negated (this is `pose_metrics::symmetric_twin`, so the symmetric
//! error of a prediction is the same against either ground truth).

use bin_cloud::Normalization;
use binpose_geom::Pose;
use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::error::{CnnError, Result};

/// Smallest norm accepted for a predicted axis (and for y once z is removed from it); below
/// it the direction is numerically undefined.
pub const MIN_AXIS_NORM: f64 = 1e-9;

/// The rotation canonicalised for the bin's 180-degree symmetry about its z axis: if
/// `R[0][1] < 0`, the first two columns are negated (the 2022 `dataset.py` rule).
pub fn canonicalize_rotation(r: &Matrix3<f64>) -> Matrix3<f64> {
    if r[(0, 1)] < 0.0 {
        pose_metrics::symmetric_twin(r)
    } else {
        *r
    }
}

/// What the network learns for one scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseTargets {
    /// Bin z axis in camera coordinates (unit), of the canonical rotation.
    pub z: [f32; 3],
    /// Bin y axis in camera coordinates (unit), of the canonical rotation.
    pub y: [f32; 3],
    /// Translation in normalised units, `(t_mm - mean_mm) / std_mm` per axis.
    pub t: [f32; 3],
}

impl PoseTargets {
    /// The targets of a row-major bin -> camera transform (mm), canonicalised first.
    pub fn from_transform(transform: &[[f64; 4]; 4], normalization: &Normalization) -> Self {
        let r = Matrix3::from_fn(|i, j| transform[i][j]);
        let r = canonicalize_rotation(&r);
        let col = |j: usize| [0, 1, 2].map(|i| r[(i, j)] as f32);
        let t = [0, 1, 2].map(|k| {
            ((transform[k][3] - normalization.mean_mm[k]) / normalization.std_mm[k]) as f32
        });
        Self {
            z: col(2),
            y: col(1),
            t,
        }
    }
}

/// Maps a normalised translation back to mm (`t * std + mean`).
pub fn denormalize_translation(t: [f64; 3], normalization: &Normalization) -> [f64; 3] {
    [0, 1, 2].map(|k| t[k] * normalization.std_mm[k] + normalization.mean_mm[k])
}

/// The pose from two predicted axes by Gram-Schmidt: `z` normalised, `y` orthogonalised
/// against `z` and normalised, `x = y x z`. The result is a proper rotation (det +1) whose
/// third column is the direction of `z`. Errors when an input is not finite or an axis is
/// degenerate (zero, or `y` parallel to `z`).
pub fn pose_from_axes(z: [f64; 3], y: [f64; 3], translation_mm: [f64; 3]) -> Result<Pose> {
    if z.iter()
        .chain(&y)
        .chain(&translation_mm)
        .any(|v| !v.is_finite())
    {
        return Err(CnnError::Output(format!(
            "non-finite prediction: z {z:?}, y {y:?}, t {translation_mm:?}"
        )));
    }
    let z = Vector3::from(z);
    let zn = z.norm();
    if zn < MIN_AXIS_NORM {
        return Err(CnnError::Output(format!(
            "predicted z axis has norm {zn:e}"
        )));
    }
    let z = z / zn;
    let y = Vector3::from(y);
    let y = y - z * y.dot(&z);
    let yn = y.norm();
    if yn < MIN_AXIS_NORM {
        return Err(CnnError::Output(
            "predicted y axis is parallel to the z axis".into(),
        ));
    }
    let y = y / yn;
    let x = y.cross(&z);
    let m = Matrix3::from_columns(&[x, y, z]);
    Ok(Pose::new(
        Rotation3::from_matrix_unchecked(m),
        Vector3::from(translation_mm),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn rot(axis_angle: [f64; 3]) -> Matrix3<f64> {
        *Rotation3::new(Vector3::from(axis_angle)).matrix()
    }

    #[test]
    fn gram_schmidt_recovers_a_known_rotation_and_is_proper() {
        let r = rot([0.4, -1.1, 2.3]);
        let z = r.column(2).into_owned();
        let y = r.column(1).into_owned();
        // Perturb y along z and scale both: Gram-Schmidt must undo it.
        let y_bad = y * 3.0 + z * 0.7;
        let p = pose_from_axes((z * 0.2).into(), y_bad.into(), [1.0, 2.0, 900.0]).unwrap();
        assert_relative_eq!(*p.rotation.matrix(), r, epsilon = 1e-12);
        assert_eq!(p.translation_mm, Vector3::new(1.0, 2.0, 900.0));

        // Arbitrary, non-orthogonal axes still give a proper rotation keeping z's direction.
        let p = pose_from_axes([0.3, -2.0, 0.5], [1.0, 1.0, 1.0], [0.0; 3]).unwrap();
        let m = p.rotation.matrix();
        assert_relative_eq!(m.transpose() * m, Matrix3::identity(), epsilon = 1e-12);
        assert_relative_eq!(m.determinant(), 1.0, epsilon = 1e-12);
        let zdir = Vector3::new(0.3, -2.0, 0.5).normalize();
        assert_relative_eq!(m.column(2).into_owned(), zdir, epsilon = 1e-12);
        binpose_geom::Pose::from_rotation_rows(p.rotation_rows(), [0.0; 3]).unwrap();
    }

    #[test]
    fn degenerate_axes_are_errors() {
        assert!(pose_from_axes([0.0; 3], [0.0, 1.0, 0.0], [0.0; 3]).is_err());
        assert!(pose_from_axes([0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [0.0; 3]).is_err());
        assert!(pose_from_axes([f64::NAN, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0; 3]).is_err());
    }

    #[test]
    fn canonicalisation_matches_the_2022_rule_and_the_symmetric_metric() {
        let norm = Normalization::new([10.0, -20.0, 1000.0], [100.0, 200.0, 400.0]).unwrap();
        for aa in [[0.1, 0.2, 3.0], [0.3, -0.2, 0.4], [2.0, 1.0, -0.5]] {
            let r = rot(aa);
            let canon = canonicalize_rotation(&r);
            assert!(canon[(0, 1)] >= 0.0);
            // Either r itself or its 180-degree twin about z, and idempotent.
            let twin = pose_metrics::symmetric_twin(&r);
            assert!(canon == r || canon == twin);
            assert_eq!(canonicalize_rotation(&canon), canon);
            assert_eq!(canonicalize_rotation(&twin), canon);
            // Both ground truths are the same scan to the symmetric metric.
            let e = pose_metrics::rotation_error_symmetric_deg(&r, &canon);
            assert!(e < 1e-4, "{e}");
            // Hand-applied rule: negate columns 0 and 1 when R[0][1] < 0.
            let mut want = r;
            if r[(0, 1)] < 0.0 {
                for i in 0..3 {
                    want[(i, 0)] = -want[(i, 0)];
                    want[(i, 1)] = -want[(i, 1)];
                }
            }
            assert_eq!(canon, want);

            let mut m = [[0.0; 4]; 4];
            for i in 0..3 {
                for j in 0..3 {
                    m[i][j] = r[(i, j)];
                }
            }
            m[0][3] = 110.0;
            m[1][3] = 180.0;
            m[2][3] = 1200.0;
            m[3][3] = 1.0;
            let tg = PoseTargets::from_transform(&m, &norm);
            for i in 0..3 {
                assert_relative_eq!(tg.z[i], canon[(i, 2)] as f32);
                assert_relative_eq!(tg.y[i], canon[(i, 1)] as f32);
            }
            assert_eq!(tg.t, [1.0, 1.0, 0.5]);
            let back = denormalize_translation(tg.t.map(f64::from), &norm);
            assert_relative_eq!(back[2], 1200.0, epsilon = 1e-9);
        }
    }
}
