//! Pose metrics of a network on held-out scans (the paper's e_TE in cm and e_RE in degrees,
//! symmetric, from `pose_metrics`).

use bin_cloud::Normalization;
use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::data::ValScan;
use crate::estimator::estimate_with;
use crate::model::CnnNet;

/// Summary of pose errors over a set of scans.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseMetrics {
    /// Scans evaluated.
    pub scans: usize,
    /// Scans without a pose (an error from the network or the metric).
    pub failures: usize,
    /// Mean e_TE, cm.
    pub mean_ete_cm: f64,
    /// Median e_TE, cm.
    pub median_ete_cm: f64,
    /// Mean symmetric e_RE, degrees.
    pub mean_ere_deg: f64,
    /// Median symmetric e_RE, degrees.
    pub median_ere_deg: f64,
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn median(v: &[f64]) -> f64 {
    pose_metrics::Stats::of(v).map_or(f64::NAN, |s| s.median)
}

/// Errors of every scan (`None` where no pose came out), in order.
pub fn scan_errors(
    net: &CnnNet,
    normalization: &Normalization,
    scans: &[ValScan],
) -> Vec<Option<pose_metrics::PoseErrors>> {
    scans
        .iter()
        .map(|s| {
            let pose = estimate_with(net, normalization, &s.cloud, &Device::Cpu).ok()?;
            pose_metrics::pose_errors(
                &s.r_gt,
                &s.t_gt_mm,
                pose.rotation.matrix(),
                &pose.translation_mm,
            )
            .ok()
        })
        .collect()
}

/// Mean and median errors of `net` on `scans`.
pub fn evaluate(net: &CnnNet, normalization: &Normalization, scans: &[ValScan]) -> PoseMetrics {
    let errs = scan_errors(net, normalization, scans);
    let ok: Vec<_> = errs.iter().flatten().collect();
    let te: Vec<f64> = ok.iter().map(|e| e.e_te_cm).collect();
    let re: Vec<f64> = ok.iter().map(|e| e.e_re_deg).collect();
    PoseMetrics {
        scans: scans.len(),
        failures: errs.len() - ok.len(),
        mean_ete_cm: mean(&te),
        median_ete_cm: median(&te),
        mean_ere_deg: mean(&re),
        median_ere_deg: median(&re),
    }
}
