//! The network: ResNet body to `layer3`, global average pool, three MLP heads.

use candle_core::{Tensor, D};
use candle_nn::{Init, VarBuilder};
use linedet3d::backbone::Backbone;

use crate::config::CnnConfig;
use crate::error::{CnnError, Result};
use crate::ops::leaky_relu;

/// Variable prefix of the backbone (torchvision key names below it: `conv1.weight`,
/// `layer1.0.conv1.weight`, ...).
pub const BACKBONE_PREFIX: &str = "backbone";
/// Variable prefixes of the three heads, as the 2022 baseline's attribute names.
pub const HEAD_NAMES: [&str; 3] = ["fc_z", "fc_y", "fc_t"];

/// A fully connected layer `y = x W^T + b`, PyTorch's default initialisation (weight and bias
/// uniform in `+-1/sqrt(in)`).
#[derive(Debug, Clone)]
struct Dense {
    /// `[out, in]`.
    weight: Tensor,
    /// `[out]`.
    bias: Tensor,
}

impl Dense {
    fn new(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        let b = 1.0 / (in_dim as f64).sqrt();
        let init = Init::Uniform { lo: -b, up: b };
        Ok(Self {
            weight: vb.get_with_hints((out_dim, in_dim), "weight", init)?,
            bias: vb.get_with_hints(out_dim, "bias", init)?,
        })
    }

    /// `[B, in]` -> `[B, out]`; `train == false` uses detached weights (no graph).
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (w, b) = if train {
            (self.weight.clone(), self.bias.clone())
        } else {
            (self.weight.detach(), self.bias.detach())
        };
        Ok(x.matmul(&w.t()?)?.broadcast_add(&b)?)
    }
}

/// One head: `Linear(C, h0) - LeakyReLU - Linear(h0, h1) - LeakyReLU - Linear(h1, 3)`, keys
/// `0`, `2`, `4` as the baseline's `torch.nn.Sequential`.
#[derive(Debug, Clone)]
struct Head {
    layers: [Dense; 3],
    slope: f64,
}

impl Head {
    fn new(cfg: &CnnConfig, vb: VarBuilder) -> Result<Self> {
        let c = cfg.feature_channels();
        let [h0, h1] = cfg.head_hidden;
        Ok(Self {
            layers: [
                Dense::new(c, h0, vb.pp("0"))?,
                Dense::new(h0, h1, vb.pp("2"))?,
                Dense::new(h1, 3, vb.pp("4"))?,
            ],
            slope: cfg.leaky_slope,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let [l0, l1, l2] = &self.layers;
        let h = leaky_relu(&l0.forward(x, train)?, self.slope)?;
        let h = leaky_relu(&l1.forward(&h, train)?, self.slope)?;
        l2.forward(&h, train)
    }
}

/// The three raw outputs of the network for a batch.
#[derive(Debug, Clone)]
pub struct CnnOutput {
    /// Predicted bin z axis in camera coordinates, not normalised, `[B, 3]`.
    pub z: Tensor,
    /// Predicted bin y axis in camera coordinates, not normalised, `[B, 3]`.
    pub y: Tensor,
    /// Predicted translation (bin origin in the camera frame) in normalised units
    /// (`(t_mm - mean_mm) / std_mm` per axis), `[B, 3]`.
    pub t: Tensor,
}

/// The 2022 baseline network (see [`CnnConfig`]).
#[derive(Debug, Clone)]
pub struct CnnNet {
    cfg: CnnConfig,
    backbone: Backbone,
    heads: [Head; 3],
}

impl CnnNet {
    /// Builds the network, taking or creating its variables under `vb` (`backbone.*`,
    /// `fc_z.*`, `fc_y.*`, `fc_t.*`).
    pub fn new(cfg: &CnnConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let backbone = Backbone::new(&cfg.backbone_config(), vb.pp(BACKBONE_PREFIX))?;
        let [z, y, t] = HEAD_NAMES;
        Ok(Self {
            cfg: *cfg,
            backbone,
            heads: [
                Head::new(cfg, vb.pp(z))?,
                Head::new(cfg, vb.pp(y))?,
                Head::new(cfg, vb.pp(t))?,
            ],
        })
    }

    /// The configuration.
    pub fn config(&self) -> &CnnConfig {
        &self.cfg
    }

    fn run(&self, x: &Tensor, train: bool) -> Result<CnnOutput> {
        let (_, c, h, w) = x.dims4()?;
        if c != 3 || h != self.cfg.input_height || w != self.cfg.input_width {
            return Err(CnnError::Input(format!(
                "expected input [B, 3, {}, {}], got {:?}",
                self.cfg.input_height,
                self.cfg.input_width,
                x.dims()
            )));
        }
        let maps = if train {
            self.backbone.forward(x)?
        } else {
            self.backbone.forward_inference(x)?
        };
        let last = maps
            .last()
            .ok_or_else(|| CnnError::Config("backbone returned no feature map".into()))?;
        // Global average pool over W then H, as the baseline (`mean(-1)` twice): [B, C].
        let pooled = last.mean(D::Minus1)?.mean(D::Minus1)?;
        let [hz, hy, ht] = &self.heads;
        Ok(CnnOutput {
            z: hz.forward(&pooled, train)?,
            y: hy.forward(&pooled, train)?,
            t: ht.forward(&pooled, train)?,
        })
    }

    /// Training forward pass: normalised clouds `[B, 3, H, W]` -> [`CnnOutput`], recording
    /// the autograd graph.
    pub fn forward(&self, x: &Tensor) -> Result<CnnOutput> {
        self.run(x, true)
    }

    /// Inference forward pass: as [`CnnNet::forward`] with every weight detached (no graph).
    pub fn forward_inference(&self, x: &Tensor) -> Result<CnnOutput> {
        self.run(&x.detach(), false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn output_shapes_and_key_names() {
        let cfg = CnnConfig::tiny();
        let vm = VarMap::new();
        let vb = binpose_train::init::seeded_var_builder(&vm, 1, DType::F32, &Device::Cpu);
        let net = CnnNet::new(&cfg, vb).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 3, 24, 32), &Device::Cpu).unwrap();
        let out = net.forward(&x).unwrap();
        for t in [&out.z, &out.y, &out.t] {
            assert_eq!(t.dims(), &[2, 3]);
        }
        let inf = net.forward_inference(&x).unwrap();
        let d = (inf.t - out.t).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        for key in [
            "backbone.conv1.weight",
            "backbone.layer2.0.downsample.0.weight",
            "fc_z.0.weight",
            "fc_y.2.bias",
            "fc_t.4.weight",
        ] {
            assert!(names.iter().any(|n| n == key), "{key} missing: {names:?}");
        }
        let wrong = Tensor::zeros((1, 3, 20, 32), DType::F32, &Device::Cpu).unwrap();
        assert!(matches!(net.forward(&wrong), Err(CnnError::Input(_))));
    }
}
