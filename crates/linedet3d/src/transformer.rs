//! DETR's transformer (as in the reference's `transformer.py`): encoder layers over the image
//! tokens with the sine encoding added to queries and keys, decoder layers over learned query
//! positions starting from a zero target, and the decoder norm applied to every layer's output
//! (`return_intermediate`), so auxiliary losses can use every decoder layer.
//!
//! Post-norm by default (`normalize_before = false`, the reference's setting); the pre-norm
//! variant (with the final encoder norm) is available too. Dropout is active only in training.

use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::attention::MultiheadAttention;
use crate::error::{LinedetError, Result};
use crate::nn::{Dropout, DropoutRng, LayerNorm, Linear};

/// Sizes of one transformer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransformerConfig {
    /// Model width `d`.
    pub d_model: usize,
    /// Attention heads.
    pub nhead: usize,
    /// Encoder layers (0 allowed: the memory is then the projected features).
    pub num_encoder_layers: usize,
    /// Decoder layers (at least 1).
    pub num_decoder_layers: usize,
    /// Hidden width of the feed-forward blocks.
    pub dim_feedforward: usize,
    /// Dropout probability (training only).
    pub dropout: f64,
    /// Pre-norm layers.
    pub normalize_before: bool,
}

fn add_pos(x: &Tensor, pos: Option<&Tensor>) -> Result<Tensor> {
    match pos {
        Some(p) => Ok(x.broadcast_add(p)?),
        None => Ok(x.clone()),
    }
}

/// Feed-forward block `linear2(dropout(relu(linear1(x))))`.
#[derive(Debug, Clone)]
struct FeedForward {
    linear1: Linear,
    linear2: Linear,
    dropout: Dropout,
}

impl FeedForward {
    fn new(cfg: &TransformerConfig, rng: &DropoutRng, vb: &VarBuilder) -> Result<Self> {
        Ok(Self {
            linear1: Linear::xavier(cfg.d_model, cfg.dim_feedforward, false, vb.pp("linear1"))?,
            linear2: Linear::xavier(cfg.dim_feedforward, cfg.d_model, false, vb.pp("linear2"))?,
            dropout: Dropout::new(cfg.dropout, rng),
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.linear1.forward(x)?.relu()?;
        self.linear2.forward(&self.dropout.forward(&h, train)?)
    }
}

/// One encoder layer: self-attention and feed-forward, each with residual, dropout and norm.
#[derive(Debug, Clone)]
pub struct TransformerEncoderLayer {
    self_attn: MultiheadAttention,
    ffn: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    dropout1: Dropout,
    dropout2: Dropout,
    normalize_before: bool,
}

impl TransformerEncoderLayer {
    /// The layer under `vb` (keys `self_attn.*`, `linear1/2.*`, `norm1/2.*`).
    pub fn new(cfg: &TransformerConfig, rng: &DropoutRng, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::new(
                cfg.d_model,
                cfg.nhead,
                cfg.dropout,
                rng,
                vb.pp("self_attn"),
            )?,
            ffn: FeedForward::new(cfg, rng, &vb)?,
            norm1: LayerNorm::new(cfg.d_model, vb.pp("norm1"))?,
            norm2: LayerNorm::new(cfg.d_model, vb.pp("norm2"))?,
            dropout1: Dropout::new(cfg.dropout, rng),
            dropout2: Dropout::new(cfg.dropout, rng),
            normalize_before: cfg.normalize_before,
        })
    }

    /// `src` `[B, S, d]`, `pos` `[B, S, d]`, `mask` `[B, S]` (1 = padded) -> `[B, S, d]`.
    pub fn forward(
        &self,
        src: &Tensor,
        mask: Option<&Tensor>,
        pos: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        if self.normalize_before {
            let s2 = self.norm1.forward(src)?;
            let qk = add_pos(&s2, pos)?;
            let a = self.self_attn.forward(&qk, &qk, &s2, mask, train)?;
            let src = (src + self.dropout1.forward(&a, train)?)?;
            let s2 = self.norm2.forward(&src)?;
            let f = self.ffn.forward(&s2, train)?;
            return Ok((src + self.dropout2.forward(&f, train)?)?);
        }
        let qk = add_pos(src, pos)?;
        let a = self.self_attn.forward(&qk, &qk, src, mask, train)?;
        let src = self
            .norm1
            .forward(&(src + self.dropout1.forward(&a, train)?)?)?;
        let f = self.ffn.forward(&src, train)?;
        self.norm2
            .forward(&(src + self.dropout2.forward(&f, train)?)?)
    }
}

/// One decoder layer: self-attention over the queries, cross-attention to the memory and
/// feed-forward, each with residual, dropout and norm.
#[derive(Debug, Clone)]
pub struct TransformerDecoderLayer {
    self_attn: MultiheadAttention,
    multihead_attn: MultiheadAttention,
    ffn: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    dropout1: Dropout,
    dropout2: Dropout,
    dropout3: Dropout,
    normalize_before: bool,
}

impl TransformerDecoderLayer {
    /// The layer under `vb` (keys `self_attn.*`, `multihead_attn.*`, `linear1/2.*`,
    /// `norm1/2/3.*`).
    pub fn new(cfg: &TransformerConfig, rng: &DropoutRng, vb: VarBuilder) -> Result<Self> {
        let att = |name: &str| {
            MultiheadAttention::new(cfg.d_model, cfg.nhead, cfg.dropout, rng, vb.pp(name))
        };
        Ok(Self {
            self_attn: att("self_attn")?,
            multihead_attn: att("multihead_attn")?,
            ffn: FeedForward::new(cfg, rng, &vb)?,
            norm1: LayerNorm::new(cfg.d_model, vb.pp("norm1"))?,
            norm2: LayerNorm::new(cfg.d_model, vb.pp("norm2"))?,
            norm3: LayerNorm::new(cfg.d_model, vb.pp("norm3"))?,
            dropout1: Dropout::new(cfg.dropout, rng),
            dropout2: Dropout::new(cfg.dropout, rng),
            dropout3: Dropout::new(cfg.dropout, rng),
            normalize_before: cfg.normalize_before,
        })
    }

    /// `tgt` `[B, Q, d]`, `memory` `[B, S, d]`, `pos` `[B, S, d]`, `query_pos` `[B or 1, Q, d]`,
    /// `memory_mask` `[B, S]` (1 = padded) -> `[B, Q, d]`.
    pub fn forward(
        &self,
        tgt: &Tensor,
        memory: &Tensor,
        memory_mask: Option<&Tensor>,
        pos: Option<&Tensor>,
        query_pos: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let key = add_pos(memory, pos)?;
        if self.normalize_before {
            let t2 = self.norm1.forward(tgt)?;
            let qk = add_pos(&t2, query_pos)?;
            let a = self.self_attn.forward(&qk, &qk, &t2, None, train)?;
            let tgt = (tgt + self.dropout1.forward(&a, train)?)?;
            let t2 = self.norm2.forward(&tgt)?;
            let q = add_pos(&t2, query_pos)?;
            let a = self
                .multihead_attn
                .forward(&q, &key, memory, memory_mask, train)?;
            let tgt = (tgt + self.dropout2.forward(&a, train)?)?;
            let t2 = self.norm3.forward(&tgt)?;
            let f = self.ffn.forward(&t2, train)?;
            return Ok((tgt + self.dropout3.forward(&f, train)?)?);
        }
        let qk = add_pos(tgt, query_pos)?;
        let a = self.self_attn.forward(&qk, &qk, tgt, None, train)?;
        let tgt = self
            .norm1
            .forward(&(tgt + self.dropout1.forward(&a, train)?)?)?;
        let q = add_pos(&tgt, query_pos)?;
        let a = self
            .multihead_attn
            .forward(&q, &key, memory, memory_mask, train)?;
        let tgt = self
            .norm2
            .forward(&(tgt + self.dropout2.forward(&a, train)?)?)?;
        let f = self.ffn.forward(&tgt, train)?;
        self.norm3
            .forward(&(tgt + self.dropout3.forward(&f, train)?)?)
    }
}

/// Output of [`Transformer::forward`].
#[derive(Debug, Clone)]
pub struct TransformerOutput {
    /// Every decoder layer's output after the decoder norm, first to last, each `[B, Q, d]`.
    pub hs: Vec<Tensor>,
    /// Encoder output `[B, H*W, d]`.
    pub memory: Tensor,
}

/// Encoder + decoder under keys `encoder.layers.{i}.*`, `decoder.layers.{i}.*`,
/// `decoder.norm.*` (and `encoder.norm.*` when pre-norm).
#[derive(Debug, Clone)]
pub struct Transformer {
    encoder_layers: Vec<TransformerEncoderLayer>,
    encoder_norm: Option<LayerNorm>,
    decoder_layers: Vec<TransformerDecoderLayer>,
    decoder_norm: LayerNorm,
    d_model: usize,
}

impl Transformer {
    /// The transformer under `vb`; dropout layers draw from `rng`.
    pub fn new(cfg: &TransformerConfig, rng: &DropoutRng, vb: VarBuilder) -> Result<Self> {
        if cfg.num_decoder_layers == 0 {
            return Err(LinedetError::Config(
                "the decoder needs at least one layer".into(),
            ));
        }
        let enc = vb.pp("encoder");
        let dec = vb.pp("decoder");
        let encoder_layers = (0..cfg.num_encoder_layers)
            .map(|i| TransformerEncoderLayer::new(cfg, rng, enc.pp("layers").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let decoder_layers = (0..cfg.num_decoder_layers)
            .map(|i| TransformerDecoderLayer::new(cfg, rng, dec.pp("layers").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let encoder_norm = if cfg.normalize_before {
            Some(LayerNorm::new(cfg.d_model, enc.pp("norm"))?)
        } else {
            None
        };
        Ok(Self {
            encoder_layers,
            encoder_norm,
            decoder_layers,
            decoder_norm: LayerNorm::new(cfg.d_model, dec.pp("norm"))?,
            d_model: cfg.d_model,
        })
    }

    /// Model width `d`.
    pub fn d_model(&self) -> usize {
        self.d_model
    }

    /// Runs encoder and decoder on image features.
    ///
    /// * `src`: projected features `[B, d, H, W]`; `pos`: their encoding `[B, d, H, W]`;
    /// * `mask`: `[B, H*W]` (1 = padded token, f32) or `None` for no padding;
    /// * `query_pos`: query positions `[Q, d]` (learned queries, shared by the batch) or
    ///   `[B, Q, d]` (per-sample, as the fine stage's coarse decoder output).
    pub fn forward(
        &self,
        src: &Tensor,
        mask: Option<&Tensor>,
        query_pos: &Tensor,
        pos: &Tensor,
        train: bool,
    ) -> Result<TransformerOutput> {
        let (b, d, h, w) = src.dims4()?;
        let tokens = |t: &Tensor| -> Result<Tensor> {
            Ok(t.reshape((b, d, h * w))?.transpose(1, 2)?.contiguous()?)
        };
        self.forward_tokens(&tokens(src)?, mask, query_pos, &tokens(pos)?, train)
    }

    /// As [`Transformer::forward`] on tokens: `src` and `pos` `[B, S, d]`, `mask` `[B, S]`.
    pub fn forward_tokens(
        &self,
        src: &Tensor,
        mask: Option<&Tensor>,
        query_pos: &Tensor,
        pos: &Tensor,
        train: bool,
    ) -> Result<TransformerOutput> {
        let (b, _, d) = src.dims3()?;
        let query_pos = match query_pos.rank() {
            2 => query_pos.unsqueeze(0)?,
            3 => query_pos.clone(),
            r => {
                return Err(LinedetError::Input(format!(
                    "query positions must be [Q, d] or [B, Q, d], got rank {r}"
                )))
            }
        };
        let q = query_pos.dim(1)?;
        let mut memory = src.clone();
        for layer in &self.encoder_layers {
            memory = layer.forward(&memory, mask, Some(pos), train)?;
        }
        if let Some(norm) = &self.encoder_norm {
            memory = norm.forward(&memory)?;
        }
        let mut out = Tensor::zeros((b, q, d), memory.dtype(), memory.device())?;
        let mut hs = Vec::with_capacity(self.decoder_layers.len());
        for layer in &self.decoder_layers {
            out = layer.forward(&out, &memory, mask, Some(pos), Some(&query_pos), train)?;
            hs.push(self.decoder_norm.forward(&out)?);
        }
        Ok(TransformerOutput { hs, memory })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::check_gradients;
    use candle_core::{DType, Device, Var};

    fn randomise(vm: &candle_nn::VarMap) {
        for var in vm.all_vars() {
            let t = (Tensor::randn(0f64, 0.4, var.shape(), var.device()).unwrap()
                + if var.rank() == 1 { 0.3 } else { 0.0 })
            .unwrap();
            var.set(&t).unwrap();
        }
    }

    fn cfg(pre: bool) -> TransformerConfig {
        TransformerConfig {
            d_model: 4,
            nhead: 2,
            num_encoder_layers: 1,
            num_decoder_layers: 2,
            dim_feedforward: 6,
            dropout: 0.1,
            normalize_before: pre,
        }
    }

    #[test]
    fn encoder_layer_gradients_match_finite_differences() {
        for pre in [false, true] {
            let dev = Device::Cpu;
            let vm = candle_nn::VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F64, &dev);
            let layer = TransformerEncoderLayer::new(&cfg(pre), &DropoutRng::new(1), vb).unwrap();
            randomise(&vm);
            let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 5, 4), &dev).unwrap()).unwrap();
            let pos = Tensor::randn(0f64, 1.0, (2, 5, 4), &dev).unwrap();
            let mut vars = vec![x.clone()];
            vars.extend(vm.all_vars());
            check_gradients(&vars, || {
                layer.forward(x.as_tensor(), None, Some(&pos), false)
            });
        }
    }

    #[test]
    fn decoder_layer_gradients_match_finite_differences() {
        for pre in [false, true] {
            let dev = Device::Cpu;
            let vm = candle_nn::VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F64, &dev);
            let layer = TransformerDecoderLayer::new(&cfg(pre), &DropoutRng::new(1), vb).unwrap();
            randomise(&vm);
            let t = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 3, 4), &dev).unwrap()).unwrap();
            let m = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 5, 4), &dev).unwrap()).unwrap();
            let pos = Tensor::randn(0f64, 1.0, (2, 5, 4), &dev).unwrap();
            let qpos =
                Var::from_tensor(&Tensor::randn(0f64, 1.0, (1, 3, 4), &dev).unwrap()).unwrap();
            let mut vars = vec![t.clone(), m.clone(), qpos.clone()];
            vars.extend(vm.all_vars());
            check_gradients(&vars, || {
                let mask = Tensor::new(&[[0f64, 0., 0., 0., 1.], [0., 0., 0., 0., 0.]], &dev)?;
                layer.forward(
                    t.as_tensor(),
                    m.as_tensor(),
                    Some(&mask),
                    Some(&pos),
                    Some(qpos.as_tensor()),
                    false,
                )
            });
        }
    }

    #[test]
    fn transformer_returns_every_decoder_layer_and_is_deterministic_in_training() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let rng = DropoutRng::new(3);
        let tr = Transformer::new(&cfg(false), &rng, vb).unwrap();
        let src = Tensor::randn(0f32, 1.0, (2, 4, 2, 3), &dev).unwrap();
        let pos = Tensor::randn(0f32, 1.0, (2, 4, 2, 3), &dev).unwrap();
        let query = Tensor::randn(0f32, 1.0, (3, 4), &dev).unwrap();
        let out = tr.forward(&src, None, &query, &pos, false).unwrap();
        assert_eq!(out.hs.len(), 2);
        assert_eq!(out.hs[1].dims(), &[2, 3, 4]);
        assert_eq!(out.memory.dims(), &[2, 6, 4]);
        let eval_again = tr.forward(&src, None, &query, &pos, false).unwrap();
        let same = |a: &Tensor, b: &Tensor| {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert_eq!(same(&out.hs[1], &eval_again.hs[1]), 0.0);
        rng.reseed(11).unwrap();
        let t1 = tr.forward(&src, None, &query, &pos, true).unwrap();
        rng.reseed(11).unwrap();
        let t2 = tr.forward(&src, None, &query, &pos, true).unwrap();
        assert_eq!(same(&t1.hs[1], &t2.hs[1]), 0.0);
        assert!(
            same(&t1.hs[1], &out.hs[1]) > 1e-4,
            "dropout must change training outputs"
        );
    }
}
