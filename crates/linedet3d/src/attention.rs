//! Multi-head attention with the parameters of `torch.nn.MultiheadAttention`
//! (`in_proj_weight` `[3d, d]`, `in_proj_bias` `[3d]`, `out_proj.weight` `[d, d]`,
//! `out_proj.bias` `[d]`), written with differentiable candle ops.
//!
//! Tensors are batch-first (`[B, L, d]`) here, where PyTorch uses `[L, B, d]`; the arithmetic
//! is the same. Softmax is composed of ops ([`softmax_last_dim`]; candle's `softmax_last_dim`
//! has no backward).

use candle_core::{Tensor, D};
use candle_nn::VarBuilder;

use crate::error::Result;
use crate::nn::{linear, Dropout, DropoutRng, Linear};

/// Additive bias that removes a padded key from the softmax (exp underflows to exactly 0).
const MASKED_SCORE: f64 = -1e9;

/// `torch.nn.MultiheadAttention` (no bias_k/v, no zero attention, dropout on the weights).
#[derive(Debug, Clone)]
pub struct MultiheadAttention {
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: Linear,
    num_heads: usize,
    embed_dim: usize,
    dropout: Dropout,
}

impl MultiheadAttention {
    /// Attention of width `embed_dim` with `num_heads` heads under `vb`; the attention weights
    /// get dropout `dropout` in training.
    pub fn new(
        embed_dim: usize,
        num_heads: usize,
        dropout: f64,
        rng: &DropoutRng,
        vb: VarBuilder,
    ) -> Result<Self> {
        let bound = (6.0 / (4 * embed_dim) as f64).sqrt();
        let in_proj_weight = vb.get_with_hints(
            (3 * embed_dim, embed_dim),
            "in_proj_weight",
            candle_nn::Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let in_proj_bias =
            vb.get_with_hints(3 * embed_dim, "in_proj_bias", candle_nn::Init::Const(0.0))?;
        let out_proj = Linear::xavier(embed_dim, embed_dim, true, vb.pp("out_proj"))?;
        Ok(Self {
            in_proj_weight,
            in_proj_bias,
            out_proj,
            num_heads,
            embed_dim,
            dropout: Dropout::new(dropout, rng),
        })
    }

    fn project(&self, x: &Tensor, part: usize) -> Result<Tensor> {
        let d = self.embed_dim;
        let w = self.in_proj_weight.narrow(0, part * d, d)?;
        let b = self.in_proj_bias.narrow(0, part * d, d)?;
        linear(x, &w, Some(&b))
    }

    /// `[B, L, d]` -> `[B, heads, L, d / heads]`.
    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let hd = self.embed_dim / self.num_heads;
        Ok(x.reshape((b, l, self.num_heads, hd))?
            .transpose(1, 2)?
            .contiguous()?)
    }

    /// Attends `query` `[B, Lq, d]` to `key` `[B, Lk, d]` / `value` `[B, Lk, d]`; returns
    /// `[B, Lq, d]`. `key_padding_mask` is `[B, Lk]` (1 = padded key, f32) or `None`.
    pub fn forward(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        key_padding_mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (b, lq, d) = query.dims3()?;
        let hd = d / self.num_heads;
        let scaling = (hd as f64).powf(-0.5);
        let q = (self.project(query, 0)? * scaling)?;
        let k = self.project(key, 1)?;
        let v = self.project(value, 2)?;
        let (q, k, v) = (
            self.split_heads(&q)?,
            self.split_heads(&k)?,
            self.split_heads(&v)?,
        );
        let mut scores = q.matmul(&k.t()?.contiguous()?)?; // [B, h, Lq, Lk]
        if let Some(mask) = key_padding_mask {
            let lk = mask.dim(1)?;
            let bias = (mask.to_dtype(scores.dtype())? * MASKED_SCORE)?.reshape((b, 1, 1, lk))?;
            scores = scores.broadcast_add(&bias)?;
        }
        let weights = softmax_last_dim(&scores)?;
        let weights = self.dropout.forward(&weights, train)?;
        let out = weights.matmul(&v)?; // [B, h, Lq, hd]
        let out = out.transpose(1, 2)?.contiguous()?.reshape((b, lq, d))?;
        self.out_proj.forward(&out)
    }
}

/// Softmax over the last axis that backpropagates. The row maximum subtracted for stability
/// is detached: softmax does not depend on it, so its exact gradient contribution is zero, and
/// skipping the max's backward saves a large share of the attention's backward pass.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    let max = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&max)?.exp()?;
    let sum = e.sum_keepdim(D::Minus1)?;
    Ok(e.broadcast_div(&sum)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::check_gradients;
    use candle_core::{DType, Device, Var};

    fn randomise(vm: &candle_nn::VarMap) {
        for var in vm.all_vars() {
            let t = Tensor::randn(0f64, 0.5, var.shape(), var.device()).unwrap();
            var.set(&t).unwrap();
        }
    }

    #[test]
    fn attention_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &dev);
        let att = MultiheadAttention::new(4, 2, 0.0, &DropoutRng::new(0), vb).unwrap();
        randomise(&vm);
        let q = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 3, 4), &dev).unwrap()).unwrap();
        let kv = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 5, 4), &dev).unwrap()).unwrap();
        let mask = Tensor::new(&[[0f64, 0., 0., 1., 1.], [0., 0., 0., 0., 0.]], &dev).unwrap();
        let mut vars = vec![q.clone(), kv.clone()];
        vars.extend(vm.all_vars());
        check_gradients(&vars, || {
            att.forward(
                q.as_tensor(),
                kv.as_tensor(),
                kv.as_tensor(),
                Some(&mask),
                false,
            )
        });
    }

    #[test]
    fn padded_keys_are_ignored() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let att = MultiheadAttention::new(4, 2, 0.0, &DropoutRng::new(0), vb).unwrap();
        let q = Tensor::randn(0f32, 1.0, (1, 3, 4), &dev).unwrap();
        let kv = Tensor::randn(0f32, 1.0, (1, 5, 4), &dev).unwrap();
        let mask = Tensor::new(&[[0f32, 0., 0., 1., 1.]], &dev).unwrap();
        let masked = att.forward(&q, &kv, &kv, Some(&mask), false).unwrap();
        let kv3 = kv.narrow(1, 0, 3).unwrap();
        let cut = att.forward(&q, &kv3, &kv3, None, false).unwrap();
        let diff = (masked - cut).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
    }
}
