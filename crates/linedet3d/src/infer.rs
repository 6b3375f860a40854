//! `binpose detect-raw`: the network on a raw tensor, the interface by which it is checked
//! against the reference. Keep it stable.
//!
//! Input: a safetensors file holding `input` `[B, 3, H, W]` f32 (already normalised; other
//! tensors are ignored). Output: a safetensors file with `pred_logits` `[B, Q, 2]` and
//! `pred_lines` `[B, Q, 6]` of the last decoder layer.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::checkpoint::LoadReport;
use crate::config::LetrConfig;
use crate::detector::Detector;
use crate::error::{LinedetError, Result};

/// Name of the input tensor.
pub const INPUT_TENSOR: &str = "input";

/// What [`detect_raw`] did.
#[derive(Debug, Clone)]
pub struct DetectRawSummary {
    /// Input shape `[B, 3, H, W]`.
    pub input_shape: Vec<usize>,
    /// Number of queries per image.
    pub num_queries: usize,
    /// How the weights loaded (unexpected keys are listed there).
    pub load: LoadReport,
}

/// Reads the `input` tensor `[B, 3, H, W]` of a safetensors file, as f32.
pub fn read_input(path: &Path, device: &Device) -> Result<Tensor> {
    let tensors = candle_core::safetensors::load(path, device).map_err(|e| {
        LinedetError::Input(format!("{}: reading safetensors: {e}", path.display()))
    })?;
    let x = tensors.get(INPUT_TENSOR).ok_or_else(|| {
        let mut names: Vec<&String> = tensors.keys().collect();
        names.sort();
        LinedetError::Input(format!(
            "{}: no tensor named `{INPUT_TENSOR}` (found {names:?})",
            path.display()
        ))
    })?;
    if x.rank() != 4 || x.dim(1)? != 3 {
        return Err(LinedetError::Input(format!(
            "{}: `{INPUT_TENSOR}` must be [B, 3, H, W], got {:?}",
            path.display(),
            x.dims()
        )));
    }
    let x = x.to_dtype(DType::F32)?;
    // A NaN or infinity spreads through every layer: the whole output would be NaN. The
    // reference's loader writes missing points as zeros, so a non-finite input is corrupt.
    let non_finite = x
        .flatten_all()?
        .to_vec1::<f32>()?
        .iter()
        .filter(|v| !v.is_finite())
        .count();
    if non_finite > 0 {
        return Err(LinedetError::Input(format!(
            "{}: `{INPUT_TENSOR}` holds {non_finite} NaN or infinite value(s); a normalised input has none (missing points are 0)",
            path.display()
        )));
    }
    Ok(x)
}

/// Runs the stage-`stage` network with the weights `weights` and the JSON configuration
/// `config` (the reference's argument names; unknown keys ignored, missing ones defaulted) on
/// the tensor `input` of `input`, writing `pred_logits` and `pred_lines` to `output`. On the
/// CPU; [`detect_raw_on`] takes a device.
pub fn detect_raw(
    weights: &Path,
    config: &Path,
    stage: u8,
    input: &Path,
    output: &Path,
) -> Result<DetectRawSummary> {
    detect_raw_on(weights, config, stage, input, output, &Device::Cpu)
}

/// [`detect_raw`] on `device` (see [`crate::device::parse_device`]).
pub fn detect_raw_on(
    weights: &Path,
    config: &Path,
    stage: u8,
    input: &Path,
    output: &Path,
    device: &Device,
) -> Result<DetectRawSummary> {
    let device = device.clone();
    let cfg = LetrConfig::from_json_file(config)?;
    let (model, load) = Detector::load(&cfg, stage, weights, &device)?;
    let x = read_input(input, &device)?;
    let out = model.infer(&x)?;
    let mut tensors = HashMap::new();
    tensors.insert("pred_logits".to_string(), out.pred_logits.contiguous()?);
    tensors.insert("pred_lines".to_string(), out.pred_lines.contiguous()?);
    candle_core::safetensors::save(&tensors, output).map_err(|e| LinedetError::Io {
        path: output.display().to_string(),
        source: std::io::Error::other(e.to_string()),
    })?;
    Ok(DetectRawSummary {
        input_shape: x.dims().to_vec(),
        num_queries: cfg.num_queries,
        load,
    })
}
