//! Structured fuzzing of the `binpose` CLI on the stable toolchain.
//!
//! Cases are made from committed seeds (`fixtures/fuzz/seeds`: a small scan as EXR and PLY, a
//! `pose-from-lines` cases file; the shipped model's card and weights) by mutations that know
//! the formats: EXR header attributes and chunk tables, PLY header lines, JSON values of cases
//! and model cards, safetensors headers, nonsense point sets, hostile sizes on the command
//! line and hostile file systems (planted links, FIFOs, folders, closed or full standard
//! output). Each case runs `binpose` in a child process under a time and an address-space
//! limit, and must end in a clean result or a clean one-line refusal: a panic, a crash, a hang,
//! an allocation failure, a pose from nonsense, a non-finite or non-rigid result, an error that
//! is not one printable line, or an output touched by a failed run is a failure.
//!
//! A run first replays every committed regression case (`fixtures/fuzz/regressions`), then
//! fuzzes for the time asked. Failures are saved under `OUT/failures/` as case folders; copy
//! one into the regressions folder to keep it fixed for good.

pub mod case;
pub mod gen;
pub mod regressions;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use case::{Case, CaseSpec, Env, Expect, Failure, Limits, Outcome};

/// The repository root (this crate lives in `ROOT/crates/binpose-fuzz`).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Arguments of a fuzz run.
#[derive(clap::Args, Clone, Debug)]
pub struct FuzzArgs {
    /// Seconds of fuzzing after the regression cases are replayed (0: replay only).
    #[arg(long, default_value_t = 60)]
    pub seconds: u64,
    /// Master seed: case N of a run is made from (seed, N), so a run can be repeated.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The `binpose` binary under test (default: `binpose` beside this program, i.e. the same
    /// cargo profile's build).
    #[arg(long)]
    pub binary: Option<PathBuf>,
    /// Model bundle the cases use (default: the shipped model).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Seed folder (default: fixtures/fuzz/seeds).
    #[arg(long)]
    pub seeds: Option<PathBuf>,
    /// Regression cases replayed first (default: fixtures/fuzz/regressions).
    #[arg(long)]
    pub regressions: Option<PathBuf>,
    /// Where failures and the report go (default: target/fuzz).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Only these input kinds (comma separated; default: all of exr, ply, points, args, cases,
    /// card, weights, outputs).
    #[arg(long, value_delimiter = ',')]
    pub targets: Option<Vec<String>>,
    /// Parallel child processes (default: the number of cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Wall-clock limit of one case, seconds.
    #[arg(long, default_value_t = 20)]
    pub timeout_s: u64,
    /// Address-space limit of one case, MiB.
    #[arg(long, default_value_t = 4096)]
    pub memory_mib: u64,
    /// Write the seed folder from the committed scans, and the regression cases built from the
    /// seeds (see the `regressions` module), instead of fuzzing.
    #[arg(long)]
    pub make_seeds: bool,
}

/// What a run found.
#[derive(Debug, Default, serde::Serialize)]
pub struct Report {
    /// Regression cases replayed.
    pub replayed: usize,
    /// Fuzz cases run.
    pub executions: u64,
    /// Cases run per input kind.
    pub per_target: BTreeMap<String, u64>,
    /// Clean refusals (non-zero exit with a proper message) among the executions.
    pub refusals: u64,
    /// Distinct failures: key -> (count, saved case folder).
    pub distinct: BTreeMap<String, (u64, String)>,
    /// The master seed.
    pub seed: u64,
    /// Seconds of fuzzing.
    pub seconds: f64,
}

/// Runs the replay and the fuzzing; an error when anything failed.
pub fn run(args: &FuzzArgs) -> Result<Report> {
    let root = repo_root();
    let seeds_dir = args
        .seeds
        .clone()
        .unwrap_or_else(|| root.join("fixtures/fuzz/seeds"));
    let model = args
        .model
        .clone()
        .unwrap_or_else(|| root.join("fixtures/models/letr3d-cpu"));
    let regressions = args
        .regressions
        .clone()
        .unwrap_or_else(|| root.join("fixtures/fuzz/regressions"));
    if args.make_seeds {
        make_seeds(&seeds_dir)?;
        let seeds = gen::Seeds::load(&seeds_dir, &model)?;
        let cases = regressions::regression_cases(&seeds)?;
        for (name, case) in &cases {
            let dir = regressions.join(name);
            if dir.exists() {
                std::fs::remove_dir_all(&dir)?;
            }
            std::fs::create_dir_all(&dir)?;
            case.save(&dir)?;
        }
        eprintln!(
            "binpose-fuzz: seeds written to {}, {} regression cases to {}",
            seeds_dir.display(),
            cases.len(),
            regressions.display()
        );
        return Ok(Report::default());
    }
    let binary = match &args.binary {
        Some(b) => b.clone(),
        None => std::env::current_exe()?
            .parent()
            .map(|d| d.join("binpose"))
            .context("no folder of this program")?,
    };
    if !binary.is_file() {
        bail!(
            "{}: no binpose binary to fuzz; build it (cargo build -p binpose, or --release) or pass --binary",
            binary.display()
        );
    }
    let out = args.out.clone().unwrap_or_else(|| root.join("target/fuzz"));
    let failures_dir = out.join("failures");
    std::fs::create_dir_all(&failures_dir)?;
    let scratch = tempfile::Builder::new().prefix("binpose-fuzz").tempdir()?;
    let limits = Limits {
        timeout: Duration::from_secs(args.timeout_s),
        memory_mib: args.memory_mib,
    };
    let seeds = gen::Seeds::load(&seeds_dir, &model)?;
    let env = Env {
        binary: binary.clone(),
        model: model.clone(),
        seeds: seeds_dir.clone(),
        scratch: scratch.path().to_path_buf(),
    };
    let targets: Vec<String> = match &args.targets {
        Some(t) => {
            for name in t {
                if !gen::TARGETS.contains(&name.as_str()) {
                    bail!("--targets: unknown {name:?} (one of {:?})", gen::TARGETS);
                }
            }
            t.clone()
        }
        None => gen::TARGETS.iter().map(|s| s.to_string()).collect(),
    };
    let jobs = args
        .jobs
        .unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        })
        .max(1);

    let mut report = Report {
        seed: args.seed,
        ..Default::default()
    };
    // 1. every committed regression case, in order
    let mut regression_failures = Vec::new();
    for dir in case::case_dirs(&regressions)? {
        let case = Case::load(&dir)?;
        let outcome = case.run(&env, limits)?;
        report.replayed += 1;
        for f in &outcome.failures {
            regression_failures.push(format!(
                "{}: {} ({})",
                dir.file_name().unwrap_or_default().to_string_lossy(),
                f.class,
                f.detail
            ));
        }
    }
    eprintln!(
        "binpose-fuzz: {} regression case(s) replayed, {} failure(s)",
        report.replayed,
        regression_failures.len()
    );
    for f in &regression_failures {
        eprintln!("  {f}");
    }

    // 2. fresh cases for the time asked, `jobs` at once
    let start = Instant::now();
    let deadline = start + Duration::from_secs(args.seconds);
    let next = AtomicU64::new(0);
    let stop = AtomicBool::new(false);
    {
        let shared = Mutex::new(&mut report);
        let last_print = Mutex::new(Instant::now());
        std::thread::scope(|s| {
            for _ in 0..jobs {
                s.spawn(|| {
                while Instant::now() < deadline && !stop.load(Ordering::Relaxed) {
                    let n = next.fetch_add(1, Ordering::Relaxed);
                    let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ n.wrapping_mul(0x9e37_79b9_7f4a_7c15));
                    let target = targets[rng.random_range(0..targets.len())].clone();
                    let result = gen::make_case(&target, &seeds, &mut rng)
                        .and_then(|case| Ok((case.run(&env, limits)?, case)));
                    let (outcome, case) = match result {
                        Ok(r) => r,
                        Err(e) => {
                            eprintln!("binpose-fuzz: case {n} ({target}) could not run: {e:#}");
                            stop.store(true, Ordering::Relaxed);
                            break;
                        }
                    };
                    let Ok(mut r) = shared.lock() else { break };
                    r.executions += 1;
                    *r.per_target.entry(target.clone()).or_default() += 1;
                    if outcome.failures.is_empty() && outcome.code != Some(0) {
                        r.refusals += 1;
                    }
                    for f in &outcome.failures {
                        let key = f.key(&target);
                        let seen = r.distinct.len();
                        let entry = r.distinct.entry(key.clone()).or_insert((0, String::new()));
                        entry.0 += 1;
                        if entry.0 == 1 {
                            let dir = failures_dir.join(format!("{target}-{:03}-{n}", seen + 1));
                            if std::fs::create_dir_all(&dir).is_ok() && case.save(&dir).is_ok() {
                                let _ = std::fs::write(
                                    dir.join("result.txt"),
                                    format!(
                                        "{}: {}\nexit {:?} after {:.2} s\nstderr:\n{}\n",
                                        f.class, f.detail, outcome.code, outcome.elapsed.as_secs_f64(), outcome.stderr
                                    ),
                                );
                                entry.1 = dir.display().to_string();
                            }
                            eprintln!("binpose-fuzz: NEW {key}  [case {n}: {}]", case.spec.why);
                        }
                    }
                    if let Ok(mut t) = last_print.lock() {
                        if t.elapsed() > Duration::from_secs(10) {
                            *t = Instant::now();
                            eprintln!(
                                "binpose-fuzz: {:>4.0} s  {} executions  {} refusals  {} distinct failures",
                                start.elapsed().as_secs_f64(),
                                r.executions,
                                r.refusals,
                                r.distinct.len()
                            );
                        }
                    }
                }
            });
            }
        });
    }
    report.seconds = start.elapsed().as_secs_f64();
    std::fs::write(
        out.join("report.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )?;
    eprintln!(
        "binpose-fuzz: {} executions in {:.0} s ({:.1}/s), {} clean refusals, {} distinct failure(s); report {}",
        report.executions,
        report.seconds,
        report.executions as f64 / report.seconds.max(1e-9),
        report.refusals,
        report.distinct.len(),
        out.join("report.json").display()
    );
    for (k, (count, dir)) in &report.distinct {
        eprintln!("  {count:>5} x {k}  -> {dir}");
    }
    if !regression_failures.is_empty() || !report.distinct.is_empty() {
        bail!(
            "{} regression failure(s), {} distinct new failure(s)",
            regression_failures.len(),
            report.distinct.len()
        );
    }
    if stop.load(Ordering::Relaxed) {
        bail!("a case could not be run (see above)");
    }
    Ok(report)
}

/// Writes the seed folder: a 129 x 97 version of the first committed scan (nearest-exact, as
/// the network's resize) as EXR, ASCII and binary organised PLY, the first three cases of
/// `fixtures/geom/reference_cases.json`, and `seeds.json` (the scan's bin size).
pub fn make_seeds(dir: &Path) -> Result<()> {
    let root = repo_root();
    let scans = root.join("fixtures/scans");
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(scans.join("scans.json"))?)?;
    let first = &meta["scans"][0];
    let name = first["scan"].as_str().context("scans.json: scan")?;
    let full = bin_cloud::read_exr(&scans.join(name))?.cloud;
    let small =
        bin_cloud::resize::resize_nearest_exact(&full, full.width() / 4, full.height() / 4)?;
    std::fs::create_dir_all(dir)?;
    bin_cloud::write_exr(&dir.join("scan.exr"), &small, &Default::default())?;
    for (file, ascii) in [("scan_ascii.ply", true), ("scan_binary.ply", false)] {
        bin_cloud::ply::write_ply(
            &dir.join(file),
            &small,
            None,
            &[],
            &bin_cloud::ply::PlyWriteOptions {
                organised: true,
                ascii,
                ..Default::default()
            },
        )?;
    }
    let cases: serde_json::Value = serde_json::from_slice(&std::fs::read(
        root.join("fixtures/geom/reference_cases.json"),
    )?)?;
    let three: Vec<serde_json::Value> = cases["cases"]
        .as_array()
        .context("reference_cases.json: cases")?
        .iter()
        .take(3)
        .cloned()
        .collect();
    std::fs::write(
        dir.join("cases.json"),
        serde_json::to_string_pretty(&serde_json::json!({ "cases": three }))? + "\n",
    )?;
    let top = &first["bin_top_mm"];
    std::fs::write(
        dir.join("seeds.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "about": format!("made by `cargo xtask fuzz --make-seeds` from fixtures/scans/{name} (a quarter of its size) and fixtures/geom/reference_cases.json"),
            "bin_height_mm": first["bin_height_mm"],
            "bin_length_mm": top[0],
            "bin_width_mm": top[1],
        }))? + "\n",
    )?;
    Ok(())
}
