//! The rigid transform from the bin's frame to the camera's frame.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::GeomError;

/// Tolerance on `R^T R - I` (max abs entry) and `det R - 1` when accepting a rotation matrix.
pub const RIGIDITY_TOLERANCE: f64 = 1e-6;

/// A bin pose: maps points from the bin frame to the camera frame, in millimetres.
///
/// `p_camera = rotation * p_bin + translation_mm`. The bin frame has its origin at the bin's
/// centre, x along the long side, z along the top-face normal (pointing out of the bin, toward
/// the camera) and y = z x x. The camera frame is x right, y down, z forward.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Rotation bin -> camera (columns are the bin's axes in camera coordinates).
    pub rotation: Rotation3<f64>,
    /// Position of the bin's origin in the camera frame (mm).
    pub translation_mm: Vector3<f64>,
}

fn check_finite(values: &[f64], what: &str) -> Result<(), GeomError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(GeomError::NonFinite {
            what: what.to_string(),
        })
    }
}

/// Check that `m` is a rotation: orthonormal to [`RIGIDITY_TOLERANCE`] with det +1.
fn check_rotation(m: &Matrix3<f64>) -> Result<(), GeomError> {
    check_finite(m.as_slice(), "rotation matrix")?;
    let off = (m.transpose() * m - Matrix3::identity()).abs().max();
    if off > RIGIDITY_TOLERANCE {
        return Err(GeomError::NotRigid {
            reason: format!("rotation is not orthonormal (max |R^T R - I| = {off:e})"),
        });
    }
    let det = m.determinant();
    if (det - 1.0).abs() > RIGIDITY_TOLERANCE {
        return Err(GeomError::NotRigid {
            reason: format!("rotation determinant is {det}, expected +1"),
        });
    }
    Ok(())
}

impl Pose {
    /// A pose from a rotation and a translation (mm).
    pub fn new(rotation: Rotation3<f64>, translation_mm: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation_mm,
        }
    }

    /// The identity pose.
    pub fn identity() -> Self {
        Self::new(Rotation3::identity(), Vector3::zeros())
    }

    /// A pose from a 3x3 rotation given as rows and a translation (mm), validating rigidity.
    pub fn from_rotation_rows(
        rows: [[f64; 3]; 3],
        translation_mm: [f64; 3],
    ) -> Result<Self, GeomError> {
        let m = Matrix3::from_fn(|r, c| rows[r][c]);
        check_rotation(&m)?;
        check_finite(&translation_mm, "translation")?;
        Ok(Self::new(
            Rotation3::from_matrix_unchecked(m),
            Vector3::from(translation_mm),
        ))
    }

    /// The rotation as rows: `rows[r][c]` is entry (r, c).
    pub fn rotation_rows(&self) -> [[f64; 3]; 3] {
        let m = self.rotation.matrix();
        [
            [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
            [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
            [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
        ]
    }

    /// A pose from a row-major homogeneous 4x4 matrix `[[R t], [0 0 0 1]]` (translation in mm).
    ///
    /// Errors when the rotation block is not orthonormal with det +1 (to [`RIGIDITY_TOLERANCE`]),
    /// the last row is not `[0, 0, 0, 1]`, or a value is not finite.
    pub fn from_matrix4_row_major(m: &[[f64; 4]; 4]) -> Result<Self, GeomError> {
        check_finite(&m.concat(), "4x4 matrix")?;
        let last = m[3];
        if last != [0.0, 0.0, 0.0, 1.0] {
            return Err(GeomError::NotRigid {
                reason: format!("last row is {last:?}, expected [0, 0, 0, 1]"),
            });
        }
        let rows = [
            [m[0][0], m[0][1], m[0][2]],
            [m[1][0], m[1][1], m[1][2]],
            [m[2][0], m[2][1], m[2][2]],
        ];
        Self::from_rotation_rows(rows, [m[0][3], m[1][3], m[2][3]])
    }

    /// The pose as a row-major homogeneous 4x4 matrix (translation in mm).
    pub fn to_matrix4_row_major(&self) -> [[f64; 4]; 4] {
        let r = self.rotation_rows();
        let t = self.translation_mm;
        [
            [r[0][0], r[0][1], r[0][2], t.x],
            [r[1][0], r[1][1], r[1][2], t.y],
            [r[2][0], r[2][1], r[2][2], t.z],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// The rotation as a unit quaternion `[w, x, y, z]` with `w >= 0`.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let q = UnitQuaternion::from_rotation_matrix(&self.rotation);
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [s * q.w, s * q.i, s * q.j, s * q.k]
    }

    /// A pose from a quaternion `[w, x, y, z]` (normalised here; must be finite and non-zero).
    pub fn from_quaternion_wxyz(q: [f64; 4], translation_mm: [f64; 3]) -> Result<Self, GeomError> {
        check_finite(&q, "quaternion")?;
        check_finite(&translation_mm, "translation")?;
        let raw = nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]);
        if raw.norm() < 1e-12 {
            return Err(GeomError::NotRigid {
                reason: "quaternion has zero norm".to_string(),
            });
        }
        let uq = UnitQuaternion::from_quaternion(raw);
        Ok(Self::new(
            uq.to_rotation_matrix(),
            Vector3::from(translation_mm),
        ))
    }

    /// The rotation as an axis-angle vector: unit axis times the angle in radians (`[0, pi]`).
    pub fn axis_angle(&self) -> Vector3<f64> {
        self.rotation.scaled_axis()
    }

    /// A pose from an axis-angle vector (axis times angle in radians) and a translation (mm).
    pub fn from_axis_angle(
        axis_angle: Vector3<f64>,
        translation_mm: Vector3<f64>,
    ) -> Result<Self, GeomError> {
        check_finite(axis_angle.as_slice(), "axis-angle")?;
        check_finite(translation_mm.as_slice(), "translation")?;
        Ok(Self::new(Rotation3::new(axis_angle), translation_mm))
    }

    /// The pose as an nalgebra isometry.
    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(self.translation_mm),
            UnitQuaternion::from_rotation_matrix(&self.rotation),
        )
    }

    /// Map a point from the bin frame to the camera frame (mm).
    pub fn transform_bin_to_camera(&self, p_bin: &Point3<f64>) -> Point3<f64> {
        self.rotation * p_bin + self.translation_mm
    }

    /// The inverse pose (camera -> bin).
    pub fn inverse(&self) -> Pose {
        let r_inv = self.rotation.inverse();
        Pose::new(r_inv, -(r_inv * self.translation_mm))
    }

    /// The turn (degrees) from this pose to `other`, the 180 degree twin about the bin's z axis
    /// ([`Pose::symmetric_twin`]) counting as no turn: the same rectangle. The angle comes from
    /// the relative rotation's trace, clamped (`Rotation3::angle` is NaN for a rotation a
    /// rounding error away from the identity, and `f64::min` then takes the twin's 180).
    pub fn turn_deg_to(&self, other: &Pose) -> f64 {
        let angle = |r: Rotation3<f64>| ((r.matrix().trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
        let a = angle(self.rotation.inverse() * other.rotation);
        let b = angle(self.symmetric_twin().rotation.inverse() * other.rotation);
        a.min(b).to_degrees()
    }

    /// The same bin turned by 180 degrees about its own z axis: the rotation with its first two
    /// columns negated. A rectangular bin looks identical in both poses.
    pub fn symmetric_twin(&self) -> Pose {
        let mut m = *self.rotation.matrix();
        for r in 0..3 {
            m[(r, 0)] = -m[(r, 0)];
            m[(r, 1)] = -m[(r, 1)];
        }
        Pose::new(Rotation3::from_matrix_unchecked(m), self.translation_mm)
    }

    /// The same origin turned by 90 degrees about the bin's own z axis: length and width swap
    /// places (the other side assignment of a rectangle).
    pub fn quarter_turned(&self) -> Pose {
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        Pose::new(self.rotation * rz, self.translation_mm)
    }

    /// The bin's axes in camera coordinates: `(x, y, z)` = the rotation's columns.
    pub fn axes(&self) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let m = self.rotation.matrix();
        (
            m.column(0).into_owned(),
            m.column(1).into_owned(),
            m.column(2).into_owned(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn matrix4_roundtrip_and_rejects_non_rigid() {
        let p = Pose::from_axis_angle(
            Vector3::new(0.3, -0.2, 1.1),
            Vector3::new(10.0, -20.0, 900.0),
        )
        .unwrap();
        let m = p.to_matrix4_row_major();
        let q = Pose::from_matrix4_row_major(&m).unwrap();
        assert_relative_eq!(p.rotation.matrix(), q.rotation.matrix(), epsilon = 1e-15);
        assert_eq!(q.translation_mm, p.translation_mm);

        let mut scaled = m;
        scaled[0][0] *= 1.01;
        assert!(matches!(
            Pose::from_matrix4_row_major(&scaled),
            Err(GeomError::NotRigid { .. })
        ));
        let mut reflect = m;
        for row in reflect.iter_mut().take(3) {
            row[0] = -row[0];
        }
        assert!(matches!(
            Pose::from_matrix4_row_major(&reflect),
            Err(GeomError::NotRigid { .. })
        ));
        let mut last = m;
        last[3][0] = 0.5;
        assert!(Pose::from_matrix4_row_major(&last).is_err());
        let mut nan = m;
        nan[1][3] = f64::NAN;
        assert!(matches!(
            Pose::from_matrix4_row_major(&nan),
            Err(GeomError::NonFinite { .. })
        ));
    }

    #[test]
    fn quaternion_and_axis_angle_roundtrip() {
        let p = Pose::from_axis_angle(
            Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
            Vector3::zeros(),
        )
        .unwrap();
        let q = p.quaternion_wxyz();
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert_relative_eq!(q[0], h, epsilon = 1e-12);
        assert_relative_eq!(q[3], h, epsilon = 1e-12);
        let back = Pose::from_quaternion_wxyz(q, [0.0; 3]).unwrap();
        assert_relative_eq!(back.rotation.matrix(), p.rotation.matrix(), epsilon = 1e-12);
        assert_relative_eq!(
            p.axis_angle(),
            Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
            epsilon = 1e-12
        );
        // Rotating bin x by 90 degrees about z gives camera y.
        let x = p.transform_bin_to_camera(&Point3::new(1.0, 0.0, 0.0));
        assert_relative_eq!(x, Point3::new(0.0, 1.0, 0.0), epsilon = 1e-12);
        assert!(Pose::from_quaternion_wxyz([0.0; 4], [0.0; 3]).is_err());
    }

    #[test]
    fn inverse_and_twin() {
        let p = Pose::from_axis_angle(Vector3::new(0.5, 0.1, -0.4), Vector3::new(1.0, 2.0, 3.0))
            .unwrap();
        let pt = Point3::new(4.0, -5.0, 6.0);
        let back = p
            .inverse()
            .transform_bin_to_camera(&p.transform_bin_to_camera(&pt));
        assert_relative_eq!(back, pt, epsilon = 1e-12);
        let twin = p.symmetric_twin();
        // The twin is a rotation by pi about the bin's z axis.
        let rel = p.rotation.inverse() * twin.rotation;
        assert_relative_eq!(rel.angle(), std::f64::consts::PI, epsilon = 1e-9);
        assert_relative_eq!(twin.rotation.matrix().determinant(), 1.0, epsilon = 1e-12);
    }

    /// The turn between poses: none to itself (a number, where `Rotation3::angle` of a product a
    /// rounding error off the identity is NaN) or to its twin, 90 degrees to its quarter turn.
    #[test]
    fn turns_between_poses() {
        for axis in [
            Vector3::new(0.5, 0.1, -0.4),
            Vector3::new(2.0, -1.0, 0.3),
            Vector3::new(0.0, 0.0, 1e-9),
        ] {
            let p = Pose::from_axis_angle(axis, Vector3::new(1.0, 2.0, 3.0)).unwrap();
            assert!(p.turn_deg_to(&p) < 1e-5, "{}", p.turn_deg_to(&p));
            assert!(p.turn_deg_to(&p.symmetric_twin()) < 1e-5);
            assert_relative_eq!(p.turn_deg_to(&p.quarter_turned()), 90.0, epsilon = 1e-6);
        }
        // A rotation whose product with its inverse has a trace just over 3.
        let nan_prone = (0..2000).find_map(|k| {
            let a = k as f64 * 0.0137;
            let p =
                Pose::from_axis_angle(Vector3::new(a.sin(), a.cos(), 0.3 * a), Vector3::zeros())
                    .unwrap();
            (p.rotation.inverse() * p.rotation)
                .angle()
                .is_nan()
                .then_some(p)
        });
        let p = nan_prone.expect("some rotation's product with its inverse rounds over trace 3");
        assert_eq!(p.turn_deg_to(&p), 0.0);
    }
}
