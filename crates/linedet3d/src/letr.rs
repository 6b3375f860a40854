//! The coarse model (the reference's `LETR`, stage 1): backbone features of stage
//! `layer1_num` -> 1x1 projection -> transformer with learned queries -> a linear layer to two
//! logits (line, no-line) and a 3-layer MLP to six numbers (two 3D endpoints in normalised
//! coordinates, no sigmoid), for every decoder layer.
//!
//! Keys: `backbone.0.body.*`, `input_proj.{weight,bias}`, `transformer.*`,
//! `query_embed.weight`, `class_embed.{weight,bias}`, `lines_embed.layers.{0,1,2}.*`.

use candle_core::{Device, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::backbone::{Backbone, BackboneConfig};
use crate::config::LetrConfig;
use crate::error::{LinedetError, Result};
use crate::nn::{linear, DropoutRng, Linear, Mlp};
use crate::position::{resize_mask, PositionEmbeddingSine};
use crate::transformer::{Transformer, TransformerConfig};

/// Numbers per predicted segment: two 3D endpoints.
pub const LINE_VALUES: usize = 6;
/// Logits per query: line, no-line (the last class is "no object", as DETR).
pub const NUM_CLASS_LOGITS: usize = 2;

/// One decoder layer's predictions.
#[derive(Debug, Clone)]
pub struct LinePredictions {
    /// Class logits `[B, Q, 2]` (index 0 line, 1 no-line).
    pub pred_logits: Tensor,
    /// Segments `[B, Q, 6]`: `(x0, y0, z0, x1, y1, z1)` in normalised coordinates.
    pub pred_lines: Tensor,
}

/// Network output: the last decoder layer's predictions and, when `aux_loss` is set, those of
/// the earlier layers (first to second-to-last), as the reference's `aux_outputs`.
#[derive(Debug, Clone)]
pub struct LetrOutput {
    /// Class logits of the last decoder layer `[B, Q, 2]`.
    pub pred_logits: Tensor,
    /// Segments of the last decoder layer `[B, Q, 6]`.
    pub pred_lines: Tensor,
    /// Earlier decoder layers' predictions, first layer first.
    pub aux: Vec<LinePredictions>,
}

impl LetrOutput {
    /// The output with every tensor detached from the autograd graph.
    pub fn detach(&self) -> Self {
        Self {
            pred_logits: self.pred_logits.detach(),
            pred_lines: self.pred_lines.detach(),
            aux: self
                .aux
                .iter()
                .map(|p| LinePredictions {
                    pred_logits: p.pred_logits.detach(),
                    pred_lines: p.pred_lines.detach(),
                })
                .collect(),
        }
    }
}

/// The padding mask of a batch of images (true = padded pixel), `batch` row-major
/// `height x width` slices. Inputs without batch padding need none.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageMask {
    /// Images.
    pub batch: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// `batch * height * width` flags, true where the pixel is padding.
    pub padded: Vec<bool>,
}

/// Positional encoding and key-padding mask of one feature map.
pub(crate) struct TokenContext {
    /// Encoding as tokens `[B, h*w, d]`.
    pub pos: Tensor,
    /// `[B, h*w]` (1 = padded), `None` without padding.
    pub mask: Option<Tensor>,
}

pub(crate) fn token_context(
    position: &PositionEmbeddingSine,
    mask: Option<&ImageMask>,
    (b, h, w): (usize, usize, usize),
    device: &Device,
) -> Result<TokenContext> {
    let (pos, key_mask) = match mask {
        None => (position.encode_unpadded(b, h, w, device)?, None),
        Some(m) => {
            if m.batch != b {
                return Err(LinedetError::Input(format!(
                    "padding mask covers {} images, the batch has {b}",
                    m.batch
                )));
            }
            let small = resize_mask(&m.padded, m.batch, (m.height, m.width), (h, w))?;
            let pos = position.encode(&small, b, h, w, device)?;
            let flags: Vec<f32> = small.iter().map(|&p| if p { 1.0 } else { 0.0 }).collect();
            (pos, Some(Tensor::from_vec(flags, (b, h * w), device)?))
        }
    };
    let d = pos.dim(1)?;
    let pos = pos.reshape((b, d, h * w))?.transpose(1, 2)?.contiguous()?;
    Ok(TokenContext {
        pos,
        mask: key_mask,
    })
}

/// The 1x1 convolution `input_proj` (`weight` `[d, C, 1, 1]`, `bias` `[d]`), applied as a
/// matrix product straight into token layout.
#[derive(Debug, Clone)]
pub struct InputProjection {
    weight: Tensor,
    bias: Tensor,
}

impl InputProjection {
    /// `in_channels -> d` under `vb`, PyTorch's default `Conv2d` initialisation.
    pub fn new(in_channels: usize, d: usize, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / (in_channels as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        Ok(Self {
            weight: vb.get_with_hints((d, in_channels, 1, 1), "weight", init)?,
            bias: vb.get_with_hints(d, "bias", init)?,
        })
    }

    /// Features `[B, C, H, W]` -> tokens `[B, H*W, d]`.
    pub fn forward_tokens(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let d = self.weight.dim(0)?;
        let tokens = x.reshape((b, c, h * w))?.transpose(1, 2)?;
        linear(&tokens, &self.weight.reshape((d, c))?, Some(&self.bias))
    }
}

/// Class and segment heads applied to every decoder layer.
#[derive(Debug, Clone)]
pub(crate) struct Heads {
    class_embed: Linear,
    lines_embed: Mlp,
    aux_loss: bool,
}

impl Heads {
    pub(crate) fn new(d: usize, aux_loss: bool, vb: &VarBuilder) -> Result<Self> {
        Ok(Self {
            class_embed: Linear::new(d, NUM_CLASS_LOGITS, vb.pp("class_embed"))?,
            lines_embed: Mlp::new(d, d, LINE_VALUES, 3, vb.pp("lines_embed"))?,
            aux_loss,
        })
    }

    /// Decoder outputs (each `[B, Q, d]`, first layer first) -> predictions.
    pub(crate) fn forward(&self, hs: &[Tensor]) -> Result<LetrOutput> {
        let used: &[Tensor] = if self.aux_loss {
            hs
        } else {
            hs.last().map(std::slice::from_ref).unwrap_or(&[])
        };
        if used.is_empty() {
            return Err(LinedetError::Input("decoder produced no output".into()));
        }
        let stacked = Tensor::stack(used, 0)?; // [L, B, Q, d]
        let logits = self.class_embed.forward(&stacked)?;
        let lines = self.lines_embed.forward(&stacked)?;
        let n = used.len();
        let mut aux = Vec::with_capacity(n - 1);
        for i in 0..n - 1 {
            aux.push(LinePredictions {
                pred_logits: logits.get(i)?,
                pred_lines: lines.get(i)?,
            });
        }
        Ok(LetrOutput {
            pred_logits: logits.get(n - 1)?,
            pred_lines: lines.get(n - 1)?,
            aux,
        })
    }
}

/// The backbone configuration the network configuration asks for.
pub fn backbone_config(cfg: &LetrConfig) -> Result<BackboneConfig> {
    Ok(BackboneConfig {
        kind: cfg.resnet_kind()?,
        base_width: cfg.backbone_width,
        num_stages: cfg.num_stages,
        // The reference trains layer2..layer4 when lr_backbone > 0 and nothing otherwise.
        train_from_stage: match cfg.backbone_train_from_stage {
            Some(s) => s,
            None if cfg.lr_backbone > 0.0 => 2,
            None => cfg.num_stages + 1,
        },
        norm: cfg.backbone_norm,
    })
}

/// The coarse transformer's sizes.
pub fn coarse_transformer_config(cfg: &LetrConfig) -> TransformerConfig {
    TransformerConfig {
        d_model: cfg.hidden_dim,
        nhead: cfg.nheads,
        num_encoder_layers: cfg.enc_layers,
        num_decoder_layers: cfg.dec_layers,
        dim_feedforward: cfg.dim_feedforward,
        dropout: cfg.dropout,
        normalize_before: cfg.pre_norm,
    }
}

/// The coarse model (`LETR`).
#[derive(Debug, Clone)]
pub struct Letr {
    pub(crate) backbone: Backbone,
    input_proj: InputProjection,
    transformer: Transformer,
    query_embed: Tensor,
    heads: Heads,
    pub(crate) position: PositionEmbeddingSine,
    layer1_num: usize,
}

impl Letr {
    /// Builds the model under `vb` (root of the state dict); dropout draws from `rng`.
    pub fn new(cfg: &LetrConfig, rng: &DropoutRng, vb: VarBuilder) -> Result<Self> {
        cfg.validate(1)?;
        let backbone = Backbone::new(&backbone_config(cfg)?, vb.pp("backbone").pp("0").pp("body"))?;
        let channels = backbone.stage_channels();
        let c = *channels.get(cfg.layer1_num).ok_or_else(|| {
            LinedetError::Config(format!("layer1_num {} out of range", cfg.layer1_num))
        })?;
        let d = cfg.hidden_dim;
        Ok(Self {
            backbone,
            input_proj: InputProjection::new(c, d, vb.pp("input_proj"))?,
            transformer: Transformer::new(
                &coarse_transformer_config(cfg),
                rng,
                vb.pp("transformer"),
            )?,
            query_embed: vb.get_with_hints(
                (cfg.num_queries, d),
                "query_embed.weight",
                Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )?,
            heads: Heads::new(d, cfg.aux_loss, &vb)?,
            position: PositionEmbeddingSine::new(d),
            layer1_num: cfg.layer1_num,
        })
    }

    /// Backbone features, one per stage: with the autograd graph when `track` is set, else
    /// detached.
    pub(crate) fn features(&self, x: &Tensor, track: bool) -> Result<Vec<Tensor>> {
        if track {
            Ok(self.backbone.forward(x)?)
        } else {
            Ok(self.backbone.forward_inference(x)?)
        }
    }

    /// Decoder outputs (each `[B, Q, d]`, decoder norm applied) from backbone features.
    pub(crate) fn decode(
        &self,
        features: &[Tensor],
        mask: Option<&ImageMask>,
        train: bool,
    ) -> Result<Vec<Tensor>> {
        let f = features.get(self.layer1_num).ok_or_else(|| {
            LinedetError::Input(format!("backbone returned no stage {}", self.layer1_num))
        })?;
        let (b, _, h, w) = f.dims4()?;
        let ctx = token_context(&self.position, mask, (b, h, w), f.device())?;
        let src = self.input_proj.forward_tokens(f)?;
        let out = self.transformer.forward_tokens(
            &src,
            ctx.mask.as_ref(),
            &self.query_embed,
            &ctx.pos,
            train,
        )?;
        Ok(out.hs)
    }

    /// Runs the model on `x` `[B, 3, H, W]` (normalised scan). `train` turns dropout on and
    /// records the backbone's graph; otherwise the backbone runs detached.
    pub fn forward(&self, x: &Tensor, mask: Option<&ImageMask>, train: bool) -> Result<LetrOutput> {
        let features = self.features(x, train)?;
        let hs = self.decode(&features, mask, train)?;
        self.heads.forward(&hs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::check_gradients;
    use candle_core::{DType, Var};
    use candle_nn::VarMap;

    #[test]
    fn heads_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &dev);
        let heads = Heads::new(4, true, &vb).unwrap();
        let hs: Vec<Var> = (0..2)
            .map(|_| Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 3, 4), &dev).unwrap()).unwrap())
            .collect();
        let mut vars = hs.clone();
        vars.extend(vm.all_vars());
        check_gradients(&vars, || {
            let ts: Vec<Tensor> = hs.iter().map(|v| v.as_tensor().clone()).collect();
            let out = heads.forward(&ts)?;
            let aux = &out.aux[0];
            Ok(Tensor::cat(
                &[
                    out.pred_logits.flatten_all()?,
                    out.pred_lines.flatten_all()?,
                    aux.pred_logits.flatten_all()?,
                    aux.pred_lines.flatten_all()?,
                ],
                0,
            )?)
        });
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        for key in [
            "class_embed.weight",
            "lines_embed.layers.2.bias",
            "lines_embed.layers.0.weight",
        ] {
            assert!(names.iter().any(|n| n == key), "missing {key} in {names:?}");
        }
    }
}
