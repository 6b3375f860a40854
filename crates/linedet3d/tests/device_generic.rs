//! The device-generic ops (`linedet3d::ops::generic`, what runs on a GPU) checked on the CPU:
//! the same values and gradients as the fast CPU ops, central finite differences on odd and
//! mixed-parity sizes, the PyTorch parity fixtures through a whole ResNet-50 detector, and a
//! whole training step's gradients against the fast path.
#![allow(clippy::unwrap_used, missing_docs)]

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use linedet3d::backbone::BackboneNorm;
use linedet3d::checkpoint::{read_checkpoint, strict_from_tensors};
use linedet3d::ops::generic::{takes_fast_path, with_device_generic};
use linedet3d::ops::{
    batch_norm_nchw, conv2d, conv2d_fused, layer_norm_2d, linear_2d, max_pool2d_3x3_s2_p1,
    ConvEpilogue,
};
use linedet3d::{param_groups, Detector, DropoutRng, LetrConfig};

type Op = dyn Fn(&[Tensor]) -> Tensor;
/// A named op with the shapes of its inputs.
type Case = (&'static str, Vec<Vec<usize>>, Box<Op>);

/// Distinct, well-spread values (no ties in a pooling window).
fn tensor(dims: &[usize], seed: f64, dtype: DType) -> Tensor {
    let n: usize = dims.iter().product();
    let v: Vec<f64> = (0..n)
        .map(|i| ((i as f64 + seed) * 1.618_034).sin() * 0.9 + 1e-4 * i as f64)
        .collect();
    Tensor::from_vec(v, dims, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// `sum(op(inputs) * r)` with a fixed weighting `r`, and its gradients with respect to every
/// input.
fn value_and_grads(inputs: &[Tensor], op: &Op) -> (Tensor, Vec<Tensor>) {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let y = op(&ts);
    let r = tensor(y.dims(), 0.37, y.dtype());
    let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g = vars
        .iter()
        .enumerate()
        .map(|(i, v)| grad_of(&grads, v, &format!("input {i}")))
        .collect();
    (y, g)
}

/// The gradient of `v`, which must have one.
fn grad_of(grads: &candle_core::backprop::GradStore, v: &Var, what: &str) -> Tensor {
    grads
        .get(v.as_tensor())
        .unwrap_or_else(|| panic!("{what} got no gradient"))
        .clone()
}

/// `max |t|` in f64.
fn max_abs(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

/// `max |a - b| / max(max |b|, floor)`.
fn diff_over(a: &Tensor, b: &Tensor, floor: f64) -> f64 {
    assert_eq!(a.dims(), b.dims());
    let d = (a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap()).unwrap();
    max_abs(&d) / max_abs(b).max(floor)
}

/// `max |a - b| / max(|b|, 1)`.
fn rel_diff(a: &Tensor, b: &Tensor) -> f64 {
    diff_over(a, b, 1.0)
}

/// The generic path's output and gradients equal the fast op's (f32, relative `tol`).
fn assert_generic_matches_fast(what: &str, inputs: &[Tensor], op: &Op, tol: f64) {
    assert!(takes_fast_path(&inputs[0]));
    let (y_fast, g_fast) = value_and_grads(inputs, op);
    let (y_gen, g_gen) = with_device_generic(|| {
        assert!(!takes_fast_path(&inputs[0]));
        value_and_grads(inputs, op)
    });
    let e = rel_diff(&y_gen, &y_fast);
    assert!(e < tol, "{what}: output differs by {e:e}");
    for (i, (a, b)) in g_gen.iter().zip(&g_fast).enumerate() {
        let e = rel_diff(a, b);
        assert!(e < tol, "{what}: gradient of input {i} differs by {e:e}");
    }
}

/// The generic path's gradients against central differences, in f64.
fn assert_generic_matches_finite_differences(what: &str, inputs: &[Tensor], op: &Op) {
    with_device_generic(|| {
        let (y, grads) = value_and_grads(inputs, op);
        let r = tensor(y.dims(), 0.37, DType::F64);
        let loss = |ins: &[Tensor]| -> f64 {
            (op(ins) * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        for (which, g) in grads.iter().enumerate() {
            let base = inputs[which]
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            let g = g.flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let step = (base.len() / 13).max(1);
            for idx in (0..base.len()).step_by(step).chain([base.len() - 1]) {
                let at = |delta: f64| {
                    let mut v = base.clone();
                    v[idx] += delta;
                    let mut ins = inputs.to_vec();
                    ins[which] = Tensor::from_vec(v, inputs[which].dims(), &Device::Cpu).unwrap();
                    loss(&ins)
                };
                let h = 1e-6;
                let numeric = (at(h) - at(-h)) / (2.0 * h);
                let tol = 1e-6 + 1e-5 * numeric.abs().max(g[idx].abs());
                assert!(
                    (numeric - g[idx]).abs() <= tol,
                    "{what}: input {which} element {idx}: analytic {} vs numeric {numeric}",
                    g[idx]
                );
            }
        }
    });
}

/// (input dims, kernel, stride, padding): odd, even and mixed-parity maps, strides 1-3.
const CONV_CASES: &[([usize; 4], usize, usize, usize)] = &[
    ([2, 3, 8, 10], 3, 1, 1),
    ([1, 3, 9, 8], 3, 2, 1),
    ([2, 2, 12, 13], 7, 2, 3),
    ([1, 4, 7, 6], 1, 2, 0),
    ([1, 2, 10, 8], 3, 3, 1),
    ([2, 3, 5, 5], 1, 1, 0),
];

fn conv_inputs(dims: [usize; 4], k: usize, dtype: DType) -> Vec<Tensor> {
    let c_out = 4;
    vec![
        tensor(&dims, 0.1, dtype),
        tensor(&[c_out, dims[1], k, k], 2.3, dtype),
        tensor(&[c_out], 5.7, dtype),
    ]
}

#[test]
fn conv_matches_the_fast_op_and_finite_differences() {
    for &(dims, k, s, p) in CONV_CASES {
        let op = move |t: &[Tensor]| conv2d(&t[0], &t[1], Some(&t[2]), s, p).unwrap();
        let what = format!("conv {dims:?} k{k} s{s} p{p}");
        assert_generic_matches_fast(&what, &conv_inputs(dims, k, DType::F32), &op, 1e-5);
        assert_generic_matches_finite_differences(&what, &conv_inputs(dims, k, DType::F64), &op);
    }
}

#[test]
fn fused_conv_matches_the_fast_op() {
    for &(dims, k, s, p) in CONV_CASES {
        let c_out = 4;
        let epi = ConvEpilogue {
            scale: Some((0..c_out).map(|c| 0.5 + 0.3 * c as f32).collect()),
            shift: Some((0..c_out).map(|c| 0.1 * c as f32 - 0.15).collect()),
            relu: true,
        };
        let ho = (dims[2] + 2 * p - k) / s + 1;
        let wo = (dims[3] + 2 * p - k) / s + 1;
        let inputs = vec![
            tensor(&dims, 0.1, DType::F32),
            tensor(&[c_out, dims[1], k, k], 2.3, DType::F32),
            tensor(&[dims[0], c_out, ho, wo], 4.1, DType::F32),
        ];
        let op = move |t: &[Tensor]| conv2d_fused(&t[0], &t[1], Some(&t[2]), s, p, &epi).unwrap();
        assert_generic_matches_fast(
            &format!("fused conv {dims:?} k{k} s{s}"),
            &inputs,
            &op,
            1e-5,
        );
    }
}

#[test]
fn max_pool_matches_the_fast_op_and_finite_differences() {
    for dims in [[2, 3, 9, 8], [1, 2, 6, 7], [1, 1, 1, 3], [1, 2, 4, 4]] {
        let op = |t: &[Tensor]| max_pool2d_3x3_s2_p1(&t[0]).unwrap();
        let what = format!("max pool {dims:?}");
        assert_generic_matches_fast(&what, &[tensor(&dims, 0.2, DType::F32)], &op, 1e-6);
        assert_generic_matches_finite_differences(&what, &[tensor(&dims, 0.2, DType::F64)], &op);
    }
}

#[test]
fn norms_and_linear_match_the_fast_ops_and_finite_differences() {
    let cases: Vec<Case> = vec![
        (
            "batch norm",
            vec![vec![3, 4, 5, 6], vec![4], vec![4]],
            Box::new(|t: &[Tensor]| batch_norm_nchw(&t[0], &t[1], &t[2], 1e-5).unwrap()),
        ),
        (
            "layer norm",
            vec![vec![7, 12], vec![12], vec![12]],
            Box::new(|t: &[Tensor]| layer_norm_2d(&t[0], &t[1], &t[2], 1e-5).unwrap()),
        ),
        (
            "linear",
            vec![vec![5, 6], vec![3, 6], vec![3]],
            Box::new(|t: &[Tensor]| linear_2d(&t[0], &t[1], &t[2]).unwrap()),
        ),
    ];
    for (what, dims, op) in &cases {
        let make = |dtype| -> Vec<Tensor> {
            dims.iter()
                .enumerate()
                .map(|(i, d)| tensor(d, 1.0 + i as f64, dtype))
                .collect()
        };
        assert_generic_matches_fast(what, &make(DType::F32), op.as_ref(), 2e-5);
        assert_generic_matches_finite_differences(what, &make(DType::F64), op.as_ref());
    }
}

#[test]
fn generic_ops_refuse_bad_shapes_with_an_error() {
    with_device_generic(|| {
        let x = tensor(&[1, 2, 2, 2], 0.0, DType::F32);
        let w = tensor(&[3, 2, 5, 5], 0.0, DType::F32);
        assert!(conv2d(&x, &w, None, 1, 0).is_err());
        let w3 = tensor(&[3, 4, 3, 3], 0.0, DType::F32);
        assert!(conv2d(&x, &w3, None, 1, 1).is_err());
        let empty = Tensor::zeros((1, 1, 0, 3), DType::F32, &Device::Cpu).unwrap();
        assert!(max_pool2d_3x3_s2_p1(&empty).is_err());
        let u8s = Tensor::zeros((1, 1, 3, 3), DType::U8, &Device::Cpu).unwrap();
        assert!(max_pool2d_3x3_s2_p1(&u8s).is_err());
    });
}

fn fixtures() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/linedet3d")
}

/// `max |a - b| / max |b|`.
fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    diff_over(a, b, 1e-12)
}

#[test]
fn resnet50_detector_matches_pytorch_on_the_generic_path() {
    let cfg = LetrConfig::from_json_file(&fixtures().join("parity_config.json")).unwrap();
    let io: HashMap<String, Tensor> =
        candle_core::safetensors::load(fixtures().join("parity_io.safetensors"), &Device::Cpu)
            .unwrap();
    let path = fixtures().join("parity_weights.safetensors");
    let strict = strict_from_tensors(
        read_checkpoint(&path, &Device::Cpu).unwrap(),
        &path,
        &Device::Cpu,
    );
    let m = Detector::new(&cfg, 2, &DropoutRng::new(0), strict.vb.clone()).unwrap();
    strict.finish().unwrap();
    for case in ["even", "odd"] {
        let x = &io[&format!("{case}_input")];
        let out = with_device_generic(|| m.forward_masked(x, None, false).unwrap());
        for (name, got) in [
            ("pred_logits", &out.pred_logits),
            ("pred_lines", &out.pred_lines),
        ] {
            let want = &io[&format!("{case}_s2_{name}")];
            let e = rel_err(got, want);
            assert!(
                e < 1e-4,
                "{case} {name}: relative error {e:e} against PyTorch"
            );
        }
    }
}

/// One training step of a small detector (trainable batch norm, so that path runs too):
/// every parameter's gradient on the generic path equals the fast path's.
#[test]
fn a_training_step_has_the_fast_paths_gradients() {
    for norm in [BackboneNorm::Batch, BackboneNorm::Frozen] {
        let cfg = LetrConfig {
            backbone_width: 4,
            hidden_dim: 8,
            nheads: 2,
            dim_feedforward: 16,
            num_queries: 3,
            second_hidden_dim: 8,
            second_nheads: 2,
            second_dim_feedforward: 16,
            enc_layers: 1,
            second_enc_layers: 1,
            backbone_train_from_stage: None,
            backbone_norm: norm,
            ..LetrConfig::cpu()
        };
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let dropout = DropoutRng::new(5);
        let model = Detector::new(&cfg, 2, &dropout, vb).unwrap();
        let x = tensor(&[2, 3, 41, 58], 0.3, DType::F32);
        let groups = param_groups(&vm, &cfg, 2).unwrap();
        let vars: Vec<(String, Var)> = groups.backbone.into_iter().chain(groups.rest).collect();
        assert!(vars.len() > 20);
        let step = || {
            dropout.reseed(11).unwrap();
            let out = model.forward(&x, true).unwrap();
            let mut loss = (out.pred_logits.sqr().unwrap().sum_all().unwrap()
                + out.pred_lines.sum_all().unwrap())
            .unwrap();
            for a in &out.aux {
                loss = (loss + a.pred_lines.sqr().unwrap().sum_all().unwrap()).unwrap();
            }
            let grads = loss.backward().unwrap();
            let g: Vec<Tensor> = vars.iter().map(|(n, v)| grad_of(&grads, v, n)).collect();
            (out.pred_lines, g)
        };
        let (y_fast, g_fast) = step();
        let (y_gen, g_gen) = with_device_generic(step);
        let e = rel_diff(&y_gen, &y_fast);
        assert!(e < 1e-4, "{norm:?}: lines differ by {e:e}");
        for ((name, _), (a, b)) in vars.iter().zip(g_gen.iter().zip(&g_fast)) {
            let e = rel_err(a, b);
            assert!(e < 2e-3, "{norm:?}: gradient of {name} differs by {e:e}");
        }
    }
}
