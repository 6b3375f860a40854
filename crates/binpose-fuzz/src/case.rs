//! One fuzz case: input files, a `binpose` command line, what the file system looks like
//! around it, and what must hold afterwards. Cases are folders (`case.json` beside the input
//! files), so a failure found once is replayed as it is, forever (`fixtures/fuzz/regressions`).

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

/// What a case's command must do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Expect {
    /// Either a clean result or a clean refusal.
    Any,
    /// The input is nonsense (too few points, an implausible size, a corrupt table): exit 0
    /// is a failure ("a result from nonsense").
    Failure,
}

/// How the command's standard output is connected.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StdoutKind {
    /// A file (read back for the report).
    #[default]
    File,
    /// A pipe whose reader has gone (`binpose info S | true`).
    ClosedPipe,
    /// `/dev/full`: every write fails.
    Full,
}

/// `case.json`: the command and its surroundings. In `args`, `{dir}` is the case's folder and
/// `{model}` the shipped model's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CaseSpec {
    /// Which input kind was mutated (`exr`, `ply`, `cases`, `card`, `weights`, `args`,
    /// `outputs`, `points`).
    pub target: String,
    /// What was done to the seed.
    pub why: String,
    /// The `binpose` arguments.
    pub args: Vec<String>,
    /// What must hold of the exit status.
    pub expect: Expect,
    /// Files present before the run whose content must survive a failed run.
    #[serde(default)]
    pub keep: Vec<String>,
    /// Files that must never change (targets of planted links).
    #[serde(default)]
    pub victims: Vec<String>,
    /// Symbolic links to create: name -> target (relative to the folder).
    #[serde(default)]
    pub links: BTreeMap<String, String>,
    /// FIFOs to create.
    #[serde(default)]
    pub fifos: Vec<String>,
    /// Folders to create.
    #[serde(default)]
    pub dirs: Vec<String>,
    /// Files to extend to this length (sparse), after they are written.
    #[serde(default)]
    pub sparse: BTreeMap<String, u64>,
    /// How standard output is connected.
    #[serde(default)]
    pub stdout: StdoutKind,
    /// Files copied from the seed folder: name in the case -> seed file name.
    #[serde(default)]
    pub seed_files: BTreeMap<String, String>,
    /// Files copied from the model bundle (`model.json`, `model.safetensors`).
    #[serde(default)]
    pub model_files: Vec<String>,
}

/// A case in memory: its spec and its input files.
#[derive(Clone, Debug)]
pub struct Case {
    /// The command and its surroundings.
    pub spec: CaseSpec,
    /// Input files: name -> bytes.
    pub files: BTreeMap<String, Vec<u8>>,
}

/// Where a case runs: the binary under test, the model and seed folders, scratch space.
#[derive(Clone, Debug)]
pub struct Env {
    /// The `binpose` binary.
    pub binary: PathBuf,
    /// The model bundle (`{model}` in arguments).
    pub model: PathBuf,
    /// The seed folder.
    pub seeds: PathBuf,
    /// Where case folders are made.
    pub scratch: PathBuf,
}

/// Limits of one run.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Wall-clock limit.
    pub timeout: Duration,
    /// Address-space limit of the child, MiB.
    pub memory_mib: u64,
}

/// What went wrong in a run, by class.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
pub struct Failure {
    /// `panic`, `crash`, `hang`, `out-of-memory`, `nonsense-result`, `bad-output`,
    /// `bad-message`, `lost-output`, `wrote-through-link`.
    pub class: String,
    /// What was seen (one line).
    pub detail: String,
}

impl Failure {
    fn new(class: &str, detail: impl Into<String>) -> Self {
        Self {
            class: class.into(),
            detail: detail.into(),
        }
    }

    /// A key that groups failures of the same kind: class and detail with numbers and paths
    /// blanked.
    pub fn key(&self, target: &str) -> String {
        let mut d = String::new();
        let mut last_digit = false;
        for c in self.detail.chars().take(120) {
            if c.is_ascii_digit() {
                if !last_digit {
                    d.push('#');
                }
                last_digit = true;
            } else {
                last_digit = false;
                d.push(c);
            }
        }
        format!("{target}/{}: {d}", self.class)
    }
}

/// What one run did.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// Exit code (`None`: killed by a signal).
    pub code: Option<i32>,
    /// Standard error.
    pub stderr: String,
    /// Wall time.
    pub elapsed: Duration,
    /// What went wrong; empty when the run held every rule.
    pub failures: Vec<Failure>,
}

/// Longest error line accepted (the messages are cut at a few hundred characters of file
/// content; paths come on top).
const MAX_ERROR_LINE: usize = 2_000;

impl Case {
    /// Writes the case (spec and files) to `dir`, which must exist.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::write(
            dir.join("case.json"),
            serde_json::to_string_pretty(&self.spec)? + "\n",
        )?;
        for (name, bytes) in &self.files {
            std::fs::write(dir.join(name), bytes)?;
        }
        Ok(())
    }

    /// Reads a case saved with [`Case::save`].
    pub fn load(dir: &Path) -> Result<Self> {
        let spec_path = dir.join("case.json");
        let spec: CaseSpec = serde_json::from_str(
            &std::fs::read_to_string(&spec_path)
                .with_context(|| format!("reading {}", spec_path.display()))?,
        )
        .with_context(|| format!("{}: not a fuzz case", spec_path.display()))?;
        let mut files = BTreeMap::new();
        for entry in std::fs::read_dir(dir)? {
            let entry = entry?;
            let name = entry.file_name().to_string_lossy().to_string();
            if name != "case.json" && entry.file_type()?.is_file() {
                files.insert(name, std::fs::read(entry.path())?);
            }
        }
        Ok(Self { spec, files })
    }

    /// Runs the case in a fresh folder under `scratch` with `binary` and checks every rule.
    pub fn run(&self, env: &Env, limits: Limits) -> Result<Outcome> {
        let (binary, model) = (env.binary.as_path(), env.model.as_path());
        let dir = tempfile::Builder::new()
            .prefix("case")
            .tempdir_in(&env.scratch)?;
        let d = dir.path();
        for (name, seed) in &self.spec.seed_files {
            std::fs::copy(env.seeds.join(seed), d.join(name))
                .with_context(|| format!("seed file {seed}"))?;
        }
        for name in &self.spec.model_files {
            std::fs::copy(model.join(name), d.join(name))
                .with_context(|| format!("model file {name}"))?;
        }
        for (name, bytes) in &self.files {
            std::fs::write(d.join(name), bytes)?;
        }
        for name in &self.spec.dirs {
            std::fs::create_dir_all(d.join(name))?;
        }
        for (name, len) in &self.spec.sparse {
            std::fs::OpenOptions::new()
                .write(true)
                .create(true)
                .truncate(false)
                .open(d.join(name))?
                .set_len(*len)?;
        }
        for name in &self.spec.fifos {
            let ok = Command::new("mkfifo").arg(d.join(name)).status()?.success();
            anyhow::ensure!(ok, "mkfifo {name} failed");
        }
        for (name, target) in &self.spec.links {
            std::os::unix::fs::symlink(target, d.join(name))?;
        }
        let before: BTreeMap<String, Option<Vec<u8>>> = self
            .spec
            .keep
            .iter()
            .chain(&self.spec.victims)
            .map(|n| (n.clone(), std::fs::read(d.join(n)).ok()))
            .collect();
        let args: Vec<String> = self
            .spec
            .args
            .iter()
            .map(|a| {
                a.replace("{dir}", &d.display().to_string())
                    .replace("{model}", &model.display().to_string())
            })
            .collect();

        let stderr_path = d.join(".stderr");
        let stderr_file = std::fs::File::create(&stderr_path)?;
        let mut cmd = Command::new("sh");
        cmd.arg("-c")
            .arg(format!(
                "ulimit -v {} && exec \"$0\" \"$@\"",
                limits.memory_mib * 1024
            ))
            .arg(binary)
            .args(&args)
            .current_dir(d)
            .stdin(Stdio::null())
            .stderr(stderr_file)
            .env("RUST_BACKTRACE", "0")
            .env("RAYON_NUM_THREADS", "1");
        match self.spec.stdout {
            StdoutKind::File => {
                cmd.stdout(std::fs::File::create(d.join(".stdout"))?);
            }
            StdoutKind::Full => {
                cmd.stdout(std::fs::OpenOptions::new().write(true).open("/dev/full")?);
            }
            StdoutKind::ClosedPipe => {
                // The read end closed before the child starts: every write fails, whatever
                // the scheduling (dropping the read end after the spawn raced a fast child on
                // a loaded machine, which then wrote into the pipe's buffer and exited 0).
                let (reader, writer) = std::io::pipe().context("creating a pipe")?;
                drop(reader);
                cmd.stdout(writer);
            }
        }
        let start = Instant::now();
        let mut child = cmd.spawn().context("starting binpose")?;
        let mut timed_out = false;
        let status = loop {
            if let Some(s) = child.try_wait()? {
                break s;
            }
            if start.elapsed() > limits.timeout {
                timed_out = true;
                let _ = child.kill();
                break child.wait()?;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        let elapsed = start.elapsed();
        let mut stderr = String::new();
        std::fs::File::open(&stderr_path)?
            .take(1 << 20)
            .read_to_string(&mut stderr)
            .ok();
        let code = status.code();
        let mut failures = Vec::new();
        let first_line = |s: &str| {
            s.lines()
                .next()
                .unwrap_or("")
                .chars()
                .take(200)
                .collect::<String>()
        };
        if timed_out {
            failures.push(Failure::new(
                "hang",
                format!("still running after {:?}", limits.timeout),
            ));
        } else if stderr.contains("memory allocation of") {
            failures.push(Failure::new("out-of-memory", first_line(&stderr)));
        } else if stderr.contains("internal error") || stderr.contains("panicked at") {
            let line = stderr
                .lines()
                .find(|l| l.contains("internal error") || l.contains("panicked at"))
                .unwrap_or("");
            failures.push(Failure::new("panic", first_line(line)));
        } else if code.is_none() {
            use std::os::unix::process::ExitStatusExt;
            failures.push(Failure::new(
                "crash",
                format!(
                    "killed by signal {:?}: {}",
                    status.signal(),
                    first_line(&stderr)
                ),
            ));
        }
        if failures.is_empty() {
            match code {
                Some(0) => {
                    if self.spec.expect == Expect::Failure {
                        failures.push(Failure::new(
                            "nonsense-result",
                            format!("exit 0 on {}", self.spec.why),
                        ));
                    }
                    for out in json_outputs(&args) {
                        if let Err(e) = check_output(Path::new(&out)) {
                            failures.push(Failure::new("bad-output", format!("{e:#}")));
                        }
                    }
                }
                Some(_) => {
                    if let Err(why) = check_error_message(&stderr) {
                        failures.push(Failure::new("bad-message", why));
                    }
                }
                None => {}
            }
        }
        let failed_run = code != Some(0);
        for (name, content) in &before {
            let now = std::fs::read(d.join(name)).ok();
            let is_victim = self.spec.victims.contains(name);
            if is_victim && &now != content {
                failures.push(Failure::new(
                    "wrote-through-link",
                    format!("{name} changed (a link to it was planted)"),
                ));
            } else if failed_run && !is_victim && &now != content {
                failures.push(Failure::new(
                    "lost-output",
                    format!("{name} changed although the command failed"),
                ));
            }
        }
        if failed_run {
            for name in self.spec.links.keys() {
                let still = std::fs::symlink_metadata(d.join(name))
                    .map(|m| m.file_type().is_symlink())
                    .unwrap_or(false);
                if !still {
                    failures.push(Failure::new(
                        "lost-output",
                        format!("the link {name} was replaced although the command failed"),
                    ));
                }
            }
        }
        Ok(Outcome {
            code,
            stderr,
            elapsed,
            failures,
        })
    }
}

/// The `--json`/`--output` files of a command line that are JSON results.
fn json_outputs(args: &[String]) -> Vec<String> {
    args.windows(2)
        .filter(|w| (w[0] == "--json" || w[0] == "--output") && w[1].ends_with(".json"))
        .map(|w| w[1].clone())
        .collect()
}

/// A result file must parse, hold only finite numbers, and every rotation must be a rotation
/// and every translation within 100 m.
fn check_output(path: &Path) -> Result<()> {
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(_) => return Ok(()), // a folder output in batch mode, or no output asked
    };
    if !meta.is_file() {
        return Ok(());
    }
    let text = std::fs::read_to_string(path)?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    check_value(&v, "$")
}

fn check_value(v: &serde_json::Value, at: &str) -> Result<()> {
    use serde_json::Value;
    match v {
        Value::Number(n) => {
            let x = n.as_f64().unwrap_or(f64::NAN);
            anyhow::ensure!(x.is_finite(), "{at}: {n} is not finite");
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                check_value(x, &format!("{at}[{i}]"))?;
            }
        }
        Value::Object(o) => {
            for (k, x) in o {
                check_value(x, &format!("{at}.{k}"))?;
            }
            let t = o.get("translation_mm").or_else(|| o.get("t"));
            if let Some(Value::Array(t)) = t {
                let norm: f64 = t
                    .iter()
                    .filter_map(Value::as_f64)
                    .map(|x| x * x)
                    .sum::<f64>()
                    .sqrt();
                anyhow::ensure!(
                    norm < 1e5,
                    "{at}: translation {norm:.3e} mm is not a bin in view"
                );
            }
            let r = o
                .get("R")
                .and_then(rows3)
                .or_else(|| o.get("transform").and_then(rows3));
            if let Some(r) = r {
                for i in 0..3 {
                    for j in 0..3 {
                        let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
                        let want = if i == j { 1.0 } else { 0.0 };
                        anyhow::ensure!(
                            (dot - want).abs() < 1e-6,
                            "{at}: the rotation is not orthonormal"
                        );
                    }
                }
                let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
                    - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
                    + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
                anyhow::ensure!(
                    det > 0.0,
                    "{at}: the rotation is a reflection (det {det:.3})"
                );
            }
        }
        _ => {}
    }
    Ok(())
}

fn rows3(v: &serde_json::Value) -> Option<[[f64; 3]; 3]> {
    let rows = v.as_array()?;
    let mut r = [[0.0; 3]; 3];
    for (out, row) in r.iter_mut().zip(rows) {
        let row = row.as_array()?;
        for (x, v) in out.iter_mut().zip(row) {
            *x = v.as_f64()?;
        }
        if row.len() < 3 {
            return None;
        }
    }
    (rows.len() >= 3).then_some(r)
}

/// A refusal is one line `binpose: error: ...` at the end of stderr, printable, not huge.
fn check_error_message(stderr: &str) -> std::result::Result<(), String> {
    let trimmed = stderr.trim_end_matches('\n');
    let Some(last) = trimmed.lines().last() else {
        return Err("failed without a message".into());
    };
    // clap's usage errors: `error: ...` first, then usage lines.
    let usage = trimmed.starts_with("error: ");
    if !usage && !last.starts_with("binpose: error: ") {
        return Err(format!(
            "last line is not an error: {}",
            last.chars().take(120).collect::<String>()
        ));
    }
    if let Some(c) = trimmed.chars().find(|c| c.is_control() && *c != '\n') {
        return Err(format!("a raw control character {c:?} on stderr"));
    }
    if last.len() > MAX_ERROR_LINE {
        return Err(format!("an error line of {} bytes", last.len()));
    }
    Ok(())
}

/// Every case folder under `dir` (sorted), for replay.
pub fn case_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    if !dir.is_dir() {
        return Ok(out);
    }
    for entry in std::fs::read_dir(dir)? {
        let p = entry?.path();
        if p.join("case.json").is_file() {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}
