//! The pose methods that `cargo xtask eval --method` and `cargo xtask compare` run on a split:
//! the LeTR 3D detector with each pose solver, the 2022 CNN baseline (`binpose-cnn`) and the
//! classical RANSAC baseline (`binpose-classic`), each optionally refined on the scan.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use bin_cloud::{Dataset, Sample, Split};
use binpose::evaluate::{
    detector_runs, evaluate, evaluate_method, MethodRun, ScanResult, SolverOutcome,
};
use binpose::pipeline::{Estimator, SolverKind};
use binpose_classic::{classic_pose, ClassicConfig};
use binpose_cnn::CnnEstimator;
use binpose_geom::refine::{refine_pose, RefineConfig};
use binpose_geom::{BinDimensions, Pose};
use indicatif::ProgressBar;

/// The bin's outer top size and height of a sample (what the baselines and the refinement
/// are given; never its pose).
fn bin_of(sample: &Sample) -> Result<BinDimensions> {
    let d = &sample.info.bin_dimensions;
    BinDimensions::new(d.length_mm(), d.width_mm(), sample.bin_height_mm).with_context(|| {
        format!(
            "{}: the bin's dimensions are unknown or invalid",
            sample.info.scan_path.display()
        )
    })
}

/// `pose` refined against the sample's points (the start comes back when no fit scores
/// higher); the residual is the fit's rim RMS (mm).
fn refined(sample: &Sample, pose: &Pose) -> Result<(Pose, f64)> {
    let bin = bin_of(sample)?;
    let r = refine_pose(sample.cloud.points(), pose, &bin, &RefineConfig::default())
        .context("refinement")?;
    Ok((r.pose, r.fit.inlier_rms_mm))
}

fn progress_bar(n: usize, what: &str) -> ProgressBar {
    binpose::progress::bar(
        n as u64,
        &format!("{what} {{bar:30}} {{pos}}/{{len}} scans ({{per_sec}}, eta {{eta}}) {{msg}}"),
    )
}

fn report_failure(bar: &ProgressBar, scene: &str, scan: &str, outcome: &SolverOutcome) {
    if let SolverOutcome::Failed(why) = outcome {
        binpose::progress::say(bar, format!("{scene}/{scan}: {why}"));
    }
}

/// The LeTR 3D detector of the bundle at `model` with `solvers`: the raw per-scan results
/// (for the pictures) and one run per solver, named `letr3d-SOLVER`.
pub fn letr_runs(
    model: &Path,
    device: &candle_core::Device,
    dataset: &Dataset,
    split: Split,
    solvers: &[SolverKind],
) -> Result<(Vec<ScanResult>, Vec<MethodRun>)> {
    let mut est = Estimator::load_on(model, device)?;
    let bar = progress_bar(dataset.len(split), "letr3d");
    let results = evaluate(&mut est, dataset, split, solvers, |r| {
        bar.inc(1);
        if let Some((_, o)) = r
            .outcomes
            .iter()
            .find(|(_, o)| matches!(o, SolverOutcome::Failed(_)))
        {
            report_failure(&bar, &r.scene, &r.scan_id, o);
        }
    });
    bar.finish_and_clear();
    let runs = detector_runs(&results, solvers, "letr3d");
    Ok((results, runs))
}

/// Training time (s) recorded in a LeTR bundle's card, when there is one: the whole of it
/// (`wall_seconds_total`, for a model trained in several runs), else the last run's.
pub fn letr_training_seconds(model: &Path) -> Option<f64> {
    let est = Estimator::load(model).ok()?;
    let t = &est.card().training;
    t.get("wall_seconds_total")
        .or_else(|| t.get("wall_seconds_this_run"))
        .and_then(serde_json::Value::as_f64)
}

/// The CNN bundle at `model` (default: the shipped `fixtures/models/cnn-cpu`).
pub fn load_cnn(model: Option<&Path>) -> Result<(PathBuf, CnnEstimator)> {
    let dir = model.map_or_else(binpose_cnn::default_model_dir, Path::to_path_buf);
    let est = CnnEstimator::load(&dir).with_context(|| {
        format!(
            "loading the CNN baseline from {} (train one with `cargo xtask train --method cnn \
             --out DIR` and pass --cnn-model DIR)",
            dir.display()
        )
    })?;
    Ok((dir, est))
}

/// `name` (and with `refine` also `name-refined`: its pose refined on the scan) on every scan;
/// `estimate` gives the method's pose and residual for a loaded sample.
fn runs_with_refinement(
    name: &str,
    dataset: &Dataset,
    split: Split,
    refine: bool,
    estimate: impl Fn(&Sample) -> Result<(Pose, f64)>,
) -> Vec<MethodRun> {
    let variants: &[bool] = if refine { &[false, true] } else { &[false] };
    variants
        .iter()
        .map(|&with_refine| {
            let run_name = if with_refine {
                format!("{name}-refined")
            } else {
                name.to_string()
            };
            let bar = progress_bar(dataset.len(split), &run_name);
            let scans = evaluate_method(
                dataset,
                split,
                |s| {
                    let (pose, residual) = estimate(s)?;
                    if with_refine {
                        refined(s, &pose)
                    } else {
                        Ok((pose, residual))
                    }
                },
                |r| {
                    bar.inc(1);
                    report_failure(&bar, &r.scene, &r.scan_id, &r.outcome);
                },
            );
            bar.finish_and_clear();
            MethodRun {
                name: run_name,
                scans,
            }
        })
        .collect()
}

/// The CNN baseline on every scan (`cnn`), and with `refine` also its pose refined on the
/// scan (`cnn-refined`).
pub fn cnn_runs(
    est: &CnnEstimator,
    dataset: &Dataset,
    split: Split,
    refine: bool,
) -> Vec<MethodRun> {
    runs_with_refinement("cnn", dataset, split, refine, |s| {
        Ok((est.estimate(&s.cloud).context("CNN")?, f64::NAN))
    })
}

/// The classical baseline (RANSAC rim plane + rectangle of the known size) on every scan
/// (`classic`), and with `refine` also its pose refined on the scan (`classic-refined`).
pub fn classic_runs(dataset: &Dataset, split: Split, refine: bool) -> Vec<MethodRun> {
    let cfg = ClassicConfig::default();
    runs_with_refinement("classic", dataset, split, refine, |s| {
        let bin = bin_of(s)?;
        let c = &s.cloud;
        let fit =
            classic_pose(c.points(), c.width(), c.height(), &bin, &cfg).context("classical fit")?;
        Ok((fit.pose, fit.residual_mm))
    })
}
