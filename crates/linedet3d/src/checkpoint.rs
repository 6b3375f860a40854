//! Checkpoints: safetensors and PyTorch zip-format `.pth` files (the state dict under the key
//! `model`, as LETR3D and DETR save it, or at the top level), loaded by name and shape.
//!
//! Loading into a training [`VarMap`] takes every tensor whose name and shape match and
//! reports the rest ([`LoadReport`]), so a DETR ResNet-50 checkpoint initialises what it
//! shares with this network. Loading for inference ([`strict_var_builder`]) requires every
//! tensor and fails with the first mismatches listed.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::{var_builder::SimpleBackend, Init, VarBuilder, VarMap};

use crate::error::{LinedetError, Result};

/// Key prefixes the reference skips when it initialises from the DETR checkpoint (their
/// shapes are specific to COCO boxes and classes).
pub const DETR_INIT_SKIP: [&str; 3] = ["class_embed.", "bbox_embed.", "query_embed."];

/// Mismatches listed in an error message.
const LISTED_MISMATCHES: usize = 6;

fn ckpt_err(path: &Path, message: impl Into<String>) -> LinedetError {
    LinedetError::Checkpoint {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// On-disk formats this module reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointFormat {
    /// A safetensors file.
    Safetensors,
    /// A PyTorch `.pth` in the zip format (PyTorch >= 1.6 default).
    PthZip,
}

/// Detects the format from the first bytes; the legacy (pre-1.6) `.pth` format gets an error
/// that says how to re-save it.
pub fn detect_format(path: &Path) -> Result<CheckpointFormat> {
    let mut head = [0u8; 9];
    let mut file = std::fs::File::open(path).map_err(|e| LinedetError::Io {
        path: path.display().to_string(),
        source: e,
    })?;
    let n = file.read(&mut head).map_err(|e| LinedetError::Io {
        path: path.display().to_string(),
        source: e,
    })?;
    if n >= 4 && head[..4] == *b"PK\x03\x04" {
        return Ok(CheckpointFormat::PthZip);
    }
    if n >= 2 && head[0] == 0x80 && (2..=5).contains(&head[1]) {
        return Err(ckpt_err(
            path,
            "this is a PyTorch checkpoint in the legacy (non-zip) format, which cannot be read; \
             re-save it in Python with `obj = torch.load(path, map_location='cpu', \
             weights_only=False); torch.save(obj, new_path, _use_new_zipfile_serialization=True)`",
        ));
    }
    if n == 9 && head[8] == b'{' {
        return Ok(CheckpointFormat::Safetensors);
    }
    Err(ckpt_err(
        path,
        "neither a safetensors file nor a PyTorch zip-format .pth",
    ))
}

/// Reads every tensor of a checkpoint onto `device`, as f32, by name (state-dict keys).
/// `num_batches_tracked` counters are dropped. For `.pth` files the state dict is taken from
/// the key `model` when present, else from the top level.
pub fn read_checkpoint(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let raw = match detect_format(path)? {
        CheckpointFormat::Safetensors => candle_core::safetensors::load(path, device)
            .map_err(|e| ckpt_err(path, format!("reading safetensors: {e}")))?
            .into_iter()
            .collect(),
        CheckpointFormat::PthZip => read_pth(path, device)?,
    };
    float_tensors(raw, path)
}

/// [`read_checkpoint`] of safetensors bytes already in memory (`name` names them in errors),
/// e.g. weights built into a program.
pub fn read_safetensors_bytes(
    bytes: &[u8],
    name: &Path,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    let raw = candle_core::safetensors::load_buffer(bytes, device)
        .map_err(|e| ckpt_err(name, format!("reading safetensors: {e}")))?;
    float_tensors(raw.into_iter().collect(), name)
}

/// The checkpoint's weights as f32, without batch norms' step counters. Weights stored as
/// integers or booleans are refused: a network's weights are floating point, and integer
/// bits read as numbers give a network that runs and answers nonsense.
fn float_tensors(raw: Vec<(String, Tensor)>, path: &Path) -> Result<HashMap<String, Tensor>> {
    let mut out = HashMap::with_capacity(raw.len());
    for (name, t) in raw {
        if name.ends_with("num_batches_tracked") {
            continue;
        }
        let t = match t.dtype() {
            DType::F32 => t,
            DType::F16 | DType::BF16 | DType::F64 => t.to_dtype(DType::F32)?,
            other => {
                return Err(ckpt_err(
                    path,
                    format!(
                        "tensor {name:?} is stored as {other:?}; weights must be floating point (F32, F16, BF16 or F64)"
                    ),
                ))
            }
        };
        out.insert(name, t);
    }
    Ok(out)
}

fn read_pth(path: &Path, device: &Device) -> Result<Vec<(String, Tensor)>> {
    let infos = |key: Option<&str>| candle_core::pickle::read_pth_tensor_info(path, false, key);
    let key = match infos(Some("model")) {
        Ok(v) if !v.is_empty() => Some("model"),
        _ => None,
    };
    let pth = candle_core::pickle::PthTensors::new(path, key)
        .map_err(|e| ckpt_err(path, format!("reading .pth: {e}")))?;
    let mut names: Vec<String> = pth.tensor_infos().keys().cloned().collect();
    names.sort();
    if names.is_empty() {
        return Err(ckpt_err(
            path,
            "no tensors found (expected a state dict, or one under `model`)",
        ));
    }
    let mut out = Vec::with_capacity(names.len());
    for name in names {
        let t = pth
            .get(&name)
            .map_err(|e| ckpt_err(path, format!("reading tensor {name}: {e}")))?
            .ok_or_else(|| ckpt_err(path, format!("tensor {name} vanished while reading")))?;
        out.push((name, t.to_device(device)?));
    }
    Ok(out)
}

/// Renames keys of older LETR checkpoints (`bbox_embed.` -> `lines_embed.`), as the
/// reference does when it resumes.
pub fn rename_legacy_keys(tensors: HashMap<String, Tensor>) -> HashMap<String, Tensor> {
    tensors
        .into_iter()
        .map(|(k, v)| {
            let k = match k.find("bbox_embed.") {
                Some(i) if i == 0 || k[..i].ends_with('.') => {
                    format!("{}lines_embed.{}", &k[..i], &k[i + "bbox_embed.".len()..])
                }
                _ => k,
            };
            (k, v)
        })
        .collect()
}

/// A tensor whose name matches but whose shape does not.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeMismatch {
    /// State-dict key.
    pub name: String,
    /// Shape the model has.
    pub expected: Vec<usize>,
    /// Shape the checkpoint has.
    pub found: Vec<usize>,
}

/// What a load took and what it left.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoadReport {
    /// Model tensors set from the checkpoint.
    pub loaded: Vec<String>,
    /// Model tensors the checkpoint lacks (left as initialised).
    pub missing: Vec<String>,
    /// Checkpoint tensors the model has no use for.
    pub unexpected: Vec<String>,
    /// Checkpoint tensors skipped by prefix.
    pub skipped: Vec<String>,
    /// Names present in both with different shapes (left as initialised).
    pub mismatched: Vec<ShapeMismatch>,
}

impl LoadReport {
    /// True when every model tensor was loaded.
    pub fn is_complete(&self) -> bool {
        self.missing.is_empty() && self.mismatched.is_empty()
    }

    /// One line per category with counts and the first few names.
    pub fn summary(&self) -> String {
        let list = |v: &[String]| {
            let mut s: Vec<&str> = v
                .iter()
                .take(LISTED_MISMATCHES)
                .map(String::as_str)
                .collect();
            if v.len() > LISTED_MISMATCHES {
                s.push("...");
            }
            s.join(", ")
        };
        let mism: Vec<String> = self
            .mismatched
            .iter()
            .map(|m| format!("{} (model {:?}, file {:?})", m.name, m.expected, m.found))
            .collect();
        format!(
            "loaded {}; missing {} [{}]; shape mismatches {} [{}]; unexpected {} [{}]; skipped {}",
            self.loaded.len(),
            self.missing.len(),
            list(&self.missing),
            self.mismatched.len(),
            list(&mism),
            self.unexpected.len(),
            list(&self.unexpected),
            self.skipped.len()
        )
    }

    /// An error naming the first mismatches unless the load was complete.
    pub fn ensure_complete(&self, path: &Path) -> Result<()> {
        if self.is_complete() {
            return Ok(());
        }
        let mut msg = format!(
            "does not fit the model (wrong preset or stage?): {}",
            self.summary()
        );
        if self.missing.iter().any(|k| !k.starts_with("letr."))
            && self.unexpected.iter().any(|k| k.starts_with("letr."))
        {
            msg.push_str(
                "; the file's keys start with `letr.`: it looks like a stage-2 checkpoint",
            );
        } else if self.missing.iter().any(|k| k.starts_with("letr."))
            && !self.unexpected.iter().any(|k| k.starts_with("letr."))
            && !self.unexpected.is_empty()
        {
            msg.push_str("; the model expects `letr.` keys: it looks like a stage-1 checkpoint");
        }
        Err(ckpt_err(path, msg))
    }
}

/// Sets every variable of `varmap` whose name (after `prefix` is prepended to the file's keys)
/// and shape match a tensor of `tensors`; keys starting with one of `skip` are ignored.
pub fn load_into_varmap(
    varmap: &VarMap,
    tensors: &HashMap<String, Tensor>,
    prefix: &str,
    skip: &[&str],
) -> Result<LoadReport> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| LinedetError::Config("variable map lock poisoned".into()))?;
    let mut report = LoadReport::default();
    let mut file: BTreeMap<String, &Tensor> = BTreeMap::new();
    for (k, t) in tensors {
        if skip.iter().any(|s| k.starts_with(s)) {
            report.skipped.push(k.clone());
        } else {
            file.insert(format!("{prefix}{k}"), t);
        }
    }
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        match file.remove(name) {
            None => report.missing.push(name.clone()),
            Some(t) if t.dims() != var.dims() => report.mismatched.push(ShapeMismatch {
                name: name.clone(),
                expected: var.dims().to_vec(),
                found: t.dims().to_vec(),
            }),
            Some(t) => {
                var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
                report.loaded.push(name.clone());
            }
        }
    }
    report.unexpected = file.into_keys().collect();
    report.skipped.sort();
    Ok(report)
}

/// Reads `path` ([`read_checkpoint`], legacy keys renamed) and loads it into `varmap` with
/// [`load_into_varmap`] (no prefix).
pub fn load_checkpoint(varmap: &VarMap, path: &Path, skip: &[&str]) -> Result<LoadReport> {
    let device = varmap
        .all_vars()
        .first()
        .map(|v| v.device().clone())
        .unwrap_or(Device::Cpu);
    let tensors = rename_legacy_keys(read_checkpoint(path, &device)?);
    load_into_varmap(varmap, &tensors, "", skip)
}

/// Initialises a fine-stage (`LetrStack`) model from a coarse-stage checkpoint, as the
/// reference's `--frozen_weights`: every tensor goes to `letr.<key>`, and the transformer and
/// heads also initialise the fine stage's own `transformer.*`, `class_embed.*`,
/// `lines_embed.*` where shapes match. Returns the report of the `letr.` part.
pub fn init_stack_from_coarse(
    varmap: &VarMap,
    coarse: &HashMap<String, Tensor>,
) -> Result<(LoadReport, LoadReport)> {
    let coarse_report = load_into_varmap(varmap, coarse, "letr.", &[])?;
    let own: HashMap<String, Tensor> = coarse
        .iter()
        .filter(|(k, _)| {
            k.contains("encoder")
                || k.contains("decoder")
                || k.starts_with("class_embed.")
                || k.starts_with("lines_embed.")
        })
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let mut own_report = load_into_varmap(varmap, &own, "", &[])?;
    // Only the fine stage's own copies matter in this second report.
    own_report.missing.retain(|k| !k.starts_with("letr."));
    Ok((coarse_report, own_report))
}

/// Writes every variable of `varmap` to a safetensors file under its state-dict key.
pub fn save_safetensors(varmap: &VarMap, path: &Path) -> Result<()> {
    varmap
        .save(path)
        .map_err(|e| ckpt_err(path, format!("writing safetensors: {e}")))
}

/// Writes every variable of `varmap` under the names the reference's `state_dict()` has: for
/// a stage-2 model the reference also registers the coarse backbone as `backbone.*` (an alias
/// of `letr.backbone.*`), so those tensors are written under both names and the file loads
/// into the reference with `strict=True`.
pub fn save_reference_state_dict(varmap: &VarMap, stage: u8, path: &Path) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| LinedetError::Config("variable map lock poisoned".into()))?;
    let mut out: HashMap<String, Tensor> = HashMap::with_capacity(data.len());
    for (name, var) in data.iter() {
        let t = var.as_detached_tensor();
        if stage == 2 {
            if let Some(rest) = name.strip_prefix("letr.backbone.") {
                out.insert(format!("backbone.{rest}"), t.clone());
            }
        }
        out.insert(name.clone(), t);
    }
    candle_core::safetensors::save(&out, path)
        .map_err(|e| ckpt_err(path, format!("writing safetensors: {e}")))
}

/// What a strict load found wrong.
#[derive(Debug, Default)]
struct Problems {
    missing: Vec<String>,
    mismatched: Vec<ShapeMismatch>,
    used: Vec<String>,
}

/// A [`SimpleBackend`] over a checkpoint's tensors that records missing and mis-shaped
/// tensors instead of failing at the first one (it hands out zeros for those), so a model can
/// be built once and every problem reported together.
struct CheckingBackend {
    tensors: HashMap<String, Tensor>,
    problems: Arc<Mutex<Problems>>,
}

impl SimpleBackend for CheckingBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut p = self
            .problems
            .lock()
            .map_err(|_| candle_core::Error::Msg("checkpoint check lock poisoned".into()))?;
        match self.tensors.get(name) {
            Some(t) if t.dims() == s.dims() => {
                p.used.push(name.to_string());
                t.to_dtype(dtype)?.to_device(dev)
            }
            Some(t) => {
                p.mismatched.push(ShapeMismatch {
                    name: name.to_string(),
                    expected: s.dims().to_vec(),
                    found: t.dims().to_vec(),
                });
                Tensor::zeros(s, dtype, dev)
            }
            None => {
                p.missing.push(name.to_string());
                Tensor::zeros(s, dtype, dev)
            }
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("cannot find tensor {name}"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// A [`VarBuilder`] over plain (non-trainable) checkpoint tensors, and the check to run once
/// the model is built.
pub struct StrictWeights {
    /// Builder to construct the model with.
    pub vb: VarBuilder<'static>,
    problems: Arc<Mutex<Problems>>,
    names: Vec<String>,
    path: std::path::PathBuf,
}

impl StrictWeights {
    /// Errors (listing the first mismatches) unless every tensor the model asked for was
    /// present with its shape; returns the report (unexpected keys are allowed).
    pub fn finish(self) -> Result<LoadReport> {
        let p = self
            .problems
            .lock()
            .map_err(|_| LinedetError::Config("checkpoint check lock poisoned".into()))?;
        let mut used: Vec<String> = p.used.clone();
        used.sort();
        used.dedup();
        let mut unexpected: Vec<String> = self
            .names
            .iter()
            .filter(|n| {
                used.binary_search(n).is_err() && !p.mismatched.iter().any(|m| &m.name == *n)
            })
            .cloned()
            .collect();
        unexpected.sort();
        let report = LoadReport {
            loaded: used,
            missing: p.missing.clone(),
            unexpected,
            skipped: vec![],
            mismatched: p.mismatched.clone(),
        };
        report.ensure_complete(&self.path)?;
        Ok(report)
    }
}

/// Reads `path` (legacy keys renamed) into a strict, non-trainable [`VarBuilder`]: the model
/// built from it builds no autograd graph.
pub fn strict_var_builder(path: &Path, device: &Device) -> Result<StrictWeights> {
    let tensors = rename_legacy_keys(read_checkpoint(path, device)?);
    Ok(strict_from_tensors(tensors, path, device))
}

/// [`strict_var_builder`] over tensors already in memory (`path` names them in errors).
pub fn strict_from_tensors(
    tensors: HashMap<String, Tensor>,
    path: &Path,
    device: &Device,
) -> StrictWeights {
    let names = tensors.keys().cloned().collect();
    let problems = Arc::new(Mutex::new(Problems::default()));
    let backend = CheckingBackend {
        tensors,
        problems: problems.clone(),
    };
    StrictWeights {
        vb: VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone()),
        problems,
        names,
        path: path.to_path_buf(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partial_load_reports_missing_unexpected_and_mismatched() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let _a = vb.get((2, 3), "a.weight").unwrap();
        let _b = vb.get(4, "b.bias").unwrap();
        let _c = vb.get(5, "c.bias").unwrap();
        let mut file = HashMap::new();
        file.insert(
            "a.weight".to_string(),
            Tensor::ones((2, 3), DType::F32, &dev).unwrap(),
        );
        file.insert(
            "b.bias".to_string(),
            Tensor::ones(6, DType::F32, &dev).unwrap(),
        );
        file.insert(
            "z.extra".to_string(),
            Tensor::ones(1, DType::F32, &dev).unwrap(),
        );
        file.insert(
            "class_embed.weight".to_string(),
            Tensor::ones(1, DType::F32, &dev).unwrap(),
        );
        let r = load_into_varmap(&vm, &file, "", &DETR_INIT_SKIP).unwrap();
        assert_eq!(r.loaded, vec!["a.weight"]);
        assert_eq!(r.missing, vec!["c.bias"]);
        assert_eq!(r.unexpected, vec!["z.extra"]);
        assert_eq!(r.skipped, vec!["class_embed.weight"]);
        assert_eq!(r.mismatched.len(), 1);
        assert_eq!(r.mismatched[0].found, vec![6]);
        let a = vm.data().lock().unwrap()["a.weight"]
            .as_tensor()
            .sum_all()
            .unwrap();
        assert_eq!(a.to_scalar::<f32>().unwrap(), 6.0);
        let err = r
            .ensure_complete(Path::new("x.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("c.bias") && err.contains("b.bias"), "{err}");
    }

    #[test]
    fn legacy_bbox_embed_keys_are_renamed() {
        let dev = Device::Cpu;
        let mut m = HashMap::new();
        m.insert(
            "bbox_embed.layers.0.weight".into(),
            Tensor::zeros(1, DType::F32, &dev).unwrap(),
        );
        m.insert(
            "letr.bbox_embed.layers.1.bias".into(),
            Tensor::zeros(1, DType::F32, &dev).unwrap(),
        );
        m.insert(
            "xbbox_embed.w".into(),
            Tensor::zeros(1, DType::F32, &dev).unwrap(),
        );
        let r = rename_legacy_keys(m);
        assert!(r.contains_key("lines_embed.layers.0.weight"));
        assert!(r.contains_key("letr.lines_embed.layers.1.bias"));
        assert!(r.contains_key("xbbox_embed.w"));
    }

    #[test]
    fn safetensors_round_trip_and_unknown_format() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let w = vb
            .get_with_hints(
                (3, 2),
                "layer.weight",
                Init::Randn {
                    mean: 0.,
                    stdev: 1.,
                },
            )
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        save_safetensors(&vm, &path).unwrap();
        assert_eq!(detect_format(&path).unwrap(), CheckpointFormat::Safetensors);
        let back = read_checkpoint(&path, &dev).unwrap();
        let diff = (&back["layer.weight"] - &w)
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap();
        assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
        let junk = dir.path().join("junk.bin");
        std::fs::write(&junk, b"hello world, not a checkpoint").unwrap();
        assert!(read_checkpoint(&junk, &dev).is_err());
        assert!(read_checkpoint(&dir.path().join("absent"), &dev).is_err());
    }
}
