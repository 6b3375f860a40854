//! `cargo xtask compare`: every method on one split, one table (docs/results.md).

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};
use binpose::evaluate::{
    method_csv, solver_summary_with, write_method_cdf_plots, MethodRun, SolverSummary,
};
use binpose::model::default_model_dir;
use binpose::pipeline::SolverKind;

use crate::defaults::DEFAULT_DATASET_DIR;
use crate::eval::write_file;

/// Arguments of `cargo xtask compare`.
///
/// Runs, on the same scans of one split: the LeTR 3D detector with the paper's, the robust and
/// the refined pose solver; the 2022 CNN baseline, alone and refined on the scan; the classical
/// baseline (RANSAC rim plane + rectangle of the known size), alone and refined. Writes one
/// Markdown table (e_TE / e_RE mean and median, threshold fractions, failures, time per scan,
/// training time) with the paper's own reported numbers beside it, error CDFs as PNGs next to
/// it, and the per-scan CSV of every method.
#[derive(clap::Args)]
pub struct CompareArgs {
    #[command(flatten)]
    pub data: crate::eval::DataArgs,
    /// LeTR 3D bundle (default: fixtures/models/letr3d-cpu).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// CNN baseline bundle (default: fixtures/models/cnn-cpu).
    #[arg(long)]
    pub cnn_model: Option<PathBuf>,
    /// The Markdown table (default: docs/results.md); the CDF PNGs go beside it.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Folder of the per-scan CSV (default: target/compare/SPLIT).
    #[arg(long)]
    pub csv_dir: Option<PathBuf>,
    /// Where the network runs: cpu, cuda or cuda:N (CUDA: a build with `--features cuda`,
    /// docs/gpu.md). The solvers and baselines run on the CPU.
    #[arg(long, default_value = "cpu", value_parser = linedet3d::device::DeviceSpec::parse_arg)]
    pub device: linedet3d::device::DeviceSpec,
}

/// A row of the table: a run with what the table says about it.
struct Row<'a> {
    run: &'a MethodRun,
    summary: SolverSummary,
    training: String,
    what: &'static str,
}

fn training_text(seconds: Option<f64>) -> String {
    seconds.map_or("not recorded".to_string(), |s| {
        format!("{:.1} min (CPU, 2 cores)", s / 60.0)
    })
}

fn git_commit() -> Option<String> {
    let out = std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .current_dir(crate::repo_root())
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Runs `cargo xtask compare`.
pub fn run(args: CompareArgs) -> Result<()> {
    // The device first: a wrong --device fails before any data is read.
    let device = args.device.open()?;
    let default_data = args.data.dataset.is_none();
    let (dataset, json, split) = args.data.open()?;
    let n = dataset.len(split);
    // Load everything first: a missing bundle fails before minutes of work.
    let letr_model = args.model.clone().unwrap_or_else(default_model_dir);
    let (cnn_dir, cnn) = crate::methods::load_cnn(args.cnn_model.as_deref())?;

    let solvers = [SolverKind::Paper, SolverKind::Robust, SolverKind::Refined];
    let (_, letr) = crate::methods::letr_runs(&letr_model, &device, &dataset, split, &solvers)?;
    let cnn_runs = crate::methods::cnn_runs(&cnn, &dataset, split, true);
    let classic = crate::methods::classic_runs(&dataset, split, true);

    let letr_train = training_text(crate::methods::letr_training_seconds(&letr_model));
    let cnn_train = training_text(cnn.training_seconds());
    let mut rows: Vec<Row<'_>> = Vec::new();
    let whats: [&'static str; 3] = [
        "LeTR 3D, the paper's pose procedure on the 4 best segments",
        "LeTR 3D, robust solver (binpose-geom: consensus fit, else the robust rectangle fit)",
        "LeTR 3D, robust/paper pose refined on the scan (default of `predict`)",
    ];
    for (run, what) in letr.iter().zip(whats) {
        rows.push(Row {
            run,
            summary: solver_summary_with(&run.records(), &run.solved_quality(None)),
            training: letr_train.clone(),
            what,
        });
    }
    for run in &cnn_runs {
        let what = if run.name.ends_with("refined") {
            "CNN baseline's pose refined on the scan"
        } else {
            "CNN baseline (direct regression, Gajdosech et al. 2022)"
        };
        rows.push(Row {
            run,
            summary: solver_summary_with(&run.records(), &run.solved_quality(None)),
            training: cnn_train.clone(),
            what,
        });
    }
    for run in &classic {
        let what = if run.name.ends_with("refined") {
            "classical baseline's pose refined on the scan"
        } else {
            "classical: RANSAC rim plane + known-size rectangle (no learning)"
        };
        rows.push(Row {
            run,
            summary: solver_summary_with(&run.records(), &run.solved_quality(None)),
            training: "none".to_string(),
            what,
        });
    }

    let out = args
        .out
        .clone()
        .unwrap_or_else(|| crate::repo_root().join("docs/results.md"));
    let out_dir = out
        .parent()
        .map(std::path::Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    std::fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let stem = out
        .file_stem()
        .map_or("results".to_string(), |s| s.to_string_lossy().into_owned());
    let all: Vec<MethodRun> = letr
        .iter()
        .chain(&cnn_runs)
        .chain(&classic)
        .cloned()
        .collect();
    write_method_cdf_plots(&all, &out_dir, &format!("{stem}-cdf"))?;
    let csv_dir = args.csv_dir.clone().unwrap_or_else(|| {
        crate::repo_root()
            .join("target/compare")
            .join(&args.data.split)
    });
    std::fs::create_dir_all(&csv_dir).with_context(|| format!("creating {}", csv_dir.display()))?;
    write_file(&csv_dir.join("scans.csv"), &method_csv(&all))?;

    let dataset_text = if default_data {
        format!(
            "the default synthetic dataset ({DEFAULT_DATASET_DIR}, `cargo xtask synth` defaults)"
        )
    } else {
        format!("`{}`", json.display())
    };
    let md = markdown(&MarkdownInput {
        split: &args.data.split,
        n,
        scenes: count_scenes(&all),
        dataset: &dataset_text,
        letr_model: &letr_model.display().to_string(),
        cnn_model: &cnn_dir.display().to_string(),
        rows: &rows,
        stem: &stem,
    });
    write_file(&out, &md)?;
    println!("{md}");
    println!(
        "wrote {} (CDFs {stem}-cdf_ete.png, {stem}-cdf_ere.png beside it) and {}",
        out.display(),
        csv_dir.join("scans.csv").display()
    );
    Ok(())
}

fn count_scenes(runs: &[MethodRun]) -> usize {
    let mut s: Vec<&str> = runs
        .first()
        .map(|r| r.scans.iter().map(|x| x.scene.as_str()).collect())
        .unwrap_or_default();
    s.sort_unstable();
    s.dedup();
    s.len()
}

struct MarkdownInput<'a> {
    split: &'a str,
    n: usize,
    scenes: usize,
    dataset: &'a str,
    letr_model: &'a str,
    cnn_model: &'a str,
    rows: &'a [Row<'a>],
    stem: &'a str,
}

/// The paper's Table "Comparison of pose estimation accuracy" (real test set): method, mean
/// e_TE (cm), mean e_RE (deg).
const PAPER_REPORTED: [(&str, f64, f64); 4] = [
    ("FoundationPose", 5.603, 15.298),
    ("CNN baseline", 5.791, 25.162),
    ("HS-Pose", 3.398, 20.724),
    ("LeTR 3D", 3.053, 8.273),
];

fn markdown(m: &MarkdownInput<'_>) -> String {
    let root = crate::repo_root();
    let rel = |p: &str| {
        std::path::Path::new(p)
            .canonicalize()
            .ok()
            .and_then(|c| {
                root.canonicalize()
                    .ok()
                    .and_then(|r| c.strip_prefix(r).ok().map(|x| x.display().to_string()))
            })
            .unwrap_or_else(|| p.to_string())
    };
    let mut s = String::new();
    let _ = writeln!(s, "# Results: every method on one split\n");
    let _ = writeln!(
        s,
        "Written by `cargo xtask compare --split {}`{}. Scans: the {} split of {} ({} scans, {} \
         scenes none of which any model was trained on). Models: LeTR 3D `{}`, CNN baseline \
         `{}`. Machine: {}, no GPU.\n",
        m.split,
        git_commit().map_or(String::new(), |c| format!(" at commit {c}")),
        m.split,
        m.dataset,
        m.n,
        m.scenes,
        rel(m.letr_model),
        rel(m.cnn_model),
        binpose_train::machine()
    );
    let _ = writeln!(s, "## Measured here\n");
    let _ = writeln!(
        s,
        "| method | e_TE mean (cm) | e_TE median | max | e_RE mean (deg) | e_RE median | max | within 1 cm, 1 deg | 2 cm, 2 deg | 5 cm, 5 deg | failures | flagged | time / scan (ms, median) | training |"
    );
    let _ = writeln!(
        s,
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"
    );
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    for r in m.rows {
        let w: Vec<String> = r
            .summary
            .within
            .iter()
            .map(|t| format!("{:.0}%", 100.0 * t.fraction))
            .collect();
        let _ = writeln!(
            s,
            "| `{}` | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.run.name,
            f(r.summary.mean_ete_cm),
            f(r.summary.median_ete_cm),
            f(r.summary.max_ete_cm),
            f(r.summary.mean_ere_deg),
            f(r.summary.median_ere_deg),
            f(r.summary.max_ere_deg),
            w.join(" | "),
            r.summary.failures,
            if r.run
                .solved_quality(None)
                .iter()
                .any(|(_, q)| q.fit_score.is_some())
            {
                r.summary.flagged.to_string()
            } else {
                "-".to_string()
            },
            r.run
                .median_ms()
                .map_or("-".to_string(), |t| format!("{t:.1}")),
            r.training
        );
    }
    let _ = writeln!(s);
    for r in m.rows {
        let _ = writeln!(s, "* `{}`: {}.", r.run.name, r.what);
    }
    let _ = writeln!(
        s,
        "\nErrors as the paper computes them: e_TE the distance between the predicted and true \
         bin centres, e_RE the rotation angle to the nearer of the true pose and its 180 degree \
         twin about the bin's axis; means and medians over the scans with a pose, failures \
         (no pose) counted apart; the threshold columns are fractions of all scans. The \
         baselines and the refinement are given the bin's dimensions, as the paper's pose \
         procedure is given its height. Time: per scan with the scan already in memory (reading \
         the EXR is not counted), the network (resize, normalise, forward) plus the solver for \
         LeTR 3D, on this machine with the default thread count; a refined row includes the \
         time of the method it starts from. Flagged: poses `predict` marks unreliable (fit \
         score and rim coverage, at the scan's noise and over the outline in its frame, below \
         the thresholds of `binpose::pipeline`; an unrefined pose is scored against the scan \
         too and is never that close; `-`: the baselines' runs are not scored).\n\n\
         Tuned on what: every threshold and design choice (the network's levers and stopping \
         point, the refinement's bands and search, the robust solver, the reliability \
         thresholds) was set on the validation split (`synth_val_*`, master seed 0; the \
         refinement's and the flag's also on the stress sets' validation twins); the default \
         test split is rendered with its own seed (`TEST_SEED` in `xtask/src/defaults.rs`), \
         never used in development, and was run only for these figures.\n"
    );
    let _ = writeln!(
        s,
        "![e_TE CDF]({0}-cdf_ete.png) ![e_RE CDF]({0}-cdf_ere.png)\n",
        m.stem
    );
    let _ = writeln!(s, "## Reported in the paper (not measured here)\n");
    let _ = writeln!(
        s,
        "The paper's comparison table, on its **real** test scans, with its models trained on a \
         GPU on real and synthetic data. These numbers are quoted, not reproduced: this \
         project's rows above are synthetic scans and CPU-trained models, so compare the \
         ordering of methods, not the values. FoundationPose and HS-Pose need a CAD model and a \
         segmentation mask and are not part of this project.\n"
    );
    let _ = writeln!(
        s,
        "| method (reported) | e_TE mean (cm) | e_RE mean (deg) |"
    );
    let _ = writeln!(s, "|---|---:|---:|");
    for (name, te, re) in PAPER_REPORTED {
        let _ = writeln!(s, "| {name} | {te:.3} | {re:.3} |");
    }
    s
}
