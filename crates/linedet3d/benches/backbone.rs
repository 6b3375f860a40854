#![allow(clippy::unwrap_used, missing_docs)]
//! Backbone forward (inference) and forward+backward timings, ours (im2col ops with fused
//! frozen batch norm) against the same network built from candle's own conv2d.
//!
//! `RAYON_NUM_THREADS=1 cargo bench -p linedet3d --bench backbone [filter]` (`conv3x3` for the
//! Winograd comparison).

use std::time::Duration;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use linedet3d::backbone::{Backbone, BackboneConfig, ResNetKind};
use linedet3d::ops::{
    conv2d_fused, conv3x3_winograd, max_pool2d_3x3_s2_p1, ConvEpilogue, WinogradWeights,
};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn build(cfg: &BackboneConfig) -> (VarMap, Backbone) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let bb = Backbone::new(cfg, vb).unwrap();
    (vm, bb)
}

fn input(b: usize, h: usize, w: usize) -> Tensor {
    Tensor::randn(0f32, 1.0, (b, 3, h, w), &Device::Cpu).unwrap()
}

/// Training-style loss: sum of the squared last feature map (forces the full backward).
fn loss(outs: &[Tensor]) -> Tensor {
    outs.last().unwrap().sqr().unwrap().mean_all().unwrap()
}

/// The same ResNet-18 body with candle's conv2d, unfused batch norm and ReLU (our max-pool,
/// since candle's cannot pad or differentiate a 3x3/2 window).
fn candle_forward(cfg: &BackboneConfig, vm: &VarMap, x: &Tensor, train: bool) -> Vec<Tensor> {
    let data = vm.data().lock().unwrap();
    let get = |k: &str| {
        let t = data[k].as_tensor().clone();
        if train
            && k.ends_with("conv1.weight") | k.ends_with("conv2.weight") | k.ends_with("0.weight")
            && !k.starts_with("conv1")
            && !k.starts_with("layer1")
        {
            t
        } else {
            t.detach()
        }
    };
    let conv = |x: &Tensor, k: &str, stride: usize| {
        let wt = get(&format!("{k}.weight"));
        let pad = wt.dim(3).unwrap() / 2;
        x.conv2d(&wt, pad, stride, 1, 1).unwrap()
    };
    let bn = |x: &Tensor, k: &str| {
        let r = |n: &str| get(&format!("{k}.{n}")).reshape((1, (), 1, 1)).unwrap();
        let scale = (r("weight")
            * (r("running_var") + 1e-5)
                .unwrap()
                .sqrt()
                .unwrap()
                .recip()
                .unwrap())
        .unwrap();
        let shift = (r("bias") - (r("running_mean") * &scale).unwrap()).unwrap();
        x.broadcast_mul(&scale)
            .unwrap()
            .broadcast_add(&shift)
            .unwrap()
    };
    let mut h = max_pool2d_3x3_s2_p1(&bn(&conv(x, "conv1", 2), "bn1").relu().unwrap()).unwrap();
    let mut outs = vec![];
    for (i, &n) in cfg
        .kind
        .blocks_per_stage()
        .iter()
        .enumerate()
        .take(cfg.num_stages)
    {
        for j in 0..n {
            let p = format!("layer{}.{j}", i + 1);
            let stride = if i > 0 && j == 0 { 2 } else { 1 };
            let id = if data.contains_key(&format!("{p}.downsample.0.weight")) {
                bn(
                    &conv(&h, &format!("{p}.downsample.0"), stride),
                    &format!("{p}.downsample.1"),
                )
            } else {
                h.clone()
            };
            let a = bn(
                &conv(&h, &format!("{p}.conv1"), stride),
                &format!("{p}.bn1"),
            )
            .relu()
            .unwrap();
            let y = bn(&conv(&a, &format!("{p}.conv2"), 1), &format!("{p}.bn2"));
            h = (y + id).unwrap().relu().unwrap();
        }
        outs.push(h.clone());
    }
    outs
}

struct Case {
    name: &'static str,
    cfg: BackboneConfig,
    hw: (usize, usize),
}

fn r18(width: usize, stages: usize) -> BackboneConfig {
    BackboneConfig {
        norm: linedet3d::backbone::BackboneNorm::Frozen,
        kind: ResNetKind::ResNet18,
        base_width: width,
        num_stages: stages,
        train_from_stage: 2,
    }
}

fn cases() -> Vec<Case> {
    vec![
        Case {
            name: "r18w16s3_96x128",
            cfg: r18(16, 3),
            hw: (96, 128),
        },
        Case {
            name: "r18w16s4_96x128",
            cfg: r18(16, 4),
            hw: (96, 128),
        },
        Case {
            name: "r18w32s3_192x256",
            cfg: r18(32, 3),
            hw: (192, 256),
        },
        Case {
            name: "r18w32s4_192x256",
            cfg: r18(32, 4),
            hw: (192, 256),
        },
    ]
}

fn bench(c: &mut Criterion) {
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into());
    let mut g = c.benchmark_group(format!("backbone_t{threads}"));
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    for case in cases() {
        let (vm, bb) = build(&case.cfg);
        let (h, w) = case.hw;
        for b in [1usize, 4, 8] {
            let x = input(b, h, w);
            g.bench_function(
                BenchmarkId::new(format!("ours_infer/{}", case.name), b),
                |bch| bch.iter(|| bb.forward_inference(&x).unwrap()),
            );
            g.bench_function(
                BenchmarkId::new(format!("ours_train/{}", case.name), b),
                |bch| bch.iter(|| loss(&bb.forward(&x).unwrap()).backward().unwrap()),
            );
            g.bench_function(
                BenchmarkId::new(format!("candle_infer/{}", case.name), b),
                |bch| bch.iter(|| candle_forward(&case.cfg, &vm, &x, false)),
            );
            g.bench_function(
                BenchmarkId::new(format!("candle_train/{}", case.name), b),
                |bch| {
                    bch.iter(|| {
                        loss(&candle_forward(&case.cfg, &vm, &x, true))
                            .backward()
                            .unwrap()
                    })
                },
            );
        }
    }
    let cfg = BackboneConfig::standard(ResNetKind::ResNet50);
    let (_vm, bb) = build(&cfg);
    let x = input(1, 386, 516);
    g.bench_function("ours_infer/r50_386x516/1", |bch| {
        bch.iter(|| bb.forward_inference(&x).unwrap())
    });
    // As a loaded model: the 3x3 stride-1 weights transformed once for the Winograd path.
    bb.prepare_inference().unwrap();
    g.bench_function("ours_infer_prepared/r50_386x516/1", |bch| {
        bch.iter(|| bb.forward_inference(&x).unwrap())
    });
    g.finish();
}

/// ResNet-50's 3x3 stride-1 convolutions at 386 x 516 (batch 1, frozen batch norm and ReLU
/// fused): im2col + product against Winograd F(4x4, 3x3) with prepared weights, and the
/// weight transform itself.
fn conv3x3(c: &mut Criterion) {
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into());
    let mut g = c.benchmark_group(format!("conv3x3_t{threads}"));
    g.sample_size(20)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1));
    for (ch, h, w) in [
        (64usize, 97usize, 129usize),
        (128, 49, 65),
        (256, 25, 33),
        (512, 13, 17),
    ] {
        let x = Tensor::randn(0f32, 1.0, (1, ch, h, w), &Device::Cpu).unwrap();
        let wt = Tensor::randn(0f32, 0.05, (ch, ch, 3, 3), &Device::Cpu).unwrap();
        let (scale, shift) = (vec![0.9f32; ch], vec![0.1f32; ch]);
        let epi = ConvEpilogue {
            scale: Some(scale.clone()),
            shift: Some(shift.clone()),
            relu: true,
        };
        let ww = WinogradWeights::from_tensor(&wt, Some(&scale)).unwrap();
        let id = format!("{ch}ch_{h}x{w}");
        g.bench_function(BenchmarkId::new("im2col", &id), |bch| {
            bch.iter(|| conv2d_fused(&x, &wt, None, 1, 1, &epi).unwrap())
        });
        g.bench_function(BenchmarkId::new("winograd", &id), |bch| {
            bch.iter(|| conv3x3_winograd(&x, &ww, Some(&shift), None, true).unwrap())
        });
        g.bench_function(BenchmarkId::new("weight_transform", &id), |bch| {
            bch.iter(|| WinogradWeights::from_tensor(&wt, Some(&scale)).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, bench, conv3x3);
criterion_main!(benches);
