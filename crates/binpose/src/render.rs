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
    const BAR: usize = 14;
    const SWATCH: usize = 10;
    let (w, h) = (cloud.width(), cloud.height());
    let (depth, _) = depth_image(cloud.points(), w, h)?;
    let scale = (640 / w.max(1)).max(1);
    let cam = Pinhole::fit(cloud.points(), w, h).map(|c| c.scaled(scale as f64, scale as f64));
    // The legend: a swatch and the label of each overlay with lines drawn, in its colour
    // (none without a camera: nothing is drawn then), right-aligned after the caption, or on a
    // line of its own below it when the image is too narrow for both.
    let labelled: Vec<&Overlay<'_>> = overlays
        .iter()
        .filter(|o| cam.is_some() && !o.label.is_empty() && !o.segments_mm.is_empty())
        .collect();
    let item = |o: &Overlay<'_>| SWATCH + 3 + RgbImage::text_width(o.label, 1) + 8;
    let legend: usize = labelled.iter().map(|o| item(o)).sum();
    let width = w * scale;
    let beside = RgbImage::text_width(caption, 1) + 2 + 12 + legend <= width;
    let rows = if labelled.is_empty() || beside { 1 } else { 2 };
    let mut img = RgbImage::new(width, h * scale + BAR * rows, Rgb::BLACK)?;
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
    if let Some(cam) = &cam {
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
    let y = y + (BAR * (rows - 1)) as i64;
    let mut x = width.saturating_sub(legend) as i64;
    for o in labelled {
        let mid = (y + 3) as f64;
        let end = (x + SWATCH as i64) as f64;
        img.line(x as f64, mid, end, mid, o.color, o.thickness.max(2));
        img.text(x + SWATCH as i64 + 3, y, o.label, o.color, 1);
        x += item(o) as i64;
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

    /// A `w` x `h` plane 1 m away seen by a pinhole camera (f = `w` px).
    fn plane_cloud(w: usize, h: usize) -> StructuredCloud {
        let f = w as f32;
        let points = (0..w * h)
            .map(|i| {
                let (u, v) = ((i % w) as f32, (i / w) as f32);
                let z = 1000.0;
                [
                    (u - w as f32 / 2.0) * z / f,
                    (v - h as f32 / 2.0) * z / f,
                    z,
                ]
            })
            .collect();
        StructuredCloud::new(w, h, points).unwrap()
    }

    /// Pixels of `color` in the rows `rows` of the image.
    fn count(img: &RgbImage, rows: std::ops::Range<usize>, color: Rgb) -> usize {
        rows.flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get(x, y) == Some(color))
            .count()
    }

    #[test]
    fn the_caption_bar_names_each_overlay_in_its_colour() {
        let (w, h) = (64, 48);
        let cloud = plane_cloud(w, h);
        let seg = [[-100.0, 0.0, 1000.0, 100.0, 0.0, 1000.0]];
        let overlay = |segments_mm, label| Overlay {
            segments_mm,
            color: Rgb::YELLOW,
            thickness: 1,
            label,
        };
        let top = h * (640 / w);
        let with = draw_scan(&cloud, &[overlay(&seg, "BIN")], "A").unwrap();
        assert_eq!(with.height(), top + 14);
        assert!(count(&with, top..with.height(), Rgb::YELLOW) > 20);
        assert!(
            count(&with, 0..top, Rgb::YELLOW) > 0,
            "the segment is drawn"
        );
        // An overlay without a label, or without lines, is not in the legend.
        for (segs, label) in [(&seg[..], ""), (&[][..], "BIN")] {
            let img = draw_scan(&cloud, &[overlay(segs, label)], "A").unwrap();
            assert_eq!(count(&img, top..img.height(), Rgb::YELLOW), 0, "{label:?}");
        }
    }

    #[test]
    fn a_narrow_picture_puts_the_legend_on_a_line_of_its_own() {
        // 400 px wide (not upscaled): a long caption leaves no room beside it.
        let (w, h) = (400, 30);
        let cloud = plane_cloud(w, h);
        let seg = [[-100.0, 0.0, 1000.0, 100.0, 0.0, 1000.0]];
        let overlays = [
            Overlay {
                segments_mm: &seg,
                color: Rgb::YELLOW,
                thickness: 1,
                label: "BIN AT THE POSE",
            },
            Overlay {
                segments_mm: &seg,
                color: Rgb::MAGENTA,
                thickness: 1,
                label: "4 BEST SEGMENTS",
            },
        ];
        let caption = "REFINED SOLVER, RESIDUAL 1.0 MM, A LONG CAPTION";
        let img = draw_scan(&cloud, &overlays, caption).unwrap();
        assert_eq!((img.width(), img.height()), (w, h + 28));
        for color in [Rgb::YELLOW, Rgb::MAGENTA] {
            assert_eq!(count(&img, h..h + 14, color), 0);
            assert!(count(&img, h + 14..h + 28, color) > 20);
        }
    }
}
