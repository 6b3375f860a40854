//! Small building blocks written with differentiable candle ops: linear layers, layer norm,
//! seeded dropout and the heads' MLP.
//!
//! candle's fused `LayerNorm` has no backward pass and its CPU random generator cannot be
//! seeded: layer norm and the linear layer run as our own ops with their own backward pass on
//! the CPU ([`crate::ops::layer_norm_2d`], [`crate::ops::linear_2d`]; composed of candle ops
//! elsewhere), dropout draws from a seeded ChaCha generator (training is reproducible from the
//! seed).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use candle_core::{Module, Tensor, D};
use candle_nn::VarBuilder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{LinedetError, Result};

/// Applies `x W^T + b` over the last axis of `x` (`[..., in]` -> `[..., out]`), as
/// `torch.nn.functional.linear`; `weight` is `[out, in]`, `bias` `[out]`.
pub fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let in_dim = *dims
        .last()
        .ok_or_else(|| LinedetError::Input("linear on a scalar".into()))?;
    let rows = x.elem_count() / in_dim.max(1);
    let out_dim = weight.dim(0)?;
    let x2 = x.reshape((rows, in_dim))?;
    let y = match bias {
        // One op with its own backward on the CPU, composed of candle's ops elsewhere.
        Some(b) => crate::ops::linear_2d(&x2, weight, b)?,
        None => x2.matmul(&weight.t()?)?,
    };
    let mut out_dims = dims;
    if let Some(last) = out_dims.last_mut() {
        *last = out_dim;
    }
    Ok(y.reshape(out_dims)?)
}

/// A fully connected layer (`torch.nn.Linear`): keys `weight` `[out, in]` and `bias` `[out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    /// Creates the layer under `vb` (keys `weight`, `bias`) with candle's default init:
    /// Kaiming-normal weight (std `sqrt(2 / in)`, not PyTorch's uniform in `+-1/sqrt(in)`),
    /// bias uniform in `+-1/sqrt(in)`. The shipped models were trained with it.
    pub fn new(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        let l = candle_nn::linear(in_dim, out_dim, vb)?;
        let bias = l
            .bias()
            .cloned()
            .ok_or_else(|| LinedetError::Config("linear layer without bias".into()))?;
        Ok(Self {
            weight: l.weight().clone(),
            bias,
        })
    }

    /// The layer as the reference's transformer initialises it: Xavier-uniform weight
    /// (`Transformer._reset_parameters`), bias uniform in `+-1/sqrt(in)` (PyTorch's default) or
    /// zero (`zero_bias`, as `MultiheadAttention.out_proj`).
    pub fn xavier(in_dim: usize, out_dim: usize, zero_bias: bool, vb: VarBuilder) -> Result<Self> {
        let bound = (6.0 / (in_dim + out_dim) as f64).sqrt();
        let weight = vb.get_with_hints(
            (out_dim, in_dim),
            "weight",
            candle_nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let b = 1.0 / (in_dim as f64).sqrt();
        let bias_init = if zero_bias {
            candle_nn::Init::Const(0.0)
        } else {
            candle_nn::Init::Uniform { lo: -b, up: b }
        };
        let bias = vb.get_with_hints(out_dim, "bias", bias_init)?;
        Ok(Self { weight, bias })
    }

    /// `[..., in]` -> `[..., out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        linear(x, &self.weight, Some(&self.bias))
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        Linear::forward(self, x).map_err(|e| candle_core::Error::Msg(e.to_string()))
    }
}

/// Layer normalisation over the last axis (`torch.nn.LayerNorm`, eps 1e-5): on the CPU one op
/// with its own backward ([`crate::ops::layer_norm_2d`]), elsewhere composed of mean /
/// variance / affine ops; input, weight and bias all get gradients.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

/// The epsilon of `torch.nn.LayerNorm`'s default.
pub const LAYER_NORM_EPS: f64 = 1e-5;

impl LayerNorm {
    /// Creates the layer under `vb` (keys `weight` initialised to 1, `bias` to 0, `[dim]`).
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            eps: LAYER_NORM_EPS,
        })
    }

    /// Normalises `[..., dim]` over its last axis.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.rank() == 0 {
            return Err(LinedetError::Input("layer norm on a scalar".into()));
        }
        // One op with its own backward on the CPU, composed of candle's ops elsewhere.
        let d = x.dim(D::Minus1)?;
        let rows = x.elem_count() / d.max(1);
        let y =
            crate::ops::layer_norm_2d(&x.reshape((rows, d))?, &self.weight, &self.bias, self.eps)?;
        Ok(y.reshape(x.shape())?)
    }
}

/// A seeded random generator shared by every dropout layer of one model, so that a training
/// run is reproducible from its seed.
#[derive(Debug, Clone)]
pub struct DropoutRng {
    rng: Arc<Mutex<ChaCha8Rng>>,
    /// Whether a device's generator (a GPU's) was seeded from `rng` since the last reseed.
    device_seeded: Arc<AtomicBool>,
}

impl DropoutRng {
    /// A generator seeded with `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: Arc::new(Mutex::new(ChaCha8Rng::seed_from_u64(seed))),
            device_seeded: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Restarts the generator from `seed` (shared by all layers holding this generator).
    pub fn reseed(&self, seed: u64) -> Result<()> {
        let mut rng = self
            .rng
            .lock()
            .map_err(|_| LinedetError::Config("dropout generator lock poisoned".into()))?;
        *rng = ChaCha8Rng::seed_from_u64(seed);
        self.device_seeded.store(false, Ordering::SeqCst);
        Ok(())
    }

    /// Runs `f` with every dropout mask drawn on this thread (by any model) from a generator
    /// seeded with `seed` instead of the model's shared one; the previous stream is restored
    /// afterwards, so streams nest. Shards of a batch that run at the same time
    /// ([`crate::parallel::sharded_backward`]) each take their own stream and stay
    /// reproducible whatever order their masks are drawn in.
    pub fn with_stream<R>(seed: u64, f: impl FnOnce() -> R) -> R {
        let previous = STREAM.with(|s| s.replace(Some(ChaCha8Rng::seed_from_u64(seed))));
        let out = f();
        STREAM.with(|s| s.replace(previous));
        out
    }

    /// Runs `f` on this thread's stream if one is active, else on the shared generator.
    fn with_rng<R>(&self, mut f: impl FnMut(&mut ChaCha8Rng) -> R) -> Result<R> {
        if let Some(r) = STREAM.with(|s| s.borrow_mut().as_mut().map(&mut f)) {
            return Ok(r);
        }
        let mut rng = self
            .rng
            .lock()
            .map_err(|_| LinedetError::Config("dropout generator lock poisoned".into()))?;
        Ok(f(&mut rng))
    }

    /// A mask of `x`'s shape holding 0 with probability `p` and `1 / (1 - p)` otherwise.
    ///
    /// On the CPU every element is drawn from the ChaCha generator. On another device (a GPU)
    /// the mask is drawn there, by the device's generator, seeded from one draw of the ChaCha
    /// generator at the first mask after each [`DropoutRng::reseed`] (once per training step;
    /// on every mask within a [`DropoutRng::with_stream`]): reproducible from the run's seed on
    /// that device, and no mask crosses from the host.
    fn mask_like(&self, x: &Tensor, p: f32) -> Result<Tensor> {
        let n = x.elem_count();
        let keep = 1.0 / (1.0 - p);
        if !x.device().is_cpu() {
            let on_stream = STREAM.with(|s| s.borrow().is_some());
            if on_stream || !self.device_seeded.swap(true, Ordering::SeqCst) {
                let seed = self.with_rng(|rng| rng.random::<u64>())?;
                x.device().set_seed(seed)?;
            }
            let u = Tensor::rand(0f32, 1f32, x.shape(), x.device())?;
            return Ok(u
                .ge(f64::from(p))?
                .to_dtype(x.dtype())?
                .affine(f64::from(keep), 0.0)?);
        }
        let values = self.with_rng(|rng| -> Vec<f32> {
            (0..n)
                .map(|_| if rng.random::<f32>() < p { 0.0 } else { keep })
                .collect()
        })?;
        Ok(Tensor::from_vec(values, x.shape(), x.device())?.to_dtype(x.dtype())?)
    }
}

thread_local! {
    /// The stream of [`DropoutRng::with_stream`] on this thread, if one is active.
    static STREAM: std::cell::RefCell<Option<ChaCha8Rng>> = const { std::cell::RefCell::new(None) };
}

impl Default for DropoutRng {
    fn default() -> Self {
        Self::new(0)
    }
}

/// Inverted dropout (`torch.nn.Dropout`): active only when `train` is true.
#[derive(Debug, Clone)]
pub struct Dropout {
    p: f32,
    rng: DropoutRng,
}

impl Dropout {
    /// Dropout with probability `p` drawing from `rng`.
    pub fn new(p: f64, rng: &DropoutRng) -> Self {
        Self {
            p: p as f32,
            rng: rng.clone(),
        }
    }

    /// Identity in evaluation; zeroes elements with probability `p` and scales the rest by
    /// `1 / (1 - p)` in training.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train || self.p <= 0.0 {
            return Ok(x.clone());
        }
        let mask = self.rng.mask_like(x, self.p)?;
        Ok(x.mul(&mask)?)
    }
}

/// The heads' multi-layer perceptron (the reference's `MLP`): `layers.{i}` linear layers with
/// ReLU between them, none after the last.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// `num_layers` linear layers `input_dim -> hidden_dim -> ... -> output_dim` under
    /// `vb.pp("layers")`.
    pub fn new(
        input_dim: usize,
        hidden_dim: usize,
        output_dim: usize,
        num_layers: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mut layers = Vec::with_capacity(num_layers);
        for i in 0..num_layers {
            let n_in = if i == 0 { input_dim } else { hidden_dim };
            let n_out = if i + 1 == num_layers {
                output_dim
            } else {
                hidden_dim
            };
            layers.push(Linear::new(n_in, n_out, vb.pp("layers").pp(i))?);
        }
        Ok(Self { layers })
    }

    /// `[..., input_dim]` -> `[..., output_dim]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        let last = self.layers.len().saturating_sub(1);
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x)?;
            if i < last {
                x = x.relu()?;
            }
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::check_gradients;
    use candle_core::{DType, Device, Var};

    #[test]
    fn layer_norm_matches_definition_and_has_gradients() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &dev);
        let ln = LayerNorm::new(5, vb).unwrap();
        let row = [1f64, 2., 4., 8., -3.];
        let x = Tensor::new(&[row, [0.5, 0.5, 0.5, 0.5, 1.0]], &dev).unwrap();
        let y = ln.forward(&x).unwrap().to_vec2::<f64>().unwrap();
        let m = row.iter().sum::<f64>() / 5.0;
        let v = row.iter().map(|r| (r - m) * (r - m)).sum::<f64>() / 5.0;
        for (j, r) in row.iter().enumerate() {
            approx::assert_abs_diff_eq!(y[0][j], (r - m) / (v + 1e-5).sqrt(), epsilon = 1e-9);
        }
        // Non-trivial affine parameters, then finite differences for input, weight and bias.
        for var in vm.all_vars() {
            let vals: Vec<f64> = (0..var.elem_count())
                .map(|i| 0.7 + 0.13 * i as f64)
                .collect();
            var.set(&Tensor::from_vec(vals, var.shape(), &dev).unwrap())
                .unwrap();
        }
        let xv = Var::from_tensor(&x).unwrap();
        let mut vars = vec![xv.clone()];
        vars.extend(vm.all_vars());
        check_gradients(&vars, || ln.forward(xv.as_tensor()));
    }

    #[test]
    fn mlp_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &dev);
        let mlp = Mlp::new(4, 5, 6, 3, vb).unwrap();
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 3, 4), &dev).unwrap()).unwrap();
        let mut vars = vec![x.clone()];
        vars.extend(vm.all_vars());
        check_gradients(&vars, || mlp.forward(x.as_tensor()));
    }

    #[test]
    fn dropout_is_seeded_scaled_and_off_in_eval() {
        let dev = Device::Cpu;
        let x = Tensor::ones((200, 50), DType::F32, &dev).unwrap();
        let a = Dropout::new(0.25, &DropoutRng::new(7))
            .forward(&x, true)
            .unwrap();
        let b = Dropout::new(0.25, &DropoutRng::new(7))
            .forward(&x, true)
            .unwrap();
        let c = Dropout::new(0.25, &DropoutRng::new(8))
            .forward(&x, true)
            .unwrap();
        let av = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(av, b.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert_ne!(av, c.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let zeros = av.iter().filter(|v| **v == 0.0).count() as f32 / av.len() as f32;
        assert!((zeros - 0.25).abs() < 0.03, "dropped fraction {zeros}");
        assert!(av
            .iter()
            .all(|v| *v == 0.0 || (*v - 1.0 / 0.75).abs() < 1e-6));
        let e = Dropout::new(0.25, &DropoutRng::new(7))
            .forward(&x, false)
            .unwrap();
        assert_eq!(e.sum_all().unwrap().to_scalar::<f32>().unwrap(), 10_000.0);
    }
}
