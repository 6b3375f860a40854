//! The JSON files of `binpose pose-from-lines`: cases in, poses out.
//!
//! Input (`CasesFile`):
//! `{"cases": [{"lines": [[x1,y1,z1,x2,y2,z2], ...], "scores": [...], "bin_height": H,
//! "normalized": {"means": [mx,my,mz], "stds": [sx,sy,sz]}, "bin_length": L, "bin_width": W}]}`
//! where `normalized`, `bin_length` and `bin_width` are optional (mm). With `normalized` the
//! lines are network outputs and are mapped back to mm first (`line * std + mean`).
//!
//! Output (`PosesFile`), one entry per case in order:
//! `{"poses": [{"R": [[r00,r01,r02],[r10,r11,r12],[r20,r21,r22]], "t": [x,y,z]} | {"error": "..."}]}`.
//! A bad case gets its own `error` entry; the other cases are still solved. This shape is the
//! interface the geometry is checked against the reference implementation with: keep it stable.

use serde::{Deserialize, Serialize};

use crate::robust::{robust_pose_from_segments, RobustConfig};
use crate::{pose_from_segments, segments_from_lines, GeomError, Normalization, Pose};

/// Normalisation statistics as written in a case (`"normalized": {"means": .., "stds": ..}`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormalizedSpec {
    /// Per-axis means `[x, y, z]` (mm).
    pub means: Vec<f64>,
    /// Per-axis standard deviations `[x, y, z]` (mm).
    pub stds: Vec<f64>,
}

/// One pose problem: predicted lines, their scores and the bin's size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Case {
    /// `[n][6]` lines `[x1, y1, z1, x2, y2, z2]` (mm, or normalised when `normalized` is set).
    pub lines: Vec<Vec<f64>>,
    /// `[n]` confidence of each line.
    pub scores: Vec<f64>,
    /// Bin height (mm); the pose's origin is the bin's centre, `bin_height / 2` below the top.
    pub bin_height: f64,
    /// Present when `lines` are normalised network outputs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normalized: Option<NormalizedSpec>,
    /// Outer length of the bin's top (mm); used by the robust solver, estimated when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bin_length: Option<f64>,
    /// Outer width of the bin's top (mm); used by the robust solver, estimated when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bin_width: Option<f64>,
}

/// The input file: `{"cases": [...]}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CasesFile {
    /// The cases, solved independently and in order.
    pub cases: Vec<Case>,
}

/// One solved case: a rotation and translation, or why there is none.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PoseEntry {
    /// A pose: `R` (rows of the bin -> camera rotation) and `t` (mm).
    Pose {
        /// Rotation rows, `R[r][c]`.
        #[serde(rename = "R")]
        rotation_rows: [[f64; 3]; 3],
        /// Translation (mm).
        #[serde(rename = "t")]
        translation_mm: [f64; 3],
    },
    /// The case could not be solved.
    Error {
        /// What was wrong with the case.
        error: String,
    },
}

impl PoseEntry {
    /// The entry for a pose.
    pub fn from_pose(pose: &Pose) -> Self {
        let t = pose.translation_mm;
        PoseEntry::Pose {
            rotation_rows: pose.rotation_rows(),
            translation_mm: [t.x, t.y, t.z],
        }
    }

    /// The pose of a `Pose` entry (validating the rotation), `None` for an `Error` entry.
    pub fn to_pose(&self) -> Option<Result<Pose, GeomError>> {
        match self {
            PoseEntry::Pose {
                rotation_rows,
                translation_mm,
            } => Some(Pose::from_rotation_rows(*rotation_rows, *translation_mm)),
            PoseEntry::Error { .. } => None,
        }
    }
}

/// The output file: `{"poses": [...]}`, one entry per case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PosesFile {
    /// One entry per input case, in order.
    pub poses: Vec<PoseEntry>,
}

/// Which pose procedure solves the cases.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Solver {
    /// The paper's procedure, [`pose_from_segments`].
    #[default]
    Paper,
    /// The consensus solver, [`robust_pose_from_segments`].
    Robust(RobustConfig),
}

/// Solve one case with `solver`.
///
/// For the robust solver the top's size comes from `bin_length`/`bin_width` when both are
/// present and is estimated from the segments otherwise (see [`robust_pose_from_segments`]).
pub fn solve_case(case: &Case, solver: &Solver) -> Result<Pose, GeomError> {
    let norm = match &case.normalized {
        Some(spec) => Some(Normalization::from_slices(&spec.means, &spec.stds)?),
        None => None,
    };
    let segments = segments_from_lines(&case.lines, norm.as_ref())?;
    match solver {
        Solver::Paper => pose_from_segments(&segments, &case.scores, case.bin_height),
        Solver::Robust(cfg) => {
            let top = match (case.bin_length, case.bin_width) {
                (Some(l), Some(w)) => Some([l, w]),
                _ => None,
            };
            robust_pose_from_segments(&segments, &case.scores, case.bin_height, top, cfg)
                .map(|fit| fit.pose)
        }
    }
}

/// Solve every case; a failing case gets an `{"error": "case N: ..."}` entry, never aborting
/// the others.
pub fn solve_cases(cases: &CasesFile, solver: &Solver) -> PosesFile {
    PosesFile {
        poses: cases
            .cases
            .iter()
            .enumerate()
            .map(|(i, case)| match solve_case(case, solver) {
                Ok(pose) => PoseEntry::from_pose(&pose),
                Err(e) => PoseEntry::Error {
                    error: format!("case {i}: {e}"),
                },
            })
            .collect(),
    }
}
