//! The model bundle: what `cargo xtask train` ships and `binpose predict` loads.
//!
//! A bundle is a folder holding `model.safetensors` (weights, keys as the reference's PyTorch
//! state dict) and `model.json` ([`ModelCard`]: configuration, stage, input size and the
//! normalisation the network was trained with). `--model` may name the folder, the
//! `model.json` or the `.safetensors` file (then `model.json` is looked for beside it).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use bin_cloud::normalize::Normalization;
use linedet3d::LetrConfig;
use serde::{Deserialize, Serialize};

/// Format tag of [`ModelCard`].
pub const MODEL_FORMAT: &str = "binpose-model/1";

/// File name of the weights inside a bundle.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// File name of the card inside a bundle.
pub const CARD_FILE: &str = "model.json";

/// `model.json`: everything needed to run the weights. The network input size is the
/// configuration's `input_width` x `input_height`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelCard {
    /// Always [`MODEL_FORMAT`].
    pub format: String,
    /// 1: coarse model (LETR); 2: fine model (LETRstack).
    pub stage: u8,
    /// The network configuration (the reference's argument names).
    pub config: LetrConfig,
    /// The per-channel normalisation the network was trained with (inputs and line targets).
    pub normalization: Normalization,
    /// Free-form facts about training (data, epochs, time, machine).
    #[serde(default)]
    pub training: serde_json::Value,
    /// Run the zoom pass by default (a second pass on the crop around the first pass's
    /// segments, see `Estimator::set_zoom`); chosen on the validation split.
    #[serde(default)]
    pub zoom_pass: bool,
    /// Views the network reads each scan in by default (1, 2 or 4: the scan itself, mirrored
    /// left-right, mirrored top-bottom, turned half a turn), their segments averaged; see
    /// `Estimator::set_flip_views`. Chosen on the validation split.
    #[serde(default = "one_view", skip_serializing_if = "is_one_view")]
    pub flip_views: u8,
}

fn one_view() -> u8 {
    1
}

fn is_one_view(v: &u8) -> bool {
    *v == 1
}

/// Where a bundle's two files are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BundlePaths {
    /// `model.json`.
    pub card: PathBuf,
    /// The weights.
    pub weights: PathBuf,
}

impl BundlePaths {
    /// Resolves `--model`: a folder, a `model.json`, or a `.safetensors` file.
    pub fn resolve(path: &Path) -> Result<Self> {
        if path.is_dir() {
            return Ok(Self {
                card: path.join(CARD_FILE),
                weights: path.join(WEIGHTS_FILE),
            });
        }
        let dir = path.parent().unwrap_or(Path::new("."));
        match path.extension().and_then(|e| e.to_str()) {
            Some("json") => Ok(Self {
                card: path.to_path_buf(),
                weights: dir.join(WEIGHTS_FILE),
            }),
            Some("safetensors") => Ok(Self {
                card: dir.join(CARD_FILE),
                weights: path.to_path_buf(),
            }),
            _ if !path.exists() => bail!("{}: no such model folder or file", path.display()),
            _ => bail!(
                "{}: a model is a folder with {CARD_FILE} and {WEIGHTS_FILE}, or one of those files",
                path.display()
            ),
        }
    }
}

impl ModelCard {
    /// Reads and checks `model.json`.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading model card {}", path.display()))?;
        Self::from_json(&text, path)
    }

    /// Parses and checks a card's JSON text (`name` names it in errors).
    pub fn from_json(text: &str, name: &Path) -> Result<Self> {
        let card: ModelCard = serde_json::from_str(text)
            .with_context(|| format!("{}: not a binpose model card", name.display()))?;
        card.check()
            .with_context(|| format!("{}", name.display()))?;
        Ok(card)
    }

    /// Checks the card's own consistency.
    pub fn check(&self) -> Result<()> {
        if self.format != MODEL_FORMAT {
            bail!("format {:?}, expected {MODEL_FORMAT:?}", self.format);
        }
        if self.config.input_width == 0 || self.config.input_height == 0 {
            bail!(
                "input size {} x {}",
                self.config.input_width,
                self.config.input_height
            );
        }
        self.normalization.checked()?;
        self.config
            .validate(self.stage)
            .map_err(|e| anyhow::anyhow!("configuration: {e}"))?;
        Ok(())
    }

    /// Writes the card as pretty JSON.
    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))
    }
}

/// Key of the weights' safetensors metadata that records the architecture they were trained
/// with ([`architecture`]), written by `cargo xtask train` (and `cargo xtask stamp-model`).
pub const ARCHITECTURE_KEY: &str = "binpose.architecture";

/// Configuration fields that the weights' names and shapes do not show: a card that changes
/// one of them runs another network on the same weights without any tensor missing or left
/// over (`nheads` 64 instead of 4 splits the same projections into other heads).
pub const SHAPELESS_FIELDS: [&str; 7] = [
    "nheads",
    "second_nheads",
    "pre_norm",
    "second_pre_norm",
    "position_embedding",
    "dilation",
    "backbone_norm",
];

/// The [`SHAPELESS_FIELDS`] of `config`, as recorded in the weights.
pub fn architecture(config: &LetrConfig) -> Result<serde_json::Value> {
    let all = serde_json::to_value(config)?;
    let mut out = serde_json::Map::new();
    for k in SHAPELESS_FIELDS {
        if let Some(v) = all.get(k) {
            out.insert(k.to_string(), v.clone());
        }
    }
    Ok(serde_json::Value::Object(out))
}

/// The architecture recorded in a safetensors file's bytes (`None` when its metadata records
/// none, as the reference's checkpoints and bundles made before it was recorded, or when the
/// bytes are not safetensors: the weights' reader then says what is wrong).
pub fn recorded_architecture(bytes: &[u8], name: &Path) -> Result<Option<serde_json::Value>> {
    let Ok((_, meta)) = safetensors::SafeTensors::read_metadata(bytes) else {
        return Ok(None);
    };
    let Some(text) = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(ARCHITECTURE_KEY))
    else {
        return Ok(None);
    };
    Ok(Some(serde_json::from_str(text).with_context(|| {
        format!(
            "{}: metadata {ARCHITECTURE_KEY} is not JSON",
            name.display()
        )
    })?))
}

/// Refuses a card whose [`SHAPELESS_FIELDS`] differ from what its weights recorded.
pub fn check_architecture(
    card: &ModelCard,
    recorded: Option<serde_json::Value>,
    name: &Path,
) -> Result<()> {
    let Some(recorded) = recorded else {
        return Ok(());
    };
    let want = architecture(&card.config)?;
    for k in SHAPELESS_FIELDS {
        if let (Some(a), Some(b)) = (recorded.get(k), want.get(k)) {
            if a != b {
                bail!(
                    "{}: the weights were trained with {k} = {a}, the model card says {b}; the card and the weights are from different models",
                    name.display()
                );
            }
        }
    }
    Ok(())
}

/// Rewrites `weights` (safetensors) with `config`'s architecture in its metadata, tensors
/// unchanged, through the atomic writer.
pub fn stamp_weights(weights: &Path, config: &LetrConfig) -> Result<()> {
    let bytes = std::fs::read(weights).with_context(|| format!("reading {}", weights.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: not safetensors: {e}", weights.display()))?;
    let mut meta = std::collections::HashMap::new();
    meta.insert(
        ARCHITECTURE_KEY.to_string(),
        architecture(config)?.to_string(),
    );
    let mut tensors = st.tensors();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let out = safetensors::serialize(tensors, Some(meta))
        .map_err(|e| anyhow::anyhow!("{}: {e}", weights.display()))?;
    crate::io::write_atomic(weights, &out)
}

/// The shipped model's card, built into the library (see [`SHIPPED_WEIGHTS`]).
pub const SHIPPED_CARD: &str = include_str!("../../../fixtures/models/letr3d-cpu/model.json");

/// The shipped model's weights, built into the library: `Estimator::shipped` needs no file,
/// so a program or Python wheel built from this crate carries its model.
pub const SHIPPED_WEIGHTS: &[u8] =
    include_bytes!("../../../fixtures/models/letr3d-cpu/model.safetensors");

/// The model shipped with the repository (trained with `cargo xtask train` on synthetic data).
pub fn default_model_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/models/letr3d-cpu")
}
