//! The one way binpose writes output files: staged, then moved into place together.
//!
//! [`Outputs`] stages every output of a command in a private folder it creates beside each
//! destination (a fresh name, `create_dir` so it never reuses or follows what is there, mode
//! 0700 on Unix), so nothing planted in the destination folder (a symlink at a predictable
//! temporary name) is ever opened; writers may open their staged path by name. Destinations are
//! checked before anything is written and again before the moves: each must be absent or a
//! regular file (not a symlink, a folder, a FIFO or a device). [`Outputs::commit`] renames the
//! staged files over their destinations, in order; a failed command leaves every existing output
//! as it was, and the staging folders are removed either way.

use std::collections::hash_map::RandomState;
use std::hash::{BuildHasher, Hasher};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Why an output could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The destination exists and is not a regular file.
    #[error(
        "{path}: exists and is {what}, not a regular file; remove it or choose another output path"
    )]
    NotRegular {
        /// The destination.
        path: PathBuf,
        /// What it is.
        what: &'static str,
    },
    /// The destination's folder is missing.
    #[error("{path}: the folder {dir} does not exist")]
    NoFolder {
        /// The destination.
        path: PathBuf,
        /// Its folder.
        dir: PathBuf,
    },
    /// The path has no file name.
    #[error("{0}: not a file path")]
    NoFileName(PathBuf),
    /// The same destination twice in one command.
    #[error("{0}: the same output path is given twice")]
    Duplicate(PathBuf),
    /// An I/O error at a path.
    #[error("{path}: {source}")]
    Io {
        /// Where.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What a non-regular file system entry is, for messages.
fn kind_of(meta: &std::fs::Metadata) -> &'static str {
    let ft = meta.file_type();
    if ft.is_symlink() {
        return "a symbolic link";
    }
    if ft.is_dir() {
        return "a folder";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_fifo() {
            return "a FIFO";
        }
        if ft.is_char_device() || ft.is_block_device() {
            return "a device";
        }
        if ft.is_socket() {
            return "a socket";
        }
    }
    "not a regular file"
}

/// Checks that `path` is absent or a regular file (never following a link).
pub fn check_destination(path: &Path) -> Result<(), OutputError> {
    match std::fs::symlink_metadata(path) {
        Ok(meta) if meta.file_type().is_file() => Ok(()),
        Ok(meta) => Err(OutputError::NotRegular {
            path: path.to_path_buf(),
            what: kind_of(&meta),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(io_err(path)(e)),
    }
}

/// A hard-to-guess token (hash of a per-process random key, the time, the pid and a counter).
fn token() -> u64 {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let mut h = RandomState::new().build_hasher();
    h.write_u64(COUNTER.fetch_add(1, Ordering::Relaxed));
    h.write_u32(std::process::id());
    if let Ok(d) = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH) {
        h.write_u128(d.as_nanos());
    }
    h.finish()
}

/// Creates a fresh private folder in `dir` (never an existing one).
fn private_dir(dir: &Path) -> Result<PathBuf, OutputError> {
    for _ in 0..16 {
        let p = dir.join(format!(".binpose-stage-{:016x}", token()));
        let mut b = std::fs::DirBuilder::new();
        #[cfg(unix)]
        {
            use std::os::unix::fs::DirBuilderExt;
            b.mode(0o700);
        }
        match b.create(&p) {
            Ok(()) => return Ok(p),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(io_err(dir)(e)),
        }
    }
    Err(OutputError::Io {
        path: dir.to_path_buf(),
        source: std::io::Error::other("could not create a staging folder"),
    })
}

/// The outputs of one command, staged until [`Outputs::commit`].
#[derive(Debug, Default)]
pub struct Outputs {
    /// (destination folder, its staging folder).
    stages: Vec<(PathBuf, PathBuf)>,
    /// (staged file, destination).
    files: Vec<(PathBuf, PathBuf)>,
}

impl Outputs {
    /// No outputs yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Checks `paths` up front (each absent or a regular file, its folder present, none
    /// twice), so that a command fails before it computes or writes anything.
    pub fn check_all<'a>(paths: impl IntoIterator<Item = &'a Path>) -> Result<(), OutputError> {
        let mut seen: Vec<PathBuf> = Vec::new();
        for p in paths {
            check_destination(p)?;
            folder_of(p)?;
            let key = p.to_path_buf();
            if seen.contains(&key) {
                return Err(OutputError::Duplicate(key));
            }
            seen.push(key);
        }
        Ok(())
    }

    /// The staged path for destination `path` (same file name, in a private folder beside it)
    /// for a writer that opens files by name; the file is moved to `path` by
    /// [`Outputs::commit`].
    pub fn stage_path(&mut self, path: &Path) -> Result<PathBuf, OutputError> {
        check_destination(path)?;
        if self.files.iter().any(|(_, d)| d == path) {
            return Err(OutputError::Duplicate(path.to_path_buf()));
        }
        let dir = folder_of(path)?;
        let name = path
            .file_name()
            .ok_or_else(|| OutputError::NoFileName(path.to_path_buf()))?;
        let stage = match self.stages.iter().find(|(d, _)| *d == dir) {
            Some((_, s)) => s.clone(),
            None => {
                let s = private_dir(&dir)?;
                self.stages.push((dir, s.clone()));
                s
            }
        };
        let staged = stage.join(name);
        self.files.push((staged.clone(), path.to_path_buf()));
        Ok(staged)
    }

    /// Stages `bytes` for `path`.
    pub fn stage_bytes(&mut self, path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
        let staged = self.stage_path(path)?;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&staged)
            .map_err(io_err(&staged))?;
        f.write_all(bytes).map_err(io_err(path))?;
        f.sync_all().map_err(io_err(path))?;
        Ok(())
    }

    /// Moves every staged file over its destination (each checked again first), then removes
    /// the staging folders.
    pub fn commit(mut self) -> Result<(), OutputError> {
        for (_, dest) in &self.files {
            check_destination(dest)?;
        }
        for (staged, dest) in std::mem::take(&mut self.files) {
            let meta = std::fs::symlink_metadata(&staged).map_err(io_err(&dest))?;
            if !meta.file_type().is_file() {
                return Err(OutputError::NotRegular {
                    path: dest,
                    what: kind_of(&meta),
                });
            }
            std::fs::rename(&staged, &dest).map_err(io_err(&dest))?;
        }
        Ok(())
    }
}

impl Drop for Outputs {
    fn drop(&mut self) {
        for (_, stage) in &self.stages {
            let _ = std::fs::remove_dir_all(stage);
        }
    }
}

/// The folder of `path` (`.` for a bare name), which must exist.
fn folder_of(path: &Path) -> Result<PathBuf, OutputError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !dir.is_dir() {
        return Err(OutputError::NoFolder {
            path: path.to_path_buf(),
            dir,
        });
    }
    Ok(dir)
}

/// Writes one output: `bytes` to `path` through [`Outputs`].
pub fn write_output(path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
    let mut out = Outputs::new();
    out.stage_bytes(path, bytes)?;
    out.commit()
}
