//! The crate's error type.

use std::path::PathBuf;

/// Everything that can stop training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A configuration value is invalid.
    #[error("invalid training configuration: {0}")]
    Config(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        source: std::io::Error,
    },
    /// A checkpoint is malformed or does not fit the model.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// The optimiser state does not fit the parameters.
    #[error("optimiser state: {0}")]
    OptimizerState(String),
    /// The data pipeline failed.
    #[error("data: {0}")]
    Data(String),
    /// The loss became NaN or infinite.
    #[error("stage {stage}, epoch {epoch}, step {step}: loss is not finite ({value})")]
    NonFiniteLoss {
        /// Training stage.
        stage: u8,
        /// Epoch (0-based).
        epoch: usize,
        /// Step within the epoch.
        step: usize,
        /// The loss value.
        value: f32,
    },
    /// A candle operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// The network failed.
    #[error(transparent)]
    Network(#[from] linedet3d::LinedetError),
    /// Matching or loss computation failed.
    #[error(transparent)]
    Loss(#[from] hungarian_loss::Error),
    /// A point cloud or dataset operation failed.
    #[error(transparent)]
    Cloud(#[from] bin_cloud::CloudError),
    /// The synthetic generator failed.
    #[error(transparent)]
    Synth(#[from] bin_synth::SynthError),
}

/// Result with [`TrainError`].
pub type Result<T> = std::result::Result<T, TrainError>;

impl TrainError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}
