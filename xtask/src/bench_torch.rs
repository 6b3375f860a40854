//! `cargo xtask bench-torch`: times the candle network against its PyTorch copy
//! (`benches/torch/letr_bench.py`) side by side, interleaved case by case (ours, PyTorch,
//! ours, PyTorch, ...), at each thread count, and prints ours, PyTorch, the ratio and the
//! spread as a markdown table.
//!
//! Both sides are long-lived processes speaking the same line protocol (`CASE ITERS` in, one
//! JSON line of per-iteration milliseconds out); models are built on first use and warmed up,
//! so process start and construction are not timed. The Rust side is the `torch_compare`
//! bench of `binpose-train` (mimalloc) or `torch_compare_glibc` (system allocator), run with the
//! environment in [`OURS_ENV`].

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use anyhow::{anyhow, bail, Context};

/// Arguments of `cargo xtask bench-torch`.
#[derive(clap::Args)]
pub struct BenchTorchArgs {
    /// Python interpreter with torch installed (a venv's `bin/python`).
    #[arg(long, default_value = "python3")]
    pub python: PathBuf,
    /// Rounds of the interleaved comparison (each round times every case on both sides).
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Math-thread counts to compare at (each side gets the same count).
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub threads: Vec<usize>,
    /// Cases: train-cpu-b16, train-cpu-b8, infer-cpu-b1, infer-paper-b1, train-paper-b1.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "train-cpu-b16,train-cpu-b8,infer-cpu-b1,infer-paper-b1"
    )]
    pub cases: Vec<String>,
    /// Also time the Rust side on the system allocator (glibc malloc) as a third column.
    #[arg(long)]
    pub glibc: bool,
    /// Skip PyTorch (only the Rust sides).
    #[arg(long)]
    pub no_torch: bool,
    /// Timed iterations per case and round, overriding the per-case default.
    #[arg(long)]
    pub iters: Option<usize>,
    /// Also time `bin_cloud::read_exr` against OpenCV's `imread` (interleaved, same file;
    /// the Python interpreter needs opencv-python-headless 4.x).
    #[arg(long)]
    pub exr: bool,
    /// EXR file for `--exr`; default: a synthetic 516 x 386 scan written by OpenCV.
    #[arg(long)]
    pub exr_file: Option<PathBuf>,
    /// Skip the network comparison (with `--exr`: only the EXR read).
    #[arg(long)]
    pub no_net: bool,
}

/// Environment of the Rust side unless the caller sets these variables (chosen by
/// measurement, see `docs/performance.md`): candle's own element-wise thread pool off (its
/// busy-waiting workers fight the rayon threads our convolutions run on), and mimalloc keeping
/// freed memory instead of returning it to the system (each training step would otherwise
/// fault its large buffers in again).
const OURS_ENV: [(&str, &str); 2] = [("CANDLE_NUM_THREADS", "1"), ("MIMALLOC_PURGE_DELAY", "-1")];

/// Timed iterations per round of a case (steps of about 0.1 s to 1 s get few).
fn default_iters(case: &str) -> usize {
    match case {
        "train-cpu-b16" => 3,
        "train-cpu-b8" => 4,
        "infer-cpu-b1" => 20,
        "infer-paper-b1" => 2,
        _ => 1,
    }
}

struct Side {
    name: String,
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl Side {
    fn spawn(name: &str, mut cmd: Command) -> anyhow::Result<Self> {
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {name}: {cmd:?}"))?;
        let stdin = child
            .stdin
            .take()
            .ok_or_else(|| anyhow!("{name}: no stdin"))?;
        let stdout = BufReader::new(
            child
                .stdout
                .take()
                .ok_or_else(|| anyhow!("{name}: no stdout"))?,
        );
        let mut side = Self {
            name: name.to_string(),
            child,
            stdin,
            stdout,
        };
        let ready = side.read_json()?;
        if ready.get("ready").is_none() {
            bail!("{name}: unexpected greeting {ready}");
        }
        Ok(side)
    }

    fn read_json(&mut self) -> anyhow::Result<serde_json::Value> {
        let mut line = String::new();
        loop {
            line.clear();
            if self.stdout.read_line(&mut line)? == 0 {
                bail!("{}: exited before answering", self.name);
            }
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(line.trim()) {
                return Ok(v);
            }
        }
    }

    /// Runs `iters` timed iterations of `case`; returns their milliseconds and the phases.
    fn time(&mut self, case: &str, iters: usize) -> anyhow::Result<(Vec<f64>, String)> {
        writeln!(self.stdin, "{case} {iters}")?;
        self.stdin.flush()?;
        let v = self.read_json()?;
        let ms = v
            .get("ms")
            .and_then(|m| m.as_array())
            .ok_or_else(|| anyhow!("{}: no `ms` in {v}", self.name))?
            .iter()
            .filter_map(serde_json::Value::as_f64)
            .collect::<Vec<_>>();
        if ms.is_empty() {
            bail!("{}: no timings for {case}", self.name);
        }
        let phases = v
            .get("phases_ms")
            .map(|p| p.to_string())
            .unwrap_or_default();
        Ok((ms, phases))
    }
}

impl Drop for Side {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Builds the Rust bench binary `bench` of linedet3d in release mode and returns its path.
fn build_bench(bench: &str) -> anyhow::Result<PathBuf> {
    let out = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .current_dir(crate::repo_root())
        .args([
            "bench",
            "-p",
            "binpose-train",
            "--bench",
            bench,
            "--no-run",
            "--message-format=json",
        ])
        .stderr(Stdio::inherit())
        .output()
        .context("running cargo bench --no-run")?;
    if !out.status.success() {
        bail!("building the {bench} bench failed");
    }
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let is_it = v.pointer("/target/name").and_then(|n| n.as_str()) == Some(bench);
        if let (true, Some(exe)) = (is_it, v.get("executable").and_then(|e| e.as_str())) {
            return Ok(PathBuf::from(exe));
        }
    }
    bail!("cargo did not report the {bench} executable")
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}

/// Per-side record of one case at one thread count: the median of each round.
#[derive(Default, Clone)]
struct Record {
    round_medians: Vec<f64>,
    all: Vec<f64>,
    phases: String,
}

impl Record {
    fn push(&mut self, ms: Vec<f64>, phases: String) {
        self.round_medians.push(median(&ms));
        self.all.extend(ms);
        self.phases = phases;
    }
    fn median(&self) -> f64 {
        median(&self.all)
    }
    fn spread(&self) -> String {
        let lo = self.all.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = self.all.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        format!("{lo:.1}-{hi:.1}")
    }
}

/// Times `read_exr` (in this process) against OpenCV's `imread` (a Python process) on one
/// file, interleaved, and prints one table row per side.
fn run_exr(args: &BenchTorchArgs) -> anyhow::Result<()> {
    let root = crate::repo_root();
    let script = root.join("benches/torch/exr_bench.py");
    let dir = std::env::temp_dir().join(format!("binpose-bench-exr-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = match &args.exr_file {
        Some(p) => p.clone(),
        None => {
            let p = dir.join("scan_516x386.exr");
            let st = Command::new(&args.python)
                .arg(&script)
                .arg("--write")
                .arg(&p)
                .args(["--width", "516", "--height", "386"])
                .stdout(Stdio::null())
                .status()
                .context("writing the EXR scan with OpenCV")?;
            if !st.success() {
                bail!("OpenCV could not write {}", p.display());
            }
            p
        }
    };
    let mut cv = {
        let mut c = Command::new(&args.python);
        c.arg(&script).arg("--read").arg(&path);
        Side::spawn("opencv", c)?
    };
    let load_start = load_average();
    let iters = args.iters.unwrap_or(10);
    let (mut ours, mut theirs) = (Record::default(), Record::default());
    let loaded = bin_cloud::read_exr(&path)?;
    let (w, h) = (loaded.cloud.width(), loaded.cloud.height());
    for _ in 0..args.rounds.max(1) * 2 {
        let mut ms = Vec::with_capacity(iters);
        for _ in 0..iters {
            let t = std::time::Instant::now();
            let c = bin_cloud::read_exr(&path)?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box(c);
        }
        ours.push(ms, String::new());
        let (ms, _) = cv.time("imread", iters)?;
        theirs.push(ms, String::new());
    }
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "\nEXR read of {} ({w} x {h}); load average {load_start} at start, {} at end",
        path.display(),
        load_average()
    );
    println!("| reader | median ms [min-max] | ratio |\n|---|---|---|");
    println!(
        "| bin_cloud::read_exr | {:.2} [{}] | {:.2} |",
        ours.median(),
        ours.spread(),
        ours.median() / theirs.median()
    );
    println!(
        "| OpenCV imread (1 thread) | {:.2} [{}] | 1 |",
        theirs.median(),
        theirs.spread()
    );
    Ok(())
}

/// Runs the comparison and prints the table.
pub fn run(args: BenchTorchArgs) -> anyhow::Result<()> {
    if args.exr {
        run_exr(&args)?;
    }
    if args.no_net {
        return Ok(());
    }
    let root = crate::repo_root();
    let script = root.join("benches/torch/letr_bench.py");
    let ours_exe = build_bench("torch_compare")?;
    let glibc_exe = if args.glibc {
        Some(build_bench("torch_compare_glibc")?)
    } else {
        None
    };
    let load_start = load_average();
    let nproc = std::thread::available_parallelism().map_or(0, |n| n.get());
    // results[(threads, case, side)]
    let mut results: Vec<(usize, String, &'static str, Record)> = Vec::new();
    for &threads in &args.threads {
        let t = threads.to_string();
        let rust = |exe: &PathBuf| {
            let mut c = Command::new(exe);
            c.env("RAYON_NUM_THREADS", &t);
            for (key, value) in OURS_ENV {
                if std::env::var_os(key).is_none() {
                    c.env(key, value);
                }
            }
            c
        };
        let mut sides: Vec<(&'static str, Side)> =
            vec![("ours", Side::spawn("ours", rust(&ours_exe))?)];
        if !args.no_torch {
            let mut c = Command::new(&args.python);
            c.arg(&script)
                .args(["--threads", &t])
                .env("OMP_NUM_THREADS", &t)
                .env("MKL_NUM_THREADS", &t);
            sides.push(("pytorch", Side::spawn("pytorch", c)?));
        }
        if let Some(exe) = &glibc_exe {
            sides.push(("ours-glibc", Side::spawn("ours-glibc", rust(exe))?));
        }
        for round in 0..args.rounds {
            for case in &args.cases {
                let iters = args.iters.unwrap_or_else(|| default_iters(case));
                for (label, side) in &mut sides {
                    let (ms, phases) = side.time(case, iters)?;
                    eprintln!(
                        "threads {threads} round {round} {case} {label}: median {:.2} ms",
                        median(&ms)
                    );
                    match results
                        .iter_mut()
                        .find(|(th, c, l, _)| *th == threads && c == case && l == label)
                    {
                        Some((_, _, _, r)) => r.push(ms, phases),
                        None => {
                            let mut r = Record::default();
                            r.push(ms, phases);
                            results.push((threads, case.clone(), *label, r));
                        }
                    }
                }
            }
        }
    }
    let load_end = load_average();
    let get = |th: usize, case: &str, label: &str| {
        results
            .iter()
            .find(|(t, c, l, _)| *t == th && c == case && *l == label)
            .map(|(_, _, _, r)| r.clone())
    };
    println!(
        "\nmachine: {nproc} CPUs; load average (1/5/15 min) {load_start} at start, {load_end} at end"
    );
    let env: Vec<String> = OURS_ENV
        .iter()
        .map(|(k, v)| match std::env::var(k) {
            Ok(set) => format!("{k}={set} (caller's)"),
            Err(_) => format!("{k}={v}"),
        })
        .collect();
    println!(
        "ours ran with RAYON_NUM_THREADS = threads, {}",
        env.join(", ")
    );
    println!("median ms over all timed iterations [min-max]; ratio = ours / PyTorch at the same threads; vs best = ours / PyTorch's best over thread counts\n");
    print!("| case | threads | ours (ms) | PyTorch (ms) | ratio | vs best PyTorch |");
    if args.glibc {
        print!(" ours glibc (ms) |");
    }
    println!();
    print!("|---|---|---|---|---|---|");
    if args.glibc {
        print!("---|");
    }
    println!();
    for case in &args.cases {
        let torch_best = args
            .threads
            .iter()
            .filter_map(|&t| get(t, case, "pytorch").map(|r| r.median()))
            .fold(f64::INFINITY, f64::min);
        for &t in &args.threads {
            let Some(ours) = get(t, case, "ours") else {
                continue;
            };
            let torch = get(t, case, "pytorch");
            let (tcol, ratio) = match &torch {
                Some(r) => (
                    format!("{:.1} [{}]", r.median(), r.spread()),
                    format!("{:.2}", ours.median() / r.median()),
                ),
                None => ("-".into(), "-".into()),
            };
            let best = if torch_best.is_finite() {
                format!("{:.2}", ours.median() / torch_best)
            } else {
                "-".into()
            };
            print!(
                "| {case} | {t} | {:.1} [{}] | {tcol} | {ratio} | {best} |",
                ours.median(),
                ours.spread()
            );
            if let Some(g) = get(t, case, "ours-glibc") {
                print!(" {:.1} [{}] |", g.median(), g.spread());
            }
            println!();
        }
    }
    println!("\nphases of ours (median ms, last round):");
    for (t, case, label, r) in &results {
        if *label == "ours" && !r.phases.is_empty() {
            println!("  {case} threads {t}: {}", r.phases);
        }
    }
    Ok(())
}
