//! A tiny detector overfits one fixed batch of real synthetic samples: the loss must fall at
//! least tenfold within a bounded number of steps. A silently dead gradient anywhere (an op
//! without backward, a detached branch, a variable left out of the optimiser) fails here.
#![allow(clippy::unwrap_used)]

use bin_cloud::Normalization;
use bin_synth::SynthConfig;
use binpose_train::data::{make_batch, BatchPlan, SampleRef, Sources, SynthSource};
use binpose_train::init::seeded_var_builder;
use binpose_train::{AdamW, AdamWConfig, ParamGroup};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use hungarian_loss::{LossConfig, SetCriterion};
use linedet3d::backbone::BackboneNorm;
use linedet3d::{param_groups, Detector, DropoutRng, LetrConfig};

mod common;

fn tiny_network(norm: BackboneNorm) -> LetrConfig {
    LetrConfig {
        hidden_dim: 32,
        dropout: 0.0,
        backbone_norm: norm,
        ..common::tiny_network()
    }
}

/// Losses of `steps` AdamW steps on one fixed batch of 4 synthetic samples.
fn overfit(norm: BackboneNorm, centring: Option<f64>, invariant: bool, steps: usize) -> Vec<f32> {
    let cfg = tiny_network(norm);
    let (w, h) = (cfg.input_width, cfg.input_height);
    let mut sources = Sources {
        synth: Some(Box::new(
            SynthSource::new(&SynthConfig::default(), w, h, 11).unwrap(),
        )),
        dataset: None,
    };
    let normalization = Normalization::new([0.0, 0.0, 1500.0], [430.0, 320.0, 430.0])
        .unwrap()
        .with_centring(centring)
        .unwrap();
    let plan = BatchPlan {
        samples: (0..4).map(SampleRef::Synthetic).collect(),
        batch_size: 4,
        cutout: None,
        normalization,
        width: w,
        height: h,
    };
    let batch = make_batch(&mut sources, &plan, 0).unwrap();
    let x = batch.input_tensor(&Device::Cpu).unwrap();
    let varmap = VarMap::new();
    let vb = seeded_var_builder(&varmap, 3, DType::F32, &Device::Cpu);
    let det = Detector::new(&cfg, 1, &DropoutRng::new(0), vb).unwrap();
    let groups = param_groups(&varmap, &cfg, 1).unwrap();
    if norm == BackboneNorm::Batch {
        assert!(
            groups
                .backbone
                .iter()
                .any(|(n, _)| n.ends_with("bn1.weight")),
            "trainable batch norms are optimised"
        );
    }
    let vars: Vec<_> = groups.backbone.into_iter().chain(groups.rest).collect();
    let mut opt = AdamW::new(
        vec![ParamGroup {
            name: "all".into(),
            lr: 2e-3,
            vars,
        }],
        AdamWConfig::default(),
    )
    .unwrap();
    let criterion = SetCriterion::new(LossConfig {
        endpoint_order_invariant: invariant,
        ..LossConfig::default()
    })
    .unwrap();
    let mut losses = Vec::with_capacity(steps);
    for _ in 0..steps {
        let out = det.forward(&x, true).unwrap();
        let layers: Vec<(Tensor, Tensor)> = std::iter::once((out.pred_logits, out.pred_lines))
            .chain(out.aux.into_iter().map(|p| (p.pred_logits, p.pred_lines)))
            .collect();
        let l = criterion.compute(&layers, &batch.targets).unwrap();
        losses.push(l.total_value);
        let grads = l.total.backward().unwrap();
        opt.step(&grads, 1.0, None).unwrap();
    }
    losses
}

fn assert_falls_tenfold(losses: &[f32], what: &str) {
    let first = losses[0];
    let best = losses.iter().copied().fold(f32::INFINITY, f32::min);
    assert!(
        best * 10.0 <= first,
        "{what}: loss {first} -> best {best} in {} steps (less than tenfold)",
        losses.len()
    );
}

#[test]
fn tiny_model_overfits_one_batch_with_every_lever() {
    let losses = overfit(BackboneNorm::Batch, Some(250.0), true, 300);
    assert_falls_tenfold(&losses, "batch norm + centring + order-invariant");
}

#[test]
fn tiny_model_overfits_one_batch_as_the_reference() {
    let losses = overfit(BackboneNorm::Frozen, None, false, 300);
    assert_falls_tenfold(
        &losses,
        "frozen batch norm, global normalisation, fixed order",
    );
}
