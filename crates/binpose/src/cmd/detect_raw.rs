//! `binpose detect-raw`: the network alone, on an already normalised tensor.

use std::path::PathBuf;

use anyhow::{Context, Result};

/// Arguments of `binpose detect-raw`.
///
/// Runs the network in inference mode on the tensor named `input` (`[B, 3, H, W]`, f32,
/// already normalised; other tensors in the file are ignored) and writes `pred_logits`
/// `[B, Q, 2]` and `pred_lines` `[B, Q, 6]`. The configuration is a JSON object with the
/// reference's argument names (`backbone`, `hidden_dim`, `nheads`, `enc_layers`, ...); keys it
/// does not use are ignored, missing ones take the reference's defaults. This is the interface
/// by which the network is checked against the reference implementation.
#[derive(clap::Args)]
pub struct DetectRawArgs {
    /// Weights: safetensors or a zip-format PyTorch .pth (state dict, or under "model").
    #[arg(long)]
    pub weights: PathBuf,
    /// Network configuration (JSON, reference argument names).
    #[arg(long)]
    pub config: PathBuf,
    /// 1: the coarse model (LETR); 2: the fine model (LETRstack).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub stage: u8,
    /// Input safetensors file holding `input` [B, 3, H, W].
    #[arg(long)]
    pub input: PathBuf,
    /// Output safetensors file (`pred_logits`, `pred_lines`).
    #[arg(long)]
    pub output: PathBuf,
    /// Where the network runs: cpu, cuda or cuda:N. CUDA needs a build with `--features
    /// cuda` and an NVIDIA GPU (docs/gpu.md).
    #[arg(long, default_value = "cpu", value_parser = linedet3d::device::DeviceSpec::parse_arg)]
    pub device: linedet3d::device::DeviceSpec,
}

/// Runs `binpose detect-raw`.
pub fn run(args: DetectRawArgs) -> Result<()> {
    let device = args.device.open()?;
    let mut summary = None;
    crate::io::write_atomic_with(&args.output, |tmp| {
        summary = Some(
            linedet3d::infer::detect_raw_on(
                &args.weights,
                &args.config,
                args.stage,
                &args.input,
                tmp,
                &device,
            )
            .with_context(|| format!("detect-raw with weights {}", args.weights.display()))?,
        );
        Ok(())
    })?;
    if let Some(s) = summary {
        note!(
            "binpose: input {:?}, {} queries -> {}",
            s.input_shape,
            s.num_queries,
            args.output.display()
        );
        if !s.load.unexpected.is_empty() {
            note!(
                "binpose: {} tensor(s) in the weights were not used (first: {})",
                s.load.unexpected.len(),
                s.load.unexpected[0]
            );
        }
    }
    Ok(())
}
