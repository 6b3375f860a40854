//! A pinhole camera recovered from a structured point cloud.
//!
//! In a structured cloud the point at column `u`, row `v` satisfies `u = fx * x / z + cx` and
//! `v = fy * y / z + cy` (up to the sensor's rectification). Two independent least-squares line
//! fits over the valid pixels recover `fx, cx` and `fy, cy`, which lets us draw 3D segments on
//! the depth image of any scan without its calibration file.

/// Pinhole intrinsics in pixels: `u = fx * x / z + cx`, `v = fy * y / z + cy`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pinhole {
    /// Focal length along image columns, pixels.
    pub fx: f64,
    /// Focal length along image rows, pixels.
    pub fy: f64,
    /// Principal point column, pixels.
    pub cx: f64,
    /// Principal point row, pixels.
    pub cy: f64,
}

/// At most this many pixels enter the fit (an even subsample beyond it).
const MAX_FIT_SAMPLES: usize = 20_000;

impl Pinhole {
    /// Fits the intrinsics to a row-major `width` x `height` grid of camera-frame points (mm).
    /// Pixel `(u, v)` is taken at its centre, `u + 0.5`, as a sensor samples it. Returns `None`
    /// when fewer than 10 valid points with `z > 0` exist or the fit is degenerate (all points
    /// on one image line).
    pub fn fit(points: &[[f32; 3]], width: usize, height: usize) -> Option<Self> {
        if width == 0 || points.len() != width * height {
            return None;
        }
        let step = (points.len() / MAX_FIT_SAMPLES).max(1);
        let (mut su, mut sv) = (LineFit::default(), LineFit::default());
        for i in (0..points.len()).step_by(step) {
            let p = points[i];
            let z = p[2] as f64;
            if !(z > 0.0 && p[0].is_finite() && p[1].is_finite() && z.is_finite()) {
                continue;
            }
            let (u, v) = ((i % width) as f64 + 0.5, (i / width) as f64 + 0.5);
            su.add(p[0] as f64 / z, u);
            sv.add(p[1] as f64 / z, v);
        }
        let (fx, cx) = su.solve()?;
        let (fy, cy) = sv.solve()?;
        (fx.abs() > 1e-9 && fy.abs() > 1e-9).then_some(Self { fx, fy, cx, cy })
    }

    /// Projects a camera-frame point (mm) to pixel coordinates; `None` behind the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<(f64, f64)> {
        (p[2] > 1e-9 && p.iter().all(|v| v.is_finite())).then(|| {
            (
                self.fx * p[0] / p[2] + self.cx,
                self.fy * p[1] / p[2] + self.cy,
            )
        })
    }

    /// The same camera for an image scaled by `sx` along columns and `sy` along rows.
    pub fn scaled(&self, sx: f64, sy: f64) -> Self {
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
        }
    }
}

/// Running sums for the least-squares line `y = a * x + b`.
#[derive(Default)]
struct LineFit {
    n: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
}

impl LineFit {
    fn add(&mut self, x: f64, y: f64) {
        self.n += 1.0;
        self.sx += x;
        self.sy += y;
        self.sxx += x * x;
        self.sxy += x * y;
    }

    fn solve(&self) -> Option<(f64, f64)> {
        if self.n < 10.0 {
            return None;
        }
        let det = self.n * self.sxx - self.sx * self.sx;
        if det.abs() < 1e-12 * self.n * self.n {
            return None;
        }
        let a = (self.n * self.sxy - self.sx * self.sy) / det;
        let b = (self.sy - a * self.sx) / self.n;
        (a.is_finite() && b.is_finite()).then_some((a, b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_intrinsics_of_a_rendered_plane() {
        let cam = Pinhole {
            fx: 560.0,
            fy: 555.0,
            cx: 258.3,
            cy: 190.1,
        };
        let (w, h) = (64, 48);
        let mut pts = vec![[0.0f32; 3]; w * h];
        for v in 0..h {
            for u in 0..w {
                if (u + v) % 7 == 0 {
                    continue; // missing points are skipped
                }
                let z = 900.0 + 3.0 * u as f64;
                let x = (u as f64 + 0.5 - cam.cx) / cam.fx * z;
                let y = (v as f64 + 0.5 - cam.cy) / cam.fy * z;
                pts[v * w + u] = [x as f32, y as f32, z as f32];
            }
        }
        let fit = Pinhole::fit(&pts, w, h).unwrap();
        assert!((fit.fx - cam.fx).abs() < 0.05, "{fit:?}");
        assert!((fit.cy - cam.cy).abs() < 0.05, "{fit:?}");
        let (u, v) = fit.project([10.0, -20.0, 1000.0]).unwrap();
        assert!((u - (560.0 * 0.01 + 258.3)).abs() < 0.1);
        assert!((v - (555.0 * -0.02 + 190.1)).abs() < 0.1);
        assert!(fit.project([0.0, 0.0, -5.0]).is_none());
    }

    #[test]
    fn empty_cloud_has_no_camera() {
        assert!(Pinhole::fit(&[[0.0; 3]; 12], 4, 3).is_none());
        assert!(Pinhole::fit(&[[0.0; 3]; 12], 5, 3).is_none());
    }
}
