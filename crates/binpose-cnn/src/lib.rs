//! binpose-cnn: the direct-regression CNN baseline the paper compares with (Gajdosech et al.,
//! "6D Bin Pose Estimation", VISAPP 2022, code `gajdosech2/bin-detect`), written with candle.
//!
//! * [`model::CnnNet`]: ResNet-18 truncated after its third stage (stem + `layer1`..`layer3`,
//!   linedet3d's backbone with frozen batch norm), global average pooling, and three heads
//!   `Linear(C, 128) - LeakyReLU - Linear(128, 64) - LeakyReLU - Linear(64, 3)` predicting the
//!   bin's z axis, its y axis and its translation; [`config::CnnConfig`] with the presets
//!   [`config::CnnConfig::paper`] and [`config::CnnConfig::cpu`].
//! * [`loss`]: `angle(z) + angle(y) + w * L1(t)` with the baseline's clamped `acos`
//!   ([`ops::acos`] has its own backward pass; candle has no `acos`).
//! * [`pose`]: the ground truth canonicalised for the bin's 180-degree symmetry as the
//!   baseline's `dataset.py`, and the pose from the two predicted axes by Gram-Schmidt.
//! * [`train`]: Adam over the `bin-synth` stream (optionally mixed with a dataset), validation
//!   pose metrics, checkpoints with resumption, the model bundle ([`bundle`]).
//! * [`CnnEstimator`]: a bundle loaded for inference on scans of any resolution.
//!
//! `docs/cnn-baseline.md` records the choices and the measured figures.

pub mod bundle;
pub mod config;
pub mod data;
pub mod error;
pub mod estimator;
pub mod eval;
pub mod loss;
pub mod model;
pub mod ops;
pub mod pose;
pub mod train;

pub use config::CnnConfig;
pub use error::{CnnError, Result};
pub use estimator::{default_model_dir, CnnEstimator};
pub use eval::PoseMetrics;
pub use model::{CnnNet, CnnOutput};
pub use train::{train, CnnEpochRecord, CnnProgress, CnnTrainConfig, CnnTrainSummary};
