//! One type over both stages, construction from a checkpoint for inference, and the
//! grouping of trainable variables.

use std::path::Path;

use candle_core::{Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use crate::checkpoint::{strict_var_builder, LoadReport};
use crate::config::LetrConfig;
use crate::error::{LinedetError, Result};
use crate::letr::{backbone_config, ImageMask, Letr, LetrOutput};
use crate::letr_stack::LetrStack;
use crate::nn::DropoutRng;

/// The detector of either stage.
#[derive(Debug, Clone)]
pub enum Detector {
    /// Stage 1, the coarse model (`LETR`).
    Coarse(Letr),
    /// Stage 2, the fine model (`LETRstack`).
    Fine(LetrStack),
}

impl Detector {
    /// Builds the model of `stage` (1 or 2) under `vb`; dropout draws from `rng` (reseed it
    /// for reproducible training).
    pub fn new(cfg: &LetrConfig, stage: u8, rng: &DropoutRng, vb: VarBuilder) -> Result<Self> {
        match stage {
            1 => Ok(Self::Coarse(Letr::new(cfg, rng, vb)?)),
            2 => Ok(Self::Fine(LetrStack::new(cfg, rng, vb)?)),
            s => Err(LinedetError::Config(format!(
                "stage must be 1 or 2, got {s}"
            ))),
        }
    }

    /// Builds the model of `stage` from a checkpoint (safetensors or zip `.pth`) for
    /// inference: every tensor must be present with its shape (the error lists the first
    /// mismatches); unexpected tensors are allowed and reported. The weights are plain
    /// tensors, so no autograd graph is built.
    pub fn load(
        cfg: &LetrConfig,
        stage: u8,
        weights: &Path,
        device: &Device,
    ) -> Result<(Self, LoadReport)> {
        cfg.validate(stage)?;
        let strict = strict_var_builder(weights, device)?;
        let model = Self::new(cfg, stage, &DropoutRng::default(), strict.vb.clone())?;
        let report = strict.finish()?;
        Ok((model, report))
    }

    /// 1 for the coarse model, 2 for the fine one.
    pub fn stage(&self) -> u8 {
        match self {
            Self::Coarse(_) => 1,
            Self::Fine(_) => 2,
        }
    }

    /// Runs the network on `x` `[B, 3, H, W]` (normalised scan, no batch padding).
    /// `train` turns dropout on and records the autograd graph of the backbone; with `train`
    /// false the backbone runs detached (evaluation losses still work, backward reaches only
    /// the transformer and heads).
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<LetrOutput> {
        self.forward_masked(x, None, train)
    }

    /// As [`Detector::forward`] with a batch-padding mask.
    pub fn forward_masked(
        &self,
        x: &Tensor,
        mask: Option<&ImageMask>,
        train: bool,
    ) -> Result<LetrOutput> {
        if x.rank() != 4 || x.dim(1)? != 3 {
            return Err(LinedetError::Input(format!(
                "expected input [B, 3, H, W], got {:?}",
                x.dims()
            )));
        }
        match self {
            Self::Coarse(m) => m.forward(x, mask, train),
            Self::Fine(m) => m.forward(x, mask, train),
        }
    }

    /// Inference: dropout off, backbone detached, outputs detached.
    pub fn infer(&self, x: &Tensor) -> Result<LetrOutput> {
        Ok(self.forward(&x.detach(), false)?.detach())
    }
}

/// Trainable variables of a model built on a [`VarMap`], in the reference's two optimiser
/// groups (`backbone` at `lr_backbone`, the rest at `lr`). Frozen batch-norm tensors, frozen
/// backbone stages and, with `layer1_frozen` in stage 2, the whole coarse model are left out.
#[derive(Debug, Clone, Default)]
pub struct ParamGroups {
    /// Backbone variables that train (key names containing `backbone`).
    pub backbone: Vec<(String, Var)>,
    /// Every other trainable variable.
    pub rest: Vec<(String, Var)>,
}

impl ParamGroups {
    /// Total number of trainable scalars.
    pub fn num_params(&self) -> usize {
        self.backbone
            .iter()
            .chain(&self.rest)
            .map(|(_, v)| v.elem_count())
            .sum()
    }
}

/// Whether `name` is one of a frozen batch norm's tensors (`bn*` or `downsample.1`).
fn is_batch_norm(name: &str) -> bool {
    name.split('.').any(|part| part.starts_with("bn")) || name.contains("downsample.1.")
}

/// Groups the variables of `varmap` (a model of `stage` built with `cfg`) for the optimiser.
pub fn param_groups(varmap: &VarMap, cfg: &LetrConfig, stage: u8) -> Result<ParamGroups> {
    let bb = backbone_config(cfg)?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| LinedetError::Config("variable map lock poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut groups = ParamGroups::default();
    for name in names {
        let var = &data[name];
        let local = match name.strip_prefix("letr.") {
            Some(rest) if stage == 2 => {
                if cfg.layer1_frozen {
                    continue;
                }
                rest
            }
            _ => name.as_str(),
        };
        if let Some(body) = local.strip_prefix("backbone.0.body.") {
            if is_batch_norm(body) {
                continue;
            }
            let stage_index = body
                .strip_prefix("layer")
                .and_then(|s| s.split('.').next())
                .and_then(|s| s.parse::<usize>().ok())
                .unwrap_or(0);
            if stage_index < bb.train_from_stage {
                continue;
            }
            groups.backbone.push((name.clone(), var.clone()));
        } else {
            groups.rest.push((name.clone(), var.clone()));
        }
    }
    Ok(groups)
}
