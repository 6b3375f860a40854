//! binpose-train: the training engine of the LeTR 3D bin detector ("Detecting 3D Line
//! Segments for 6DoF Pose Estimation with Limited Data").
//!
//! * [`config`]: [`TrainConfig`] with the paper's staged schedule ([`TrainConfig::paper`]) and
//!   a CPU schedule ([`TrainConfig::cpu`]).
//! * [`data`]: sample sources (the `bin-synth` stream, a dataset in the published layout),
//!   the deterministic per-epoch plan that mixes them, cutout, normalisation, batching, and a
//!   worker thread ([`data::DataPipeline`]).
//! * [`optim`]: AdamW with parameter groups, in-place updates, saveable state and global-norm
//!   clipping; [`schedule`]: step drops, warm-up + cosine, constant.
//! * [`checkpoint`]: atomic checkpoints (weights, optimiser state, position, configuration,
//!   normalisation) in one safetensors file.
//! * [`trainer`]: [`Trainer`] / [`train`], the loop over stages and epochs, with a progress
//!   callback, a JSON-lines log and resumption.
//! * [`init`] and [`seed`]: seeded weight initialisation and seed derivation, so a run is
//!   reproducible for a seed (on one thread).

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod error;
pub mod init;
pub mod optim;
pub mod schedule;
pub mod seed;
pub mod trainer;

pub use config::{DataConfig, DatasetSource, StageConfig, TrainConfig};

/// The machine in words for training records and reports: `"N cores, CPU model"` (the model
/// from `/proc/cpuinfo` where there is one).
pub fn machine() -> String {
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_default();
    format!("{cpus} cores, {model}")
}
pub use error::{Result, TrainError};
pub use optim::{AdamW, AdamWConfig, ParamGroup};
pub use schedule::LrSchedule;
pub use trainer::{
    read_log, train, EpochRecord, NoHooks, Progress, ProgressFn, TrainHooks, TrainOptions,
    TrainSummary, Trainer,
};
