//! 3D line segments in the camera frame and the network's output normalisation.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::GeomError;

/// A 3D line segment with endpoints in the camera frame, in millimetres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Segment3 {
    /// First endpoint (mm, camera frame).
    pub p1: Point3<f64>,
    /// Second endpoint (mm, camera frame).
    pub p2: Point3<f64>,
}

impl Segment3 {
    /// A segment from its two endpoints (mm).
    pub fn new(p1: Point3<f64>, p2: Point3<f64>) -> Self {
        Self { p1, p2 }
    }

    /// A segment from `[x1, y1, z1, x2, y2, z2]` (mm), the layout of the network's output rows.
    pub fn from_array(v: [f64; 6]) -> Self {
        Self {
            p1: Point3::new(v[0], v[1], v[2]),
            p2: Point3::new(v[3], v[4], v[5]),
        }
    }

    /// The segment as `[x1, y1, z1, x2, y2, z2]` (mm).
    pub fn to_array(&self) -> [f64; 6] {
        [
            self.p1.x, self.p1.y, self.p1.z, self.p2.x, self.p2.y, self.p2.z,
        ]
    }

    /// `p1 - p2` (mm), the direction the reference uses for a segment.
    pub fn direction_mm(&self) -> Vector3<f64> {
        self.p1 - self.p2
    }

    /// Euclidean length (mm).
    pub fn length_mm(&self) -> f64 {
        self.direction_mm().norm()
    }

    /// Midpoint (mm).
    pub fn midpoint(&self) -> Point3<f64> {
        nalgebra::center(&self.p1, &self.p2)
    }

    /// Squared distance (mm²) from `q` to the nearest point of the segment.
    pub fn distance_squared_to_point(&self, q: &Point3<f64>) -> f64 {
        let d = self.p2 - self.p1;
        let len2 = d.norm_squared();
        let t = if len2 > 0.0 {
            ((q - self.p1).dot(&d) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (self.p1 + d * t - q).norm_squared()
    }

    /// The same segment with its endpoints swapped.
    pub fn reversed(&self) -> Self {
        Self {
            p1: self.p2,
            p2: self.p1,
        }
    }

    /// True when all six coordinates are finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }
}

/// Per-coordinate statistics the network's line outputs are normalised with.
///
/// A normalised coordinate `v` of axis `c` (0 = x, 1 = y, 2 = z) maps back to millimetres as
/// `v * stds[c] + means[c]`, applied to both endpoints of a line, exactly as the reference's
/// `((lines.reshape(-1, 3) * stds) + means).reshape(-1, 6)` (a multiply then an add, no fused
/// multiply-add).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Per-axis means (mm), `[x, y, z]`.
    pub means: [f64; 3],
    /// Per-axis standard deviations (mm), `[x, y, z]`.
    pub stds: [f64; 3],
}

impl Normalization {
    /// Statistics from slices, checking there are 3 finite values in each.
    pub fn from_slices(means: &[f64], stds: &[f64]) -> Result<Self, GeomError> {
        let to3 = |v: &[f64], what: &str| -> Result<[f64; 3], GeomError> {
            let arr: [f64; 3] = v.try_into().map_err(|_| GeomError::BadNormalization {
                reason: format!("{what} has {} values, expected 3", v.len()),
            })?;
            if arr.iter().any(|x| !x.is_finite()) {
                return Err(GeomError::BadNormalization {
                    reason: format!("{what} holds a non-finite value"),
                });
            }
            Ok(arr)
        };
        let (means, stds) = (to3(means, "means")?, to3(stds, "stds")?);
        // A std of zero or less would collapse or mirror the lines; beyond the camera's range
        // (or a mean beyond it) the lines are nowhere a camera sees.
        if stds.iter().any(|&s| !(s > 0.0 && s <= crate::MAX_RANGE_MM))
            || means.iter().any(|m| m.abs() > crate::MAX_RANGE_MM)
        {
            return Err(GeomError::BadNormalization {
                reason: format!(
                    "stds must be in (0, {} mm] and means within it, got means {means:?}, stds {stds:?}",
                    crate::MAX_RANGE_MM
                ),
            });
        }
        Ok(Self { means, stds })
    }

    /// Map one normalised line `[x1, y1, z1, x2, y2, z2]` back to millimetres.
    pub fn denormalize_line(&self, line: &[f64; 6]) -> [f64; 6] {
        let mut out = [0.0; 6];
        for (k, (o, v)) in out.iter_mut().zip(line.iter()).enumerate() {
            let c = k % 3;
            *o = v * self.stds[c] + self.means[c];
        }
        out
    }

    /// Map one normalised segment back to millimetres.
    pub fn denormalize_segment(&self, s: &Segment3) -> Segment3 {
        Segment3::from_array(self.denormalize_line(&s.to_array()))
    }
}

/// Turn rows of `[x1, y1, z1, x2, y2, z2]` into segments in millimetres.
///
/// `lines` has shape `[n, 6]`; with `normalization` the rows are network outputs and are mapped
/// back to mm first (see [`Normalization`]). A row without exactly 6 values is an error naming it.
pub fn segments_from_lines(
    lines: &[Vec<f64>],
    normalization: Option<&Normalization>,
) -> Result<Vec<Segment3>, GeomError> {
    lines
        .iter()
        .enumerate()
        .map(|(index, row)| {
            let arr: [f64; 6] = row.as_slice().try_into().map_err(|_| GeomError::BadLine {
                index,
                len: row.len(),
            })?;
            let arr = match normalization {
                Some(n) => n.denormalize_line(&arr),
                None => arr,
            };
            Ok(Segment3::from_array(arr))
        })
        .collect()
}
