//! Inference and one training step (forward, backward, AdamW) of the network presets.
//!
//! Run with one math thread, as training does on the 2-core machine:
//! `RAYON_NUM_THREADS=1 cargo bench -p linedet3d --bench model`.
//! `LINEDET3D_BENCH_PAPER=0` skips the (slow) paper-preset inference;
//! `LINEDET3D_BENCH_CANDIDATES=1` adds the variants the CPU preset was chosen against;
//! `LINEDET3D_BENCH_PAPER_TRAIN=1` adds a paper-preset training step (batch 1, slow).
#![allow(clippy::unwrap_used, missing_docs)]

use std::time::Duration;

use candle_core::{DType, Device, Tensor, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use linedet3d::{param_groups, Detector, DropoutRng, LetrConfig, LetrOutput};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// A stand-in for the set criterion with the same graph shape: cross-entropy-like term on the
/// logits and L1 on the lines, over the last and every auxiliary layer.
fn surrogate_loss(out: &LetrOutput) -> Tensor {
    let term = |logits: &Tensor, lines: &Tensor| {
        let lsm = candle_nn::ops::log_softmax(logits, D::Minus1).unwrap();
        let ce = lsm
            .narrow(D::Minus1, 1, 1)
            .unwrap()
            .mean_all()
            .unwrap()
            .neg()
            .unwrap();
        let l1 = lines.abs().unwrap().mean_all().unwrap();
        (ce + (l1 * 5.0).unwrap()).unwrap()
    };
    let mut loss = term(&out.pred_logits, &out.pred_lines);
    for a in &out.aux {
        loss = (loss + term(&a.pred_logits, &a.pred_lines)).unwrap();
    }
    loss
}

fn input(cfg: &LetrConfig, batch: usize) -> Tensor {
    Tensor::randn(
        0f32,
        1.0,
        (batch, 3, cfg.input_height, cfg.input_width),
        &Device::Cpu,
    )
    .unwrap()
}

fn bench_train_step(c: &mut Criterion, name: &str, cfg: &LetrConfig, stage: u8, batches: &[usize]) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let rng = DropoutRng::new(1);
    let model = Detector::new(cfg, stage, &rng, vb).unwrap();
    let groups = param_groups(&vm, cfg, stage).unwrap();
    let vars = groups
        .backbone
        .iter()
        .chain(&groups.rest)
        .map(|(_, v)| v.clone())
        .collect();
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: 1e-4,
            weight_decay: 1e-4,
            ..Default::default()
        },
    )
    .unwrap();
    let mut g = c.benchmark_group(format!("train_step_{name}_stage{stage}"));
    g.sample_size(10).measurement_time(Duration::from_secs(8));
    for &b in batches {
        let x = input(cfg, b);
        g.bench_with_input(
            BenchmarkId::from_parameter(format!("batch{b}")),
            &x,
            |bench, x| {
                bench.iter(|| {
                    let out = model.forward(x, true).unwrap();
                    opt.backward_step(&surrogate_loss(&out)).unwrap();
                })
            },
        );
    }
    g.finish();
}

fn bench_inference(c: &mut Criterion, name: &str, cfg: &LetrConfig, stage: u8, samples: usize) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model = Detector::new(cfg, stage, &DropoutRng::new(1), vb).unwrap();
    let x = input(cfg, 1);
    let mut g = c.benchmark_group(format!("inference_{name}_stage{stage}"));
    g.sample_size(samples)
        .measurement_time(Duration::from_secs(5));
    g.bench_function("batch1", |bench| bench.iter(|| model.infer(&x).unwrap()));
    g.finish();
}

/// Variants around the CPU preset that its choice was measured against.
fn candidates() -> Vec<(&'static str, LetrConfig)> {
    let base = LetrConfig::cpu();
    let four_stages = LetrConfig {
        num_stages: 4,
        layer1_num: 3,
        layer2_num: 2,
        ..base.clone()
    };
    let wide = LetrConfig {
        backbone_width: 32,
        ..base.clone()
    };
    let big_input = LetrConfig {
        input_height: 144,
        input_width: 192,
        ..base.clone()
    };
    vec![
        ("w16_4stages", four_stages),
        ("w32", wide),
        ("144x192", big_input),
    ]
}

fn benches(c: &mut Criterion) {
    let cpu = LetrConfig::cpu();
    bench_inference(c, "cpu", &cpu, 1, 20);
    bench_inference(c, "cpu", &cpu, 2, 20);
    bench_train_step(c, "cpu", &cpu, 1, &[8, 16]);
    bench_train_step(c, "cpu", &cpu, 2, &[16]);
    if std::env::var("LINEDET3D_BENCH_CANDIDATES").is_ok_and(|v| v != "0") {
        for (name, cfg) in candidates() {
            bench_train_step(c, name, &cfg, 1, &[16]);
        }
        let frozen = LetrConfig {
            layer1_frozen: true,
            ..cpu.clone()
        };
        bench_train_step(c, "cpu_layer1_frozen", &frozen, 2, &[16]);
    }
    if std::env::var("LINEDET3D_BENCH_PAPER")
        .map(|v| v != "0")
        .unwrap_or(true)
    {
        let paper = LetrConfig::paper();
        bench_inference(c, "paper", &paper, 1, 10);
        if std::env::var("LINEDET3D_BENCH_PAPER_TRAIN").is_ok_and(|v| v != "0") {
            bench_train_step(c, "paper", &paper, 1, &[1]);
        }
    }
}

criterion_group!(model_benches, benches);
criterion_main!(model_benches);
