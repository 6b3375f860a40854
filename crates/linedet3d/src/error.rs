//! Error type of the network crate.

/// Errors of model construction, checkpoint I/O and inference.
#[derive(Debug, thiserror::Error)]
pub enum LinedetError {
    /// A tensor operation failed (shapes, dtypes, ...).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A configuration value is invalid or unsupported.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A checkpoint file could not be read or does not fit the model.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The checkpoint file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// An input tensor is missing or has the wrong shape.
    #[error("input: {0}")]
    Input(String),
    /// The device asked for is unknown, not built in or not present.
    #[error("device {spec:?}: {message}")]
    Device {
        /// What the user asked for (`cpu`, `cuda`, `cuda:1`).
        spec: String,
        /// What is wrong and what to do.
        message: String,
    },
}

/// Result with [`LinedetError`].
pub type Result<T> = std::result::Result<T, LinedetError>;
