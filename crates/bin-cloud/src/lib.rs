//! Structured point clouds of bin scans and the published bin dataset.
//!
//! * [`StructuredCloud`]: an H x W grid of camera-frame points in millimetres (x right, y down,
//!   z forward), missing points exactly `[0, 0, 0]`.
//! * [`exr`]: OpenEXR read/write with explicit channel mapping (`B,G,R` -> X,Y,Z as OpenCV
//!   writes them, or `X,Y,Z`).
//! * [`ply`]: PLY export (points, colours, segments as edges) and import.
//! * [`resize`]: OpenCV `INTER_NEAREST_EXACT` resizing with the reference's aspect-keeping,
//!   centred zero padding; [`normalize`]: per-channel normalisation to the `[3, H, W]` input;
//!   [`augment`]: seeded cutout, crop and noise; [`input`]: a sample as network input.
//! * [`dataset`]: `dataset.json` in both published layouts, line annotations, bin models, the
//!   bin-height fallback, canonicalised ground truth and a scene-level splitter.
//!
//! The crate knows nothing of the network; see `docs/bin-cloud.md` for the formats.

pub mod augment;
pub mod bin_model;
pub mod catalog;
pub mod cloud;
pub mod dataset;
pub mod error;
pub mod exr;
pub mod input;
pub mod normalize;
pub mod output;
pub mod ply;
pub mod resize;

pub use catalog::BinCatalog;
pub use cloud::{is_valid_point, CloudStats, StructuredCloud, MAX_CLOUD_POINTS, MAX_CLOUD_SIDE};
pub use dataset::{Dataset, DatasetEntry, DatasetJson, Sample, Split};
pub use error::CloudError;
pub use exr::{read_exr, write_exr, ChannelLayout, ExrCompression, ExrWriteOptions, LoadedCloud};
pub use input::{prepare_input, NetworkInput};
pub use normalize::Normalization;
pub use resize::{fit_geometry, fit_into, fit_to_input, FitGeometry};
