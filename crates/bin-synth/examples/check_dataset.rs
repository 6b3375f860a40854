//! Loads a dataset written by `cargo xtask synth` through `bin_cloud::Dataset` and checks every
//! scan: finite points, missing points exactly zero, rigid canonical transforms, and how many
//! ground-truth edge samples land on a valid pixel at matching depth; prints the training
//! split's per-channel statistics.
//!
//! `cargo run --release -p bin-synth --example check_dataset -- data/synth`

use std::path::PathBuf;

use bin_cloud::{Dataset, Split};
use bin_synth::Intrinsics;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from(std::env::args().nth(1).ok_or("usage: check_dataset ROOT")?);
    let ds = Dataset::open(&root.join("dataset.json"), &root.join("lines"))?;
    for split in [Split::Train, Split::Val, Split::Test] {
        let (mut n, mut bad, mut support, mut valid) = (0usize, 0usize, 0.0f64, 0.0f64);
        for i in 0..ds.len(split) {
            let s = ds.load(split, i)?;
            let (w, h) = (s.cloud.width(), s.cloud.height());
            let intr = Intrinsics::for_size(w as u32, h as u32);
            let pts = s.cloud.points();
            let t = s.transform_bin_to_camera;
            let det = t[0][0] * (t[1][1] * t[2][2] - t[1][2] * t[2][1])
                - t[0][1] * (t[1][0] * t[2][2] - t[1][2] * t[2][0])
                + t[0][2] * (t[1][0] * t[2][1] - t[1][1] * t[2][0]);
            let sane = pts
                .iter()
                .all(|p| p.iter().all(|v| v.is_finite()) && (*p == [0.0; 3] || p[2] > 0.0));
            if !sane || (det - 1.0).abs() > 1e-9 || t[0][1] < 0.0 || s.non_finite_points > 0 {
                bad += 1;
            }
            let (mut hit, mut total) = (0usize, 0usize);
            for seg in &s.segments_camera_mm {
                for k in 0..50 {
                    let f = (k as f64 + 0.5) / 50.0;
                    let p = [
                        seg[0] + f * (seg[3] - seg[0]),
                        seg[1] + f * (seg[4] - seg[1]),
                        seg[2] + f * (seg[5] - seg[2]),
                    ];
                    let Some(uv) = intr.project(p) else { continue };
                    let (u, v) = (uv[0].round() as i64, uv[1].round() as i64);
                    if u < 1 || v < 1 || u + 1 >= w as i64 || v + 1 >= h as i64 {
                        continue;
                    }
                    total += 1;
                    let near = [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)]
                        .iter()
                        .any(|(du, dv)| {
                            let q = pts[((v + dv) as usize) * w + (u + du) as usize];
                            q[2] > 0.0 && (q[2] as f64 - p[2]).abs() < 12.0
                        });
                    hit += near as usize;
                }
            }
            support += hit as f64 / total.max(1) as f64;
            valid += s.cloud.valid_count() as f64 / pts.len() as f64;
            n += 1;
        }
        println!(
            "{}: {n} scans, {bad} failing checks, mean valid fraction {:.3}, mean edge support {:.3}",
            split.name(),
            valid / n.max(1) as f64,
            support / n.max(1) as f64
        );
    }
    let norm = ds.compute_normalization(Split::Train)?;
    println!(
        "train normalisation over valid points: mean {:?} mm, std {:?} mm",
        norm.mean_mm, norm.std_mm
    );
    Ok(())
}
