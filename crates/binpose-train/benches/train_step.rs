//! One training step of the CPU preset (forward, set criterion, backward, AdamW with
//! clipping) and the preparation of one batch from the synthetic stream.
//! Run with `RAYON_NUM_THREADS=1 cargo bench -p binpose-train --bench train_step`.
#![allow(clippy::unwrap_used, missing_docs)]

use bin_cloud::Normalization;
use binpose_train::data::{epoch_samples, make_batch, BatchPlan, Sources, SynthSource};
use binpose_train::init::seeded_var_builder;
use binpose_train::{AdamW, AdamWConfig, ParamGroup, TrainConfig};
use candle_core::{DType, Device};
use candle_nn::VarMap;
use criterion::{criterion_group, criterion_main, Criterion};
use hungarian_loss::SetCriterion;
use linedet3d::{param_groups, Detector, DropoutRng};

fn bench(c: &mut Criterion) {
    let cfg = TrainConfig::cpu();
    let stage = &cfg.stages[0];
    let net = cfg.network_for(stage);
    let (w, h) = (net.input_width, net.input_height);
    let mut sources = Sources {
        synth: Some(Box::new(
            SynthSource::new(cfg.data.synth.as_ref().unwrap(), w, h, 1).unwrap(),
        )),
        dataset: None,
    };
    let batch_size = 8;
    let plan = BatchPlan {
        samples: epoch_samples(1, 1, 0, batch_size * 4, true, 0, 0.0),
        batch_size,
        cutout: cfg.data.cutout.map(|p| (p, 3)),
        normalization: Normalization::new([0.0, 0.0, 1500.0], [430.0, 320.0, 430.0]).unwrap(),
        width: w,
        height: h,
    };
    let mut k = 0;
    c.bench_function("synth_batch_8_128x96", |b| {
        b.iter(|| {
            let batch = make_batch(&mut sources, &plan, k % 4).unwrap();
            k += 1;
            batch
        })
    });

    let batch = make_batch(&mut sources, &plan, 0).unwrap();
    let device = Device::Cpu;
    let varmap = VarMap::new();
    let dropout = DropoutRng::new(0);
    let vb = seeded_var_builder(&varmap, 1, DType::F32, &device);
    let detector = Detector::new(&net, 1, &dropout, vb).unwrap();
    let groups = param_groups(&varmap, &net, 1).unwrap();
    let mut opt = AdamW::new(
        vec![
            ParamGroup {
                name: "backbone".into(),
                lr: stage.lr_backbone,
                vars: groups.backbone,
            },
            ParamGroup {
                name: "rest".into(),
                lr: stage.lr,
                vars: groups.rest,
            },
        ],
        AdamWConfig::default(),
    )
    .unwrap();
    let criterion = SetCriterion::new(cfg.loss_for(stage)).unwrap();
    let x = batch.input_tensor(&device).unwrap();
    c.bench_function("train_step_cpu_preset_batch_8", |b| {
        b.iter(|| {
            let out = detector.forward(&x, true).unwrap();
            let mut outputs = vec![(out.pred_logits.clone(), out.pred_lines.clone())];
            outputs.extend(
                out.aux
                    .iter()
                    .map(|p| (p.pred_logits.clone(), p.pred_lines.clone())),
            );
            let losses = criterion.compute(&outputs, &batch.targets).unwrap();
            let grads = losses.total.backward().unwrap();
            opt.step(&grads, 1.0, Some(0.1)).unwrap()
        })
    });
    let out = detector.forward(&x, true).unwrap();
    let mut outputs = vec![(out.pred_logits.clone(), out.pred_lines.clone())];
    outputs.extend(
        out.aux
            .iter()
            .map(|p| (p.pred_logits.clone(), p.pred_lines.clone())),
    );
    c.bench_function("criterion_only_batch_8", |b| {
        b.iter(|| criterion.compute(&outputs, &batch.targets).unwrap())
    });
    let losses = criterion.compute(&outputs, &batch.targets).unwrap();
    let grads = losses.total.backward().unwrap();
    c.bench_function("adamw_step_cpu_preset", |b| {
        b.iter(|| opt.step(&grads, 1e-3, Some(0.1)).unwrap())
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10);
    targets = bench
}
criterion_main!(benches);
