//! Pose accuracy metrics of the paper (e_TE, e_RE), per-scan records and summaries.
//!
//! As the reference's `eval_utils/err_metrics.py` and `eval_predictions.py` (4zzz/LETR3D):
//!
//! * e_TE = `|t_pred - t_gt|_2 / 10`: translation error in **cm** from translations in mm;
//! * e_RE = `arccos(clip(trace(R_gt R_pred^-1) - 1, -2, 2) / 2)`, reported here in **degrees**
//!   (the reference returns radians; the paper's tables are in degrees);
//! * symmetric e_RE: the minimum over `R_gt` and `R_gt` with its first two columns negated
//!   (the bin turned by 180 degrees about its z axis looks the same), as the reference does;
//!   the plain, non-symmetric e_RE is reported beside it.
//!
//! Depends on nalgebra and serde only; knows nothing of the model or the geometry crate.

mod report;

pub use report::{
    records_to_csv, summarize, to_markdown, Report, ScanRecord, Stats, Summary, ThresholdFraction,
    THRESHOLDS,
};

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Errors of the metric functions.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MetricsError {
    /// A NaN or infinite entry in a pose.
    #[error("non-finite value in {what}")]
    NonFinite {
        /// Which input ("predicted rotation", ...).
        what: &'static str,
    },
    /// Writing the JSON report failed.
    #[error("serialising the report: {0}")]
    Json(String),
}

/// The errors of one predicted pose against its ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseErrors {
    /// Translation error (cm).
    pub e_te_cm: f64,
    /// Rotation error, minimum over the two symmetric ground truths (degrees).
    pub e_re_deg: f64,
    /// Rotation error against the ground truth as given, no symmetry (degrees).
    pub e_re_nosym_deg: f64,
}

/// e_TE: Euclidean distance of the translations (given in mm), in centimetres.
pub fn translation_error_cm(t_gt_mm: &Vector3<f64>, t_pred_mm: &Vector3<f64>) -> f64 {
    (t_pred_mm - t_gt_mm).norm() / 10.0
}

/// e_RE without symmetry: the angle of `R_gt R_pred^-1` in degrees, with the arccos argument
/// clamped as the reference does (`clip(trace - 1, -2, 2) / 2`). The inverse is a true inverse
/// (as `np.linalg.inv`), falling back to the transpose for a singular matrix.
pub fn rotation_error_deg(r_gt: &Matrix3<f64>, r_pred: &Matrix3<f64>) -> f64 {
    let inv = r_pred.try_inverse().unwrap_or_else(|| r_pred.transpose());
    let num = ((r_gt * inv).trace() - 1.0).clamp(-2.0, 2.0);
    (num / 2.0).acos().to_degrees()
}

/// The symmetric twin of a bin rotation: its first two columns negated (a turn of 180 degrees
/// about the bin's z axis).
pub fn symmetric_twin(r: &Matrix3<f64>) -> Matrix3<f64> {
    let mut m = *r;
    for row in 0..3 {
        m[(row, 0)] = -m[(row, 0)];
        m[(row, 1)] = -m[(row, 1)];
    }
    m
}

/// e_RE with symmetry: the smaller of the errors against `r_gt` and its twin (degrees).
pub fn rotation_error_symmetric_deg(r_gt: &Matrix3<f64>, r_pred: &Matrix3<f64>) -> f64 {
    rotation_error_deg(r_gt, r_pred).min(rotation_error_deg(&symmetric_twin(r_gt), r_pred))
}

/// All errors of a predicted pose (`r_*` bin -> camera rotations, `t_*` translations in mm).
pub fn pose_errors(
    r_gt: &Matrix3<f64>,
    t_gt_mm: &Vector3<f64>,
    r_pred: &Matrix3<f64>,
    t_pred_mm: &Vector3<f64>,
) -> Result<PoseErrors, MetricsError> {
    let finite = |s: &[f64]| s.iter().all(|v| v.is_finite());
    for (ok, what) in [
        (finite(r_gt.as_slice()), "ground-truth rotation"),
        (finite(t_gt_mm.as_slice()), "ground-truth translation"),
        (finite(r_pred.as_slice()), "predicted rotation"),
        (finite(t_pred_mm.as_slice()), "predicted translation"),
    ] {
        if !ok {
            return Err(MetricsError::NonFinite { what });
        }
    }
    Ok(PoseErrors {
        e_te_cm: translation_error_cm(t_gt_mm, t_pred_mm),
        e_re_deg: rotation_error_symmetric_deg(r_gt, r_pred),
        e_re_nosym_deg: rotation_error_deg(r_gt, r_pred),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::{Rotation3, Vector3};
    use proptest::prelude::*;

    fn rz(deg: f64) -> Matrix3<f64> {
        *Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()).matrix()
    }

    #[test]
    fn hand_checked_values() {
        // 3-4-12 triangle: |(3, 4, 12)| = 13 mm = 1.3 cm.
        assert_relative_eq!(
            translation_error_cm(&Vector3::zeros(), &Vector3::new(3.0, 4.0, 12.0)),
            1.3,
            epsilon = 1e-12
        );
        assert_relative_eq!(
            rotation_error_deg(&Matrix3::identity(), &rz(30.0)),
            30.0,
            epsilon = 1e-9
        );
        // 170 degrees about z is 10 degrees from the twin (180 about z).
        assert_relative_eq!(
            rotation_error_deg(&Matrix3::identity(), &rz(170.0)),
            170.0,
            epsilon = 1e-9
        );
        assert_relative_eq!(
            rotation_error_symmetric_deg(&Matrix3::identity(), &rz(170.0)),
            10.0,
            epsilon = 1e-9
        );
        // 180 degrees about x is not a symmetry of the bin.
        let rx = *Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI).matrix();
        assert_relative_eq!(
            rotation_error_symmetric_deg(&Matrix3::identity(), &rx),
            180.0,
            epsilon = 1e-9
        );
    }

    #[test]
    fn clamps_the_arccos_argument() {
        // A slightly shrunk identity: its inverse has trace 3 + 3e-12, whose arccos argument
        // (trace - 1) / 2 > 1 would give NaN without the clamp.
        let m = Matrix3::identity() * (1.0 - 1e-12);
        assert_eq!(rotation_error_deg(&Matrix3::identity(), &m), 0.0);
        assert_eq!(
            rotation_error_deg(
                &Matrix3::identity(),
                &(-Matrix3::identity() * (1.0 - 1e-12))
            ),
            180.0
        );
    }

    #[test]
    fn rejects_non_finite() {
        let mut r = Matrix3::identity();
        r[(1, 1)] = f64::NAN;
        assert!(pose_errors(
            &Matrix3::identity(),
            &Vector3::zeros(),
            &r,
            &Vector3::zeros()
        )
        .is_err());
    }

    fn arb_rot() -> impl Strategy<Value = Matrix3<f64>> {
        prop::array::uniform3(-3.0..3.0f64).prop_map(|v| *Rotation3::new(Vector3::from(v)).matrix())
    }

    proptest! {
        #[test]
        fn zero_error_for_identical_poses(r in arb_rot(), t in prop::array::uniform3(-2e3..2e3f64)) {
            let t = Vector3::from(t);
            let e = pose_errors(&r, &t, &r, &t).unwrap();
            prop_assert_eq!(e.e_te_cm, 0.0);
            prop_assert!(e.e_re_deg < 1e-5 && e.e_re_nosym_deg < 1e-5, "{:?}", e);
        }

        #[test]
        fn symmetric_error_ignores_the_twin(r_gt in arb_rot(), r_pred in arb_rot()) {
            let a = rotation_error_symmetric_deg(&r_gt, &r_pred);
            let b = rotation_error_symmetric_deg(&symmetric_twin(&r_gt), &r_pred);
            let c = rotation_error_symmetric_deg(&r_gt, &symmetric_twin(&r_pred));
            prop_assert!((a - b).abs() < 1e-6 && (a - c).abs() < 1e-6, "{} {} {}", a, b, c);
            prop_assert!(a <= rotation_error_deg(&r_gt, &r_pred) + 1e-12);
            prop_assert!((0.0..=180.0).contains(&a));
            // Against an independent computation: the twin is the ground truth turned 180
            // degrees about its own z axis (a twin that returned its input would pass the
            // lines above), and the symmetric error is the smaller angle to the two.
            let half_turn = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), std::f64::consts::PI);
            let twin = r_gt * half_turn.matrix();
            prop_assert!((symmetric_twin(&r_gt) - twin).norm() < 1e-9);
            let angle = |r: &Matrix3<f64>| {
                let q = nalgebra::UnitQuaternion::from_matrix(&(r.transpose() * r_pred));
                q.angle().to_degrees()
            };
            prop_assert!((a - angle(&r_gt).min(angle(&twin))).abs() < 1e-5, "{} vs {}", a, angle(&r_gt).min(angle(&twin)));
        }

        #[test]
        fn rotation_error_is_the_relative_angle(r_gt in arb_rot(), axis in prop::array::uniform3(-1.0..1.0f64), deg in 0.5..179.5f64) {
            let v = Vector3::from(axis);
            prop_assume!(v.norm() > 0.1);
            let d = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(v), deg.to_radians());
            let r_pred = d.matrix() * r_gt;
            prop_assert!((rotation_error_deg(&r_gt, &r_pred) - deg).abs() < 1e-6);
        }
    }
}
