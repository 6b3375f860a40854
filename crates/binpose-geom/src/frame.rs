//! The frame of a structured scan: which camera-frame points a scan's grid could have seen.
//!
//! A structured cloud is an image: the point of pixel (column u, row v) lies on that pixel's
//! ray. For a pinhole camera (and any rectified scan) `u = fx * x / z + cx` and
//! `v = fy * y / z + cy`, two straight lines that the valid points fit by least squares; no
//! intrinsics file is needed. A point projecting outside `[0, width - 1] x [0, height - 1]`
//! is out of the frame: a rim there is missing from the scan because the frame cut it, not
//! because the pose is wrong.

use nalgebra::Vector3;

/// A pinhole camera fitted to a structured scan's grid ([`GridCamera::fit`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridCamera {
    /// Column = `fx * x / z + cx` (pixels).
    pub fx: f64,
    /// See [`GridCamera::fx`].
    pub cx: f64,
    /// Row = `fy * y / z + cy` (pixels).
    pub fy: f64,
    /// See [`GridCamera::fy`].
    pub cy: f64,
    /// The grid's size: columns, rows.
    pub size: [usize; 2],
    /// RMS of the fit's column and row residuals over the points it used (pixels).
    pub rms_px: f64,
}

/// The most a grid's points may miss the fitted pinhole's pixels (RMS, pixels) for
/// [`GridCamera::fit`] to return it: a rectified scan's points sit on their pixels' rays to
/// a fraction of a pixel; a grid that is not one camera's image (a mosaic, a cloud sorted
/// into a grid by other means, strong lens distortion) misses by far more.
pub const GRID_CAMERA_MAX_RMS_PX: f64 = 1.5;

/// The fewest valid points [`GridCamera::fit`] fits a camera to.
pub const GRID_CAMERA_MIN_POINTS: usize = 100;

impl GridCamera {
    /// The pinhole whose pixels the scan's points lie on: `points` row-major, `width` a row,
    /// invalid points (non-finite, all zero or not in front of the camera) left out; about
    /// `max_points` of them used, on a regular stride of the grid. `None` when the points are
    /// not a grid of that width, fewer than [`GRID_CAMERA_MIN_POINTS`] are valid, their rays
    /// do not spread along both axes, or the fit misses by more than
    /// [`GRID_CAMERA_MAX_RMS_PX`].
    pub fn fit(points: &[[f32; 3]], width: usize, max_points: usize) -> Option<Self> {
        if width == 0 || points.is_empty() || points.len() % width != 0 {
            return None;
        }
        let height = points.len() / width;
        let stride = ((points.len() as f64 / max_points.max(1) as f64)
            .sqrt()
            .ceil() as usize)
            .clamp(1, width.max(height));
        let mut rays = Vec::with_capacity(max_points.min(points.len()) + width + height);
        for r in (0..height).step_by(stride) {
            for c in (0..width).step_by(stride) {
                let p = points[r * width + c];
                if p.iter().all(|v| v.is_finite()) && p[2] > 0.0 {
                    let z = f64::from(p[2]);
                    rays.push((c as f64, r as f64, f64::from(p[0]) / z, f64::from(p[1]) / z));
                }
            }
        }
        let n = rays.len();
        if n < GRID_CAMERA_MIN_POINTS {
            return None;
        }
        let nf = n as f64;
        let (mut su, mut sv, mut sa, mut sb) = (0.0, 0.0, 0.0, 0.0);
        for &(u, v, a, b) in &rays {
            su += u;
            sv += v;
            sa += a;
            sb += b;
        }
        let (mu, mv, ma, mb) = (su / nf, sv / nf, sa / nf, sb / nf);
        let (mut saa, mut sbb, mut sau, mut sbv) = (0.0, 0.0, 0.0, 0.0);
        for &(u, v, a, b) in &rays {
            saa += (a - ma) * (a - ma);
            sbb += (b - mb) * (b - mb);
            sau += (a - ma) * (u - mu);
            sbv += (b - mb) * (v - mv);
        }
        // Rays spread over less than a hundredth of a radian along an axis say nothing of
        // its focal length.
        if saa / nf < 1e-4 || sbb / nf < 1e-4 {
            return None;
        }
        let (fx, fy) = (sau / saa, sbv / sbb);
        let (cx, cy) = (mu - fx * ma, mv - fy * mb);
        let mut se = 0.0;
        for &(u, v, a, b) in &rays {
            se += (u - fx * a - cx).powi(2) + (v - fy * b - cy).powi(2);
        }
        let rms_px = (se / (2.0 * nf)).sqrt();
        let cam = Self {
            fx,
            cx,
            fy,
            cy,
            size: [width, height],
            rms_px,
        };
        (rms_px.is_finite() && rms_px <= GRID_CAMERA_MAX_RMS_PX && fx != 0.0 && fy != 0.0)
            .then_some(cam)
    }

    /// The pixel (column, row) of a camera-frame point; `None` behind the camera.
    pub fn project(&self, p: &Vector3<f64>) -> Option<[f64; 2]> {
        (p.z > 0.0 && p.iter().all(|v| v.is_finite()))
            .then(|| [self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy])
    }

    /// Whether a camera-frame point projects inside the frame (pixel centres' span).
    pub fn in_frame(&self, p: &Vector3<f64>) -> bool {
        self.project(p).is_some_and(|[u, v]| {
            (0.0..=(self.size[0] - 1) as f64).contains(&u)
                && (0.0..=(self.size[1] - 1) as f64).contains(&v)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grid of a pinhole (f 500, centre (40.5, 30.5)) looking at a tilted plane.
    fn pinhole_grid(w: usize, h: usize) -> Vec<[f32; 3]> {
        let mut pts = Vec::with_capacity(w * h);
        for r in 0..h {
            for c in 0..w {
                let (a, b) = ((c as f64 - 40.5) / 500.0, (r as f64 - 30.5) / 480.0);
                let z = 1000.0 + 200.0 * a;
                pts.push([(a * z) as f32, (b * z) as f32, z as f32]);
            }
        }
        pts
    }

    #[test]
    fn fits_the_pinhole_and_tells_in_frame_from_out() {
        let mut pts = pinhole_grid(80, 60);
        pts[5] = [0.0; 3];
        pts[7] = [f32::NAN, 0.0, 1.0];
        let cam = GridCamera::fit(&pts, 80, 1000).expect("a pinhole grid");
        assert!((cam.fx - 500.0).abs() < 0.05, "{cam:?}");
        assert!((cam.fy - 480.0).abs() < 0.05, "{cam:?}");
        assert!((cam.cx - 40.5).abs() < 0.01 && (cam.cy - 30.5).abs() < 0.01);
        assert!(cam.rms_px < 0.01);
        let at = |u: f64, v: f64| {
            Vector3::new(
                (u - 40.5) / 500.0 * 900.0,
                (v - 30.5) / 480.0 * 900.0,
                900.0,
            )
        };
        assert!(cam.in_frame(&at(0.5, 0.5)) && cam.in_frame(&at(78.5, 58.5)));
        assert!(!cam.in_frame(&at(-1.0, 30.0)) && !cam.in_frame(&at(40.0, 59.5)));
        assert!(!cam.in_frame(&Vector3::new(0.0, 0.0, -900.0)));
    }

    #[test]
    fn not_a_camera_grid_is_none() {
        let pts = pinhole_grid(80, 60);
        assert!(GridCamera::fit(&pts, 81, 1000).is_none(), "wrong width");
        assert!(
            GridCamera::fit(&pts[..50], 50, 1000).is_none(),
            "too few points"
        );
        // The rows shuffled: points no longer on their pixels' rays.
        let mut shuffled = pts.clone();
        for r in 0..60 {
            let s = (r * 37) % 60;
            shuffled[r * 80..(r + 1) * 80].copy_from_slice(&pts[s * 80..(s + 1) * 80]);
        }
        assert!(GridCamera::fit(&shuffled, 80, 1000).is_none());
        // One depth: every ray the same.
        let flat = vec![[1.0f32, 2.0, 1000.0]; 80 * 60];
        assert!(GridCamera::fit(&flat, 80, 1000).is_none());
    }
}
