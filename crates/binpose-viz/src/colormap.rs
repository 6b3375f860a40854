//! Depth images of structured point clouds.

use crate::{Rgb, RgbImage, VizError};

/// The turbo colour map at `t` in `[0, 1]` (polynomial fit of Google's Turbo; values outside
/// are clamped).
pub fn turbo(t: f64) -> Rgb {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let r = 0.13572138
        + t * (4.61539260
            + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
    let g = 0.09140261
        + t * (2.19418839
            + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
    let b = 0.10667330
        + t * (12.64194608
            + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
    let to_u8 = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    Rgb([to_u8(r), to_u8(g), to_u8(b)])
}

/// Renders the depth (z, mm) of a row-major `width` x `height` grid of points as a turbo colour
/// image: near is blue, far is red, missing points (all zero or non-finite) black. The colour
/// range spans the 2nd to 98th percentile of the valid depths, so a few flying pixels do not
/// wash out the image. Returns the image and the depth range used, in mm.
pub fn depth_image(
    points: &[[f32; 3]],
    width: usize,
    height: usize,
) -> Result<(RgbImage, [f64; 2]), VizError> {
    let mut img = RgbImage::new(width, height, Rgb::BLACK)?;
    if points.len() != width * height {
        return Err(VizError::Size { width, height });
    }
    let valid = |p: &[f32; 3]| p.iter().all(|v| v.is_finite()) && p.iter().any(|&v| v != 0.0);
    let mut depths: Vec<f32> = points.iter().filter(|p| valid(p)).map(|p| p[2]).collect();
    if depths.is_empty() {
        return Ok((img, [0.0, 0.0]));
    }
    depths.sort_by(|a, b| a.total_cmp(b));
    let pick = |q: f64| depths[((depths.len() - 1) as f64 * q).round() as usize] as f64;
    let (lo, hi) = (pick(0.02), pick(0.98));
    let span = (hi - lo).max(1e-6);
    for (i, p) in points.iter().enumerate() {
        if valid(p) {
            let color = turbo((p[2] as f64 - lo) / span);
            img.put((i % width) as i64, (i / width) as i64, color);
        }
    }
    Ok((img, [lo, hi]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turbo_ends_differ_and_clamp() {
        assert_ne!(turbo(0.0), turbo(1.0));
        assert_eq!(turbo(-3.0), turbo(0.0));
        assert_eq!(turbo(f64::NAN), turbo(0.0));
    }

    #[test]
    fn missing_points_are_black_and_depth_orders_colour() {
        let pts = vec![
            [0.0, 0.0, 0.0],
            [1.0, 1.0, 500.0],
            [1.0, 1.0, 1500.0],
            [f32::NAN, 0.0, 1.0],
        ];
        let (img, range) = depth_image(&pts, 2, 2).unwrap();
        assert_eq!(img.get(0, 0), Some(Rgb::BLACK));
        assert_eq!(img.get(1, 1), Some(Rgb::BLACK));
        assert_eq!(img.get(1, 0), Some(turbo(0.0)));
        assert_eq!(img.get(0, 1), Some(turbo(1.0)));
        assert_eq!(range, [500.0, 1500.0]);
        assert!(depth_image(&pts, 3, 2).is_err());
    }
}
