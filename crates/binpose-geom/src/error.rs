//! The error type of every fallible function in this crate.

use thiserror::Error;

/// What went wrong while building a pose or solving for one.
///
/// Indices are positions in the caller's slices (segment `i` is `segments[i]`).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GeomError {
    /// Fewer segments than the solver needs.
    #[error("{got} segment(s) given, at least {min} needed")]
    TooFewSegments {
        /// Number of segments given.
        got: usize,
        /// Minimum the solver needs.
        min: usize,
    },
    /// The score slice does not have one score per segment.
    #[error("{scores} score(s) given for {segments} segment(s)")]
    ScoreCountMismatch {
        /// Number of segments.
        segments: usize,
        /// Number of scores.
        scores: usize,
    },
    /// A NaN or infinite coordinate, score or parameter.
    #[error("non-finite value in {what}")]
    NonFinite {
        /// Which input holds it, e.g. "segment 3" or "score 0".
        what: String,
    },
    /// A segment endpoint farther from the camera than [`crate::MAX_RANGE_MM`].
    #[error("{what} is {distance_mm:.3e} mm from the camera, beyond the {max_mm} mm any 3D camera measures (check the units: millimetres)")]
    OutOfRange {
        /// Which input, e.g. "segment 3".
        what: String,
        /// Its distance from the camera, mm.
        distance_mm: f64,
        /// [`crate::MAX_RANGE_MM`].
        max_mm: f64,
    },
    /// A selected segment whose endpoints coincide (its direction is undefined).
    #[error("segment {index} has zero length ({length_mm} mm)")]
    ZeroLengthSegment {
        /// Index of the segment.
        index: usize,
        /// Its length in mm.
        length_mm: f64,
    },
    /// The endpoints do not span a plane (all on one line or one point).
    #[error(
        "segment endpoints are collinear: no plane normal (singular values {singular_values:?})"
    )]
    Collinear {
        /// Singular values of the centred endpoint matrix, descending.
        singular_values: [f64; 3],
    },
    /// The long-side direction is parallel to the plane normal (Gram-Schmidt fails).
    #[error("long-side direction is parallel to the plane normal")]
    DirectionParallelToNormal,
    /// The bin height is zero, negative or not finite.
    #[error("bin height must be a positive number of mm, got {value}")]
    NonPositiveBinHeight {
        /// The value given.
        value: f64,
    },
    /// A bin length or width that is zero, negative or not finite.
    #[error("bin {what} must be a positive number of mm, got {value}")]
    NonPositiveBinSize {
        /// "length" or "width".
        what: &'static str,
        /// The value given.
        value: f64,
    },
    /// A bin dimension outside [`crate::MIN_BIN_SIDE_MM`] - [`crate::MAX_BIN_SIDE_MM`].
    #[error("bin {what} of {value} mm is outside the plausible range 10 mm - 5 m (check the units: millimetres)")]
    ImplausibleBinSize {
        /// "length", "width" or "height".
        what: &'static str,
        /// The value given.
        value: f64,
    },
    /// A 4x4 matrix or rotation that is not a rigid transform.
    #[error("not a rigid transform: {reason}")]
    NotRigid {
        /// What is wrong (non-orthonormal rotation, det, last row...).
        reason: String,
    },
    /// A line that does not have 6 coordinates.
    #[error("line {index} has {len} values, expected 6 (x1,y1,z1,x2,y2,z2)")]
    BadLine {
        /// Index of the line.
        index: usize,
        /// Number of values it has.
        len: usize,
    },
    /// Normalisation statistics that are unusable (wrong length or non-finite).
    #[error("bad normalization: {reason}")]
    BadNormalization {
        /// What is wrong.
        reason: String,
    },
    /// The robust solver found no plane supported by enough segments.
    #[error("no top plane found: {reason}")]
    NoPlane {
        /// Why the consensus failed.
        reason: String,
    },
    /// The robust solver could not fit a rectangle to the in-plane segments.
    #[error("no rectangle fit: {reason}")]
    NoRectangle {
        /// Why the fit failed.
        reason: String,
    },
}
