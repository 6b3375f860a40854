//! Checks and conventions for the ground-truth transforms.

use super::json::Matrix4;

/// Tolerance on `R^T R = I` and `det R = 1` for a transform to count as rigid.
pub const RIGID_TOLERANCE: f64 = 1e-3;

/// Determinant of the rotation block.
pub fn rotation_det(t: &Matrix4) -> f64 {
    let r = |i: usize, j: usize| t[i][j];
    r(0, 0) * (r(1, 1) * r(2, 2) - r(1, 2) * r(2, 1))
        - r(0, 1) * (r(1, 0) * r(2, 2) - r(1, 2) * r(2, 0))
        + r(0, 2) * (r(1, 0) * r(2, 1) - r(1, 1) * r(2, 0))
}

/// Why a 4x4 is not a rigid transform, or `None` if it is (finite, orthonormal rotation with
/// det +1 within [`RIGID_TOLERANCE`], last row `[0, 0, 0, 1]`).
pub fn rigid_violation(t: &Matrix4) -> Option<String> {
    if t.iter().flatten().any(|v| !v.is_finite()) {
        return Some("transform has a non-finite value".into());
    }
    let last = t[3];
    if last[0].abs() > 1e-9
        || last[1].abs() > 1e-9
        || last[2].abs() > 1e-9
        || (last[3] - 1.0).abs() > 1e-9
    {
        return Some(format!(
            "transform's last row is {last:?}, not [0, 0, 0, 1]"
        ));
    }
    let mut worst = 0.0f64;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| t[k][i] * t[k][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            worst = worst.max((dot - want).abs());
        }
    }
    if worst > RIGID_TOLERANCE {
        return Some(format!(
            "rotation is not orthonormal (|R^T R - I| up to {worst:.3e})"
        ));
    }
    let det = rotation_det(t);
    if (det - 1.0).abs() > RIGID_TOLERANCE {
        return Some(format!("rotation has determinant {det:.6}, not +1"));
    }
    None
}

/// The older layout's fix of a mirrored annotation: if `det R < 0`, negate the second column
/// of the rotation.
pub fn fix_mirrored(mut t: Matrix4) -> Matrix4 {
    if rotation_det(&t) < 0.0 {
        for row in t.iter_mut().take(3) {
            row[1] = -row[1];
        }
    }
    t
}

/// The reference's canonicalisation of the bin's 180-degree symmetry about its local z: if
/// `t[0][1] < 0`, negate the first two columns of the rotation.
pub fn canonicalize_symmetric(mut t: Matrix4) -> Matrix4 {
    if t[0][1] < 0.0 {
        for row in t.iter_mut() {
            row[0] = -row[0];
            row[1] = -row[1];
        }
    }
    t
}

/// Applies a 4x4 (rigid) transform to segments `[x1, y1, z1, x2, y2, z2]`.
pub fn transform_segments(t: &Matrix4, segments: &[[f64; 6]]) -> Vec<[f64; 6]> {
    let apply = |p: [f64; 3]| -> [f64; 3] {
        std::array::from_fn(|i| t[i][0] * p[0] + t[i][1] * p[1] + t[i][2] * p[2] + t[i][3])
    };
    segments
        .iter()
        .map(|s| {
            let a = apply([s[0], s[1], s[2]]);
            let b = apply([s[3], s[4], s[5]]);
            [a[0], a[1], a[2], b[0], b[1], b[2]]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROT_Z_90: Matrix4 = [
        [0.0, -1.0, 0.0, 10.0],
        [1.0, 0.0, 0.0, 20.0],
        [0.0, 0.0, 1.0, 30.0],
        [0.0, 0.0, 0.0, 1.0],
    ];

    #[test]
    fn canonicalisation_and_rigidity() {
        assert!(rigid_violation(&ROT_Z_90).is_none());
        let c = canonicalize_symmetric(ROT_Z_90);
        assert_eq!(c[0][1], 1.0);
        assert_eq!(c[1][0], -1.0);
        assert_eq!(c[0][3], 10.0);
        assert!(rigid_violation(&c).is_none());
        // Already canonical: unchanged.
        assert_eq!(canonicalize_symmetric(c), c);
        let mut scaled = ROT_Z_90;
        scaled[0][1] = -2.0;
        assert!(rigid_violation(&scaled).unwrap().contains("orthonormal"));
        let mut mirrored = ROT_Z_90;
        mirrored[2][2] = -1.0;
        assert!(rigid_violation(&mirrored).unwrap().contains("determinant"));
        let fixed = fix_mirrored(mirrored);
        assert!(rigid_violation(&fixed).is_none());
        assert_eq!(fixed[0][1], 1.0);
        let mut nan = ROT_Z_90;
        nan[1][3] = f64::NAN;
        assert!(rigid_violation(&nan).unwrap().contains("non-finite"));
    }

    #[test]
    fn segments_transform() {
        let s = transform_segments(&ROT_Z_90, &[[1.0, 0.0, 0.0, 0.0, 2.0, 5.0]]);
        assert_eq!(s, vec![[10.0, 21.0, 30.0, 8.0, 20.0, 35.0]]);
    }
}
