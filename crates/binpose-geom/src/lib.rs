//! Bin pose from 3D line segments.
//!
//! The paper ("Detecting 3D Line Segments for 6DoF Pose Estimation with Limited Data") detects
//! the four top edges of an industrial bin as 3D segments and turns them into a 6DoF pose. This
//! crate holds that geometry, free of the network:
//!
//! * [`Segment3`], [`Pose`] (bin -> camera, mm) and their conversions;
//! * [`pose_from_segments`]: the paper's procedure exactly as the reference implementation
//!   computes it (see `docs/geometry.md`);
//! * [`robust::robust_pose_from_segments`]: a consensus solver that uses every prediction and
//!   the bin's known size (the paper's future work);
//! * [`cases`]: the JSON case/pose files of `binpose pose-from-lines`.
//!
//! All lengths are millimetres in the camera frame (x right, y down, z forward).

mod error;
mod paper;
mod pose;
mod segment;

pub mod cases;
pub mod frame;
pub mod rectfit;
pub mod refine;
pub mod robust;
pub mod topsize;

pub use error::GeomError;

/// Farthest a segment endpoint (a measured point) may be from the camera, mm: 100 m, far beyond
/// the working range of any structured-light or time-of-flight camera. Inputs beyond it are
/// corrupt data or the wrong units, and a pose from them would be made up.
pub const MAX_RANGE_MM: f64 = 100_000.0;
pub use paper::{
    merge_closest, plane_normal_svd, pose_from_segments, reference_length_mm, top_k_by_score,
    COLLINEAR_RATIO, MERGED_POINTS, MIN_SEGMENT_LENGTH_MM, PAPER_SEGMENTS, PARALLEL_RATIO,
};
pub use pose::{Pose, RIGIDITY_TOLERANCE};
pub use robust::{BinDimensions, RobustConfig, RobustFit, MAX_BIN_SIDE_MM, MIN_BIN_SIDE_MM};
pub use segment::{segments_from_lines, Normalization, Segment3};
