//! `cargo xtask synth`: render a synthetic dataset in the published layout (crate `bin-synth`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use bin_synth::{write_dataset, DatasetSpec, ExrCompression, SynthConfig};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `cargo xtask synth`.
#[derive(clap::Args)]
pub struct SynthArgs {
    /// Dataset root to write (dataset.json, scans/, bin_models/, lines/, previews/).
    #[arg(long)]
    pub out: PathBuf,
    /// Training scenes.
    #[arg(long, default_value_t = 75)]
    pub scenes: u32,
    /// Views (scans) per scene.
    #[arg(long, default_value_t = 20)]
    pub views: u32,
    /// Scan size WIDTHxHEIGHT, px (intrinsics scaled from the 2064x1544, fx = 2240 sensor).
    #[arg(long, default_value = "516x386")]
    pub size: String,
    /// Master seed (the same seed gives byte-identical files).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Held-out test scenes.
    #[arg(long, default_value_t = 0)]
    pub test_scenes: u32,
    /// Held-out validation scenes.
    #[arg(long, default_value_t = 0)]
    pub val_scenes: u32,
    /// Also write previews/<scene>/scan_NNN.png (depth colour map + ground-truth edges).
    #[arg(long)]
    pub previews: bool,
    /// EXR compression: rle (default; lossless, fast), zip16 (what OpenCV writes), zip1, piz,
    /// none.
    #[arg(long, default_value = "rle")]
    pub exr_compression: String,
    /// Largest fraction of the rim a view may leave outside the image (default 0.15; e.g.
    /// 0.4 for close views where the frame cuts the rim).
    #[arg(long, value_name = "FRACTION")]
    pub max_rim_outside: Option<f64>,
    /// Camera-to-rim distance range in mm (default 700 1800).
    #[arg(long, num_args = 2, value_names = ["NEAR", "FAR"])]
    pub distance_mm: Option<Vec<f64>>,
}

fn parse_compression(s: &str) -> anyhow::Result<ExrCompression> {
    Ok(match s.to_ascii_lowercase().as_str() {
        "none" => ExrCompression::None,
        "rle" => ExrCompression::Rle,
        "zip1" | "zips" => ExrCompression::Zip1,
        "zip16" | "zip" => ExrCompression::Zip16,
        "piz" => ExrCompression::Piz,
        other => bail!("--exr-compression {other:?}: expected none, rle, zip1, zip16 or piz"),
    })
}

fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--size {s:?}: expected WIDTHxHEIGHT, e.g. 516x386"))?;
    let w: u32 = w
        .trim()
        .parse()
        .with_context(|| format!("--size {s:?}: bad width"))?;
    let h: u32 = h
        .trim()
        .parse()
        .with_context(|| format!("--size {s:?}: bad height"))?;
    if w < 8 || h < 8 || w > 8192 || h > 8192 {
        bail!("--size {s:?}: each side must be within 8..=8192 px");
    }
    Ok((w, h))
}

/// Runs `cargo xtask synth`.
pub fn run(args: SynthArgs) -> anyhow::Result<()> {
    let (w, h) = parse_size(&args.size)?;
    let mut config = SynthConfig::for_size(w, h);
    if let Some(f) = args.max_rim_outside {
        if !(0.0..1.0).contains(&f) {
            bail!("--max-rim-outside must be in [0, 1), got {f}");
        }
        config.view.max_rim_outside_fraction = f;
    }
    if let Some(d) = &args.distance_mm {
        match d.as_slice() {
            &[near, far] if near.is_finite() && near > 0.0 && far.is_finite() && far > near => {
                config.view.distance_mm = (near, far);
            }
            _ => bail!("--distance-mm needs NEAR FAR in mm with 0 < NEAR < FAR, got {d:?}"),
        }
    }
    let spec = DatasetSpec {
        root: args.out.clone(),
        train_scenes: args.scenes,
        val_scenes: args.val_scenes,
        test_scenes: args.test_scenes,
        views_per_scene: args.views,
        seed: args.seed,
        config,
        previews: args.previews,
        exr_compression: parse_compression(&args.exr_compression)?,
    };
    let total = (args.scenes + args.val_scenes + args.test_scenes) as u64 * args.views as u64;
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} scans ({per_sec}, eta {eta})",
        )
        .context("progress bar template")?,
    );
    let start = Instant::now();
    let report = write_dataset(&spec, &|| bar.inc(1))
        .with_context(|| format!("writing the synthetic dataset to {}", args.out.display()))?;
    bar.finish();
    let secs = start.elapsed().as_secs_f64();
    let n = report.total_scans();
    println!(
        "wrote {n} scans ({} train / {} val / {} test; {} views given up) at {w}x{h} to {} in {secs:.1} s ({:.1} scans/s)",
        report.train.scans,
        report.val.scans,
        report.test.scans,
        report.train.skipped + report.val.skipped + report.test.skipped,
        args.out.display(),
        n as f64 / secs.max(1e-9),
    );
    println!(
        "lines dir: {}  bin models: {}",
        report.lines_dir.display(),
        report.model_ids.len()
    );
    Ok(())
}
