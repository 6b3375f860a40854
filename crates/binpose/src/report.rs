//! What a prediction reports: the JSON of `binpose predict --json`, and the dictionary of the
//! Python package's `Prediction.to_dict()` (one type, so the two cannot drift apart).

use std::path::Path;

use binpose_geom::refine::FitQuality;
use serde::Serialize;

use crate::pipeline::{BinSize, Detections, Estimate, TopSource};

/// One detected segment.
#[derive(Clone, Debug, Serialize)]
pub struct SegmentReport {
    /// First endpoint, camera frame, mm.
    pub p1_mm: [f64; 3],
    /// Second endpoint, camera frame, mm.
    pub p2_mm: [f64; 3],
    /// Line probability.
    pub score: f64,
}

/// A bin pose with everything that came with it.
#[derive(Clone, Debug, Serialize)]
pub struct Prediction {
    /// The scan file, when the prediction came from one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scan: Option<String>,
    /// Bin -> camera, 4x4 row-major, mm.
    pub transform: [[f64; 4]; 4],
    /// The bin centre in the camera frame, mm.
    pub translation_mm: [f64; 3],
    /// The rotation bin -> camera as a unit quaternion `[w, x, y, z]`.
    pub quaternion_wxyz: [f64; 4],
    /// The network's segments, best score first.
    pub segments: Vec<SegmentReport>,
    /// The solver that gave the pose (another than asked for when that one failed: see
    /// `note`).
    pub solver: &'static str,
    /// The solver's residual (see [`Estimate::residual_mm`]), mm.
    pub residual_mm: f64,
    /// Whether the rim's fit to the scan passes the reliability thresholds.
    pub reliable: bool,
    /// The rim's fit to the scan (absent when the top size is unknown).
    pub fit: Option<FitQuality>,
    /// A warning about the estimate.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    /// The bin height the pose used, mm.
    pub bin_height_mm: f64,
    /// `[length, width]` of the top the pose used (mm), when known.
    pub top_mm: Option<[f64; 2]>,
    /// Where `top_mm` came from: `given`, `scan` (measured, per axis), `segments`, `unknown`.
    pub top_source: TopSource,
    /// Height of the posed bin's lowest bottom corner above the support the scan shows beside
    /// it (mm; absent when none is seen): more than 5 mm below 0, the pose is not reliable.
    pub support_mm: Option<f64>,
    /// The scan's depth noise on the posed rim (mm, one standard deviation; absent when the top
    /// size is unknown or too few rim points lie on the grid).
    pub noise_mm: Option<f64>,
    /// The fraction of the posed outline inside the scan's frame (absent when the top size is
    /// unknown or the scan's grid is not one camera's image).
    pub in_view: Option<f64>,
    /// The score `reliable` compares with 0.7: the fit's score with the residuals' scale
    /// widened to three times `noise_mm` (at most 12 mm) where that exceeds 3 mm and, when at
    /// least half the outline is in the frame and that part is covered at least 0.8, the
    /// coverage counted over that part (absent when not scored).
    pub reliability_score: Option<f64>,
}

impl Prediction {
    /// The report of an estimate solved from `dets` for a bin of `size`.
    pub fn new(scan: Option<&Path>, dets: &Detections, e: &Estimate, size: &BinSize) -> Self {
        let t = e.pose.translation_mm;
        Self {
            scan: scan.map(|p| p.display().to_string()),
            transform: e.pose.to_matrix4_row_major(),
            translation_mm: [t.x, t.y, t.z],
            quaternion_wxyz: e.pose.quaternion_wxyz(),
            segments: dets
                .segments_mm
                .iter()
                .zip(&dets.scores)
                .map(|(s, &score)| SegmentReport {
                    p1_mm: [s[0], s[1], s[2]],
                    p2_mm: [s[3], s[4], s[5]],
                    score,
                })
                .collect(),
            solver: e.solver.name(),
            residual_mm: e.residual_mm,
            reliable: e.reliable,
            fit: e.fit,
            note: e.note.clone(),
            bin_height_mm: size.height_mm,
            top_mm: e.top_mm,
            top_source: e.top_source,
            support_mm: e.support_mm,
            noise_mm: e.noise_mm,
            in_view: e.in_view,
            reliability_score: e.reliability_score(),
        }
    }
}
