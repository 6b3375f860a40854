#![allow(clippy::unwrap_used, missing_docs)]
//! Time per call of the paper's pose procedure and the robust solver.

#[path = "../tests/common/mod.rs"]
mod common;

use std::hint::black_box;

use binpose_geom::robust::robust_pose_with_dimensions;
use binpose_geom::{pose_from_segments, RobustConfig};
use common::*;
use criterion::{criterion_group, criterion_main, Criterion};
use rand::SeedableRng;

fn bench(c: &mut Criterion) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let clean = make_trial(&mut rng, Scenario::Clean, 2.0);
    let noisy = make_trial(&mut rng, Scenario::Distractors, 2.0);
    // A network-sized output: 100 predictions, 4 of them the true edges.
    let mut many = noisy.clone();
    while many.segments.len() < 100 {
        let k = many.segments.len() % noisy.segments.len();
        let mut s = noisy.segments[k];
        s.p1.x += many.segments.len() as f64;
        many.segments.push(s);
        many.scores.push(0.01);
    }
    let cfg = RobustConfig::default();
    c.bench_function("pose_from_segments/4", |b| {
        b.iter(|| {
            pose_from_segments(
                black_box(&clean.segments),
                black_box(&clean.scores),
                clean.dims.height_mm,
            )
            .unwrap()
        })
    });
    c.bench_function("pose_from_segments/100", |b| {
        b.iter(|| {
            pose_from_segments(
                black_box(&many.segments),
                black_box(&many.scores),
                many.dims.height_mm,
            )
            .unwrap()
        })
    });
    c.bench_function("robust/4", |b| {
        b.iter(|| {
            robust_pose_with_dimensions(
                black_box(&clean.segments),
                black_box(&clean.scores),
                &clean.dims,
                &cfg,
            )
            .unwrap()
        })
    });
    let n = noisy.segments.len();
    c.bench_function(&format!("robust/{n} (distractors)"), |b| {
        b.iter(|| {
            robust_pose_with_dimensions(
                black_box(&noisy.segments),
                black_box(&noisy.scores),
                &noisy.dims,
                &cfg,
            )
            .unwrap()
        })
    });
    // Network-like segments (every endpoint 30 mm off): the consensus gates reject them and
    // the rectangle fit (all its hypotheses) decides.
    let mut jittered = clean.clone();
    for (i, s) in jittered.segments.iter_mut().enumerate() {
        let mut v = s.to_array();
        for (k, x) in v.iter_mut().enumerate() {
            *x += 30.0 * ((i * 6 + k) as f64 * 2.399).sin();
        }
        *s = binpose_geom::Segment3::from_array(v);
    }
    c.bench_function("robust/4 (30 mm off: rectangle fit)", |b| {
        b.iter(|| {
            robust_pose_with_dimensions(
                black_box(&jittered.segments),
                black_box(&jittered.scores),
                &jittered.dims,
                &cfg,
            )
            .unwrap()
        })
    });
    c.bench_function("robust/100", |b| {
        b.iter(|| {
            robust_pose_with_dimensions(
                black_box(&many.segments),
                black_box(&many.scores),
                &many.dims,
                &cfg,
            )
            .unwrap()
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
