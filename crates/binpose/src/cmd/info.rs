//! `binpose info`: what is in a scan.

use std::path::PathBuf;

use anyhow::Result;
use serde::Serialize;

use crate::io::read_scan;

/// Arguments of `binpose info`.
#[derive(clap::Args)]
pub struct InfoArgs {
    /// The scan (.exr or .ply).
    pub scan: PathBuf,
    /// Print exactly one JSON object on stdout instead of text.
    #[arg(long)]
    pub json: bool,
}

/// The `--json` output. Ranges and means are over the valid points (`null` when there are
/// none); `nan_points` counts points with a NaN or infinite coordinate in the file, which are
/// treated as missing.
#[derive(Serialize)]
struct Info {
    width: usize,
    height: usize,
    valid_points: usize,
    nan_points: usize,
    min_mm: Option<[f64; 3]>,
    max_mm: Option<[f64; 3]>,
    mean_mm: Option<[f64; 3]>,
}

/// Runs `binpose info`.
pub fn run(args: InfoArgs) -> Result<()> {
    let loaded = read_scan(&args.scan)?;
    let cloud = &loaded.cloud;
    let stats = cloud.stats();
    let info = Info {
        width: cloud.width(),
        height: cloud.height(),
        valid_points: stats.map_or(0, |s| s.valid_points),
        nan_points: loaded.non_finite_points,
        min_mm: stats.map(|s| s.min_mm),
        max_mm: stats.map(|s| s.max_mm),
        mean_mm: stats.map(|s| s.mean_mm),
    };
    if args.json {
        out!("{}", serde_json::to_string(&info)?)?;
        return Ok(());
    }
    let total = info.width * info.height;
    out!("scan        {}", args.scan.display())?;
    out!(
        "size        {} x {} ({} pixels)",
        info.width,
        info.height,
        total
    )?;
    out!(
        "valid       {} ({:.1}%)",
        info.valid_points,
        100.0 * info.valid_points as f64 / total.max(1) as f64
    )?;
    out!("NaN/Inf     {} (treated as missing)", info.nan_points)?;
    let fmt = |v: Option<[f64; 3]>| match v {
        Some([x, y, z]) => format!("x {x:10.2}  y {y:10.2}  z {z:10.2}"),
        None => "-".to_string(),
    };
    out!("min (mm)    {}", fmt(info.min_mm))?;
    out!("max (mm)    {}", fmt(info.max_mm))?;
    out!("mean (mm)   {}", fmt(info.mean_mm))?;
    Ok(())
}
