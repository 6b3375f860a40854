//! Network configuration under the reference implementation's argument names.
//!
//! The JSON form uses the names of LETR3D's `args.py` (`backbone`, `hidden_dim`, `nheads`,
//! `enc_layers`, ...). Keys the network does not use (`lr`, `epochs`, ...) are ignored and
//! missing keys take the reference's defaults, so a configuration written for the reference
//! parses unchanged. Two fields are this crate's own: `backbone_width` (channels of the stem;
//! 64 is the standard ResNet) and `num_stages` (residual stages kept; 4 is the standard ResNet).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::backbone::{BackboneNorm, ResNetKind};
use crate::error::{LinedetError, Result};

/// Configuration of the coarse (`LETR`) and fine (`LETRstack`) models.
///
/// Field names and defaults follow the reference's `args.py`; `second_*` fields configure the
/// fine stage's transformer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LetrConfig {
    /// Backbone name: `resnet18`, `resnet34` or `resnet50`.
    pub backbone: String,
    /// Stem width of the backbone in channels (64 = the standard torchvision ResNet).
    pub backbone_width: usize,
    /// Residual stages kept in the backbone, 1 to 4 (4 = the standard ResNet).
    pub num_stages: usize,
    /// Learning rate of the backbone; 0 freezes the whole backbone (as the reference).
    pub lr_backbone: f64,
    /// First trained backbone stage (0 = stem, 1 = `layer1`, ...), this crate's own field.
    /// `None` follows the reference: stages from `layer2` train when `lr_backbone > 0` (the
    /// stem and `layer1` stay as pretrained), none otherwise. A backbone trained from scratch
    /// needs `Some(0)`.
    pub backbone_train_from_stage: Option<usize>,
    /// The backbone's batch norms, this crate's own field: `frozen` (DETR's frozen batch norm,
    /// for pretrained checkpoints; the default) or `batch` (trainable, batch statistics in
    /// training and calibrated running statistics in inference, for a backbone trained from
    /// scratch). Key names are the same either way.
    pub backbone_norm: BackboneNorm,
    /// Dilation in the last stage (DC5); not supported, must be false.
    pub dilation: bool,
    /// Positional encoding; only `sine` is supported.
    pub position_embedding: String,
    /// Backbone stage (0-based: 0 = `layer1`) whose features feed the coarse transformer.
    pub layer1_num: usize,
    /// Backbone stage (0-based) whose features feed the fine transformer.
    pub layer2_num: usize,
    /// Freeze the coarse model (backbone included) while training the fine stage.
    pub layer1_frozen: bool,
    /// Encoder layers of the coarse transformer.
    pub enc_layers: usize,
    /// Decoder layers of the coarse transformer.
    pub dec_layers: usize,
    /// Hidden size of the feed-forward blocks of the coarse transformer.
    pub dim_feedforward: usize,
    /// Model width of the coarse transformer.
    pub hidden_dim: usize,
    /// Dropout probability of the coarse transformer (training only).
    pub dropout: f64,
    /// Attention heads of the coarse transformer.
    pub nheads: usize,
    /// Number of line queries.
    pub num_queries: usize,
    /// Pre-norm transformer layers (the reference's default is post-norm).
    pub pre_norm: bool,
    /// Encoder layers of the fine transformer.
    pub second_enc_layers: usize,
    /// Decoder layers of the fine transformer.
    pub second_dec_layers: usize,
    /// Hidden size of the feed-forward blocks of the fine transformer.
    pub second_dim_feedforward: usize,
    /// Model width of the fine transformer (must equal `hidden_dim`, as in the reference).
    pub second_hidden_dim: usize,
    /// Dropout probability of the fine transformer (training only).
    pub second_dropout: f64,
    /// Attention heads of the fine transformer.
    pub second_nheads: usize,
    /// Pre-norm layers in the fine transformer.
    pub second_pre_norm: bool,
    /// Auxiliary outputs of every decoder layer (used by the losses).
    pub aux_loss: bool,
    /// Input height in pixels (the reference's `bins_input_height`).
    #[serde(alias = "bins_input_height")]
    pub input_height: usize,
    /// Input width in pixels (the reference's `bins_input_width`).
    #[serde(alias = "bins_input_width")]
    pub input_width: usize,
}

impl Default for LetrConfig {
    /// The reference's `args.py` defaults.
    fn default() -> Self {
        Self {
            backbone: "resnet50".to_string(),
            backbone_width: 64,
            num_stages: 4,
            lr_backbone: 1e-5,
            backbone_train_from_stage: None,
            backbone_norm: BackboneNorm::Frozen,
            dilation: false,
            position_embedding: "sine".to_string(),
            layer1_num: 3,
            layer2_num: 2,
            layer1_frozen: false,
            enc_layers: 6,
            dec_layers: 6,
            dim_feedforward: 2048,
            hidden_dim: 256,
            dropout: 0.1,
            nheads: 8,
            num_queries: 1000,
            pre_norm: false,
            second_enc_layers: 6,
            second_dec_layers: 6,
            second_dim_feedforward: 2048,
            second_hidden_dim: 256,
            second_dropout: 0.1,
            second_nheads: 8,
            second_pre_norm: false,
            aux_loss: true,
            input_height: 256,
            input_width: 256,
        }
    }
}

impl LetrConfig {
    /// The paper's network: ResNet-50, d = 256, 8 heads, 6 + 6 layers, FFN 2048, 4 queries,
    /// 516 x 386 (width x height) input; coarse features from `layer4`, fine from `layer3`.
    pub fn paper() -> Self {
        Self {
            num_queries: 4,
            input_height: 386,
            input_width: 516,
            ..Self::default()
        }
    }

    /// The CPU preset: 96 x 128 (height x width) input, BasicBlock ResNet (ResNet-18 topology)
    /// of widths 16/32/64 with the fourth stage dropped (stride 16, 6 x 8 tokens), d = 64,
    /// 2 + 2 layers, FFN 256, 4 heads, 4 queries; the fine stage reads `layer2` (stride 8).
    /// The backbone trains from the stem on (`backbone_train_from_stage: Some(0)`), since
    /// there is no pretrained network of this width, with trainable batch norms
    /// (`backbone_norm: batch`; a frozen batch norm left at identity is no normalisation).
    /// `docs/presets.md` records the measurements that chose it.
    pub fn cpu() -> Self {
        Self {
            backbone_train_from_stage: Some(0),
            backbone_norm: BackboneNorm::Batch,
            backbone: "resnet18".to_string(),
            backbone_width: 16,
            num_stages: 3,
            layer1_num: 2,
            layer2_num: 1,
            enc_layers: 2,
            dec_layers: 2,
            dim_feedforward: 256,
            hidden_dim: 64,
            nheads: 4,
            num_queries: 4,
            second_enc_layers: 2,
            second_dec_layers: 2,
            second_dim_feedforward: 256,
            second_hidden_dim: 64,
            second_nheads: 4,
            input_height: 96,
            input_width: 128,
            ..Self::default()
        }
    }

    /// Parses a JSON object; unknown keys are ignored, missing keys take the defaults.
    pub fn from_json_str(text: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| LinedetError::Config(format!("invalid JSON: {e}")))
    }

    /// Reads a JSON configuration file (see [`LetrConfig::from_json_str`]).
    pub fn from_json_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| LinedetError::Io {
            path: path.display().to_string(),
            source: e,
        })?;
        serde_json::from_str(&text)
            .map_err(|e| LinedetError::Config(format!("{}: invalid JSON: {e}", path.display())))
    }

    /// The backbone architecture named by `backbone`.
    pub fn resnet_kind(&self) -> Result<ResNetKind> {
        match self.backbone.as_str() {
            "resnet18" => Ok(ResNetKind::ResNet18),
            "resnet34" => Ok(ResNetKind::ResNet34),
            "resnet50" => Ok(ResNetKind::ResNet50),
            other => Err(LinedetError::Config(format!(
                "backbone `{other}` is not supported (resnet18, resnet34, resnet50)"
            ))),
        }
    }

    /// Checks the settings the coarse model (`stage` 1) or the fine model (`stage` 2) needs.
    pub fn validate(&self, stage: u8) -> Result<()> {
        let bad = |msg: String| Err(LinedetError::Config(msg));
        self.resnet_kind()?;
        if !(1..=2).contains(&stage) {
            return bad(format!("stage must be 1 or 2, got {stage}"));
        }
        if self.dilation {
            return bad("dilation (DC5) is not supported".into());
        }
        if self.position_embedding != "sine" {
            return bad(format!(
                "position_embedding `{}` is not supported (only `sine`)",
                self.position_embedding
            ));
        }
        if !(1..=4).contains(&self.num_stages) {
            return bad(format!("num_stages must be 1..=4, got {}", self.num_stages));
        }
        if self.backbone_width == 0 {
            return bad("backbone_width must be positive".into());
        }
        if self.layer1_num >= self.num_stages {
            return bad(format!(
                "layer1_num {} needs a backbone stage that exists (num_stages {})",
                self.layer1_num, self.num_stages
            ));
        }
        check_transformer(
            "",
            self.hidden_dim,
            self.nheads,
            self.dec_layers,
            self.dropout,
        )?;
        if self.num_queries == 0 {
            return bad("num_queries must be positive".into());
        }
        // Bounds on every size a card gives, checked before anything is allocated: a hostile
        // or mistyped card must be an error, not an allocation of terabytes.
        let area = self.input_width.saturating_mul(self.input_height);
        if area > MAX_INPUT_PIXELS {
            return bad(format!(
                "input {} x {} is {area} px, more than the {MAX_INPUT_PIXELS} px a network input may have",
                self.input_width, self.input_height
            ));
        }
        for (name, v, lo, hi) in [
            (
                "input_width",
                self.input_width,
                MIN_INPUT_SIDE,
                MAX_INPUT_SIDE,
            ),
            (
                "input_height",
                self.input_height,
                MIN_INPUT_SIDE,
                MAX_INPUT_SIDE,
            ),
            ("hidden_dim", self.hidden_dim, 2, MAX_WIDTH),
            ("second_hidden_dim", self.second_hidden_dim, 2, MAX_WIDTH),
            ("dim_feedforward", self.dim_feedforward, 1, MAX_FEEDFORWARD),
            (
                "second_dim_feedforward",
                self.second_dim_feedforward,
                1,
                MAX_FEEDFORWARD,
            ),
            ("backbone_width", self.backbone_width, 1, MAX_WIDTH),
            ("enc_layers", self.enc_layers, 1, MAX_LAYERS),
            ("dec_layers", self.dec_layers, 1, MAX_LAYERS),
            ("second_enc_layers", self.second_enc_layers, 1, MAX_LAYERS),
            ("second_dec_layers", self.second_dec_layers, 1, MAX_LAYERS),
            ("num_queries", self.num_queries, 1, MAX_QUERIES),
        ] {
            if !(lo..=hi).contains(&v) {
                return bad(format!("{name} must be within {lo}..={hi}, got {v}"));
            }
        }
        if stage == 2 {
            if self.layer2_num >= self.num_stages {
                return bad(format!(
                    "layer2_num {} needs a backbone stage that exists (num_stages {})",
                    self.layer2_num, self.num_stages
                ));
            }
            if self.second_hidden_dim != self.hidden_dim {
                return bad(format!(
                    "second_hidden_dim {} must equal hidden_dim {}: the fine stage's projection, \
                     heads and query embedding are sized by the coarse model's width",
                    self.second_hidden_dim, self.hidden_dim
                ));
            }
            check_transformer(
                "second_",
                self.second_hidden_dim,
                self.second_nheads,
                self.second_dec_layers,
                self.second_dropout,
            )?;
        }
        Ok(())
    }
}

/// Smallest network input side (px): the backbone's downsampling must leave cells to attend over.
pub const MIN_INPUT_SIDE: usize = 16;
/// Largest network input side (px): the published scans' full resolution.
pub const MAX_INPUT_SIDE: usize = 2064;
/// Largest network input area (px): 1 Mpx, five times the paper's 516 x 386. The activations
/// of the backbone's first layers grow with the area (at 2048 x 1536 one buffer alone is
/// 2.4 GB), so a card asking for more is refused before anything is allocated.
pub const MAX_INPUT_PIXELS: usize = 1 << 20;
/// Largest transformer or backbone width.
pub const MAX_WIDTH: usize = 4096;
/// Largest feed-forward width.
pub const MAX_FEEDFORWARD: usize = 16_384;
/// Most encoder or decoder layers.
pub const MAX_LAYERS: usize = 24;
/// Most queries.
pub const MAX_QUERIES: usize = 1000;

fn check_transformer(prefix: &str, d: usize, heads: usize, dec: usize, p: f64) -> Result<()> {
    if d == 0 || d % 2 != 0 {
        return Err(LinedetError::Config(format!(
            "{prefix}hidden_dim must be positive and even (sine encoding uses d/2 per axis), got {d}"
        )));
    }
    if heads == 0 || d % heads != 0 {
        return Err(LinedetError::Config(format!(
            "{prefix}hidden_dim {d} must be divisible by {prefix}nheads {heads}"
        )));
    }
    if dec == 0 {
        return Err(LinedetError::Config(format!(
            "{prefix}dec_layers must be at least 1"
        )));
    }
    if !(0.0..1.0).contains(&p) {
        return Err(LinedetError::Config(format!(
            "{prefix}dropout must be in [0, 1), got {p}"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_keys_take_reference_defaults_and_unknown_are_ignored() {
        let cfg =
            LetrConfig::from_json_str(r#"{"hidden_dim": 64, "lr": 0.001, "epochs": 3}"#).unwrap();
        assert_eq!(cfg.hidden_dim, 64);
        assert_eq!(cfg.num_queries, 1000);
        assert_eq!(cfg.layer1_num, 3);
        assert_eq!(cfg.layer2_num, 2);
        assert_eq!(cfg.backbone, "resnet50");
        assert!(!cfg.pre_norm);
    }

    #[test]
    fn reference_input_size_names_are_accepted() {
        let cfg =
            LetrConfig::from_json_str(r#"{"bins_input_width": 516, "bins_input_height": 386}"#)
                .unwrap();
        assert_eq!((cfg.input_height, cfg.input_width), (386, 516));
    }

    #[test]
    fn presets_validate_and_round_trip() {
        for cfg in [LetrConfig::paper(), LetrConfig::cpu()] {
            cfg.validate(1).unwrap();
            cfg.validate(2).unwrap();
            let text = serde_json::to_string(&cfg).unwrap();
            assert_eq!(LetrConfig::from_json_str(&text).unwrap(), cfg);
        }
    }

    #[test]
    fn invalid_settings_are_rejected() {
        let mut cfg = LetrConfig::cpu();
        cfg.nheads = 5;
        assert!(cfg.validate(1).is_err());
        let mut cfg = LetrConfig::cpu();
        cfg.layer1_num = 3;
        assert!(cfg.validate(1).is_err());
        let mut cfg = LetrConfig::cpu();
        cfg.second_hidden_dim = 32;
        assert!(cfg.validate(1).is_ok());
        assert!(cfg.validate(2).is_err());
        let mut cfg = LetrConfig::cpu();
        cfg.backbone = "vgg16".into();
        assert!(cfg.validate(1).is_err());
        assert!(LetrConfig::from_json_str("[1, 2]").is_err());
    }
}
