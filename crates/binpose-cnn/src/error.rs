//! The crate's error type.

use std::path::{Path, PathBuf};

use thiserror::Error;

/// Errors of the CNN baseline: configuration, bundle files, input scans, training.
#[derive(Debug, Error)]
pub enum CnnError {
    /// An invalid configuration value.
    #[error("configuration: {0}")]
    Config(String),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A file exists but its content is not what this crate writes (format tag, JSON, tensors).
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A scan the network cannot use (no valid point, wrong size).
    #[error("input: {0}")]
    Input(String),
    /// The network produced something that is not a pose (non-finite or degenerate axes).
    #[error("output: {0}")]
    Output(String),
    /// Training data could not be produced.
    #[error("data: {0}")]
    Data(String),
    /// A tensor operation failed.
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
    /// A point-cloud or dataset operation failed.
    #[error(transparent)]
    Cloud(#[from] bin_cloud::CloudError),
    /// The synthetic generator failed.
    #[error(transparent)]
    Synth(#[from] bin_synth::SynthError),
    /// The backbone or a layer of linedet3d failed.
    #[error(transparent)]
    Linedet(#[from] linedet3d::LinedetError),
    /// The optimiser failed.
    #[error(transparent)]
    Train(#[from] binpose_train::TrainError),
}

impl CnnError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// A content error in `path`.
    pub fn format(path: &Path, message: impl Into<String>) -> Self {
        Self::Format {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

/// Result with [`CnnError`].
pub type Result<T, E = CnnError> = std::result::Result<T, E>;
