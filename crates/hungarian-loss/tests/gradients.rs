//! Finite-difference checks of the criterion's gradients (f64, tiny case).
#![allow(clippy::unwrap_used)]

use candle_core::{DType, Device, Tensor, Var};
use hungarian_loss::{LossConfig, SetCriterion, Target};

fn pseudo_random(n: usize, seed: u64, scale: f64) -> Vec<f64> {
    // xorshift: deterministic values without a dev-dependency on rand.
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) * scale
        })
        .collect()
}

fn check(config: LossConfig) {
    let dev = Device::Cpu;
    let (b, q, layers) = (2, 4, 2);
    let targets = vec![
        Target::new(vec![
            [0.1, 0.2, -0.3, 0.4, -0.1, 0.0],
            [0.5, -0.5, 0.2, 0.1, 0.3, -0.2],
        ]),
        Target::new(vec![
            [-0.4, 0.1, 0.0, 0.2, 0.2, 0.6],
            [0.3, 0.3, -0.1, -0.3, 0.0, 0.1],
            [0.0, -0.2, 0.4, 0.5, -0.4, 0.2],
        ]),
    ];
    let vars: Vec<(Var, Var)> = (0..layers)
        .map(|l| {
            let lg = pseudo_random(b * q * 2, 1 + l as u64, 1.5);
            let ln = pseudo_random(b * q * 6, 100 + l as u64, 0.6);
            (
                Var::from_tensor(&Tensor::from_vec(lg, (b, q, 2), &dev).unwrap()).unwrap(),
                Var::from_tensor(&Tensor::from_vec(ln, (b, q, 6), &dev).unwrap()).unwrap(),
            )
        })
        .collect();
    let criterion = SetCriterion::new(config).unwrap();
    let eval = |outputs: &[(Tensor, Tensor)]| -> f64 {
        let out = criterion.compute(outputs, &targets).unwrap();
        out.total
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let outputs: Vec<(Tensor, Tensor)> = vars
        .iter()
        .map(|(a, c)| (a.as_tensor().clone(), c.as_tensor().clone()))
        .collect();
    let base = criterion.compute(&outputs, &targets).unwrap();
    let grads = base.total.backward().unwrap();
    let eps = 1e-6;
    let mut checked = 0;
    for (layer, (lg, ln)) in vars.iter().enumerate() {
        for (which, var) in [(0, lg), (1, ln)] {
            let analytic = grads
                .get(var.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            let values = var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            for i in 0..values.len() {
                let mut numeric = 0.0;
                for sign in [1.0, -1.0] {
                    let mut v = values.clone();
                    v[i] += sign * eps;
                    let t = Tensor::from_vec(v, var.as_tensor().shape(), &dev).unwrap();
                    let mut outs = outputs.clone();
                    if which == 0 {
                        outs[layer].0 = t;
                    } else {
                        outs[layer].1 = t;
                    }
                    numeric += sign * eval(&outs) / (2.0 * eps);
                }
                let a = analytic[i];
                assert!(
                    (a - numeric).abs() < 1e-6 * (1.0 + numeric.abs()),
                    "layer {layer} tensor {which} element {i}: analytic {a}, numeric {numeric}"
                );
                checked += 1;
            }
        }
    }
    assert_eq!(checked, layers * b * q * 8);
}

#[test]
fn cross_entropy_gradients_match_finite_differences() {
    check(LossConfig::default());
}

#[test]
fn focal_gradients_match_finite_differences() {
    check(LossConfig {
        focal: true,
        ..LossConfig::default()
    });
}

#[test]
fn focal_with_other_gamma_and_weights() {
    check(LossConfig {
        focal: true,
        focal_gamma: 1.5,
        eos_coef: 0.3,
        line_loss_coef: 2.0,
        ..LossConfig::default()
    });
}
