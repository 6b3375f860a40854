//! Training checkpoints: one safetensors file holding the model's variables under their
//! state-dict names, the optimiser's moments under `optimizer.exp_avg.<name>` and
//! `optimizer.exp_avg_sq.<name>`, and a JSON metadata entry ([`CheckpointMeta`]: stage,
//! epoch, step counts, random-state position, configuration, normalisation).
//!
//! Files are written to a temporary file in the same directory, synced, then renamed over
//! the old one, so a run killed at any moment leaves either the previous or the new
//! checkpoint, never a torn one. A checkpoint is also a weights file: linedet3d's loaders
//! read the model's tensors from it by name (the `optimizer.` ones are extra).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use bin_cloud::Normalization;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::optim::{AdamW, OptimizerState, ParamState};

/// Identifies the checkpoint format in the metadata.
pub const CHECKPOINT_FORMAT: &str = "binpose-train-checkpoint/1";
/// Metadata key of the JSON [`CheckpointMeta`].
pub const META_KEY: &str = "binpose_train";
const EXP_AVG: &str = "optimizer.exp_avg.";
const EXP_AVG_SQ: &str = "optimizer.exp_avg_sq.";

/// Where the random decisions stand. Every draw of training is keyed to the seed and its
/// coordinates (see [`crate::seed`]), so this position is the whole random state: resuming
/// from it replays the same samples, augmentations and dropout masks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// Master seed.
    pub seed: u64,
    /// Training stage (1-3) of the next epoch.
    pub stage: u8,
    /// The next epoch (0-based) within that stage.
    pub next_epoch: usize,
}

/// What a checkpoint says about the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// [`CHECKPOINT_FORMAT`].
    pub format: String,
    /// Index into `config.stages` of the stage in progress (or just finished).
    pub stage_index: usize,
    /// Training stage (1-3).
    pub stage: u8,
    /// Network stage of the weights (1 coarse, 2 fine).
    pub network_stage: u8,
    /// Epochs of this stage completed.
    pub epochs_done: usize,
    /// Optimiser steps taken in this stage.
    pub stage_steps: u64,
    /// Random-state position.
    pub rng: RngState,
    /// The run's configuration.
    pub config: TrainConfig,
    /// Input and target normalisation of the model.
    pub normalization: Normalization,
    /// Per-parameter optimiser step counts.
    pub optimizer_steps: BTreeMap<String, u64>,
}

/// A checkpoint read back.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Its metadata.
    pub meta: CheckpointMeta,
    /// Model variables by name.
    pub weights: HashMap<String, Tensor>,
    /// Optimiser state.
    pub optimizer: OptimizerState,
}

/// Writes a checkpoint of `varmap` and `optimizer` atomically to `path`.
pub fn write_checkpoint(
    path: &Path,
    meta: &CheckpointMeta,
    varmap: &VarMap,
    optimizer: &AdamW,
) -> Result<()> {
    let mut entries: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, tensor) in varmap_tensors(varmap)? {
        entries.push((name, tensor.dims().to_vec(), f32_bytes(&tensor)?));
    }
    let state = optimizer.state()?;
    for p in &state.params {
        entries.push((
            format!("{EXP_AVG}{}", p.name),
            p.shape.clone(),
            le_bytes(&p.exp_avg),
        ));
        entries.push((
            format!("{EXP_AVG_SQ}{}", p.name),
            p.shape.clone(),
            le_bytes(&p.exp_avg_sq),
        ));
    }
    let meta_json = serde_json::to_string(meta)
        .map_err(|e| ckpt_err(path, format!("encoding metadata: {e}")))?;
    let views = entries
        .iter()
        .map(|(name, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| ckpt_err(path, format!("tensor {name}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let info = HashMap::from([(META_KEY.to_string(), meta_json)]);
    let bytes = safetensors::tensor::serialize(views, Some(info))
        .map_err(|e| ckpt_err(path, format!("serialising: {e}")))?;
    write_atomic(path, &bytes)
}

/// Reads a checkpoint written by [`write_checkpoint`] onto `device`.
pub fn read_checkpoint(path: &Path, device: &Device) -> Result<Checkpoint> {
    let bytes = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| ckpt_err(path, format!("not a safetensors file: {e}")))?;
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| ckpt_err(path, format!("reading metadata: {e}")))?;
    let meta_json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| {
            ckpt_err(
                path,
                format!("no `{META_KEY}` metadata: not a training checkpoint"),
            )
        })?;
    let meta: CheckpointMeta = serde_json::from_str(meta_json)
        .map_err(|e| ckpt_err(path, format!("invalid metadata: {e}")))?;
    if meta.format != CHECKPOINT_FORMAT {
        return Err(ckpt_err(
            path,
            format!("format `{}`, expected `{CHECKPOINT_FORMAT}`", meta.format),
        ));
    }
    let mut weights = HashMap::new();
    let mut moments: HashMap<String, Moments> = HashMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(ckpt_err(
                path,
                format!("tensor {name} is {:?}, expected F32", view.dtype()),
            ));
        }
        let values = from_le_bytes(view.data());
        if let Some(p) = name.strip_prefix(EXP_AVG_SQ) {
            moments
                .entry(p.to_string())
                .or_insert_with(|| Moments::new(view.shape()))
                .exp_avg_sq = Some(values);
        } else if let Some(p) = name.strip_prefix(EXP_AVG) {
            moments
                .entry(p.to_string())
                .or_insert_with(|| Moments::new(view.shape()))
                .exp_avg = Some(values);
        } else {
            let t = Tensor::from_vec(values, view.shape(), device)?;
            weights.insert(name, t);
        }
    }
    let mut params = Vec::with_capacity(moments.len());
    for (name, m) in moments {
        let exp_avg = m
            .exp_avg
            .ok_or_else(|| ckpt_err(path, format!("{name}: exp_avg missing")))?;
        let exp_avg_sq = m
            .exp_avg_sq
            .ok_or_else(|| ckpt_err(path, format!("{name}: exp_avg_sq missing")))?;
        let shape = m.shape;
        let step = meta.optimizer_steps.get(&name).copied().ok_or_else(|| {
            ckpt_err(
                path,
                format!("{name}: no optimiser step count in the metadata"),
            )
        })?;
        params.push(ParamState {
            name,
            shape,
            step,
            exp_avg,
            exp_avg_sq,
        });
    }
    params.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(Checkpoint {
        meta,
        weights,
        optimizer: OptimizerState { params },
    })
}

/// The two moments of one parameter while a checkpoint is read.
struct Moments {
    shape: Vec<usize>,
    exp_avg: Option<Vec<f32>>,
    exp_avg_sq: Option<Vec<f32>>,
}

impl Moments {
    fn new(shape: &[usize]) -> Self {
        Self {
            shape: shape.to_vec(),
            exp_avg: None,
            exp_avg_sq: None,
        }
    }
}

/// Writes every variable of `varmap` to a plain safetensors weights file, atomically.
pub fn write_weights(path: &Path, varmap: &VarMap) -> Result<()> {
    write_tensors(path, &varmap_tensors(varmap)?)
}

/// Writes named tensors (as `f32`) to a plain safetensors file, atomically.
pub fn write_tensors(path: &Path, tensors: &[(String, Tensor)]) -> Result<()> {
    let mut entries = Vec::new();
    for (name, tensor) in tensors {
        entries.push((name.clone(), tensor.dims().to_vec(), f32_bytes(tensor)?));
    }
    let views = entries
        .iter()
        .map(|(name, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| ckpt_err(path, format!("tensor {name}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let bytes = safetensors::tensor::serialize(views, None)
        .map_err(|e| ckpt_err(path, format!("serialising: {e}")))?;
    write_atomic(path, &bytes)
}

/// The variables of `varmap` sorted by name, as plain tensors.
pub fn varmap_tensors(varmap: &VarMap) -> Result<Vec<(String, Tensor)>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| TrainError::Config("variable map lock poisoned".into()))?;
    let mut out: Vec<(String, Tensor)> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// Writes `bytes` to `path` through a synced temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
    if let Some(d) = dir {
        std::fs::create_dir_all(d).map_err(|e| TrainError::io(d, e))?;
    }
    // The shared writer: staged in a private folder, the destination absent or a regular file,
    // no planted link followed (see `bin_cloud::output`).
    bin_cloud::output::write_output(path, bytes).map_err(|e| ckpt_err(path, e.to_string()))
}

fn f32_bytes(t: &Tensor) -> Result<Vec<u8>> {
    let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    Ok(le_bytes(&v))
}

fn le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn from_le_bytes(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn ckpt_err(path: &Path, message: String) -> TrainError {
    TrainError::Checkpoint {
        path: path.to_path_buf(),
        message,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::{AdamWConfig, ParamGroup};
    use candle_core::Var;

    #[test]
    fn round_trip_restores_weights_optimiser_and_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt/checkpoint.safetensors");
        let vm = VarMap::new();
        let w = Var::from_tensor(&Tensor::new(&[[1.0f32, 2.0], [3.0, 4.0]], &Device::Cpu).unwrap())
            .unwrap();
        vm.data()
            .lock()
            .unwrap()
            .insert("layer.weight".into(), w.clone());
        let mut opt = AdamW::new(
            vec![ParamGroup {
                name: "rest".into(),
                lr: 0.1,
                vars: vec![("layer.weight".into(), w.clone())],
            }],
            AdamWConfig::default(),
        )
        .unwrap();
        let loss = w.as_tensor().sqr().unwrap().sum_all().unwrap();
        opt.step(&loss.backward().unwrap(), 1.0, None).unwrap();
        let state = opt.state().unwrap();
        let meta = CheckpointMeta {
            format: CHECKPOINT_FORMAT.into(),
            stage_index: 0,
            stage: 1,
            network_stage: 1,
            epochs_done: 3,
            stage_steps: 1,
            rng: RngState {
                seed: 5,
                stage: 1,
                next_epoch: 3,
            },
            config: TrainConfig::cpu(),
            normalization: Normalization::reference(),
            optimizer_steps: state
                .params
                .iter()
                .map(|p| (p.name.clone(), p.step))
                .collect(),
        };
        write_checkpoint(&path, &meta, &vm, &opt).unwrap();
        assert!(!dir.path().join("ckpt/.checkpoint.safetensors.tmp").exists());
        let back = read_checkpoint(&path, &Device::Cpu).unwrap();
        assert_eq!(back.meta, meta);
        assert_eq!(back.optimizer, state);
        assert_eq!(
            back.weights["layer.weight"].to_vec2::<f32>().unwrap(),
            w.as_tensor().to_vec2::<f32>().unwrap()
        );
        // A plain weights file is not a training checkpoint.
        let plain = dir.path().join("weights.safetensors");
        write_weights(&plain, &vm).unwrap();
        match read_checkpoint(&plain, &Device::Cpu) {
            Err(TrainError::Checkpoint { message, .. }) => {
                assert!(message.contains("not a training checkpoint"), "{message}")
            }
            other => panic!("expected a checkpoint error, got {other:?}"),
        }
    }
}
