//! Pictures of a result: the depth image with segments and the projected bin box, and PLY
//! scenes with the same lines.

use std::path::Path;

use anyhow::Result;
use bin_cloud::StructuredCloud;
use binpose_geom::Pose;
use binpose_viz::{colormap::depth_image, Pinhole, Rgb, RgbImage};
use nalgebra::Point3;

use crate::pipeline::BinSize;

/// The 12 edges of the bin's outer box in the camera frame (mm), top rectangle first; empty
/// when the top size is unknown.
pub fn bin_box_edges_mm(pose: &Pose, size: &BinSize) -> Vec<[f64; 6]> {
    let Some([l, w]) = size.top_mm else {
        return Vec::new();
    };
    let (hx, hy, hz) = (l / 2.0, w / 2.0, size.height_mm / 2.0);
    let iso = pose.isometry();
    let corner = |sx: f64, sy: f64, sz: f64| iso * Point3::new(sx * hx, sy * hy, sz * hz);
    let ring = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)];
    let mut edges = Vec::with_capacity(12);
    for z in [1.0, -1.0] {
        for i in 0..4 {
            let (a, b) = (ring[i], ring[(i + 1) % 4]);
            let (p, q) = (corner(a.0, a.1, z), corner(b.0, b.1, z));
            edges.push([p.x, p.y, p.z, q.x, q.y, q.z]);
        }
    }
    for (x, y) in ring {
        let (p, q) = (corner(x, y, 1.0), corner(x, y, -1.0));
        edges.push([p.x, p.y, p.z, q.x, q.y, q.z]);
    }
    edges
}

/// A set of 3D segments to draw in one colour.
pub struct Overlay<'a> {
    /// `[x1, y1, z1, x2, y2, z2]` camera-frame mm.
    pub segments_mm: &'a [[f64; 6]],
    /// Line colour.
    pub color: Rgb,
    /// Pen width in pixels.
    pub thickness: usize,
    /// What the lines are, for the legend in the caption bar (empty: not in the legend).
    pub label: &'a str,
}

/// The scan's depth image (turbo colours, missing points black) with overlays projected
/// through the camera recovered from the cloud itself, upscaled so small scans stay legible.
pub fn draw_scan(
    cloud: &StructuredCloud,
    overlays: &[Overlay<'_>],
    caption: &str,
) -> Result<RgbImage> {
    let (w, h) = (cloud.width(), cloud.height());
    let (depth, _) = depth_image(cloud.points(), w, h)?;
    let scale = (640 / w.max(1)).max(1);
    let mut img = RgbImage::new(w * scale, h * scale + 14, Rgb::BLACK)?;
    for y in 0..h {
        for x in 0..w {
            if let Some(c) = depth.get(x, y) {
                img.fill_rect(
                    (x * scale) as i64,
                    (y * scale) as i64,
                    ((x + 1) * scale) as i64,
                    ((y + 1) * scale) as i64,
                    c,
                );
            }
        }
    }
    if let Some(cam) = Pinhole::fit(cloud.points(), w, h) {
        let cam = cam.scaled(scale as f64, scale as f64);
        for o in overlays {
            for s in o.segments_mm {
                if let (Some(a), Some(b)) = (
                    cam.project([s[0], s[1], s[2]]),
                    cam.project([s[3], s[4], s[5]]),
                ) {
                    img.line(a.0, a.1, b.0, b.1, o.color, o.thickness);
                }
            }
        }
    }
    let y = (h * scale + 4) as i64;
    img.text(2, y, caption, Rgb::WHITE, 1);
    // The legend, right-aligned after the caption: a swatch and the label in each colour.
    const SWATCH: usize = 10;
    let labelled: Vec<&Overlay<'_>> = overlays.iter().filter(|o| !o.label.is_empty()).collect();
    let width: usize = labelled
        .iter()
        .map(|o| SWATCH + 3 + RgbImage::text_width(o.label, 1) + 8)
        .sum();
    let start = RgbImage::text_width(caption, 1) + 2 + 12;
    if !labelled.is_empty() && start + width <= img.width() {
        let mut x = (img.width() - width) as i64;
        for o in labelled {
            img.line(
                x as f64,
                (y + 3) as f64,
                (x + SWATCH as i64) as f64,
                (y + 3) as f64,
                o.color,
                o.thickness.max(2),
            );
            x += SWATCH as i64 + 3;
            img.text(x, y, o.label, o.color, 1);
            x += (RgbImage::text_width(o.label, 1) + 8) as i64;
        }
    }
    Ok(img)
}

/// Writes the cloud with the given segments as PLY edges (valid points only).
pub fn write_scene_ply(
    path: &Path,
    cloud: &StructuredCloud,
    segments_mm: &[[f64; 6]],
) -> Result<()> {
    let opts = bin_cloud::ply::PlyWriteOptions {
        organised: false,
        ..Default::default()
    };
    bin_cloud::ply::write_ply(path, cloud, None, segments_mm, &opts)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 64 x 48 plane 1 m away seen by a pinhole camera (f = 60 px).
    fn plane_cloud() -> StructuredCloud {
        let (w, h) = (64usize, 48usize);
        let points = (0..w * h)
            .map(|i| {
                let (u, v) = ((i % w) as f32, (i / w) as f32);
                let z = 1000.0;
                [(u - 32.0) * z / 60.0, (v - 24.0) * z / 60.0, z]
            })
            .collect();
        StructuredCloud::new(w, h, points).unwrap()
    }

    /// Pixels of `color` in the caption bar below the depth image.
    fn in_caption_bar(img: &RgbImage, cloud_height: usize, scale: usize, color: Rgb) -> usize {
        (cloud_height * scale..img.height())
            .flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get(x, y) == Some(color))
            .count()
    }

    #[test]
    fn the_caption_bar_names_each_overlay_in_its_colour() {
        let cloud = plane_cloud();
        let seg = [[-100.0, 0.0, 1000.0, 100.0, 0.0, 1000.0]];
        let overlay = |label| Overlay {
            segments_mm: &seg,
            color: Rgb::YELLOW,
            thickness: 1,
            label,
        };
        let scale = 640 / 64;
        let with = draw_scan(&cloud, &[overlay("BIN")], "A").unwrap();
        assert!(in_caption_bar(&with, 48, scale, Rgb::YELLOW) > 20);
        // An overlay without a label is drawn but not in the legend.
        let without = draw_scan(&cloud, &[overlay("")], "A").unwrap();
        assert_eq!(in_caption_bar(&without, 48, scale, Rgb::YELLOW), 0);
        assert!(
            (0..48 * scale)
                .any(|y| (0..without.width()).any(|x| without.get(x, y) == Some(Rgb::YELLOW))),
            "the segment is drawn"
        );
    }
}
