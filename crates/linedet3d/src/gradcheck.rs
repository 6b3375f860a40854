//! Finite-difference gradient checks for the blocks of this crate (tests only).
//!
//! A block whose op silently drops its gradient (candle's `softmax_last_dim`, fused layer
//! norm) fails here: the analytic gradient is zero or missing while the numerical one is not.

use candle_core::{DType, Tensor, Var};

use crate::error::Result;

/// Elements checked per variable (spread over the tensor).
const PROBES_PER_VAR: usize = 12;
/// Central-difference step (f64).
const STEP: f64 = 1e-5;

/// A fixed, non-uniform weighting of the output so that every output element matters.
fn output_weights(y: &Tensor) -> Tensor {
    let n = y.elem_count();
    let w: Vec<f64> = (0..n)
        .map(|i| ((i as f64) * 1.37 + 0.4).sin() + 0.2)
        .collect();
    Tensor::from_vec(w, y.shape(), y.device()).expect("weights tensor")
}

fn scalar_loss(y: &Tensor, w: &Tensor) -> f64 {
    (y.to_dtype(DType::F64).expect("f64") * w)
        .expect("mul")
        .sum_all()
        .expect("sum")
        .to_scalar::<f64>()
        .expect("scalar")
}

/// Compares the backward pass of `f` with central differences, for every variable in `vars`
/// (f64 vars; up to [`PROBES_PER_VAR`] elements each). Panics with the offending variable,
/// element and values when they differ, or when a variable gets no gradient.
pub fn check_gradients(vars: &[Var], f: impl Fn() -> Result<Tensor>) {
    let y = f().expect("forward");
    let w = output_weights(&y);
    let loss = (y.to_dtype(DType::F64).expect("f64") * &w)
        .expect("mul")
        .sum_all()
        .expect("sum");
    let grads = loss.backward().expect("backward");
    for (vi, var) in vars.iter().enumerate() {
        let n = var.elem_count();
        let analytic = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("variable {vi} {:?} got no gradient", var.shape()))
            .flatten_all()
            .expect("flatten")
            .to_vec1::<f64>()
            .expect("grad values");
        let base = var
            .flatten_all()
            .expect("flatten")
            .to_vec1::<f64>()
            .expect("values");
        let stride = n.div_ceil(PROBES_PER_VAR).max(1);
        for idx in (0..n).step_by(stride) {
            let mut plus = base.clone();
            plus[idx] += STEP;
            var.set(&Tensor::from_vec(plus, var.shape(), var.device()).expect("t"))
                .expect("set");
            let lp = scalar_loss(&f().expect("forward+"), &w);
            let mut minus = base.clone();
            minus[idx] -= STEP;
            var.set(&Tensor::from_vec(minus, var.shape(), var.device()).expect("t"))
                .expect("set");
            let lm = scalar_loss(&f().expect("forward-"), &w);
            var.set(&Tensor::from_vec(base.clone(), var.shape(), var.device()).expect("t"))
                .expect("set");
            let numeric = (lp - lm) / (2.0 * STEP);
            let a = analytic[idx];
            let tol = 1e-6 + 1e-4 * numeric.abs().max(a.abs());
            assert!(
                (numeric - a).abs() <= tol,
                "variable {vi} {:?} element {idx}: analytic {a} vs numeric {numeric}",
                var.shape()
            );
        }
    }
}
