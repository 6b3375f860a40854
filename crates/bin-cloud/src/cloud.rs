//! The structured point cloud: an H x W grid of camera-frame points.

use crate::error::CloudError;

/// Largest number of points a cloud may have (64 Mi points, 768 MiB of `f32` XYZ). The full
/// sensor of the dataset's camera is 2064 x 1544 = 3.2 M points; anything claiming far more is a
/// corrupt or hostile header and is refused before any allocation.
pub const MAX_CLOUD_POINTS: usize = 64 * 1024 * 1024;

/// Largest width or height accepted for a cloud.
pub const MAX_CLOUD_SIDE: usize = 1 << 16;

/// `true` for a measured point: all coordinates finite and not all exactly zero.
///
/// The dataset marks a pixel without a measurement as exactly `[0, 0, 0]`.
pub fn is_valid_point(p: &[f32; 3]) -> bool {
    p.iter().all(|c| c.is_finite()) && p.iter().any(|&c| c != 0.0)
}

/// Checks a grid size against [`MAX_CLOUD_POINTS`] and [`MAX_CLOUD_SIDE`]; `context` names the
/// source for the error message.
pub fn check_grid_size(width: usize, height: usize, context: &str) -> Result<usize, CloudError> {
    let too_large = || CloudError::TooLarge {
        context: context.to_string(),
        width,
        height,
        limit: MAX_CLOUD_POINTS,
    };
    if width > MAX_CLOUD_SIDE || height > MAX_CLOUD_SIDE {
        return Err(too_large());
    }
    let n = width.checked_mul(height).ok_or_else(too_large)?;
    if n > MAX_CLOUD_POINTS {
        return Err(too_large());
    }
    Ok(n)
}

/// A structured (organised) point cloud: `height` rows of `width` points, row-major, each
/// point `[x, y, z]` in millimetres in the camera frame (x right, y down, z forward).
/// A missing point is exactly `[0, 0, 0]`.
#[derive(Debug, Clone, PartialEq)]
pub struct StructuredCloud {
    width: usize,
    height: usize,
    points: Vec<[f32; 3]>,
}

impl StructuredCloud {
    /// Wraps a row-major buffer of `width * height` points (`points[row * width + col]`).
    pub fn new(width: usize, height: usize, points: Vec<[f32; 3]>) -> Result<Self, CloudError> {
        let expected = check_grid_size(width, height, "StructuredCloud::new")?;
        if points.len() != expected {
            return Err(CloudError::SizeMismatch {
                width,
                height,
                expected,
                got: points.len(),
            });
        }
        Ok(Self {
            width,
            height,
            points,
        })
    }

    /// A cloud of `width * height` missing points. Sizes beyond [`MAX_CLOUD_POINTS`] give an
    /// empty (0 x 0) cloud rather than an allocation attempt; use [`StructuredCloud::new`] to
    /// get an error instead.
    pub fn zeros(width: usize, height: usize) -> Self {
        match check_grid_size(width, height, "StructuredCloud::zeros") {
            Ok(n) => Self {
                width,
                height,
                points: vec![[0.0; 3]; n],
            },
            Err(_) => Self {
                width: 0,
                height: 0,
                points: Vec::new(),
            },
        }
    }

    /// Width in pixels (number of columns).
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels (number of rows).
    pub fn height(&self) -> usize {
        self.height
    }

    /// Number of pixels, `width * height`.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// `true` when the grid has no pixels.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The row-major points, `[height * width]` of `[x, y, z]` mm.
    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    /// The row-major points, mutable.
    pub fn points_mut(&mut self) -> &mut [[f32; 3]] {
        &mut self.points
    }

    /// Consumes the cloud, returning its row-major points.
    pub fn into_points(self) -> Vec<[f32; 3]> {
        self.points
    }

    /// The point at `(row, col)`, `None` outside the grid.
    pub fn get(&self, row: usize, col: usize) -> Option<[f32; 3]> {
        if row >= self.height || col >= self.width {
            return None;
        }
        self.points.get(row * self.width + col).copied()
    }

    /// Sets the point at `(row, col)`; returns `false` (and changes nothing) outside the grid.
    pub fn set(&mut self, row: usize, col: usize, p: [f32; 3]) -> bool {
        if row >= self.height || col >= self.width {
            return false;
        }
        match self.points.get_mut(row * self.width + col) {
            Some(slot) => {
                *slot = p;
                true
            }
            None => false,
        }
    }

    /// One row, `[width]` points; `None` outside the grid.
    pub fn row(&self, row: usize) -> Option<&[[f32; 3]]> {
        if row >= self.height {
            return None;
        }
        self.points.get(row * self.width..(row + 1) * self.width)
    }

    /// Number of valid points (see [`is_valid_point`]).
    pub fn valid_count(&self) -> usize {
        self.points.iter().filter(|p| is_valid_point(p)).count()
    }

    /// Iterates over `(row, col, point)` for the valid points, row-major.
    pub fn valid_points(&self) -> impl Iterator<Item = (usize, usize, [f32; 3])> + '_ {
        let w = self.width.max(1);
        self.points
            .iter()
            .enumerate()
            .filter(|(_, p)| is_valid_point(p))
            .map(move |(i, p)| (i / w, i % w, *p))
    }

    /// Replaces every non-finite point (any coordinate NaN or infinite) by `[0, 0, 0]` and
    /// returns how many were replaced.
    pub fn sanitize_non_finite(&mut self) -> usize {
        let mut n = 0;
        for p in &mut self.points {
            if !p.iter().all(|c| c.is_finite()) {
                *p = [0.0; 3];
                n += 1;
            }
        }
        n
    }

    /// Per-axis minimum, maximum and mean of the valid points in mm, `None` without valid points.
    pub fn stats(&self) -> Option<CloudStats> {
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        let mut sum = [0.0f64; 3];
        let mut n = 0usize;
        for (_, _, p) in self.valid_points() {
            for k in 0..3 {
                let v = f64::from(p[k]);
                min[k] = min[k].min(v);
                max[k] = max[k].max(v);
                sum[k] += v;
            }
            n += 1;
        }
        if n == 0 {
            return None;
        }
        Some(CloudStats {
            valid_points: n,
            min_mm: min,
            max_mm: max,
            mean_mm: sum.map(|s| s / n as f64),
        })
    }
}

/// Summary of a cloud's valid points (what `binpose info` reports).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CloudStats {
    /// Number of valid points.
    pub valid_points: usize,
    /// Per-axis minimum `[x, y, z]` mm.
    pub min_mm: [f64; 3],
    /// Per-axis maximum `[x, y, z]` mm.
    pub max_mm: [f64; 3],
    /// Per-axis mean `[x, y, z]` mm.
    pub mean_mm: [f64; 3],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_checks_length_and_get_is_bounded() {
        assert!(matches!(
            StructuredCloud::new(3, 2, vec![[0.0; 3]; 5]),
            Err(CloudError::SizeMismatch {
                expected: 6,
                got: 5,
                ..
            })
        ));
        let mut pts = vec![[0.0; 3]; 6];
        pts[4] = [1.0, 2.0, 3.0];
        let c = StructuredCloud::new(3, 2, pts).unwrap();
        assert_eq!(c.get(1, 1), Some([1.0, 2.0, 3.0]));
        assert_eq!(c.get(2, 0), None);
        assert_eq!(c.get(0, 3), None);
        assert_eq!(c.valid_count(), 1);
        assert_eq!(c.valid_points().next(), Some((1, 1, [1.0, 2.0, 3.0])));
    }

    #[test]
    fn validity_rule() {
        assert!(!is_valid_point(&[0.0, 0.0, 0.0]));
        assert!(!is_valid_point(&[-0.0, 0.0, 0.0]));
        assert!(!is_valid_point(&[f32::NAN, 1.0, 1.0]));
        assert!(!is_valid_point(&[1.0, f32::INFINITY, 1.0]));
        assert!(is_valid_point(&[0.0, 0.0, 1e-30]));
    }

    #[test]
    fn absurd_sizes_are_refused() {
        assert!(matches!(
            StructuredCloud::new(1 << 20, 1 << 20, Vec::new()),
            Err(CloudError::TooLarge { .. })
        ));
        assert!(StructuredCloud::zeros(usize::MAX, 2).is_empty());
    }

    #[test]
    fn sanitize_and_stats() {
        let mut c = StructuredCloud::new(
            2,
            2,
            vec![
                [1.0, 2.0, 3.0],
                [f32::NAN, 0.0, 1.0],
                [3.0, 4.0, 5.0],
                [0.0; 3],
            ],
        )
        .unwrap();
        assert_eq!(c.sanitize_non_finite(), 1);
        let s = c.stats().unwrap();
        assert_eq!(s.valid_points, 2);
        assert_eq!(s.min_mm, [1.0, 2.0, 3.0]);
        assert_eq!(s.max_mm, [3.0, 4.0, 5.0]);
        assert_eq!(s.mean_mm, [2.0, 3.0, 4.0]);
    }
}
