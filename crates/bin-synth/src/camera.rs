//! Pinhole cameras: intrinsics presets of an industrial structured-light camera.
//!
//! Pixel convention is OpenCV's: the centre of pixel (u, v) has image coordinates (u, v), so a
//! camera-frame point (x, y, z) (x right, y down, z forward, mm) lands at
//! `(fx x / z + cx, fy y / z + cy)`.

use serde::{Deserialize, Serialize};

/// Width of the full sensor of the reference camera, px.
pub const FULL_SENSOR_WIDTH_PX: u32 = 2064;
/// Height of the full sensor of the reference camera, px.
pub const FULL_SENSOR_HEIGHT_PX: u32 = 1544;
/// Focal length of the full sensor, px (fx = fy).
pub const FULL_SENSOR_FOCAL_PX: f64 = 2240.0;

/// Pinhole intrinsics of one image size.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Focal length along x, px.
    pub fx: f64,
    /// Focal length along y, px.
    pub fy: f64,
    /// Principal point x, px (OpenCV convention).
    pub cx: f64,
    /// Principal point y, px (OpenCV convention).
    pub cy: f64,
}

impl Intrinsics {
    /// The full 2064 x 1544 sensor, fx = fy = 2240 px, principal point at the image centre.
    pub fn full_sensor() -> Self {
        Self {
            width: FULL_SENSOR_WIDTH_PX,
            height: FULL_SENSOR_HEIGHT_PX,
            fx: FULL_SENSOR_FOCAL_PX,
            fy: FULL_SENSOR_FOCAL_PX,
            cx: (FULL_SENSOR_WIDTH_PX as f64 - 1.0) / 2.0,
            cy: (FULL_SENSOR_HEIGHT_PX as f64 - 1.0) / 2.0,
        }
    }

    /// The 1680 x 1200 mode (same field of view across the width).
    pub fn preset_1680x1200() -> Self {
        Self::full_sensor().scaled_to(1680, 1200)
    }

    /// The 1120 x 800 mode (same field of view across the width).
    pub fn preset_1120x800() -> Self {
        Self::full_sensor().scaled_to(1120, 800)
    }

    /// The reference's working size 516 x 386 (the full sensor divided by 4).
    pub fn working_516x386() -> Self {
        Self::full_sensor().scaled_to(516, 386)
    }

    /// A camera of `width` x `height` px with the full sensor's horizontal field of view
    /// (fx = fy = 2240 * width / 2064, principal point at the image centre).
    pub fn for_size(width: u32, height: u32) -> Self {
        Self::full_sensor().scaled_to(width, height)
    }

    /// The same optics sampled at another resolution: focal lengths scale with the width ratio
    /// (square pixels), the principal point maps pixel centres as a resize does
    /// (`c' = (c + 0.5) s - 0.5`, and the centre of the new image for a centred original).
    pub fn scaled_to(&self, width: u32, height: u32) -> Self {
        let s = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Self {
            width,
            height,
            fx: self.fx * s,
            fy: self.fy * s,
            cx: (self.cx + 0.5) * s - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
        }
    }

    /// Projects a camera-frame point (mm) to pixel coordinates; `None` behind or on the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        if p[2] <= 1e-6 {
            return None;
        }
        Some([
            self.fx * p[0] / p[2] + self.cx,
            self.fy * p[1] / p[2] + self.cy,
        ])
    }

    /// Whether pixel coordinates lie inside the image (pixel centres 0..=width-1 plus half a pixel).
    pub fn contains(&self, uv: [f64; 2]) -> bool {
        uv[0] >= -0.5
            && uv[1] >= -0.5
            && uv[0] < self.width as f64 - 0.5
            && uv[1] < self.height as f64 - 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn working_size_is_a_quarter_of_the_sensor() {
        let k = Intrinsics::working_516x386();
        assert_eq!((k.width, k.height), (516, 386));
        assert!((k.fx - 560.0).abs() < 1e-9);
        assert!((k.cx - 257.5).abs() < 1e-9 && (k.cy - 192.5).abs() < 1e-9);
    }

    #[test]
    fn projection_of_the_optical_axis_is_the_principal_point() {
        let k = Intrinsics::preset_1120x800();
        let uv = k.project([0.0, 0.0, 1000.0]).unwrap();
        assert!((uv[0] - k.cx).abs() < 1e-12 && (uv[1] - k.cy).abs() < 1e-12);
        assert!(k.project([0.0, 0.0, -1.0]).is_none());
        assert!(k.contains(uv));
        assert!(!k.contains([-1.0, 3.0]));
    }
}
