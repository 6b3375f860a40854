#![allow(clippy::unwrap_used, missing_docs)]
//! Generator throughput: scans rendered and written to disk at 516 x 386 (all cores), and
//! samples streamed at 128 x 96 on one core.

use std::time::Duration;

use bin_cloud::exr::{write_exr, ExrCompression, ExrWriteOptions};
use bin_synth::generator::{render_view, sample_scene};
use bin_synth::{write_dataset, DatasetSpec, PixelGrid, StreamConfig, SynthConfig, SynthStream};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

fn bench_render(c: &mut Criterion) {
    let cfg = SynthConfig::default();
    let grid = PixelGrid::full(&cfg.intrinsics);
    let scenes: Vec<_> = (0..16).map(|i| sample_scene(&cfg, i, 11, None)).collect();
    let mut g = c.benchmark_group("render");
    g.throughput(Throughput::Elements(1));
    let mut i = 0u64;
    g.bench_function("scan_516x386_one_core", |b| {
        b.iter(|| {
            i += 1;
            render_view(&scenes[(i % 16) as usize], &cfg, &grid, i, false).unwrap()
        })
    });
    let sample = (0..)
        .find_map(|s| render_view(&scenes[0], &cfg, &grid, s, false).unwrap())
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (name, compression) in [
        ("zip16", ExrCompression::Zip16),
        ("piz", ExrCompression::Piz),
        ("rle", ExrCompression::Rle),
        ("none", ExrCompression::None),
    ] {
        let opts = ExrWriteOptions {
            compression,
            ..Default::default()
        };
        g.bench_function(format!("exr_write_516x386_{name}"), |b| {
            b.iter(|| write_exr(&dir.path().join("x.exr"), &sample.cloud, &opts).unwrap())
        });
        write_exr(
            &dir.path().join(format!("{name}.exr")),
            &sample.cloud,
            &opts,
        )
        .unwrap();
        let len = std::fs::metadata(dir.path().join(format!("{name}.exr")))
            .unwrap()
            .len();
        eprintln!("exr {name}: {len} bytes");
    }
    g.finish();
}

fn bench_dataset(c: &mut Criterion) {
    let mut g = c.benchmark_group("dataset");
    let scans = 40u64;
    g.throughput(Throughput::Elements(scans));
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(20));
    let dir = tempfile::tempdir().unwrap();
    let mut seed = 0u64;
    g.bench_function("write_40_scans_516x386_all_cores", |b| {
        b.iter(|| {
            seed += 1;
            let spec = DatasetSpec {
                root: dir.path().join("ds"),
                train_scenes: 8,
                val_scenes: 0,
                test_scenes: 0,
                views_per_scene: 5,
                seed,
                test_seed: None,
                config: SynthConfig::default(),
                previews: false,
                exr_compression: bin_synth::dataset::DEFAULT_EXR_COMPRESSION,
            };
            write_dataset(&spec, &|| {}).unwrap()
        })
    });
    g.finish();
}

fn bench_stream(c: &mut Criterion) {
    let mut g = c.benchmark_group("stream");
    g.throughput(Throughput::Elements(1));
    let mut stream = SynthStream::new(StreamConfig::new(128, 96), 7).unwrap();
    g.bench_function("sample_128x96_one_core", |b| {
        b.iter(|| stream.next().unwrap().unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench_render, bench_dataset, bench_stream);
criterion_main!(benches);
