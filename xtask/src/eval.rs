//! `cargo xtask eval`: a method on a dataset split: the trained detector with its pose solvers
//! side by side, or one of the baselines (the 2022 CNN, the classical RANSAC fit).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use bin_cloud::{Dataset, Split};
use binpose::evaluate::{
    draw_comparison, evaluate_with, markdown_scene_table, markdown_table, method_csv,
    method_report, reliability_lines, report, scans_csv, worst_and_median, write_cdf_plots,
    write_method_cdf_plots, SizeInput, SolverOutcome,
};
use binpose::model::default_model_dir;
use binpose::pipeline::{Estimator, SolverKind};

use crate::defaults::{ensure_default_dataset, DEFAULT_DATASET_DIR};

/// Which method to evaluate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodChoice {
    /// The LeTR 3D detector (`--model`) with the pose solver(s) of `--solver`.
    Letr,
    /// The direct-regression CNN baseline of Gajdosech et al. 2022 (`--cnn-model`).
    Cnn,
    /// The classical baseline: RANSAC rim plane and a rectangle of the known bin size.
    Classic,
}

/// Which solvers to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SolverChoice {
    /// The paper's procedure.
    Paper,
    /// The robust solver.
    Robust,
    /// The refined solver (robust start refined on the scan's points).
    Refined,
    /// Paper and robust, side by side.
    Both,
    /// Paper, robust and refined, side by side.
    All,
}

/// Arguments of `cargo xtask eval`.
///
/// Runs a method on every scan of a split and prints the pose-metrics table (mean, median,
/// std, max of e_TE in cm and e_RE in degrees, threshold fractions), overall and per scene.
/// `--method letr` (default) runs the detector and the pose solvers of `--solver`; `--method
/// cnn` the CNN baseline, `--method classic` the classical baseline (both also refined on the
/// scan with `--refine`). The baselines and the refinement get the bin's dimensions from the
/// dataset, never its pose. Writes the JSON report, a per-scan CSV, error CDFs and pictures of
/// the worst and the median scan to the output folder. Scans that cannot be processed are
/// failures with their reason, counted and never averaged into the errors.
#[derive(clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Method to evaluate.
    #[arg(long, value_enum, default_value_t = MethodChoice::Letr)]
    pub method: MethodChoice,
    /// Model bundle (default: the shipped model, fixtures/models/letr3d-cpu).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// CNN baseline bundle for `--method cnn` (default: fixtures/models/cnn-cpu).
    #[arg(long)]
    pub cnn_model: Option<PathBuf>,
    /// With `--method cnn|classic`: also the baseline's pose refined on the scan.
    #[arg(long)]
    pub refine: bool,
    /// Pose solver(s) of `--method letr`.
    #[arg(long, value_enum, default_value_t = SolverChoice::All)]
    pub solver: SolverChoice,
    /// Where to write the JSON report (default: OUT/report.json).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Output folder for the CSV and pictures (default: target/eval/SPLIT).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Network passes of `--method letr`: 1 (the whole scan) or 2 (then again on the crop
    /// around the first pass's segments, the zoom pass). Default: the model card's.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub passes: Option<u8>,
    /// Views the network reads each scan in: 1 (as it is), 2 (also mirrored left-right) or 4
    /// (also mirrored top-bottom and turned half a turn), segments averaged over the views.
    /// Default: the model card's `flip_views`.
    #[arg(long, value_parser = binpose::pipeline::parse_flip_views)]
    pub flip_views: Option<u8>,
    /// What the solvers are told of the bin's size (`--method letr`): `full` (height, length
    /// and width of the dataset's bin model), `height` (the height only, as `binpose predict
    /// --bin-height`: the top is estimated) or `nominal` (length and width off by
    /// `--size-error-mm`, signs cycling per scan: a tape measure's sizes).
    #[arg(long, value_enum, default_value_t = SizeChoice::Full)]
    pub size: SizeChoice,
    /// With `--size nominal`: how far off length and width are (mm).
    #[arg(long, default_value_t = 10.0)]
    pub size_error_mm: f64,
    /// Where the network runs: cpu, cuda or cuda:N (CUDA: a build with `--features cuda`,
    /// docs/gpu.md). The solvers and baselines run on the CPU.
    #[arg(long, default_value = "cpu", value_parser = linedet3d::device::DeviceSpec::parse_arg)]
    pub device: linedet3d::device::DeviceSpec,
}

/// What the solvers are told of the bin's size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SizeChoice {
    /// Height, length and width.
    Full,
    /// The height only.
    Height,
    /// Length and width off by `--size-error-mm`.
    Nominal,
}

fn split_of(name: &str) -> Split {
    match name {
        "train" => Split::Train,
        "val" => Split::Val,
        _ => Split::Test,
    }
}

/// The split and dataset options of `eval` and `compare`.
#[derive(clap::Args)]
pub struct DataArgs {
    /// Split to run.
    #[arg(long, default_value = "test", value_parser = ["train", "val", "test"])]
    pub split: String,
    /// dataset.json of a dataset in the published layout (default: the synthetic dataset under
    /// data/synth, generated if absent).
    #[arg(long, requires = "lines_dir")]
    pub dataset: Option<PathBuf>,
    /// Folder of the bin_NNN.txt line annotations (with --dataset).
    #[arg(long)]
    pub lines_dir: Option<PathBuf>,
}

impl DataArgs {
    /// The dataset ([`open_dataset`]), the path of its dataset.json and the split, which must
    /// hold scans.
    pub(crate) fn open(&self) -> Result<(Dataset, PathBuf, Split)> {
        let split = split_of(&self.split);
        let (dataset, json) = open_dataset(self.dataset.as_deref(), self.lines_dir.as_deref())?;
        if dataset.len(split) == 0 {
            anyhow::bail!("{}: the {} split is empty", json.display(), self.split);
        }
        Ok((dataset, json, split))
    }
}

/// The dataset of `--dataset` / `--lines-dir`, or the default synthetic one (rendered when
/// absent); also the path of its dataset.json.
fn open_dataset(dataset: Option<&Path>, lines_dir: Option<&Path>) -> Result<(Dataset, PathBuf)> {
    let (json, lines) = match (dataset, lines_dir) {
        (Some(d), Some(l)) => (d.to_path_buf(), l.to_path_buf()),
        _ => {
            let root = crate::repo_root().join(DEFAULT_DATASET_DIR);
            ensure_default_dataset(&root)?;
            (root.join("dataset.json"), root.join("lines"))
        }
    };
    let dataset = Dataset::open(&json, &lines).with_context(|| {
        format!(
            "opening dataset {} (lines {})",
            json.display(),
            lines.display()
        )
    })?;
    Ok((dataset, json))
}

/// Runs `cargo xtask eval`.
pub fn run(args: EvalArgs) -> Result<()> {
    // The device first: a wrong --device fails before any data is read.
    if args.method != MethodChoice::Letr && args.device != linedet3d::device::DeviceSpec::Cpu {
        bail!(
            "--device {}: the baselines run on the CPU; --device applies to --method letr",
            args.device
        );
    }
    let device = args.device.open()?;
    let (dataset, json, split) = args.data.open()?;
    if args.method != MethodChoice::Letr {
        return run_baseline(&args, &dataset, split, &json);
    }
    let model_path = args.model.clone().unwrap_or_else(default_model_dir);
    let mut est = Estimator::load_on(&model_path, &device)?;
    if let Some(p) = args.passes {
        est.set_zoom(p == 2);
    }
    if let Some(v) = args.flip_views {
        est.set_flip_views(v)?;
    }
    let solvers: Vec<SolverKind> = match args.solver {
        SolverChoice::Paper => vec![SolverKind::Paper],
        SolverChoice::Robust => vec![SolverKind::Robust],
        SolverChoice::Refined => vec![SolverKind::Refined],
        SolverChoice::Both => vec![SolverKind::Paper, SolverKind::Robust],
        SolverChoice::All => vec![SolverKind::Paper, SolverKind::Robust, SolverKind::Refined],
    };
    let n = dataset.len(split);
    let out_dir = args.out.clone().unwrap_or_else(|| {
        crate::repo_root()
            .join("target/eval")
            .join(&args.data.split)
    });
    std::fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;

    let bar = binpose::progress::bar(
        n as u64,
        "eval {bar:40} {pos}/{len} scans ({per_sec}, eta {eta}) {msg}",
    );
    let size_input = match args.size {
        SizeChoice::Full => SizeInput::Full,
        SizeChoice::Height => SizeInput::HeightOnly,
        SizeChoice::Nominal => {
            if !(args.size_error_mm.is_finite() && args.size_error_mm.abs() < 1000.0) {
                anyhow::bail!(
                    "--size-error-mm must be a number of mm under 1000, got {}",
                    args.size_error_mm
                );
            }
            SizeInput::Nominal {
                error_mm: args.size_error_mm,
            }
        }
    };
    let results = evaluate_with(&mut est, &dataset, split, &solvers, size_input, |r| {
        bar.inc(1);
        if let Some((_, SolverOutcome::Failed(why))) = r
            .outcomes
            .iter()
            .find(|(_, o)| matches!(o, SolverOutcome::Failed(_)))
        {
            binpose::progress::say(&bar, format!("{}/{}: {why}", r.scene, r.scan_id));
        }
    });
    bar.finish_and_clear();

    let rep = report(
        &results,
        split,
        &solvers,
        &model_path.display().to_string(),
        &json.display().to_string(),
    );
    println!(
        "{} split: {} scans, model {}\n",
        args.data.split,
        rep.n,
        model_path.display()
    );
    println!("{}", markdown_table(&rep));
    println!("{}", reliability_lines(&rep));
    println!("per scene (mean):\n\n{}", markdown_scene_table(&rep));
    if let Some(ms) = rep.median_detect_ms {
        println!("median network time per scan: {ms:.1} ms");
    }

    let report_path = args
        .report
        .clone()
        .unwrap_or_else(|| out_dir.join("report.json"));
    write_file(&report_path, &serde_json::to_string_pretty(&rep)?)?;
    write_file(&out_dir.join("scans.csv"), &scans_csv(&results))?;
    write_file(
        &out_dir.join("summary.md"),
        &format!("{}\n{}", markdown_table(&rep), markdown_scene_table(&rep)),
    )?;
    write_cdf_plots(&results, &solvers, &out_dir)?;
    let best = *solvers.last().unwrap_or(&SolverKind::Paper);
    if let Some((worst, median)) = worst_and_median(&results, best) {
        for (tag, i) in [("worst", worst), ("median", median)] {
            let r = &results[i];
            let Some(dets) = &r.detections else { continue };
            let sample = dataset.load(split, r.index)?;
            let e = r.outcomes.iter().find_map(|(k, o)| match o {
                SolverOutcome::Solved { errors, .. } if *k == best => Some(*errors),
                _ => None,
            });
            let caption = match e {
                Some(e) => format!(
                    "{}/{} {}: {:.1} cm {:.1} deg",
                    r.scene,
                    r.scan_id,
                    best.name(),
                    e.e_te_cm,
                    e.e_re_deg
                ),
                None => format!("{}/{}", r.scene, r.scan_id),
            };
            draw_comparison(
                &sample.cloud,
                &sample.segments_camera_mm,
                dets,
                &caption,
                &out_dir.join(format!("{tag}_scan.png")),
            )?;
        }
    }
    println!(
        "\nreport {}\nper-scan CSV, CDFs and worst/median pictures in {}",
        report_path.display(),
        out_dir.display()
    );
    Ok(())
}

/// `--method cnn|classic`: the baseline (and its refined variant), report, CSV and CDFs.
fn run_baseline(args: &EvalArgs, dataset: &Dataset, split: Split, json: &Path) -> Result<()> {
    let out_dir = args.out.clone().unwrap_or_else(|| {
        let name = match args.method {
            MethodChoice::Cnn => "cnn",
            _ => "classic",
        };
        crate::repo_root()
            .join("target/eval")
            .join(format!("{}-{name}", args.data.split))
    });
    std::fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let (model, runs) = match args.method {
        MethodChoice::Cnn => {
            let (dir, est) = crate::methods::load_cnn(args.cnn_model.as_deref())?;
            (
                dir.display().to_string(),
                crate::methods::cnn_runs(&est, dataset, split, args.refine),
            )
        }
        _ => (
            "none (classical)".to_string(),
            crate::methods::classic_runs(dataset, split, args.refine),
        ),
    };
    let rep = method_report(&runs, split, &model, &json.display().to_string());
    println!(
        "{} split: {} scans, model {model}\n",
        args.data.split, rep.n
    );
    println!("{}", markdown_table(&rep));
    println!("{}", reliability_lines(&rep));
    println!("per scene (mean):\n\n{}", markdown_scene_table(&rep));
    for run in &runs {
        if let Some(ms) = run.median_ms() {
            println!("{}: median time per scan {ms:.1} ms", run.name);
        }
    }
    let report_path = args
        .report
        .clone()
        .unwrap_or_else(|| out_dir.join("report.json"));
    write_file(&report_path, &serde_json::to_string_pretty(&rep)?)?;
    write_file(&out_dir.join("scans.csv"), &method_csv(&runs))?;
    write_file(
        &out_dir.join("summary.md"),
        &format!("{}\n{}", markdown_table(&rep), markdown_scene_table(&rep)),
    )?;
    write_method_cdf_plots(&runs, &out_dir, "cdf")?;
    println!(
        "\nreport {}\nper-scan CSV and CDFs in {}",
        report_path.display(),
        out_dir.display()
    );
    Ok(())
}

pub(crate) fn write_file(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}
