//! Reading scans by format and writing outputs atomically.

use std::path::Path;

use anyhow::{bail, Context, Result};
use bin_cloud::output::Outputs;
use bin_cloud::StructuredCloud;

/// Scan file formats the CLI reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScanFormat {
    /// OpenEXR.
    Exr,
    /// PLY.
    Ply,
}

impl ScanFormat {
    /// The format named by a path's extension.
    pub fn from_extension(path: &Path) -> Option<Self> {
        match path.extension()?.to_str()?.to_ascii_lowercase().as_str() {
            "exr" => Some(Self::Exr),
            "ply" => Some(Self::Ply),
            _ => None,
        }
    }

    /// The format of an existing file: its magic bytes, else its extension.
    pub fn detect(path: &Path) -> Result<Self> {
        let mut magic = [0u8; 4];
        let n = std::fs::File::open(path)
            .and_then(|mut f| std::io::Read::read(&mut f, &mut magic))
            .with_context(|| format!("reading {}", path.display()))?;
        if n == 4 && magic == [0x76, 0x2f, 0x31, 0x01] {
            return Ok(Self::Exr);
        }
        if n >= 3 && &magic[..3] == b"ply" {
            return Ok(Self::Ply);
        }
        match Self::from_extension(path) {
            Some(f) => Ok(f),
            None => bail!(
                "{}: not an OpenEXR or PLY file (no EXR/PLY signature and no .exr/.ply extension)",
                path.display()
            ),
        }
    }
}

/// A scan as read, with the number of points that were NaN or infinite in the file (they are
/// missing points in `cloud`).
pub struct Scan {
    /// The cloud; organised PLYs keep their grid, unorganised ones are `1 x N`.
    pub cloud: StructuredCloud,
    /// Points with a NaN or infinite coordinate in the file.
    pub non_finite_points: usize,
}

/// Reads a scan (EXR or PLY, detected from the file). Only regular files (or links to them)
/// are read: a FIFO, a device or a folder is refused before it is opened.
pub fn read_scan(path: &Path) -> Result<Scan> {
    let meta = std::fs::metadata(path).with_context(|| format!("reading {}", path.display()))?;
    if !meta.is_file() {
        // An I/O error (not a format error): the file system holds no scan there.
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!(
                "{}: not a regular file (a folder, FIFO or device); give a scan file",
                path.display()
            ),
        )
        .into());
    }
    match ScanFormat::detect(path)? {
        ScanFormat::Exr => {
            let loaded = bin_cloud::read_exr(path)?;
            Ok(Scan {
                cloud: loaded.cloud,
                non_finite_points: loaded.non_finite_points,
            })
        }
        ScanFormat::Ply => {
            let ply = bin_cloud::ply::read_ply(path)?;
            let non_finite_points = ply
                .points
                .iter()
                .filter(|p| !p.iter().all(|c| c.is_finite()))
                .count();
            let cloud = match ply.grid {
                Some((w, h)) => ply
                    .to_structured(w, h)
                    .with_context(|| format!("{}: organised PLY", path.display()))?,
                None => ply.to_unorganised()?,
            };
            Ok(Scan {
                cloud,
                non_finite_points,
            })
        }
    }
}

/// Writes `bytes` to `path` through [`bin_cloud::output`]: staged in a private folder, then
/// renamed over `path` (which must be absent or a regular file), so that readers never see a
/// partial file, an existing file survives a failed write and no planted link is followed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(bin_cloud::output::write_output(path, bytes)?)
}

/// Runs `write` on a staged path for `path` (see [`write_atomic`]), then moves it into place;
/// nothing is left behind if `write` fails.
pub fn write_atomic_with(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let mut out = Outputs::new();
    let staged = out.stage_path(path)?;
    write(&staged)?;
    Ok(out.commit()?)
}
