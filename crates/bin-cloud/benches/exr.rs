#![allow(clippy::unwrap_used, missing_docs)]
//! read_exr on dataset-sized float EXRs, and resize + normalise into the network buffer.

use std::hint::black_box;

use bin_cloud::normalize::Normalization;
use bin_cloud::{read_exr, write_exr, ExrCompression, ExrWriteOptions, StructuredCloud};
use criterion::{criterion_group, criterion_main, Criterion};

fn synthetic_scan(width: usize, height: usize) -> StructuredCloud {
    let mut pts = Vec::with_capacity(width * height);
    for r in 0..height {
        for c in 0..width {
            let missing =
                (r * 31 + c * 17) % 23 == 0 || (r > height / 3 && r < height / 2 && c < width / 5);
            if missing {
                pts.push([0.0; 3]);
            } else {
                let z = 900.0 + 0.05 * (r as f32) + 0.02 * (c as f32) + ((r ^ c) % 7) as f32 * 0.1;
                let x = (c as f32 - width as f32 / 2.0) * z / 2240.0 * (2064.0 / width as f32);
                let y = (r as f32 - height as f32 / 2.0) * z / 2240.0 * (2064.0 / width as f32);
                pts.push([x, y, z]);
            }
        }
    }
    StructuredCloud::new(width, height, pts).unwrap()
}

fn bench_exr(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let mut group = c.benchmark_group("read_exr");
    group.sample_size(10);
    for (w, h) in [(516usize, 386usize), (2064, 1544)] {
        let path = dir.path().join(format!("scan_{w}x{h}.exr"));
        write_exr(&path, &synthetic_scan(w, h), &ExrWriteOptions::default()).unwrap();
        group.bench_function(format!("f32_zip_{w}x{h}"), |b| {
            b.iter(|| black_box(read_exr(black_box(&path)).unwrap()))
        });
    }
    group.finish();

    let full = synthetic_scan(2064, 1544);
    let n = Normalization::reference();
    let mut scratch = Vec::new();
    let mut out = vec![0.0f32; 3 * 516 * 386];
    c.bench_function("fit_normalize_into_2064x1544_to_516x386", |b| {
        b.iter(|| {
            n.fit_normalize_into(black_box(&full), 516, 386, &mut scratch, &mut out)
                .unwrap();
            black_box(&out);
        })
    });
    let mut group = c.benchmark_group("write_exr");
    group.sample_size(10);
    let small = synthetic_scan(516, 386);
    for (name, cloud, compression) in [
        ("f32_zip_516x386", &small, ExrCompression::Zip16),
        ("f32_zip_2064x1544", &full, ExrCompression::Zip16),
        ("f32_none_2064x1544", &full, ExrCompression::None),
    ] {
        let path = dir.path().join(format!("write_{name}.exr"));
        let opts = ExrWriteOptions {
            compression,
            ..Default::default()
        };
        group.bench_function(name, |b| {
            b.iter(|| write_exr(&path, black_box(cloud), &opts).unwrap())
        });
    }
    let path = dir.path().join("none_2064x1544.exr");
    write_exr(
        &path,
        &full,
        &ExrWriteOptions {
            compression: ExrCompression::None,
            ..Default::default()
        },
    )
    .unwrap();
    group.finish();
    let mut group = c.benchmark_group("read_exr");
    group.sample_size(10);
    group.bench_function("f32_none_2064x1544", |b| {
        b.iter(|| black_box(read_exr(black_box(&path)).unwrap()))
    });
    group.finish();
}

criterion_group!(benches, bench_exr);
criterion_main!(benches);
