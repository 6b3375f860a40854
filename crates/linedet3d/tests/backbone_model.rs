//! The ResNet backbone: torchvision key names and shapes, a forward pass equal to one written
//! with candle's own ops, finite-difference gradients through whole Basic/Bottleneck networks,
//! and DETR-style freezing.

#![allow(clippy::unwrap_used)]

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use linedet3d::backbone::{Backbone, BackboneConfig, BackboneNorm, ResNetKind};

fn values(n: usize, seed: f32) -> Vec<f32> {
    (0..n)
        .map(|i| ((i as f32 + seed) * 1.618_034).sin())
        .collect()
}

fn tensor(dims: &[usize], seed: f32) -> Tensor {
    Tensor::from_vec(values(dims.iter().product(), seed), dims, &Device::Cpu).unwrap()
}

fn build(cfg: &BackboneConfig) -> (VarMap, Backbone) {
    build_dtype(cfg, DType::F32)
}

fn build_dtype(cfg: &BackboneConfig, dtype: DType) -> (VarMap, Backbone) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, dtype, &Device::Cpu);
    let bb = Backbone::new(cfg, vb.pp("backbone").pp("0").pp("body")).unwrap();
    (vm, bb)
}

/// Gives the frozen batch norms non-trivial statistics (running_var positive) and every conv
/// a fixed pseudo-random weight (Kaiming-like scale), so tests do not depend on the RNG.
fn randomise_batch_norms(vm: &VarMap) {
    let data = vm.data().lock().unwrap();
    // In name order: the map's own order changes from run to run, and with it the weights.
    let mut entries: Vec<_> = data.iter().collect();
    entries.sort_by(|a, b| a.0.cmp(b.0));
    for (i, (name, var)) in entries.into_iter().enumerate() {
        let n = var.elem_count();
        let v = values(n, i as f32 * 3.1);
        let v: Vec<f32> = if name.ends_with("running_var") {
            v.iter().map(|x| 0.5 + x.abs()).collect()
        } else if name.ends_with("bn1.weight")
            || name.ends_with("bn2.weight")
            || name.ends_with("bn3.weight")
            || name.ends_with("downsample.1.weight")
        {
            v.iter().map(|x| 0.6 + 0.3 * x).collect()
        } else if name.contains("bn") || name.contains("downsample.1") {
            v.iter().map(|x| 0.2 * x).collect()
        } else {
            let dims = var.dims();
            let fan_in: usize = dims[1..].iter().product();
            let std = (2.0 / fan_in as f32).sqrt() * 1.2;
            v.iter().map(|x| x * std).collect()
        };
        let t = Tensor::from_vec(v, var.shape(), &Device::Cpu)
            .unwrap()
            .to_dtype(var.dtype())
            .unwrap();
        var.set(&t).unwrap();
    }
}

fn snapshot(vm: &VarMap) -> HashMap<String, Tensor> {
    vm.data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().copy().unwrap()))
        .collect()
}

fn max_rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
        / scale
}

#[test]
fn parameter_names_and_shapes_are_torchvisions() {
    for (kind, n_keys) in [
        (ResNetKind::ResNet18, 100),
        (ResNetKind::ResNet34, 180),
        (ResNetKind::ResNet50, 265),
    ] {
        let (vm, bb) = build(&BackboneConfig::standard(kind));
        let data = vm.data().lock().unwrap();
        // torchvision's state_dict minus fc and num_batches_tracked.
        assert_eq!(data.len(), n_keys, "{kind:?}");
        assert!(data.keys().all(|k| k.starts_with("backbone.0.body.")));
        let shape = |k: &str| {
            data.get(&format!("backbone.0.body.{k}"))
                .unwrap_or_else(|| panic!("{kind:?}: no {k}"))
                .dims()
                .to_vec()
        };
        assert_eq!(shape("conv1.weight"), vec![64, 3, 7, 7]);
        for b in ["weight", "bias", "running_mean", "running_var"] {
            assert_eq!(shape(&format!("bn1.{b}")), vec![64]);
        }
        match kind {
            ResNetKind::ResNet50 => {
                assert_eq!(shape("layer1.0.downsample.0.weight"), vec![256, 64, 1, 1]);
                assert_eq!(shape("layer1.0.downsample.1.running_var"), vec![256]);
                assert_eq!(shape("layer2.0.conv1.weight"), vec![128, 256, 1, 1]);
                assert_eq!(shape("layer2.0.conv2.weight"), vec![128, 128, 3, 3]);
                assert_eq!(shape("layer4.2.conv3.weight"), vec![2048, 512, 1, 1]);
                assert_eq!(bb.stage_channels(), vec![256, 512, 1024, 2048]);
            }
            _ => {
                assert!(!data.contains_key("backbone.0.body.layer1.0.downsample.0.weight"));
                assert_eq!(shape("layer2.0.downsample.0.weight"), vec![128, 64, 1, 1]);
                assert_eq!(shape("layer2.0.conv1.weight"), vec![128, 64, 3, 3]);
                assert_eq!(shape("layer4.1.conv2.weight"), vec![512, 512, 3, 3]);
                assert_eq!(bb.stage_channels(), vec![64, 128, 256, 512]);
            }
        }
        assert!(!data
            .keys()
            .any(|k| k.contains("fc") || k.contains("num_batches_tracked")));
        assert_eq!(bb.stage_strides(), vec![4, 8, 16, 32]);
    }
    let cfg = BackboneConfig {
        norm: BackboneNorm::Frozen,
        kind: ResNetKind::ResNet18,
        base_width: 16,
        num_stages: 3,
        train_from_stage: 2,
    };
    let (vm, bb) = build(&cfg);
    assert_eq!(bb.stage_channels(), vec![16, 32, 64]);
    assert_eq!(bb.stage_strides(), vec![4, 8, 16]);
    assert!(!vm
        .data()
        .lock()
        .unwrap()
        .keys()
        .any(|k| k.contains("layer4")));
    assert!(Backbone::new(
        &BackboneConfig {
            num_stages: 5,
            ..cfg
        },
        VarBuilder::zeros(DType::F32, &Device::Cpu)
    )
    .is_err());
}

/// The same network written with candle's conv2d and broadcast ops (forward only).
fn reference_forward(cfg: &BackboneConfig, w: &HashMap<String, Tensor>, x: &Tensor) -> Vec<Tensor> {
    let get = |k: &str| {
        w.get(&format!("backbone.0.body.{k}"))
            .unwrap_or_else(|| panic!("missing {k}"))
            .clone()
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
    let mut h = bn(&conv(x, "conv1", 2), "bn1").relu().unwrap();
    // 3x3/2 max-pool, padding -inf.
    let (b, c, hh, ww) = h.dims4().unwrap();
    let ninf =
        |d: (usize, usize, usize, usize)| Tensor::full(f32::NEG_INFINITY, d, &Device::Cpu).unwrap();
    let hp = Tensor::cat(&[&ninf((b, c, 1, ww)), &h, &ninf((b, c, 1, ww))], 2).unwrap();
    let hp = Tensor::cat(
        &[&ninf((b, c, hh + 2, 1)), &hp, &ninf((b, c, hh + 2, 1))],
        3,
    )
    .unwrap();
    let (ho, wo) = ((hh - 1) / 2 + 1, (ww - 1) / 2 + 1);
    let mut pooled: Option<Tensor> = None;
    for ki in 0..3 {
        for kj in 0..3 {
            let rows: Vec<u32> = (0..ho).map(|o| (2 * o + ki) as u32).collect();
            let cols: Vec<u32> = (0..wo).map(|o| (2 * o + kj) as u32).collect();
            let v = hp
                .index_select(&Tensor::new(rows.as_slice(), &Device::Cpu).unwrap(), 2)
                .unwrap()
                .index_select(&Tensor::new(cols.as_slice(), &Device::Cpu).unwrap(), 3)
                .unwrap();
            pooled = Some(match pooled {
                None => v,
                Some(p) => p.maximum(&v).unwrap(),
            });
        }
    }
    h = pooled.unwrap();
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
            let has_ds = w.contains_key(&format!("backbone.0.body.{p}.downsample.0.weight"));
            let id = if has_ds {
                bn(
                    &conv(&h, &format!("{p}.downsample.0"), stride),
                    &format!("{p}.downsample.1"),
                )
            } else {
                h.clone()
            };
            let y = match cfg.kind {
                ResNetKind::ResNet50 => {
                    let a = bn(&conv(&h, &format!("{p}.conv1"), 1), &format!("{p}.bn1"))
                        .relu()
                        .unwrap();
                    let a = bn(
                        &conv(&a, &format!("{p}.conv2"), stride),
                        &format!("{p}.bn2"),
                    )
                    .relu()
                    .unwrap();
                    bn(&conv(&a, &format!("{p}.conv3"), 1), &format!("{p}.bn3"))
                }
                _ => {
                    let a = bn(
                        &conv(&h, &format!("{p}.conv1"), stride),
                        &format!("{p}.bn1"),
                    )
                    .relu()
                    .unwrap();
                    bn(&conv(&a, &format!("{p}.conv2"), 1), &format!("{p}.bn2"))
                }
            };
            h = (y + id).unwrap().relu().unwrap();
        }
        outs.push(h.clone());
    }
    outs
}

#[test]
fn forward_matches_candle_reference_on_odd_input_sizes() {
    for (kind, width, stages) in [
        (ResNetKind::ResNet18, 4, 4),
        (ResNetKind::ResNet34, 2, 3),
        (ResNetKind::ResNet50, 2, 4),
    ] {
        let cfg = BackboneConfig {
            norm: BackboneNorm::Frozen,
            kind,
            base_width: width,
            num_stages: stages,
            train_from_stage: 2,
        };
        let (vm, bb) = build(&cfg);
        randomise_batch_norms(&vm);
        for (h, w) in [(37, 50), (64, 45)] {
            let x = tensor(&[2, 3, h, w], 0.4);
            let ours = bb.forward(&x).unwrap();
            let inference = bb.forward_inference(&x).unwrap();
            let want = reference_forward(&cfg, &snapshot(&vm), &x);
            assert_eq!(ours.len(), stages);
            let mut size = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
            for (i, ((o, inf), r)) in ours.iter().zip(&inference).zip(&want).enumerate() {
                // The max-pool (stage 1) and each later stage's 3x3/2 conv halve as
                // floor((n - 1) / 2) + 1.
                size = ((size.0 - 1) / 2 + 1, (size.1 - 1) / 2 + 1);
                assert_eq!(
                    o.dims(),
                    &[2, bb.stage_channels()[i], size.0, size.1],
                    "{kind:?} stage {i}"
                );
                assert!(
                    max_rel_diff(o, r) < 1e-4,
                    "{kind:?} {h}x{w} stage {i}: {}",
                    max_rel_diff(o, r)
                );
                assert!(max_rel_diff(inf, o) < 1e-6);
                assert!(!inf.track_op(), "inference built a graph");
            }
            assert!(
                ours.last().unwrap().track_op(),
                "training forward built no graph"
            );
        }
    }
}

/// Central differences of `sum_i sum(f_i * r_i)` against backward, for the input and for a
/// few elements of every trainable conv weight named in `names`.
fn check_network_gradients(cfg: &BackboneConfig, dims: &[usize], names: &[&str]) {
    check_network_gradients_in(cfg, dims, names, false)
}

/// [`check_network_gradients`]; `batch_stats` evaluates the finite differences with the
/// training forward pass (trainable batch norms normalise with the batch's statistics, which
/// depend on the input and the weights).
fn check_network_gradients_in(
    cfg: &BackboneConfig,
    dims: &[usize],
    names: &[&str],
    batch_stats: bool,
) {
    let (vm, bb) = build_dtype(cfg, DType::F64);
    randomise_batch_norms(&vm);
    let x = Var::from_tensor(&tensor(dims, 0.8).to_dtype(DType::F64).unwrap()).unwrap();
    let outs = bb.forward(x.as_tensor()).unwrap();
    let rs: Vec<Tensor> = outs
        .iter()
        .enumerate()
        .map(|(i, o)| {
            tensor(o.dims(), i as f32 + 0.25)
                .to_dtype(DType::F64)
                .unwrap()
        })
        .collect();
    let loss_of = |outs: &[Tensor]| -> f64 {
        outs.iter()
            .zip(&rs)
            .map(|(o, r)| {
                (o * r)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_dtype(DType::F64)
                    .unwrap()
                    .to_scalar::<f64>()
                    .unwrap()
            })
            .sum()
    };
    let loss = outs
        .iter()
        .zip(&rs)
        .map(|(o, r)| (o * r).unwrap().sum_all().unwrap())
        .reduce(|a, b| (a + b).unwrap())
        .unwrap();
    let grads = loss.backward().unwrap();
    // A directional derivative along a fixed pseudo-random direction v,
    // d/dt L(p + t v) = <dL/dp, v>, checks every element of the gradient at once.
    // Batch statistics centre every pre-activation on zero, so more ReLU kinks lie within a
    // step of the current point: a smaller step there (the gradient agrees to 1e-9 at 1e-6;
    // at 1e-5 one kink of the stem is crossed).
    let step = if batch_stats { 1e-6 } else { 1e-5f64 };
    let probe = |var: &Var, what: &str| {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{what}: no gradient"))
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let base = var.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let dir = values(base.len(), 7.7);
        let eval = |t: f64| {
            let v: Vec<f64> = base
                .iter()
                .zip(&dir)
                .map(|(b, d)| b + t * *d as f64)
                .collect();
            var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu).unwrap())
                .unwrap();
            let outs = if batch_stats {
                bb.forward(&x.as_tensor().detach()).unwrap()
            } else {
                bb.forward_inference(x.as_tensor()).unwrap()
            };
            let l = loss_of(&outs);
            var.set(&Tensor::from_vec(base.clone(), var.shape(), &Device::Cpu).unwrap())
                .unwrap();
            l
        };
        let numeric = (eval(step) - eval(-step)) / (2.0 * step);
        let analytic: f64 = g.iter().zip(&dir).map(|(g, d)| g * *d as f64).sum();
        let err = (numeric - analytic).abs() / numeric.abs().max(analytic.abs()).max(1e-3);
        assert!(
            err < 1e-5,
            "{what}: directional derivative analytic {analytic} vs numeric {numeric}"
        );
        assert!(
            analytic.abs() > 1e-3,
            "{what}: gradient vanishes, test is vacuous"
        );
    };
    probe(&x, "input");
    let data = vm.data().lock().unwrap();
    for name in names {
        let var = data
            .get(&format!("backbone.0.body.{name}"))
            .unwrap_or_else(|| panic!("no {name}"))
            .clone();
        probe(&var, name);
    }
}

#[test]
fn basic_block_network_gradients_match_finite_differences() {
    let cfg = BackboneConfig {
        norm: BackboneNorm::Frozen,
        kind: ResNetKind::ResNet18,
        base_width: 4,
        num_stages: 3,
        train_from_stage: 0,
    };
    check_network_gradients(
        &cfg,
        &[2, 3, 21, 26],
        &[
            "conv1.weight",
            "layer1.0.conv1.weight",
            "layer1.1.conv2.weight",
            "layer2.0.conv1.weight",
            "layer2.0.downsample.0.weight",
            "layer3.1.conv2.weight",
        ],
    );
}

/// Trainable batch norm: gradients of the input, the convolutions and the batch norms' own
/// weight and bias through the batch statistics.
#[test]
fn batch_norm_network_gradients_match_finite_differences() {
    let cfg = BackboneConfig {
        norm: BackboneNorm::Batch,
        kind: ResNetKind::ResNet18,
        base_width: 4,
        num_stages: 2,
        train_from_stage: 0,
    };
    check_network_gradients_in(
        &cfg,
        &[2, 3, 21, 26],
        &[
            "conv1.weight",
            "bn1.weight",
            "bn1.bias",
            "layer1.0.bn2.weight",
            "layer1.1.conv2.weight",
            "layer2.0.downsample.1.weight",
            "layer2.1.bn1.bias",
        ],
        true,
    );
}

/// Loads `fixtures/linedet3d/batchnorm_weights.safetensors` (torchvision names) into `vm`.
fn load_batchnorm_fixture(vm: &VarMap) -> HashMap<String, Tensor> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/linedet3d");
    let w = candle_core::safetensors::load(dir.join("batchnorm_weights.safetensors"), &Device::Cpu)
        .unwrap();
    let data = vm.data().lock().unwrap();
    assert_eq!(
        data.len(),
        w.len(),
        "fixture and network have the same tensors"
    );
    for (k, v) in &w {
        let var = data
            .get(&format!("backbone.0.body.{k}"))
            .unwrap_or_else(|| panic!("network has no {k}"));
        var.set(v).unwrap();
    }
    candle_core::safetensors::load(dir.join("batchnorm_io.safetensors"), &Device::Cpu).unwrap()
}

/// `BackboneNorm::Batch` against PyTorch's `nn.BatchNorm2d` (`make_batchnorm.py`): eval mode
/// (running statistics) in inference, train mode (batch statistics) in training.
#[test]
fn batch_norm_matches_pytorch_in_eval_and_train_mode() {
    let cfg = BackboneConfig {
        norm: BackboneNorm::Batch,
        kind: ResNetKind::ResNet18,
        base_width: 4,
        num_stages: 3,
        train_from_stage: 0,
    };
    let (vm, bb) = build_dtype(&cfg, DType::F64);
    let io = load_batchnorm_fixture(&vm);
    let x = &io["input"];
    let eval = bb.forward_inference(x).unwrap();
    let train = bb.forward(x).unwrap();
    for (i, (e, t)) in eval.iter().zip(&train).enumerate() {
        let (want_e, want_t) = (&io[&format!("eval_l{i}")], &io[&format!("train_l{i}")]);
        let de = (e - want_e).unwrap().abs().unwrap().max_all().unwrap();
        let dt = (t - want_t).unwrap().abs().unwrap().max_all().unwrap();
        let (de, dt) = (
            de.to_scalar::<f64>().unwrap(),
            dt.to_scalar::<f64>().unwrap(),
        );
        // Inference folds the statistics into a per-channel scale and shift in f32 (as the
        // frozen batch norm): 1e-6 there, the f64 training path to 1e-9.
        assert!(
            de < 1e-6,
            "stage {i}: eval mode differs from PyTorch by {de}"
        );
        assert!(
            dt < 1e-9,
            "stage {i}: train mode differs from PyTorch by {dt}"
        );
        // The two modes differ: the test tells them apart.
        let gap = (want_e - want_t).unwrap().abs().unwrap().max_all().unwrap();
        assert!(gap.to_scalar::<f64>().unwrap() > 1e-2);
    }
}

/// Calibration sets the running statistics from the batch statistics: afterwards inference
/// on the calibration batch gives what training gives (up to the unbiased variance), and
/// frozen batch norms are not touched.
#[test]
fn calibration_makes_inference_follow_the_batch_statistics() {
    let cfg = BackboneConfig {
        norm: BackboneNorm::Batch,
        kind: ResNetKind::ResNet18,
        base_width: 4,
        num_stages: 2,
        train_from_stage: 0,
    };
    let (vm, bb) = build(&cfg);
    // Fixed weights (the default init draws from an unseeded generator).
    randomise_batch_norms(&vm);
    assert!(bb.has_trainable_norm());
    let x = tensor(&[4, 3, 40, 52], 0.3).affine(3.0, 1.0).unwrap();
    let train = bb.forward(&x).unwrap();
    // The first stage: 520 values per channel, so the unbiased running variance is within
    // 0.1% of the batch's biased one.
    let gap = |a: &[Tensor]| max_rel_diff(&a[0], &train[0]);
    let before = gap(&bb.forward_inference(&x).unwrap());
    bb.calibrate_batch_norm(std::slice::from_ref(&x)).unwrap();
    let after = gap(&bb.forward_inference(&x).unwrap());
    assert!(
        before > 0.1,
        "uncalibrated inference should differ ({before})"
    );
    assert!(
        after < 2e-2,
        "calibrated inference differs from training by {after}"
    );
    let rm = vm.data().lock().unwrap()["backbone.0.body.bn1.running_mean"]
        .as_tensor()
        .abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(rm > 0.0, "running mean was written");
    // Frozen batch norms ignore calibration.
    let (vmf, frozen) = build(&BackboneConfig {
        norm: BackboneNorm::Frozen,
        ..cfg
    });
    assert!(!frozen.has_trainable_norm());
    let snap = snapshot(&vmf);
    frozen
        .calibrate_batch_norm(std::slice::from_ref(&x))
        .unwrap();
    for (k, v) in snapshot(&vmf) {
        assert_eq!(max_rel_diff(&v, &snap[&k]), 0.0, "{k} changed");
    }
}

#[test]
fn bottleneck_network_gradients_match_finite_differences() {
    let cfg = BackboneConfig {
        norm: BackboneNorm::Frozen,
        kind: ResNetKind::ResNet50,
        base_width: 2,
        num_stages: 2,
        train_from_stage: 1,
    };
    check_network_gradients(
        &cfg,
        &[1, 3, 19, 24],
        &[
            "layer1.0.conv1.weight",
            "layer1.0.conv2.weight",
            "layer1.0.conv3.weight",
            "layer1.0.downsample.0.weight",
            "layer2.0.conv2.weight",
            "layer2.3.conv3.weight",
        ],
    );
}

#[test]
fn frozen_parts_get_no_gradient_and_do_not_move() {
    let cfg = BackboneConfig {
        norm: BackboneNorm::Frozen,
        kind: ResNetKind::ResNet18,
        base_width: 4,
        num_stages: 4,
        train_from_stage: 2,
    };
    let (vm, bb) = build(&cfg);
    randomise_batch_norms(&vm);
    assert!(!bb.stage_is_trainable(0) && !bb.stage_is_trainable(1));
    assert!(bb.stage_is_trainable(2) && bb.stage_is_trainable(4));
    let before = snapshot(&vm);
    let x = tensor(&[2, 3, 33, 40], 0.1);
    let loss = bb
        .forward(&x)
        .unwrap()
        .iter()
        .map(|o| o.sqr().unwrap().mean_all().unwrap())
        .reduce(|a, b| (a + b).unwrap())
        .unwrap();
    let grads = loss.backward().unwrap();
    let data = vm.data().lock().unwrap();
    for (name, var) in data.iter() {
        let has = grads.get(var.as_tensor()).is_some();
        let short = name.trim_start_matches("backbone.0.body.");
        let should = !short.starts_with("conv1")
            && !short.starts_with("bn1")
            && !short.starts_with("layer1")
            && (short.ends_with("conv1.weight")
                || short.ends_with("conv2.weight")
                || short.ends_with("downsample.0.weight"));
        assert_eq!(has, should, "{name}: gradient present {has}");
    }
    drop(data);
    let mut opt = candle_nn::AdamW::new_lr(vm.all_vars(), 1e-2).unwrap();
    opt.step(&grads).unwrap();
    let after = snapshot(&vm);
    for (name, t) in &before {
        let moved = max_rel_diff(&after[name], t) > 0.0;
        let trainable = grads
            .get(vm.data().lock().unwrap()[name].as_tensor())
            .is_some();
        assert_eq!(moved, trainable, "{name}");
    }
    // Loading new values into the var map is seen by the next forward (nothing is cached).
    let y0 = bb.forward_inference(&x).unwrap();
    let v = vm.data().lock().unwrap()["backbone.0.body.bn1.running_mean"].clone();
    v.set(&(v.as_tensor() + 0.5).unwrap()).unwrap();
    let y1 = bb.forward_inference(&x).unwrap();
    assert!(max_rel_diff(&y1[0], &y0[0]) > 1e-3);
}
