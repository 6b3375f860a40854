//! Preview images: a depth colour map with the ground-truth top edges drawn on it.

use std::io::BufWriter;
use std::path::Path;

use crate::camera::Intrinsics;
use crate::SynthError;

/// Colour of missing points.
const MISSING_RGB: [u8; 3] = [0, 0, 0];
/// Colour of the ground-truth edges.
const EDGE_RGB: [u8; 3] = [40, 255, 60];

/// A polynomial fit of the "turbo" colour map, `t` in [0, 1] (blue near, red far).
fn turbo(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let r = 0.1357 + t * (4.5974 - t * (42.3277 - t * (130.5887 - t * (150.5666 - t * 58.1375))));
    let g = 0.0914 + t * (2.1856 + t * (4.8052 - t * (14.0195 - t * (4.2109 + t * 2.7747))));
    let b = 0.1067 + t * (12.5925 - t * (60.1097 - t * (109.0745 - t * (88.5066 - t * 26.8183))));
    let q = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    [q(r), q(g), q(b)]
}

/// RGB pixels `[height * width]` of the depth colour map of `points` (`[height * width]`,
/// camera frame, mm) with `segments_camera_mm` projected through `intr` and drawn.
pub fn preview_rgb(
    points: &[[f32; 3]],
    width: usize,
    height: usize,
    intr: &Intrinsics,
    segments_camera_mm: &[[f64; 6]],
) -> Vec<[u8; 3]> {
    let mut zs: Vec<f32> = points.iter().filter(|p| p[2] > 0.0).map(|p| p[2]).collect();
    zs.sort_by(f32::total_cmp);
    let pick = |q: f64| {
        zs.get(((zs.len().saturating_sub(1)) as f64 * q) as usize)
            .copied()
            .unwrap_or(1.0)
    };
    let (lo, hi) = (pick(0.02), pick(0.98));
    let span = (hi - lo).max(1.0);
    let mut img: Vec<[u8; 3]> = points
        .iter()
        .map(|p| {
            if p[2] > 0.0 {
                turbo((p[2] - lo) / span)
            } else {
                MISSING_RGB
            }
        })
        .collect();
    for s in segments_camera_mm {
        let (Some(a), Some(b)) = (
            intr.project([s[0], s[1], s[2]]),
            intr.project([s[3], s[4], s[5]]),
        ) else {
            continue;
        };
        let steps = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).clamp(1, 20_000);
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let (x, y) = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]));
            for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)] {
                let (px, py) = ((x + dx).round(), (y + dy).round());
                if px >= 0.0 && py >= 0.0 && (px as usize) < width && (py as usize) < height {
                    if let Some(c) = img.get_mut(py as usize * width + px as usize) {
                        *c = EDGE_RGB;
                    }
                }
            }
        }
    }
    img
}

/// Writes an 8-bit RGB PNG.
pub fn write_png(
    path: &Path,
    rgb: &[[u8; 3]],
    width: usize,
    height: usize,
) -> Result<(), SynthError> {
    let png_err = |m: String| SynthError::Png {
        path: path.to_path_buf(),
        message: m,
    };
    if rgb.len() != width * height {
        return Err(png_err(format!(
            "{} pixels for a {width} x {height} image",
            rgb.len()
        )));
    }
    let file = std::fs::File::create(path).map_err(|e| SynthError::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width as u32, height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(|e| png_err(e.to_string()))?;
    let flat: Vec<u8> = rgb.iter().flatten().copied().collect();
    w.write_image_data(&flat)
        .map_err(|e| png_err(e.to_string()))?;
    w.finish().map_err(|e| png_err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edges_are_drawn_and_missing_is_black() {
        let intr = Intrinsics::for_size(32, 24);
        let mut pts = vec![[0.0f32; 3]; 32 * 24];
        pts[5] = [0.0, 0.0, 1000.0];
        pts[6] = [0.0, 0.0, 1200.0];
        let seg = [[-100.0, 0.0, 1000.0, 100.0, 0.0, 1000.0]];
        let img = preview_rgb(&pts, 32, 24, &intr, &seg);
        let row = intr.cy.round() as usize;
        assert_eq!(img[row * 32 + 16], EDGE_RGB);
        assert_eq!(img[0], MISSING_RGB);
        assert_ne!(img[5], img[6]);
    }
}
