//! Synthetic structured-light scans of bins, in the published dataset's layout or streamed
//! straight into memory.
//!
//! The paper ("Detecting 3D Line Segments for 6DoF Pose Estimation with Limited Data") finds
//! that synthetic scans make the detector much better when real data is scarce. This crate
//! renders them:
//!
//! * [`scene`]: a floor (sometimes a pallet or table), one open-top [`BinModel`] (walls 3-10 mm,
//!   optional flange, draft, rounded corners) with clutter inside and distractors around it.
//! * [`camera`] + [`render`]: a pinhole camera 700-1800 mm from the bin looking down at up to
//!   40 degrees, exact analytic ray casting accelerated by a screen-space tile grid
//!   ([`raycast`]), and the [`sensor`] model (range-squared noise, grazing dropouts, projector
//!   shadows, flying pixels, blobs). Missing points are exactly `[0, 0, 0]`.
//! * [`dataset`]: `ROOT/dataset.json`, `ROOT/scans/<scene>/scan_NNN_positions.exr`,
//!   `ROOT/bin_models/bin_NNN.stl`, `ROOT/lines/bin_NNN.txt`, optional previews.
//! * [`stream`]: an endless, seeded, reproducible producer of samples at the network's input
//!   size on its own thread.
//!
//! Every random decision is keyed to a seed derived from the master seed and the sample's
//! indices (and, per pixel, its working-image coordinates), so the output does not depend on
//! thread scheduling: the same seed gives byte-identical files.

pub mod bin_model;
pub mod camera;
pub mod dataset;
pub mod generator;
pub mod preview;
pub mod primitives;
pub mod raycast;
pub mod render;
pub mod rng;
pub mod scene;
pub mod sensor;
pub mod stream;

pub use bin_cloud::ExrCompression;
pub use bin_model::{BinModel, Construction};
pub use camera::Intrinsics;
pub use dataset::{write_dataset, DatasetReport, DatasetSpec};
pub use generator::{
    render_view, render_with_camera, sample_scene, SampleTruth, SynthConfig, SynthSample,
};
pub use render::{PixelGrid, ScanStats, ViewConfig};
pub use scene::{Scene, SceneConfig};
pub use sensor::{SensorConfig, SensorParams};
pub use stream::{spawn_stream, StreamConfig, SynthStream};

use std::path::PathBuf;

/// Errors of the generator.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A cloud or dataset file could not be built or written.
    #[error(transparent)]
    Cloud(#[from] bin_cloud::CloudError),
    /// A file could not be written.
    #[error("writing {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        source: std::io::Error,
    },
    /// A preview image could not be encoded.
    #[error("encoding preview {path}: {message}")]
    Png {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The configuration cannot work.
    #[error("invalid configuration: {0}")]
    Config(String),
}
