//! Evaluation of a model on a dataset split: detection and pose for every scan, errors
//! against the ground truth, the report, per-scan CSV and pictures.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use bin_cloud::{Dataset, Split, StructuredCloud};
use binpose_viz::plot::{cdf_points, LinePlot};
use binpose_viz::Rgb;
use nalgebra::{Matrix3, Vector3};
use pose_metrics::{pose_errors, PoseErrors};
use serde::Serialize;

use crate::pipeline::{solve, BinSize, Detections, Estimator, SolverKind};
use crate::render::{draw_scan, Overlay};

/// The outcome of one solver on one scan.
#[derive(Clone, Debug)]
pub enum SolverOutcome {
    /// A pose, its errors and its fit residual (mm).
    Solved {
        /// Errors against the ground truth.
        errors: PoseErrors,
        /// The solver's residual (mm).
        residual_mm: f64,
        /// The pose's fit to the scan and its reliability flag.
        quality: Quality,
    },
    /// No pose; why.
    Failed(String),
}

/// How a pose fits its scan, as `predict` reports it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Quality {
    /// Whether the pose passed the reliability thresholds (`Estimate::reliable`).
    pub reliable: bool,
    /// The rim's fit score, when scored.
    pub fit_score: Option<f64>,
    /// The outline's coverage by rim points, when scored.
    pub coverage: Option<f64>,
    /// The top size the pose used (mm), when known.
    pub top_mm: Option<[f64; 2]>,
    /// The posed bottom's height above the support beside the bin (mm), when the scan shows
    /// one (`Estimate::support_mm`).
    pub support_mm: Option<f64>,
    /// The scan's noise on the posed rim (mm, `Estimate::noise_mm`), when measured.
    pub noise_mm: Option<f64>,
    /// The fraction of the posed outline in the scan's frame (`Estimate::in_view`), when
    /// known.
    pub in_view: Option<f64>,
    /// The score the reliability flag compared (`Estimate::reliability_score`), when scored.
    pub reliability_score: Option<f64>,
}

/// What the solvers are told of the bin's size in an evaluation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SizeInput {
    /// Height, length and width from the dataset's bin model (as `--bin-model-id`).
    Full,
    /// The height only (`predict --bin-height`): the top is estimated.
    HeightOnly,
    /// A tape measure's sizes: length and width each off by `error_mm`, the signs cycling
    /// through the four combinations with the scan's index in its split.
    Nominal {
        /// How far off length and width are (mm).
        error_mm: f64,
    },
}

impl SizeInput {
    /// The top given to the solvers for the scan at `index`, from the true `top`.
    pub fn top(&self, top: Option<[f64; 2]>, index: usize) -> Option<[f64; 2]> {
        match self {
            SizeInput::Full => top,
            SizeInput::HeightOnly => None,
            SizeInput::Nominal { error_mm } => top.map(|[l, w]| {
                let sl = if index % 2 == 0 { 1.0 } else { -1.0 };
                let sw = if (index / 2) % 2 == 0 { 1.0 } else { -1.0 };
                [l + sl * error_mm, w + sw * error_mm]
            }),
        }
    }
}

/// One evaluated scan.
#[derive(Clone, Debug)]
pub struct ScanResult {
    /// Scene folder.
    pub scene: String,
    /// Scan file stem.
    pub scan_id: String,
    /// Index of the sample in its split.
    pub index: usize,
    /// Detections (none when the scan could not be read or run).
    pub detections: Option<Detections>,
    /// Per solver, in the order asked for.
    pub outcomes: Vec<(SolverKind, SolverOutcome)>,
    /// Network time (resize, normalise, forward), ms.
    pub detect_ms: f64,
    /// Per solver (same order as `outcomes`), the solver's own time, ms.
    pub solve_ms: Vec<f64>,
}

/// The scan's file stem (its index when it has none).
fn scan_id_of(info: &bin_cloud::dataset::SampleInfo, index: usize) -> String {
    info.scan_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| format!("{index}"))
}

/// Runs every scan of `split`; never stops at a bad scan (it becomes a failure with its
/// reason). `progress` is called after each scan.
pub fn evaluate(
    est: &mut Estimator,
    dataset: &Dataset,
    split: Split,
    solvers: &[SolverKind],
    progress: impl FnMut(&ScanResult),
) -> Vec<ScanResult> {
    evaluate_with(est, dataset, split, solvers, SizeInput::Full, progress)
}

/// [`evaluate`] with what the solvers are told of the bin's size.
pub fn evaluate_with(
    est: &mut Estimator,
    dataset: &Dataset,
    split: Split,
    solvers: &[SolverKind],
    size_input: SizeInput,
    mut progress: impl FnMut(&ScanResult),
) -> Vec<ScanResult> {
    let mut results = Vec::with_capacity(dataset.len(split));
    for (index, info) in dataset.infos(split).iter().enumerate() {
        let scan_id = scan_id_of(info, index);
        let mut result = ScanResult {
            scene: info.scene.clone(),
            scan_id,
            index,
            detections: None,
            outcomes: Vec::new(),
            detect_ms: f64::NAN,
            solve_ms: Vec::new(),
        };
        let fail_all = |result: &mut ScanResult, why: String| {
            result.outcomes = solvers
                .iter()
                .map(|&s| (s, SolverOutcome::Failed(why.clone())))
                .collect();
        };
        let sample = match dataset.load(split, index) {
            Ok(s) => s,
            Err(e) => {
                fail_all(&mut result, format!("loading: {e}"));
                progress(&result);
                results.push(result);
                continue;
            }
        };
        let start = Instant::now();
        let dets = match est.detect(&sample.cloud) {
            Ok(d) => d,
            Err(e) => {
                fail_all(&mut result, format!("detection: {e:#}"));
                progress(&result);
                results.push(result);
                continue;
            }
        };
        result.detect_ms = start.elapsed().as_secs_f64() * 1e3;
        let size = BinSize {
            height_mm: sample.bin_height_mm,
            top_mm: size_input.top(
                {
                    let d = &info.bin_dimensions;
                    let (l, w) = (d.length_mm(), d.width_mm());
                    (l > 0.0 && w > 0.0).then_some([l.max(w), l.min(w)])
                },
                index,
            ),
        };
        let (r_gt, t_gt) = ground_truth(&sample.transform_bin_to_camera);
        for &solver in solvers {
            let t_solve = Instant::now();
            let solved = solve(&dets, &size, solver, &sample.cloud);
            result.solve_ms.push(t_solve.elapsed().as_secs_f64() * 1e3);
            let outcome = match solved {
                Ok(e) => {
                    let r = e.pose.rotation.matrix();
                    match pose_errors(&r_gt, &t_gt, r, &e.pose.translation_mm) {
                        Ok(errors) => SolverOutcome::Solved {
                            errors,
                            residual_mm: e.residual_mm,
                            quality: Quality {
                                reliable: e.reliable,
                                fit_score: e.fit.map(|f| f.score),
                                coverage: e.fit.map(|f| f.coverage),
                                top_mm: e.top_mm,
                                support_mm: e.support_mm,
                                noise_mm: e.noise_mm,
                                in_view: e.in_view,
                                reliability_score: e.reliability_score(),
                            },
                        },
                        Err(err) => SolverOutcome::Failed(format!("errors: {err}")),
                    }
                }
                Err(err) => SolverOutcome::Failed(format!("pose: {err:#}")),
            };
            result.outcomes.push((solver, outcome));
        }
        result.detections = Some(dets);
        progress(&result);
        results.push(result);
    }
    results
}

/// The summary of one solver over a set of scans, in the report's stable shape.
#[derive(Clone, Debug, Serialize)]
pub struct SolverSummary {
    /// Mean e_TE (cm) over solved scans.
    pub mean_ete_cm: Option<f64>,
    /// Median e_TE (cm).
    pub median_ete_cm: Option<f64>,
    /// Population std of e_TE (cm).
    pub std_ete_cm: Option<f64>,
    /// Mean symmetric e_RE (deg).
    pub mean_ere_deg: Option<f64>,
    /// Median symmetric e_RE (deg).
    pub median_ere_deg: Option<f64>,
    /// Population std of e_RE (deg).
    pub std_ere_deg: Option<f64>,
    /// Scans without a pose (not in the statistics above).
    pub failures: usize,
    /// Solved scans whose pose is flagged unreliable (counted in the statistics above).
    pub flagged: usize,
    /// Of the poses flagged reliable, the fraction within 1 cm and 1 deg (`None`: none
    /// reliable).
    pub reliable_within_1cm_1deg: Option<f64>,
    /// Of the poses off by more than 5 cm or 5 deg, the fraction flagged unreliable (`None`:
    /// no such pose).
    pub gross_errors_flagged: Option<f64>,
    /// Largest e_TE (cm).
    pub max_ete_cm: Option<f64>,
    /// Largest e_RE (deg).
    pub max_ere_deg: Option<f64>,
    /// Fractions of all scans within (1 cm, 1 deg), (2 cm, 2 deg), (5 cm, 5 deg).
    pub within: Vec<pose_metrics::ThresholdFraction>,
    /// Failure reasons, `scene/scan: reason`.
    pub failure_reasons: Vec<String>,
    /// The full pose-metrics summary (also the non-symmetric e_RE).
    pub summary: pose_metrics::Summary,
}

/// Per-solver records of `results` (optionally only those of `scene`).
pub fn records(
    results: &[ScanResult],
    solver: SolverKind,
    scene: Option<&str>,
) -> Vec<pose_metrics::ScanRecord> {
    results
        .iter()
        .filter(|r| scene.is_none_or(|s| s == r.scene))
        .filter_map(|r| {
            let (_, o) = r.outcomes.iter().find(|(s, _)| *s == solver)?;
            Some(match o {
                SolverOutcome::Solved { errors, .. } => {
                    pose_metrics::ScanRecord::solved(&r.scene, &r.scan_id, *errors)
                }
                SolverOutcome::Failed(why) => {
                    pose_metrics::ScanRecord::failed(&r.scene, &r.scan_id, why)
                }
            })
        })
        .collect()
}

/// Per-solver (errors, quality) of the solved scans of `results` (optionally of `scene`).
pub fn solved_quality(
    results: &[ScanResult],
    solver: SolverKind,
    scene: Option<&str>,
) -> Vec<(PoseErrors, Quality)> {
    results
        .iter()
        .filter(|r| scene.is_none_or(|s| s == r.scene))
        .filter_map(|r| match r.outcomes.iter().find(|(s, _)| *s == solver) {
            Some((
                _,
                SolverOutcome::Solved {
                    errors, quality, ..
                },
            )) => Some((*errors, *quality)),
            _ => None,
        })
        .collect()
}

/// The reliability rates of solved poses: (flagged count, fraction of reliable ones within
/// 1 cm and 1 deg, fraction of those off by over 5 cm or 5 deg that are flagged).
pub fn reliability_rates(solved: &[(PoseErrors, Quality)]) -> (usize, Option<f64>, Option<f64>) {
    let flagged = solved.iter().filter(|(_, q)| !q.reliable).count();
    let reliable: Vec<&PoseErrors> = solved
        .iter()
        .filter(|(_, q)| q.reliable)
        .map(|(e, _)| e)
        .collect();
    let good = reliable
        .iter()
        .filter(|e| e.e_te_cm <= 1.0 && e.e_re_deg <= 1.0)
        .count();
    let gross: Vec<&Quality> = solved
        .iter()
        .filter(|(e, _)| e.e_te_cm > 5.0 || e.e_re_deg > 5.0)
        .map(|(_, q)| q)
        .collect();
    let caught = gross.iter().filter(|q| !q.reliable).count();
    (
        flagged,
        (!reliable.is_empty()).then(|| good as f64 / reliable.len() as f64),
        (!gross.is_empty()).then(|| caught as f64 / gross.len() as f64),
    )
}

/// Summarises records in the report's shape, with the reliability rates of `solved`.
pub fn solver_summary_with(
    recs: &[pose_metrics::ScanRecord],
    solved: &[(PoseErrors, Quality)],
) -> SolverSummary {
    let mut s = solver_summary(recs);
    let (flagged, precision, recall) = reliability_rates(solved);
    s.flagged = flagged;
    s.reliable_within_1cm_1deg = precision;
    s.gross_errors_flagged = recall;
    s
}

/// Summarises records in the report's shape (no reliability flags: every solved pose counts
/// as flagged, see [`solver_summary_with`]).
pub fn solver_summary(recs: &[pose_metrics::ScanRecord]) -> SolverSummary {
    let summary = pose_metrics::summarize(recs);
    let te = summary.e_te_cm;
    let re = summary.e_re_deg;
    SolverSummary {
        mean_ete_cm: te.map(|s| s.mean),
        median_ete_cm: te.map(|s| s.median),
        std_ete_cm: te.map(|s| s.std),
        mean_ere_deg: re.map(|s| s.mean),
        median_ere_deg: re.map(|s| s.median),
        std_ere_deg: re.map(|s| s.std),
        failures: summary.failed,
        flagged: summary.solved,
        reliable_within_1cm_1deg: None,
        gross_errors_flagged: None,
        max_ete_cm: te.map(|s| s.max),
        max_ere_deg: re.map(|s| s.max),
        within: summary.within.clone(),
        failure_reasons: recs
            .iter()
            .filter_map(|r| {
                r.failure
                    .as_ref()
                    .map(|f| format!("{}/{}: {f}", r.scene, r.scan_id))
            })
            .collect(),
        summary,
    }
}

/// The evaluation report (`--report`): `{"split", "n", "solvers": {name: S}, "scenes": {dir:
/// {name: S}}}` plus timing. Keep the shape stable; keys may be added.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// The split evaluated.
    pub split: String,
    /// Number of scans.
    pub n: usize,
    /// Per solver over all scans.
    pub solvers: BTreeMap<String, SolverSummary>,
    /// Per scene, per solver.
    pub scenes: BTreeMap<String, BTreeMap<String, SolverSummary>>,
    /// Median network time per scan (ms, resize + normalise + forward).
    pub median_detect_ms: Option<f64>,
    /// The model evaluated.
    pub model: String,
    /// The dataset evaluated.
    pub dataset: String,
}

/// Builds the report of `results`.
pub fn report(
    results: &[ScanResult],
    split: Split,
    solvers: &[SolverKind],
    model: &str,
    dataset: &str,
) -> EvalReport {
    let mut solver_map = BTreeMap::new();
    for &s in solvers {
        solver_map.insert(
            s.name().to_string(),
            solver_summary_with(
                &records(results, s, None),
                &solved_quality(results, s, None),
            ),
        );
    }
    let mut scenes = BTreeMap::new();
    let mut names: Vec<&str> = results.iter().map(|r| r.scene.as_str()).collect();
    names.sort_unstable();
    names.dedup();
    for scene in names {
        let mut per = BTreeMap::new();
        for &s in solvers {
            per.insert(
                s.name().to_string(),
                solver_summary_with(
                    &records(results, s, Some(scene)),
                    &solved_quality(results, s, Some(scene)),
                ),
            );
        }
        scenes.insert(scene.to_string(), per);
    }
    let mut times: Vec<f64> = results
        .iter()
        .map(|r| r.detect_ms)
        .filter(|t| t.is_finite())
        .collect();
    times.sort_by(f64::total_cmp);
    EvalReport {
        split: split.name().to_string(),
        n: results.len(),
        solvers: solver_map,
        scenes,
        median_detect_ms: times.get(times.len() / 2).copied(),
        model: model.to_string(),
        dataset: dataset.to_string(),
    }
}

/// The main table: one row per solver (mean / median / std / max of both errors, threshold
/// fractions, failures), as Markdown.
pub fn markdown_table(report: &EvalReport) -> String {
    let mut out = String::from(
        "| solver | e_TE mean cm | median | std | max | e_RE mean deg | median | std | max | <1cm,1deg | <2cm,2deg | <5cm,5deg | failures | flagged |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    for (name, s) in &report.solvers {
        let w: Vec<String> = s
            .within
            .iter()
            .map(|t| format!("{:.1}%", 100.0 * t.fraction))
            .collect();
        out.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            f(s.mean_ete_cm),
            f(s.median_ete_cm),
            f(s.std_ete_cm),
            f(s.max_ete_cm),
            f(s.mean_ere_deg),
            f(s.median_ere_deg),
            f(s.std_ere_deg),
            f(s.max_ere_deg),
            w.join(" | "),
            s.failures,
            s.flagged
        ));
    }
    out
}

/// One line per solver: how many poses are flagged, the fraction of reliable ones within
/// 1 cm and 1 deg, and the fraction of gross errors (over 5 cm or 5 deg) flagged.
pub fn reliability_lines(report: &EvalReport) -> String {
    let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.1}%", 100.0 * v));
    let mut out = String::new();
    for (name, s) in &report.solvers {
        out.push_str(&format!(
            "{name}: {} of {} poses flagged unreliable; reliable within 1 cm, 1 deg: {}; poses off by > 5 cm or 5 deg flagged: {}\n",
            s.flagged,
            report.n - s.failures,
            pct(s.reliable_within_1cm_1deg),
            pct(s.gross_errors_flagged)
        ));
    }
    out
}

/// Per-scene rows (mean e_TE / e_RE per solver).
pub fn markdown_scene_table(report: &EvalReport) -> String {
    let solvers: Vec<&String> = report.solvers.keys().collect();
    let mut out = String::from("| scene |");
    for s in &solvers {
        out.push_str(&format!(" {s} e_TE cm | {s} e_RE deg |"));
    }
    out.push_str(" failures |\n|---|");
    out.push_str(&"---:|---:|".repeat(solvers.len()));
    out.push_str("---:|\n");
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    for (scene, per) in &report.scenes {
        out.push_str(&format!("| {scene} |"));
        let mut failures = 0;
        for s in &solvers {
            if let Some(x) = per.get(*s) {
                out.push_str(&format!(" {} | {} |", f(x.mean_ete_cm), f(x.mean_ere_deg)));
                failures = failures.max(x.failures);
            }
        }
        out.push_str(&format!(" {failures} |\n"));
    }
    out
}

/// A CSV field, quoted when it holds a comma, a quote or a newline.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// The CSV columns after the method's name.
const CSV_TAIL: &str =
    "e_te_cm,e_re_deg,e_re_nosym_deg,residual_mm,ms,fit_score,coverage,reliable,top_length_mm,top_width_mm,support_mm,noise_mm,in_view,reliability_score,failure";

/// One per-scan CSV row: `scene,scan_id,name,` then [`CSV_TAIL`].
fn csv_row(out: &mut String, scene: &str, scan_id: &str, name: &str, o: &SolverOutcome, ms: f64) {
    let (scene, scan_id, name) = (csv_field(scene), csv_field(scan_id), csv_field(name));
    let opt = |v: Option<f64>, d: usize| v.map_or(String::new(), |v| format!("{v:.d$}"));
    match o {
        SolverOutcome::Solved {
            errors,
            residual_mm,
            quality,
        } => out.push_str(&format!(
            "{scene},{scan_id},{name},{:.4},{:.4},{:.4},{residual_mm:.3},{ms:.2},{},{},{},{},{},{},{},{},{},\n",
            errors.e_te_cm,
            errors.e_re_deg,
            errors.e_re_nosym_deg,
            opt(quality.fit_score, 4),
            opt(quality.coverage, 4),
            quality.reliable,
            opt(quality.top_mm.map(|t| t[0]), 1),
            opt(quality.top_mm.map(|t| t[1]), 1),
            opt(quality.support_mm, 1),
            opt(quality.noise_mm, 3),
            opt(quality.in_view, 4),
            opt(quality.reliability_score, 4),
        )),
        SolverOutcome::Failed(why) => out.push_str(&format!(
            "{scene},{scan_id},{name},,,,,{ms:.2},,,,,,,,,,{}\n",
            csv_field(why)
        )),
    }
}

/// Per-scan CSV: `scene,scan_id,solver,` then [`CSV_TAIL`] (`ms` is the network's time).
pub fn scans_csv(results: &[ScanResult]) -> String {
    let mut out = format!("scene,scan_id,solver,{CSV_TAIL}\n");
    for r in results {
        for (solver, o) in &r.outcomes {
            csv_row(
                &mut out,
                &r.scene,
                &r.scan_id,
                solver.name(),
                o,
                r.detect_ms,
            );
        }
    }
    out
}

/// The CDF of the solved scans' errors as a fraction of all `total` scans: a method that
/// fails on some scans never reaches 1.
fn cdf_of_all(values: &[f64], total: usize) -> Vec<(f64, f64)> {
    let scale = if total > 0 {
        values.len() as f64 / total as f64
    } else {
        1.0
    };
    cdf_points(values)
        .into_iter()
        .map(|(x, y)| (x, y * scale))
        .collect()
}

/// Error CDF charts (e_TE and e_RE, one curve per solver, as fractions of all scans, failures
/// included) as two PNGs in `dir`.
pub fn write_cdf_plots(results: &[ScanResult], solvers: &[SolverKind], dir: &Path) -> Result<()> {
    for (file, title, label, pick) in [
        ("cdf_ete.png", "translation error CDF", "e_TE (cm)", 0usize),
        ("cdf_ere.png", "rotation error CDF", "e_RE (deg)", 1usize),
    ] {
        let mut plot = LinePlot::new(title, label, "fraction of all scans");
        for &s in solvers {
            let values: Vec<f64> = results
                .iter()
                .filter_map(|r| match r.outcomes.iter().find(|(k, _)| *k == s) {
                    Some((_, SolverOutcome::Solved { errors, .. })) => Some(if pick == 0 {
                        errors.e_te_cm
                    } else {
                        errors.e_re_deg
                    }),
                    _ => None,
                })
                .collect();
            plot = plot.with_series(s.name(), cdf_of_all(&values, results.len()));
        }
        plot.render(640, 400)?.save_png(&dir.join(file))?;
    }
    Ok(())
}

/// Index into `results` of the worst and the median scan by `solver`'s e_TE (solved scans).
pub fn worst_and_median(results: &[ScanResult], solver: SolverKind) -> Option<(usize, usize)> {
    let mut solved: Vec<(usize, f64)> = results
        .iter()
        .enumerate()
        .filter_map(
            |(i, r)| match r.outcomes.iter().find(|(k, _)| *k == solver) {
                Some((_, SolverOutcome::Solved { errors, .. })) => Some((i, errors.e_te_cm)),
                _ => None,
            },
        )
        .collect();
    if solved.is_empty() {
        return None;
    }
    solved.sort_by(|a, b| a.1.total_cmp(&b.1));
    Some((solved[solved.len() - 1].0, solved[solved.len() / 2].0))
}

/// The depth image of a scan with the ground-truth edges (green) and the predicted top-4
/// segments (magenta).
pub fn draw_comparison(
    cloud: &StructuredCloud,
    gt_segments_mm: &[[f64; 6]],
    dets: &Detections,
    caption: &str,
    path: &Path,
) -> Result<()> {
    let top4: Vec<[f64; 6]> = dets.segments_mm.iter().take(4).copied().collect();
    let img = draw_scan(
        cloud,
        &[
            Overlay {
                segments_mm: gt_segments_mm,
                color: Rgb::GREEN,
                thickness: 2,
                label: "TRUE EDGES",
            },
            Overlay {
                segments_mm: &top4,
                color: Rgb::MAGENTA,
                thickness: 1,
                label: "4 BEST SEGMENTS",
            },
        ],
        caption,
    )?;
    img.save_png(path)?;
    Ok(())
}

/// One method's result on one scan, whatever the method (the detector with one solver, a
/// baseline): what [`evaluate_method`] returns and `cargo xtask compare` tabulates.
#[derive(Clone, Debug)]
pub struct MethodScan {
    /// Scene folder.
    pub scene: String,
    /// Scan file stem.
    pub scan_id: String,
    /// Index of the sample in its split.
    pub index: usize,
    /// The pose's errors, or why there is none.
    pub outcome: SolverOutcome,
    /// The method's time on the scan (ms; the scan is already in memory), NaN when it did
    /// not run.
    pub ms: f64,
}

/// A method's results over a split.
#[derive(Clone, Debug)]
pub struct MethodRun {
    /// Name in tables and file names (e.g. `letr3d-refined`, `cnn`, `classic`).
    pub name: String,
    /// One entry per scan of the split, in order.
    pub scans: Vec<MethodScan>,
}

impl MethodRun {
    /// The run's records for [`solver_summary`] and `pose-metrics`.
    pub fn records(&self) -> Vec<pose_metrics::ScanRecord> {
        self.scans
            .iter()
            .map(|r| match &r.outcome {
                SolverOutcome::Solved { errors, .. } => {
                    pose_metrics::ScanRecord::solved(&r.scene, &r.scan_id, *errors)
                }
                SolverOutcome::Failed(why) => {
                    pose_metrics::ScanRecord::failed(&r.scene, &r.scan_id, why)
                }
            })
            .collect()
    }

    /// (errors, quality) of the solved scans (optionally of `scene` only).
    pub fn solved_quality(&self, scene: Option<&str>) -> Vec<(PoseErrors, Quality)> {
        self.scans
            .iter()
            .filter(|r| scene.is_none_or(|s| s == r.scene))
            .filter_map(|r| match &r.outcome {
                SolverOutcome::Solved {
                    errors, quality, ..
                } => Some((*errors, *quality)),
                SolverOutcome::Failed(_) => None,
            })
            .collect()
    }

    /// Median time per scan over the scans it ran on (ms).
    pub fn median_ms(&self) -> Option<f64> {
        let mut t: Vec<f64> = self
            .scans
            .iter()
            .map(|r| r.ms)
            .filter(|t| t.is_finite())
            .collect();
        t.sort_by(f64::total_cmp);
        t.get(t.len() / 2).copied()
    }
}

/// The detector's results as one [`MethodRun`] per solver, named `PREFIX-SOLVER`; a scan's
/// time is the network's plus that solver's.
pub fn detector_runs(
    results: &[ScanResult],
    solvers: &[SolverKind],
    prefix: &str,
) -> Vec<MethodRun> {
    solvers
        .iter()
        .map(|&solver| MethodRun {
            name: format!("{prefix}-{}", solver.name()),
            scans: results
                .iter()
                .filter_map(|r| {
                    let k = r.outcomes.iter().position(|(s, _)| *s == solver)?;
                    let solve_ms = r.solve_ms.get(k).copied().unwrap_or(f64::NAN);
                    Some(MethodScan {
                        scene: r.scene.clone(),
                        scan_id: r.scan_id.clone(),
                        index: r.index,
                        outcome: r.outcomes[k].1.clone(),
                        ms: r.detect_ms + solve_ms,
                    })
                })
                .collect(),
        })
        .collect()
}

/// Ground truth of a sample: rotation bin -> camera and translation (mm).
fn ground_truth(m: &[[f64; 4]; 4]) -> (Matrix3<f64>, Vector3<f64>) {
    (
        Matrix3::new(
            m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
        ),
        Vector3::new(m[0][3], m[1][3], m[2][3]),
    )
}

/// Runs `estimate` on every scan of `split` and scores its poses. `estimate` gets the loaded
/// sample (cloud, bin dimensions and height; the ground truth is there too and must not be
/// used) and returns the pose and a residual (mm, or NaN). Loading is not timed; a scan that
/// cannot be loaded or estimated is a failure with its reason. `progress` sees every scan.
pub fn evaluate_method(
    dataset: &Dataset,
    split: Split,
    mut estimate: impl FnMut(&bin_cloud::Sample) -> Result<(binpose_geom::Pose, f64)>,
    mut progress: impl FnMut(&MethodScan),
) -> Vec<MethodScan> {
    let mut out = Vec::with_capacity(dataset.len(split));
    for (index, info) in dataset.infos(split).iter().enumerate() {
        let scan_id = scan_id_of(info, index);
        let mut scan = MethodScan {
            scene: info.scene.clone(),
            scan_id,
            index,
            outcome: SolverOutcome::Failed(String::new()),
            ms: f64::NAN,
        };
        scan.outcome = match dataset.load(split, index) {
            Err(e) => SolverOutcome::Failed(format!("loading: {e}")),
            Ok(sample) => {
                let start = Instant::now();
                let est = estimate(&sample);
                scan.ms = start.elapsed().as_secs_f64() * 1e3;
                let (r_gt, t_gt) = ground_truth(&sample.transform_bin_to_camera);
                match est {
                    Err(e) => SolverOutcome::Failed(format!("{e:#}")),
                    Ok((pose, residual_mm)) => {
                        match pose_errors(
                            &r_gt,
                            &t_gt,
                            pose.rotation.matrix(),
                            &pose.translation_mm,
                        ) {
                            Ok(errors) => SolverOutcome::Solved {
                                errors,
                                residual_mm,
                                quality: Quality::default(),
                            },
                            Err(err) => SolverOutcome::Failed(format!("errors: {err}")),
                        }
                    }
                }
            }
        };
        progress(&scan);
        out.push(scan);
    }
    out
}

/// Per-scan CSV of any runs: `scene,scan_id,method,` then [`CSV_TAIL`].
pub fn method_csv(runs: &[MethodRun]) -> String {
    let mut out = format!("scene,scan_id,method,{CSV_TAIL}\n");
    for run in runs {
        for r in &run.scans {
            csv_row(&mut out, &r.scene, &r.scan_id, &run.name, &r.outcome, r.ms);
        }
    }
    out
}

/// Error CDF charts of any runs (one curve each, fractions of all scans): `PREFIX_ete.png` and
/// `PREFIX_ere.png` in `dir`.
pub fn write_method_cdf_plots(runs: &[MethodRun], dir: &Path, prefix: &str) -> Result<()> {
    for (file, title, label, pick) in [
        ("ete", "translation error CDF", "e_TE (cm)", 0usize),
        ("ere", "rotation error CDF", "e_RE (deg)", 1usize),
    ] {
        let mut plot = LinePlot::new(title, label, "fraction of all scans");
        for run in runs {
            let values: Vec<f64> = run
                .scans
                .iter()
                .filter_map(|r| match &r.outcome {
                    SolverOutcome::Solved { errors, .. } => Some(if pick == 0 {
                        errors.e_te_cm
                    } else {
                        errors.e_re_deg
                    }),
                    SolverOutcome::Failed(_) => None,
                })
                .collect();
            plot = plot.with_series(&run.name, cdf_of_all(&values, run.scans.len()));
        }
        plot.render(640, 400)?
            .save_png(&dir.join(format!("{prefix}_{file}.png")))?;
    }
    Ok(())
}

/// The report of any runs, in the shape of [`report`] (`solvers` keyed by run name;
/// `median_detect_ms` is the median time per scan of the first run).
pub fn method_report(runs: &[MethodRun], split: Split, model: &str, dataset: &str) -> EvalReport {
    let mut solvers = BTreeMap::new();
    let mut scenes: BTreeMap<String, BTreeMap<String, SolverSummary>> = BTreeMap::new();
    for run in runs {
        let recs = run.records();
        solvers.insert(
            run.name.clone(),
            solver_summary_with(&recs, &run.solved_quality(None)),
        );
        let mut names: Vec<&str> = run.scans.iter().map(|r| r.scene.as_str()).collect();
        names.sort_unstable();
        names.dedup();
        for scene in names {
            let per: Vec<pose_metrics::ScanRecord> =
                recs.iter().filter(|r| r.scene == scene).cloned().collect();
            scenes.entry(scene.to_string()).or_default().insert(
                run.name.clone(),
                solver_summary_with(&per, &run.solved_quality(Some(scene))),
            );
        }
    }
    EvalReport {
        split: split.name().to_string(),
        n: runs.first().map_or(0, |r| r.scans.len()),
        solvers,
        scenes,
        median_detect_ms: runs.first().and_then(MethodRun::median_ms),
        model: model.to_string(),
        dataset: dataset.to_string(),
    }
}
