//! `binpose predict`: the pose of the bin in a scan (or every scan of a folder).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use bin_cloud::BinCatalog;
use binpose::model::default_model_dir;
use binpose::pipeline::{
    reliability_coverage, reliability_scale_mm, solve_with_fallback, BinSize, Estimator,
    SolverKind, TopSource,
};
use binpose::progress::{self, say};
use binpose::render::{bin_box_edges_mm, draw_scan, write_scene_ply, Overlay};
use binpose::report::Prediction;
use binpose_geom::refine::{FitQuality, RefineConfig};
use binpose_viz::Rgb;

use bin_cloud::output::Outputs;

use crate::io::{read_scan, ScanFormat};

/// Arguments of `binpose predict`.
///
/// No ground truth is needed. The bin's height is required (the pose's origin is the bin's
/// centre, half the height below the rim): give it directly or as a catalog entry, which also
/// gives the length and width the robust solver and the drawn box use.
#[derive(clap::Args)]
pub struct PredictArgs {
    /// A scan (.exr or .ply), or a folder: every .exr/.ply in it, with a progress bar.
    pub scan: PathBuf,
    /// Model bundle (folder with model.json + model.safetensors); default: the shipped model.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Outer bin height in mm.
    #[arg(long, conflicts_with = "bin_model_id")]
    pub bin_height: Option<f64>,
    /// Outer length and width of the bin's top in mm (optional with --bin-height).
    #[arg(long, num_args = 2, value_names = ["LENGTH", "WIDTH"], requires = "bin_height")]
    pub bin_top: Option<Vec<f64>>,
    /// Bin model id in the catalog (height, length and width from there).
    #[arg(long)]
    pub bin_model_id: Option<u32>,
    /// Bin catalog JSON (default: the published bins' catalog built into binpose).
    #[arg(long, requires = "bin_model_id")]
    pub catalog: Option<PathBuf>,
    /// Pose solver.
    #[arg(long, value_enum, default_value_t = SolverKind::Refined)]
    pub solver: SolverKind,
    /// Write the result as JSON (a folder in batch mode).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Draw the network's four best segments (magenta) and the bin's box at the pose (yellow;
    /// of the top the pose used, `top_mm` in the JSON: with the height alone, the one measured
    /// on the scan) on the depth image, with a legend (a folder in batch mode).
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Write the cloud with the four best segments and the box's edges as PLY (a folder in
    /// batch mode).
    #[arg(long)]
    pub ply: Option<PathBuf>,
    /// Network passes: 1 (the whole scan) or 2 (then again on the crop around the first
    /// pass's segments, the zoom pass). Default: the model card's `zoom_pass`.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub passes: Option<u8>,
    /// Views the network reads each scan in: 1 (as it is), 2 (also mirrored left-right) or 4
    /// (also mirrored top-bottom and turned half a turn), segments averaged over the views.
    /// Default: the model card's `flip_views`.
    #[arg(long, value_parser = binpose::pipeline::parse_flip_views)]
    pub flip_views: Option<u8>,
    /// Where the network runs: cpu, cuda or cuda:N. CUDA needs a build with `--features
    /// cuda` and an NVIDIA GPU (docs/gpu.md); the solvers run on the CPU either way.
    #[arg(long, default_value = "cpu", value_parser = linedet3d::device::DeviceSpec::parse_arg)]
    pub device: linedet3d::device::DeviceSpec,
}

fn bin_size(args: &PredictArgs) -> Result<BinSize> {
    if let Some(id) = args.bin_model_id {
        let catalog = match &args.catalog {
            Some(p) => BinCatalog::from_path(p)?,
            None => BinCatalog::builtin()?,
        };
        let Some(bin) = catalog.bin_model(id) else {
            bail!(
                "bin model {id} is not in the catalog{}",
                args.catalog
                    .as_ref()
                    .map(|p| format!(" {}", p.display()))
                    .unwrap_or_default()
            );
        };
        binpose_geom::BinDimensions::new(bin.outer_length_mm, bin.outer_width_mm, bin.height_mm)
            .with_context(|| format!("bin model {id} of the catalog"))?;
        return Ok(BinSize {
            height_mm: bin.height_mm,
            top_mm: Some([bin.outer_length_mm, bin.outer_width_mm]),
        });
    }
    let Some(h) = args.bin_height else {
        bail!("the bin's height is needed: pass --bin-height MM or --bin-model-id N");
    };
    let top = match args.bin_top.as_deref() {
        Some(&[l, w]) => Some([l, w]),
        Some(v) => bail!("--bin-top needs two numbers of mm, got {v:?}"),
        None => None,
    };
    BinSize::new(h, top).context("--bin-height / --bin-top")
}

fn scans_in(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut scans: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| ScanFormat::from_extension(p).is_some())
        .filter(|p| {
            // Links to files are followed; anything else with a scan's name is reported.
            let ok = p.is_file();
            if !ok {
                note!(
                    "binpose: skipping {}: not a regular file (a folder, FIFO, device or dangling link)",
                    p.display()
                );
            }
            ok
        })
        .collect();
    scans.sort();
    if scans.is_empty() {
        bail!("{}: no .exr or .ply scans in this folder", dir.display());
    }
    Ok(scans)
}

/// Runs `binpose predict`.
pub fn run(args: PredictArgs) -> Result<()> {
    // The device first: a wrong --device fails before any file is read.
    let device = args.device.open()?;
    let size = bin_size(&args)?;
    let model = args.model.clone().unwrap_or_else(default_model_dir);
    let mut est = Estimator::load_on(&model, &device)?;
    if let Some(p) = args.passes {
        est.set_zoom(p == 2);
    }
    if let Some(v) = args.flip_views {
        est.set_flip_views(v)?;
    }
    if !args.scan.is_dir() {
        let outs = [&args.json, &args.png, &args.ply];
        Outputs::check_all(outs.iter().filter_map(|p| p.as_deref()))?;
        let out = predict_one(&mut est, &args.scan, &size, &args, None)?;
        print_prediction(&out, size.top_mm.is_some())?;
        return Ok(());
    }
    let scans = scans_in(&args.scan)?;
    for dir in [&args.json, &args.png, &args.ply].into_iter().flatten() {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating folder {}", dir.display()))?;
    }
    let bar = progress::bar(
        scans.len() as u64,
        "{bar:40} {pos}/{len} scans {per_sec} eta {eta} {msg}",
    );
    let mut failures = 0usize;
    let stems = output_stems(&scans);
    for (scan, stem) in scans.iter().zip(&stems) {
        match predict_one(&mut est, scan, &size, &args, Some(stem)) {
            Ok(out) => say(
                &bar,
                format!(
                    "{}  t = [{:.1}, {:.1}, {:.1}] mm  residual {:.1} mm  {}{}",
                    scan.display(),
                    out.translation_mm[0],
                    out.translation_mm[1],
                    out.translation_mm[2],
                    out.residual_mm,
                    out.solver,
                    if out.reliable { "" } else { "  NOT reliable" }
                ),
            ),
            Err(e) => {
                failures += 1;
                say(&bar, format!("{}: error: {e:#}", scan.display()));
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    note!(
        "binpose: {} scans, {} solved, {} failed",
        scans.len(),
        scans.len() - failures,
        failures
    );
    if failures > 0 {
        bail!(
            "{failures} of {} scans in {} failed (see the lines above); the others' outputs are written",
            scans.len(),
            args.scan.display()
        );
    }
    Ok(())
}

/// Output stems of a batch: the file stem, or the whole file name where two scans share a
/// stem (`a.exr` and `a.ply` write `a.exr.json` and `a.ply.json`).
fn output_stems(scans: &[PathBuf]) -> Vec<String> {
    let stem = |p: &PathBuf| {
        p.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    scans
        .iter()
        .map(|p| {
            let s = stem(p);
            if scans.iter().filter(|q| stem(q) == s).count() > 1 {
                p.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or(s)
            } else {
                s
            }
        })
        .collect()
}

fn output_path(arg: &Option<PathBuf>, batch_stem: Option<&str>, ext: &str) -> Option<PathBuf> {
    let p = arg.as_ref()?;
    Some(match batch_stem {
        Some(stem) => p.join(format!("{stem}.{ext}")),
        None => p.clone(),
    })
}

fn predict_one(
    est: &mut Estimator,
    scan: &Path,
    size: &BinSize,
    args: &PredictArgs,
    batch_stem: Option<&str>,
) -> Result<Prediction> {
    let loaded = read_scan(scan)?;
    let cloud = loaded.cloud;
    let dets = est
        .detect(&cloud)
        .with_context(|| format!("{}", scan.display()))?;
    let estimate = solve_with_fallback(&dets, size, args.solver, &cloud)
        .with_context(|| format!("{}: pose", scan.display()))?;
    let out = Prediction::new(Some(scan), &dets, &estimate, size);
    // Every output of the scan is staged, and all are moved into place together at the end:
    // a failure leaves every existing output as it was.
    let mut outputs = Outputs::new();
    if let Some(path) = output_path(&args.json, batch_stem, "json") {
        outputs.stage_bytes(
            &path,
            (serde_json::to_string_pretty(&out)? + "\n").as_bytes(),
        )?;
    }
    let top4: Vec<[f64; 6]> = dets.segments_mm.iter().take(4).copied().collect();
    // The box of the top the pose used (`top_mm` in the JSON: given, measured on the scan or
    // the segments'), else of the given top.
    let box_edges = BinSize::new(size.height_mm, estimate.top_mm.or(size.top_mm))
        .map(|drawn| bin_box_edges_mm(&estimate.pose, &drawn))
        .unwrap_or_default();
    if let Some(path) = output_path(&args.png, batch_stem, "png") {
        let caption = format!(
            "{} solver, residual {:.1} mm",
            estimate.solver.name(),
            estimate.residual_mm
        );
        let img = draw_scan(
            &cloud,
            &[
                Overlay {
                    segments_mm: &box_edges,
                    color: Rgb::YELLOW,
                    thickness: 1,
                    label: "BIN AT THE POSE",
                },
                Overlay {
                    segments_mm: &top4,
                    color: Rgb::MAGENTA,
                    thickness: 2,
                    label: "4 BEST SEGMENTS",
                },
            ],
            &caption,
        )?;
        img.save_png(&outputs.stage_path(&path)?)?;
    }
    if let Some(path) = output_path(&args.ply, batch_stem, "ply") {
        let mut lines = top4.clone();
        lines.extend_from_slice(&box_edges);
        write_scene_ply(&outputs.stage_path(&path)?, &cloud, &lines)?;
    }
    outputs.commit()?;
    Ok(out)
}

/// Prints a prediction for a person; `top_given`: the user gave the top (an axis the scan did
/// not measure then keeps the given side).
fn print_prediction(p: &Prediction, top_given: bool) -> Result<()> {
    if let Some(scan) = &p.scan {
        out!("scan {scan}")?;
    }
    out!("bin -> camera (mm):")?;
    for row in &p.transform {
        out!(
            "  {:10.6} {:10.6} {:10.6} {:10.2}",
            row[0],
            row[1],
            row[2],
            row[3]
        )?;
    }
    let [x, y, z] = p.translation_mm;
    out!("translation_mm  [{x:.2}, {y:.2}, {z:.2}]")?;
    let [qw, qx, qy, qz] = p.quaternion_wxyz;
    out!("quaternion_wxyz [{qw:.6}, {qx:.6}, {qy:.6}, {qz:.6}]")?;
    out!("segments (mm, best first):")?;
    for s in &p.segments {
        out!(
            "  score {:.3}  [{:8.1} {:8.1} {:8.1}] -> [{:8.1} {:8.1} {:8.1}]",
            s.score,
            s.p1_mm[0],
            s.p1_mm[1],
            s.p1_mm[2],
            s.p2_mm[0],
            s.p2_mm[1],
            s.p2_mm[2]
        )?;
    }
    out!("solver {}  residual {:.2} mm", p.solver, p.residual_mm)?;
    out!("{}", top_line(p.top_mm, p.top_source, top_given))?;
    match &p.fit {
        Some(f) => out!(
            "fit score {:.3}, coverage {:.2}{}: {}",
            f.score,
            f.coverage,
            flag_terms(f, p),
            if p.reliable {
                "reliable"
            } else {
                "NOT reliable (check the pose before using it)"
            }
        )?,
        None => out!("fit: not scored (no top size): NOT reliable")?,
    }
    if let Some(s) = p.support_mm {
        out!(
            "posed bottom {s:+.1} mm above the support beside the bin{}",
            if binpose::pipeline::sinks(Some(s)) {
                " (sunk into it: the top found lies below the bin's rim)"
            } else {
                ""
            }
        )?;
    }
    if let Some(note) = &p.note {
        out!("note: {note}")?;
    }
    Ok(())
}

/// The text line of the top a pose used: its size and where it came from; `top_given`: the
/// user gave a top (an axis the scan did not measure then keeps the given side).
fn top_line(top_mm: Option<[f64; 2]>, src: TopSource, top_given: bool) -> String {
    let Some([l, w]) = top_mm else {
        return "top size unknown".to_string();
    };
    let how = match src {
        TopSource::Given => "given".to_string(),
        TopSource::Scan { measured } => {
            let axis = |m: bool| match (m, top_given) {
                (true, _) => "measured",
                (false, true) => "given, not measured: a side out of view",
                (false, false) => "not measured: a side out of view",
            };
            format!(
                "{} (length {}, width {})",
                if top_given {
                    "measured on the scan from the given top"
                } else {
                    "estimated on the scan"
                },
                axis(measured[0]),
                axis(measured[1])
            )
        }
        TopSource::Segments => "estimated from the segments".to_string(),
        TopSource::Unknown => "unknown".to_string(),
    };
    format!("top {l:.1} x {w:.1} mm, {how}")
}

/// What the reliability flag counted other than the fit score itself: the residuals' scale
/// widened to the scan's noise on the rim, the coverage over the outline's part in the frame
/// (empty when neither applied).
fn flag_terms(f: &FitQuality, p: &Prediction) -> String {
    let mut terms = Vec::new();
    if let Some(n) = p.noise_mm {
        let scale = reliability_scale_mm(n);
        if scale > RefineConfig::default().score_sigma_mm {
            terms.push(format!(
                "residual scale {scale:.1} mm from the scan's noise on the rim, {n:.1} mm"
            ));
        }
    }
    let coverage = reliability_coverage(f, p.in_view);
    if let (Some(v), true) = (p.in_view, coverage != f.coverage) {
        terms.push(format!(
            "coverage {coverage:.2} over the {:.0}% of the outline in the frame",
            100.0 * v
        ));
    }
    match (terms.is_empty(), p.reliability_score) {
        (false, Some(r)) => format!(" (for the flag: {}; score {r:.3})", terms.join(", ")),
        _ => String::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_top_line_says_which_sides_were_given_measured_or_guessed() {
        let cut = TopSource::Scan {
            measured: [false, true],
        };
        assert_eq!(
            top_line(Some([640.1, 496.0]), cut, true),
            "top 640.1 x 496.0 mm, measured on the scan from the given top (length given, not \
             measured: a side out of view, width measured)"
        );
        assert_eq!(
            top_line(Some([628.6, 496.0]), cut, false),
            "top 628.6 x 496.0 mm, estimated on the scan (length not measured: a side out of \
             view, width measured)"
        );
        assert_eq!(
            top_line(Some([630.0, 498.0]), TopSource::Given, true),
            "top 630.0 x 498.0 mm, given"
        );
        assert_eq!(
            top_line(None, TopSource::Unknown, false),
            "top size unknown"
        );
    }
}
