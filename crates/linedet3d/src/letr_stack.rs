//! The fine model (the reference's `LETRstack`, stage 2): the coarse model under `letr.`;
//! features of backbone stage `layer2_num` -> its own 1x1 projection -> its own transformer,
//! whose decoder starts from a zero target and takes the coarse decoder's last output
//! (decoder norm applied) as its per-sample query positional embedding -> its own heads.
//!
//! With `layer1_frozen` the coarse model (backbone included) gets no gradient: it runs
//! detached, so a backward pass stops at the fine stage.

use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::config::LetrConfig;
use crate::error::{LinedetError, Result};
use crate::letr::{token_context, Heads, ImageMask, InputProjection, Letr, LetrOutput};
use crate::nn::DropoutRng;
use crate::transformer::{Transformer, TransformerConfig};

/// The fine transformer's sizes.
pub fn fine_transformer_config(cfg: &LetrConfig) -> TransformerConfig {
    TransformerConfig {
        d_model: cfg.second_hidden_dim,
        nhead: cfg.second_nheads,
        num_encoder_layers: cfg.second_enc_layers,
        num_decoder_layers: cfg.second_dec_layers,
        dim_feedforward: cfg.second_dim_feedforward,
        dropout: cfg.second_dropout,
        normalize_before: cfg.second_pre_norm,
    }
}

/// The fine model (`LETRstack`).
#[derive(Debug, Clone)]
pub struct LetrStack {
    letr: Letr,
    input_proj: InputProjection,
    transformer: Transformer,
    heads: Heads,
    layer2_num: usize,
    layer1_frozen: bool,
}

impl LetrStack {
    /// Builds the model under `vb` (the coarse model under `letr.`); dropout draws from `rng`.
    pub fn new(cfg: &LetrConfig, rng: &DropoutRng, vb: VarBuilder) -> Result<Self> {
        cfg.validate(2)?;
        let letr = Letr::new(cfg, rng, vb.pp("letr"))?;
        let channels = letr.backbone.stage_channels();
        let c = *channels.get(cfg.layer2_num).ok_or_else(|| {
            LinedetError::Config(format!("layer2_num {} out of range", cfg.layer2_num))
        })?;
        // As the reference: projection and heads sized by the coarse width (validated equal).
        let d = cfg.hidden_dim;
        Ok(Self {
            letr,
            input_proj: InputProjection::new(c, d, vb.pp("input_proj"))?,
            transformer: Transformer::new(
                &fine_transformer_config(cfg),
                rng,
                vb.pp("transformer"),
            )?,
            heads: Heads::new(d, cfg.aux_loss, &vb)?,
            layer2_num: cfg.layer2_num,
            layer1_frozen: cfg.layer1_frozen,
        })
    }

    /// The coarse model inside.
    pub fn coarse(&self) -> &Letr {
        &self.letr
    }

    /// Runs both stages on `x` `[B, 3, H, W]`; the predictions are the fine stage's.
    /// `train` turns dropout on (in both stages, as PyTorch's `model.train()`) and records
    /// the graph of everything not frozen.
    pub fn forward(&self, x: &Tensor, mask: Option<&ImageMask>, train: bool) -> Result<LetrOutput> {
        let track_coarse = train && !self.layer1_frozen;
        let features = self.letr.features(x, track_coarse)?;
        let hs1 = self.letr.decode(&features, mask, train)?;
        let query_pos = hs1
            .last()
            .ok_or_else(|| LinedetError::Input("coarse decoder produced no output".into()))?;
        let query_pos = if track_coarse {
            query_pos.clone()
        } else {
            query_pos.detach()
        };
        let f = features.get(self.layer2_num).ok_or_else(|| {
            LinedetError::Input(format!("backbone returned no stage {}", self.layer2_num))
        })?;
        let (b, _, h, w) = f.dims4()?;
        let ctx = token_context(&self.letr.position, mask, (b, h, w), f.device())?;
        let src = self.input_proj.forward_tokens(f)?;
        let out = self.transformer.forward_tokens(
            &src,
            ctx.mask.as_ref(),
            &query_pos,
            &ctx.pos,
            train,
        )?;
        self.heads.forward(&out.hs)
    }
}
