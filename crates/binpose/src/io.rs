//! Reading scans by format and writing outputs atomically.

use std::io::Write;
use std::path::Path;

use anyhow::{bail, Context, Result};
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

/// Reads a scan (EXR or PLY, detected from the file).
pub fn read_scan(path: &Path) -> Result<Scan> {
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

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so that
/// readers never see a partial file and an existing file survives a failed write.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |tmp| {
        std::fs::File::create(tmp)
            .and_then(|mut f| f.write_all(bytes).and_then(|()| f.sync_all()))
            .with_context(|| format!("writing {}", tmp.display()))
    })
}

/// Runs `write` on a temporary path beside `path`, then renames it to `path`; the temporary
/// file is removed if `write` fails.
pub fn write_atomic_with(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    if !dir.is_dir() {
        bail!(
            "{}: the folder {} does not exist",
            path.display(),
            dir.display()
        );
    }
    let name = path
        .file_name()
        .with_context(|| format!("{}: not a file path", path.display()))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".tmp{}", std::process::id()));
    let tmp = dir.join(tmp_name);
    // Keep the extension last so format-by-extension writers see the right one.
    let tmp = match path.extension() {
        Some(ext) => {
            tmp.with_extension(format!("{}.{}", std::process::id(), ext.to_string_lossy()))
        }
        None => tmp,
    };
    if let Err(e) = write(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).with_context(|| {
        let _ = std::fs::remove_file(&tmp);
        format!(
            "moving the finished output into place at {}",
            path.display()
        )
    })
}
