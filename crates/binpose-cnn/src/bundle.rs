//! The model bundle: a folder with `model.json` ([`CnnCard`]) and `model.safetensors` (the
//! network's variables under their names: `backbone.*`, `fc_z.*`, `fc_y.*`, `fc_t.*`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use bin_cloud::Normalization;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::config::CnnConfig;
use crate::error::{CnnError, Result};
use crate::model::CnnNet;

/// Format tag of [`CnnCard`].
pub const CNN_FORMAT: &str = "binpose-cnn/1";
/// File name of the card inside a bundle.
pub const CARD_FILE: &str = "model.json";
/// File name of the weights inside a bundle.
pub const WEIGHTS_FILE: &str = "model.safetensors";

/// Facts about how a bundle was trained.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainingRecord {
    /// Preset name (`cpu`, `paper` or `custom`).
    pub preset: String,
    /// Wall-clock training time over all runs of this training (resumptions added), s.
    pub seconds: Option<f64>,
    /// Epochs completed.
    pub epochs: usize,
    /// Training samples seen.
    pub samples: u64,
    /// Samples per optimiser step.
    pub batch_size: usize,
    /// Master seed.
    pub seed: u64,
    /// Where the samples came from, in words.
    pub data: String,
    /// The machine, in words.
    pub machine: String,
    /// The last validation figures, if any.
    pub validation: Option<crate::eval::PoseMetrics>,
}

/// `model.json`: everything needed to run the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CnnCard {
    /// Always [`CNN_FORMAT`].
    pub format: String,
    /// The network.
    pub config: CnnConfig,
    /// Normalisation of the inputs and of the translation target.
    pub normalization: Normalization,
    /// How it was trained.
    #[serde(default)]
    pub training: TrainingRecord,
}

impl CnnCard {
    /// Reads and checks `path` (format tag, configuration ranges, normalisation constants).
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| CnnError::io(path, e))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| CnnError::format(path, format!("invalid JSON: {e}")))?;
        match value.get("format").and_then(|f| f.as_str()) {
            Some(CNN_FORMAT) => {}
            Some(other) => {
                return Err(CnnError::format(
                    path,
                    format!("format `{other}`, expected `{CNN_FORMAT}`"),
                ))
            }
            None => {
                return Err(CnnError::format(
                    path,
                    format!("no `format` field: not a `{CNN_FORMAT}` model card"),
                ))
            }
        }
        let card: CnnCard = serde_json::from_value(value)
            .map_err(|e| CnnError::format(path, format!("invalid model card: {e}")))?;
        card.config
            .validate()
            .map_err(|e| CnnError::format(path, e.to_string()))?;
        Normalization::new(card.normalization.mean_mm, card.normalization.std_mm)
            .map_err(|e| CnnError::format(path, e.to_string()))?;
        Ok(card)
    }

    /// Writes the card as pretty JSON, atomically.
    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| CnnError::format(path, format!("encoding: {e}")))?;
        binpose_train::checkpoint::write_atomic(path, format!("{text}\n").as_bytes())?;
        Ok(())
    }
}

/// Names of the frozen batch-norm buffers of the backbone (loaded and saved, never trained).
pub fn is_frozen_bn(name: &str) -> bool {
    name.starts_with("backbone.") && (name.contains(".bn") || name.contains(".downsample.1."))
}

/// Writes every variable of `varmap` to `path` (safetensors, f32, atomically).
pub fn write_weights(path: &Path, varmap: &VarMap) -> Result<()> {
    let tensors = binpose_train::checkpoint::varmap_tensors(varmap)?;
    binpose_train::checkpoint::write_tensors(path, &tensors)?;
    Ok(())
}

/// Reads a safetensors file into named tensors on `device`.
pub fn read_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    if !path.is_file() {
        return Err(CnnError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        ));
    }
    candle_core::safetensors::load(path, device)
        .map_err(|e| CnnError::format(path, format!("not a readable safetensors file: {e}")))
}

/// Copies `tensors` into the variables of `varmap`: every variable must be present with its
/// shape, and every tensor must be a variable, except names starting with one of
/// `extra_prefixes` (e.g. the optimiser's moments in a checkpoint). `path` names the file in
/// errors.
pub fn load_into_varmap(
    varmap: &VarMap,
    tensors: &HashMap<String, Tensor>,
    extra_prefixes: &[&str],
    path: &Path,
) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| CnnError::Config("variable map lock poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in &names {
        let var = &data[*name];
        let t = tensors
            .get(*name)
            .ok_or_else(|| CnnError::format(path, format!("tensor `{name}` is missing")))?;
        if t.dims() != var.dims() {
            return Err(CnnError::format(
                path,
                format!(
                    "tensor `{name}` has shape {:?}, the configuration needs {:?}",
                    t.dims(),
                    var.dims()
                ),
            ));
        }
        var.set(&t.to_dtype(DType::F32)?)?;
    }
    let mut unknown: Vec<&String> = tensors
        .keys()
        .filter(|k| !data.contains_key(*k) && !extra_prefixes.iter().any(|p| k.starts_with(p)))
        .collect();
    unknown.sort();
    if let Some(first) = unknown.first() {
        return Err(CnnError::format(
            path,
            format!(
                "{} tensor(s) the configuration does not have, e.g. `{first}`",
                unknown.len()
            ),
        ));
    }
    Ok(())
}

/// A network with freshly (seed-)initialised variables in a new var map.
pub fn build_network(cfg: &CnnConfig, seed: u64, device: &Device) -> Result<(CnnNet, VarMap)> {
    let varmap = VarMap::new();
    let vb = binpose_train::init::seeded_var_builder(&varmap, seed, DType::F32, device);
    let net = CnnNet::new(cfg, vb)?;
    Ok((net, varmap))
}

/// Writes a bundle into `dir`: `model.safetensors` from `varmap`, then `model.json`.
pub fn save_bundle(dir: &Path, card: &CnnCard, varmap: &VarMap) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| CnnError::io(dir, e))?;
    write_weights(&dir.join(WEIGHTS_FILE), varmap)?;
    card.write(&dir.join(CARD_FILE))
}

/// A bundle read back: its card, the network and its variables.
pub struct LoadedBundle {
    /// The card.
    pub card: CnnCard,
    /// The network, its weights loaded.
    pub net: CnnNet,
    /// Its variables.
    pub varmap: VarMap,
}

/// The two files of a bundle folder.
pub fn bundle_paths(dir: &Path) -> (PathBuf, PathBuf) {
    (dir.join(CARD_FILE), dir.join(WEIGHTS_FILE))
}

/// Reads a bundle folder on `device`; errors name the file and what is wrong.
pub fn load_bundle(dir: &Path, device: &Device) -> Result<LoadedBundle> {
    let (card_path, weights_path) = bundle_paths(dir);
    if !dir.is_dir() {
        return Err(CnnError::io(
            dir,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such model folder"),
        ));
    }
    let card = CnnCard::read(&card_path)?;
    let tensors = read_tensors(&weights_path, device)?;
    let (net, varmap) = build_network(&card.config, 0, device)?;
    load_into_varmap(&varmap, &tensors, &[], &weights_path)?;
    Ok(LoadedBundle { card, net, varmap })
}
