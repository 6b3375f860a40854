//! `binpose convert`: EXR <-> PLY.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use bin_cloud::ply::PlyWriteOptions;
use bin_cloud::ExrWriteOptions;

use crate::io::{read_scan, write_atomic_with, ScanFormat};

/// Arguments of `binpose convert`.
///
/// EXR -> PLY writes the valid points (an organised PLY that keeps the grid size). PLY -> EXR
/// needs an organised PLY (width and height known); EXRs are written as OpenCV writes them:
/// float32, channels B,G,R holding X,Y,Z, ZIP compression.
#[derive(clap::Args)]
pub struct ConvertArgs {
    /// The input scan (.exr or .ply).
    pub input: PathBuf,
    /// The output file; its extension (.exr or .ply) picks the format.
    pub output: PathBuf,
}

/// Runs `binpose convert`.
pub fn run(args: ConvertArgs) -> Result<()> {
    let Some(format) = ScanFormat::from_extension(&args.output) else {
        bail!(
            "{}: unknown output format; use a .exr or .ply extension",
            args.output.display()
        );
    };
    let loaded = read_scan(&args.input)?;
    let cloud = loaded.cloud;
    write_atomic_with(&args.output, |tmp| match format {
        ScanFormat::Exr => {
            if cloud.height() == 1 {
                bail!(
                    "{}: an unorganised PLY (no obj_info num_cols/num_rows) has no image grid and cannot be written as EXR",
                    args.input.display()
                );
            }
            bin_cloud::write_exr(tmp, &cloud, &ExrWriteOptions::default())
                .with_context(|| format!("writing {}", args.output.display()))
        }
        ScanFormat::Ply => {
            let opts = PlyWriteOptions {
                organised: true,
                ..PlyWriteOptions::default()
            };
            bin_cloud::ply::write_ply(tmp, &cloud, None, &[], &opts)
                .with_context(|| format!("writing {}", args.output.display()))
        }
    })?;
    note!(
        "binpose: {} ({} x {}, {} valid points) -> {}",
        args.input.display(),
        cloud.width(),
        cloud.height(),
        cloud.valid_count(),
        args.output.display()
    );
    Ok(())
}
