//! The network's configuration and its two presets.

use linedet3d::backbone::{BackboneConfig, ResNetKind};
use serde::{Deserialize, Serialize};

use crate::error::{CnnError, Result};

/// The 2022 baseline's LeakyReLU slope (`torch.nn.LeakyReLU()`'s default).
pub const LEAKY_RELU_SLOPE: f64 = 0.01;

/// Configuration of [`crate::model::CnnNet`].
///
/// The network is the 2022 baseline's: a ResNet truncated after `num_stages` residual stages
/// (`children()[:-3]` of torchvision's ResNet-18 keeps the stem and `layer1`..`layer3`), a
/// global average pool over height and width, and three heads
/// `Linear(C, h0) - LeakyReLU - Linear(h0, h1) - LeakyReLU - Linear(h1, 3)` for the bin's z
/// axis, its y axis and its translation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CnnConfig {
    /// Backbone topology (the baseline's default: ResNet-18).
    pub backbone: ResNetKind,
    /// Channels of the stem and of `layer1` (64 = torchvision's ResNet).
    pub backbone_width: usize,
    /// Residual stages kept (3 = the baseline's `children()[:-3]`).
    pub num_stages: usize,
    /// Hidden widths of every head (128, 64 in the baseline).
    pub head_hidden: [usize; 2],
    /// Negative slope of the heads' LeakyReLU.
    pub leaky_slope: f64,
    /// Network input width, px (scans are resized to it, aspect kept, zero padding).
    pub input_width: usize,
    /// Network input height, px.
    pub input_height: usize,
}

impl CnnConfig {
    /// The baseline at full width: ResNet-18 (64 .. 256 channels) to `layer3`, heads 128/64,
    /// on the project's scan size 516 x 386 (width x height), which is also the LeTR paper
    /// preset's input (the 2022 code defaults to 256 x 256 and its README trains at
    /// 1032 x 772, half its scanner's 2064 x 1544; here the scans are 516 x 386, so the
    /// network sees every pixel without upsampling).
    pub fn paper() -> Self {
        Self {
            backbone: ResNetKind::ResNet18,
            backbone_width: 64,
            num_stages: 3,
            head_hidden: [128, 64],
            leaky_slope: LEAKY_RELU_SLOPE,
            input_width: 516,
            input_height: 386,
        }
    }

    /// The CPU preset: the same network at the LeTR CPU preset's input (128 x 96, width x
    /// height) and backbone widths (16/32/64, three stages), so both methods see the same
    /// data through the same backbone on this machine.
    pub fn cpu() -> Self {
        Self {
            backbone_width: 16,
            input_width: 128,
            input_height: 96,
            ..Self::paper()
        }
    }

    /// The smallest network of the CPU preset's shape, for tests and smoke runs: width 4, two
    /// stages, heads 8 / 4, 32 x 24 input.
    pub fn tiny() -> Self {
        Self {
            backbone_width: 4,
            num_stages: 2,
            head_hidden: [8, 4],
            input_width: 32,
            input_height: 24,
            ..Self::cpu()
        }
    }

    /// The backbone's configuration: every stage trained (there are no pretrained weights at
    /// these widths), batch norm frozen at its initial identity statistics.
    pub fn backbone_config(&self) -> BackboneConfig {
        BackboneConfig {
            norm: linedet3d::backbone::BackboneNorm::Frozen,
            kind: self.backbone,
            base_width: self.backbone_width,
            num_stages: self.num_stages,
            train_from_stage: 0,
        }
    }

    /// Channels of the pooled feature vector (the heads' input): `C` of the last stage.
    pub fn feature_channels(&self) -> usize {
        self.backbone_config()
            .stage_channels()
            .last()
            .copied()
            .unwrap_or(0)
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        self.backbone_config()
            .validate()
            .map_err(|e| CnnError::Config(e.to_string()))?;
        if self.head_hidden.contains(&0) {
            return Err(CnnError::Config(format!(
                "head_hidden must be positive, got {:?}",
                self.head_hidden
            )));
        }
        if !(self.leaky_slope.is_finite() && self.leaky_slope >= 0.0) {
            return Err(CnnError::Config(format!(
                "leaky_slope must be finite and >= 0, got {}",
                self.leaky_slope
            )));
        }
        // The stem halves twice and each stage after the first once more: below 2 px per
        // side the last feature map is empty.
        let stride = self
            .backbone_config()
            .stage_strides()
            .last()
            .copied()
            .unwrap_or(1);
        if self.input_width < stride || self.input_height < stride {
            return Err(CnnError::Config(format!(
                "input {}x{} is smaller than the backbone's stride {stride}",
                self.input_width, self.input_height
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for cfg in [CnnConfig::paper(), CnnConfig::cpu()] {
            cfg.validate().unwrap();
            let text = serde_json::to_string(&cfg).unwrap();
            let back: CnnConfig = serde_json::from_str(&text).unwrap();
            assert_eq!(back, cfg);
        }
        assert_eq!(CnnConfig::paper().feature_channels(), 256);
        assert_eq!(CnnConfig::cpu().feature_channels(), 64);
        let letr = linedet3d::LetrConfig::cpu();
        let cpu = CnnConfig::cpu();
        assert_eq!(
            (
                cpu.input_width,
                cpu.input_height,
                cpu.backbone_width,
                cpu.num_stages
            ),
            (
                letr.input_width,
                letr.input_height,
                letr.backbone_width,
                letr.num_stages
            )
        );
    }

    #[test]
    fn bad_values_are_rejected() {
        let mut c = CnnConfig::cpu();
        c.num_stages = 5;
        assert!(c.validate().is_err());
        let mut c = CnnConfig::cpu();
        c.head_hidden = [0, 64];
        assert!(c.validate().is_err());
        let mut c = CnnConfig::cpu();
        c.input_width = 8;
        assert!(c.validate().is_err());
    }
}
