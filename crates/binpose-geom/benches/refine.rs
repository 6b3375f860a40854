#![allow(clippy::unwrap_used, missing_docs)]
//! Time per refinement of a ray-cast scan of a bin (walls 6 mm, a box of clutter, the floor),
//! at the working size 516 x 386 and at the full sensor 2064 x 1544, started 5 cm / 12 deg off;
//! and the reliability flag's measures of the scan at the found pose (its noise on the rim, the
//! outline's part in the frame).

use std::hint::black_box;

use binpose_geom::refine::{outline_in_view, refine_pose, rim_noise_mm, RefineConfig};
use binpose_geom::topsize::refine_pose_free_size;
use binpose_geom::{BinDimensions, Pose};
use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{Rotation3, Vector3};

/// Axis-aligned box in the bin frame: (min, max) corners, mm.
type Aabb = ([f64; 3], [f64; 3]);

fn hit_box(o: &Vector3<f64>, d: &Vector3<f64>, b: &Aabb) -> Option<f64> {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for k in 0..3 {
        let inv = 1.0 / d[k];
        let (mut a, mut c) = ((b.0[k] - o[k]) * inv, (b.1[k] - o[k]) * inv);
        if a > c {
            std::mem::swap(&mut a, &mut c);
        }
        t0 = t0.max(a);
        t1 = t1.min(c);
        if t0 > t1 {
            return None;
        }
    }
    Some(t0)
}

/// A structured scan `w x h` (row-major, camera mm, zeros missing) of the bin at `pose`, seen
/// by a pinhole camera with the full sensor's field of view.
fn scan(w: usize, h: usize, bin: &BinDimensions, pose: &Pose) -> Vec<[f32; 3]> {
    let f = 2240.0 * w as f64 / 2064.0;
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let (l, wd, hh, t) = (
        bin.length_mm / 2.0,
        bin.width_mm / 2.0,
        bin.height_mm / 2.0,
        6.0,
    );
    let boxes: Vec<Aabb> = vec![
        ([-l, -wd, -hh], [l, wd, -hh + 8.0]),
        ([l - t, -wd, -hh], [l, wd, hh]),
        ([-l, -wd, -hh], [-l + t, wd, hh]),
        ([-l, wd - t, -hh], [l, wd, hh]),
        ([-l, -wd, -hh], [l, -wd + t, hh]),
        ([-80.0, -60.0, -hh], [40.0, 60.0, hh - 40.0]),
    ];
    let inv = pose.inverse();
    let o = inv.translation_mm;
    let mut out = vec![[0.0f32; 3]; w * h];
    for (i, p) in out.iter_mut().enumerate() {
        let (u, v) = ((i % w) as f64, (i / w) as f64);
        let dc = Vector3::new((u - cx) / f, (v - cy) / f, 1.0);
        let d = inv.rotation * dc;
        let mut best = f64::INFINITY;
        for b in &boxes {
            if let Some(tt) = hit_box(&o, &d, b) {
                best = best.min(tt);
            }
        }
        // The floor z = -h/2 in the bin frame.
        if d.z.abs() > 1e-9 {
            let tt = (-hh - o.z) / d.z;
            if tt > 0.0 {
                best = best.min(tt);
            }
        }
        if best.is_finite() {
            let q = dc * best;
            *p = [q.x as f32, q.y as f32, q.z as f32];
        }
    }
    out
}

fn bench(c: &mut Criterion) {
    let bin = BinDimensions::new(600.0, 400.0, 250.0).unwrap();
    let r = Rotation3::from_euler_angles(std::f64::consts::PI - 0.2, 0.1, 0.5);
    let gt = Pose::new(r, Vector3::new(30.0, -20.0, 1300.0));
    let err = Rotation3::new(Vector3::new(0.6, -0.5, 0.62).normalize() * 12f64.to_radians());
    let start = Pose::new(
        gt.rotation * err,
        gt.translation_mm + Vector3::new(30.0, -25.0, 32.0).normalize() * 50.0,
    );
    let cfg = RefineConfig::default();
    for (w, h) in [(516, 386), (2064, 1544)] {
        let pts = scan(w, h, &bin, &gt);
        let out = refine_pose(&pts, &start, &bin, &cfg).unwrap();
        let dt = (out.pose.translation_mm - gt.translation_mm).norm();
        assert!(out.improved && dt < 3.0, "{w}x{h}: {dt} mm");
        c.bench_function(&format!("refine_pose/{w}x{h}"), |b| {
            b.iter(|| refine_pose(black_box(&pts), &start, &bin, &cfg).unwrap())
        });
        // Height only: the top measured on the scan from a guess 40 mm short and 30 mm long.
        let guess = BinDimensions::new(560.0, 430.0, 250.0).unwrap();
        let free = refine_pose_free_size(&pts, w, &start, &guess, &cfg).unwrap();
        let dt = (free.refinement.pose.translation_mm - gt.translation_mm).norm();
        assert!(
            dt < 3.0 && (free.top.length_mm - 600.0).abs() < 5.0,
            "{w}x{h} free size: {dt} mm, {:?}",
            free.top
        );
        c.bench_function(&format!("refine_pose_free_size/{w}x{h}"), |b| {
            b.iter(|| refine_pose_free_size(black_box(&pts), w, &start, &guess, &cfg).unwrap())
        });
        // The reliability flag's measures, once per pose returned.
        assert!(rim_noise_mm(&pts, w, &gt, &bin, &cfg).unwrap().is_some());
        assert_eq!(
            outline_in_view(&pts, w, &gt, &bin, &cfg).unwrap(),
            Some(1.0)
        );
        c.bench_function(&format!("rim_noise_mm/{w}x{h}"), |b| {
            b.iter(|| rim_noise_mm(black_box(&pts), w, &gt, &bin, &cfg).unwrap())
        });
        c.bench_function(&format!("outline_in_view/{w}x{h}"), |b| {
            b.iter(|| outline_in_view(black_box(&pts), w, &gt, &bin, &cfg).unwrap())
        });
        // The weak-fit path's worst case: a start 25 cm off, on the floor beside the bin,
        // where no hypothesis fits well and every offset round runs.
        let lost = Pose::new(
            gt.rotation,
            gt.translation_mm + gt.rotation * Vector3::new(250.0, 0.0, -60.0),
        );
        c.bench_function(&format!("refine_pose_weak/{w}x{h}"), |b| {
            b.iter(|| refine_pose(black_box(&pts), &lost, &bin, &cfg))
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = bench
}
criterion_main!(benches);
