//! One type over both stages, construction from a checkpoint for inference, and the
//! grouping of trainable variables.

use std::path::Path;

use candle_core::{Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use crate::backbone::BackboneNorm;
use crate::checkpoint::LoadReport;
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
        let tensors = crate::checkpoint::read_checkpoint(weights, device)?;
        Self::from_tensors(cfg, stage, tensors, weights, device)
    }

    /// [`Detector::load`] from tensors already read (e.g. with
    /// [`crate::checkpoint::read_safetensors_bytes`]); `name` names them in errors.
    pub fn from_tensors(
        cfg: &LetrConfig,
        stage: u8,
        tensors: std::collections::HashMap<String, candle_core::Tensor>,
        name: &Path,
        device: &Device,
    ) -> Result<(Self, LoadReport)> {
        cfg.validate(stage)?;
        let tensors = crate::checkpoint::rename_legacy_keys(tensors);
        let strict = crate::checkpoint::strict_from_tensors(tensors, name, device);
        let model = Self::new(cfg, stage, &DropoutRng::default(), strict.vb.clone())?;
        let report = strict.finish()?;
        model.prepare_inference()?;
        Ok((model, report))
    }

    /// Prepares inference with fixed weights (see [`crate::backbone::Backbone::prepare_inference`]):
    /// [`Detector::load`] calls it; call it on a model built otherwise only once its weights
    /// are final, as later changes are then not seen by [`Detector::infer`].
    pub fn prepare_inference(&self) -> Result<()> {
        Ok(self.coarse().backbone.prepare_inference()?)
    }

    /// Sets the running statistics of the backbone's trainable batch norms from `batches`
    /// (see [`crate::backbone::Backbone::calibrate_batch_norm`]); nothing without them.
    pub fn calibrate_batch_norm(&self, batches: &[Tensor]) -> Result<()> {
        Ok(self.coarse().backbone.calibrate_batch_norm(batches)?)
    }

    /// Whether the backbone has batch norms that train (and need calibration).
    pub fn has_trainable_norm(&self) -> bool {
        self.coarse().backbone.has_trainable_norm()
    }

    fn coarse(&self) -> &crate::letr::Letr {
        match self {
            Self::Coarse(m) => m,
            Self::Fine(m) => m.coarse(),
        }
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
/// backbone stages, the coarse heads in stage 2 (unused there) and, with `layer1_frozen` in
/// stage 2, the whole coarse model are left out.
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
                // The coarse heads are in the state dict but unused by the fine stage.
                if cfg.layer1_frozen
                    || rest.starts_with("class_embed.")
                    || rest.starts_with("lines_embed.")
                {
                    continue;
                }
                rest
            }
            _ => name.as_str(),
        };
        if let Some(body) = local.strip_prefix("backbone.0.body.") {
            // Trainable batch norms learn their weight and bias; running statistics and
            // frozen batch norms never get a gradient.
            let trains_norm = bb.norm == BackboneNorm::Batch
                && (body.ends_with(".weight") || body.ends_with(".bias"));
            if is_batch_norm(body) && !trains_norm {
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    fn tiny() -> LetrConfig {
        LetrConfig {
            backbone_width: 4,
            hidden_dim: 8,
            nheads: 2,
            dim_feedforward: 16,
            num_queries: 3,
            second_hidden_dim: 8,
            second_nheads: 2,
            second_dim_feedforward: 16,
            enc_layers: 1,
            second_enc_layers: 1,
            backbone_train_from_stage: None,
            backbone_norm: BackboneNorm::Frozen,
            ..LetrConfig::cpu()
        }
    }

    fn loss(out: &LetrOutput) -> Tensor {
        let mut total = (out.pred_logits.sqr().unwrap().mean_all().unwrap()
            + out.pred_lines.sqr().unwrap().mean_all().unwrap())
        .unwrap();
        for a in &out.aux {
            let t = (a.pred_logits.sum_all().unwrap() + a.pred_lines.sum_all().unwrap()).unwrap();
            total = (total + t).unwrap();
        }
        total
    }

    #[test]
    fn every_trainable_variable_gets_a_gradient() {
        for stage in [1u8, 2] {
            let cfg = tiny();
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
            let model = Detector::new(&cfg, stage, &DropoutRng::new(5), vb).unwrap();
            // Zero-initialised attention biases make the first decoder layer's norm1 see a
            // zero input (no gradient for its weight, as in DETR); give them values.
            for (name, var) in vm.data().lock().unwrap().iter() {
                if name.ends_with("in_proj_bias") || name.ends_with("out_proj.bias") {
                    let t = Tensor::randn(0f32, 0.5, var.shape(), var.device()).unwrap();
                    var.set(&t).unwrap();
                }
            }
            let x = Tensor::randn(0f32, 1.0, (2, 3, 48, 64), &Device::Cpu).unwrap();
            let out = model.forward(&x, true).unwrap();
            assert_eq!(out.pred_logits.dims(), &[2, 3, 2]);
            assert_eq!(out.pred_lines.dims(), &[2, 3, 6]);
            assert_eq!(out.aux.len(), 1);
            let grads = loss(&out).backward().unwrap();
            let groups = param_groups(&vm, &cfg, stage).unwrap();
            assert!(!groups.backbone.is_empty() && !groups.rest.is_empty());
            for (name, var) in groups.backbone.iter().chain(&groups.rest) {
                let g = grads.get(var.as_tensor());
                let g = g.unwrap_or_else(|| panic!("stage {stage}: {name} has no gradient"));
                let norm = g
                    .abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(norm > 0.0, "stage {stage}: {name} has a zero gradient");
            }
        }
    }

    #[test]
    fn param_groups_leave_out_frozen_parts() {
        let mut cfg = tiny();
        cfg.layer1_frozen = true;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let _ = Detector::new(&cfg, 2, &DropoutRng::new(5), vb).unwrap();
        let g = param_groups(&vm, &cfg, 2).unwrap();
        let all: Vec<&String> = g.backbone.iter().chain(&g.rest).map(|(n, _)| n).collect();
        assert!(all.iter().all(|n| !n.starts_with("letr.")));
        assert!(g.backbone.is_empty());
        assert!(all.iter().any(|n| *n == "transformer.decoder.norm.weight"));
        cfg.layer1_frozen = false;
        let g = param_groups(&vm, &cfg, 2).unwrap();
        let bb: Vec<&String> = g.backbone.iter().map(|(n, _)| n).collect();
        assert!(bb
            .iter()
            .all(|n| !n.contains("bn") && !n.contains("downsample.1")));
        assert!(bb
            .iter()
            .all(|n| !n.contains("body.conv1") && !n.contains("body.layer1.")));
        assert!(bb.iter().any(|n| n.contains("body.layer2.0.conv1.weight")));
        // Trained from scratch, as the CPU preset: the stem trains too.
        cfg.backbone_train_from_stage = Some(0);
        let g = param_groups(&vm, &cfg, 2).unwrap();
        assert!(g
            .backbone
            .iter()
            .any(|(n, _)| n == "letr.backbone.0.body.conv1.weight"));
        assert!(g.backbone.iter().all(|(n, _)| !n.contains(".bn")));
        // Trainable batch norms: their weights and biases train, running statistics never.
        cfg.backbone_norm = BackboneNorm::Batch;
        let g = param_groups(&vm, &cfg, 2).unwrap();
        let names: Vec<&String> = g.backbone.iter().map(|(n, _)| n).collect();
        assert!(names.iter().any(|n| n.ends_with("body.bn1.weight")));
        assert!(names.iter().any(|n| n.ends_with("downsample.1.bias")));
        assert!(names.iter().all(|n| !n.contains("running_")));
    }

    #[test]
    fn frozen_coarse_model_gets_no_gradient_and_inference_is_deterministic() {
        let mut cfg = tiny();
        cfg.layer1_frozen = true;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let model = Detector::new(&cfg, 2, &DropoutRng::new(5), vb).unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, 3, 40, 56), &Device::Cpu).unwrap();
        let grads = loss(&model.forward(&x, true).unwrap()).backward().unwrap();
        let data = vm.data().lock().unwrap();
        for (name, var) in data.iter() {
            if name.starts_with("letr.") {
                assert!(
                    grads.get(var.as_tensor()).is_none(),
                    "{name} got a gradient"
                );
            }
        }
        drop(data);
        let a = model.infer(&x).unwrap();
        let b = model.infer(&x).unwrap();
        let d = (a.pred_lines - b.pred_lines)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
        assert_eq!(a.pred_logits.dims(), &[1, 3, 2]);
        assert!(model
            .forward(
                &Tensor::zeros((1, 4, 8, 8), DType::F32, &Device::Cpu).unwrap(),
                false
            )
            .is_err());
    }

    #[test]
    fn reference_state_dict_round_trips_through_load() {
        let cfg = tiny();
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let trained = Detector::new(&cfg, 2, &DropoutRng::new(5), vb).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("stage2.safetensors");
        crate::checkpoint::save_reference_state_dict(&vm, 2, &path).unwrap();
        let (loaded, report) = Detector::load(&cfg, 2, &path, &Device::Cpu).unwrap();
        assert!(!report.unexpected.is_empty());
        assert!(report
            .unexpected
            .iter()
            .all(|k| k.starts_with("backbone.0.body.")));
        let x = Tensor::randn(0f32, 1.0, (1, 3, 40, 56), &Device::Cpu).unwrap();
        let a = trained.infer(&x).unwrap().pred_lines;
        let b = loaded.infer(&x).unwrap().pred_lines;
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
    }
}
