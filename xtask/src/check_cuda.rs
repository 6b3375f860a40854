//! `cargo xtask check-cuda`: builds binpose and xtask with `--features cuda` on a machine
//! without a GPU or a system CUDA toolkit, then runs the device-generic op tests in that
//! build (on the CPU) and checks that asking the CUDA build for a GPU here fails in one line.
//!
//! NVIDIA's compiler, headers and libraries come as PyPI wheels (the CUDA 13.0 `nvidia-*`
//! packages: nvcc, crt, nvvm, cccl, runtime, cuBLAS, cuRAND, NVRTC), installed into a virtual
//! environment under `target/cuda-venv`, whose `nvidia/cu13` folder has a toolkit's layout;
//! the build is pointed at it through `CUDA_HOME`, `NVCC`, `PATH`, `LIBRARY_PATH` and
//! `LD_LIBRARY_PATH`, into its own target folder (`target/cuda`), so the CPU build is left as
//! it is. See `docs/gpu.md`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};

/// The CUDA 13.0 wheels (cudarc, candle's CUDA layer, knows CUDA up to 13.4; the kernels are
/// compiled with this nvcc).
const WHEELS: &[&str] = &[
    "nvidia-cuda-nvcc~=13.0.0",
    "nvidia-cuda-crt~=13.0.0",
    "nvidia-nvvm~=13.0.0",
    "nvidia-cuda-cccl~=13.0.0",
    "nvidia-cuda-runtime~=13.0.0",
    "nvidia-cublas~=13.0.0",
    "nvidia-curand~=10.4.0",
    "nvidia-cuda-nvrtc~=13.0.0",
];

/// The libraries candle's CUDA layer links (`-lNAME`), and the versioned files the wheels
/// carry.
const LINKED_LIBRARIES: &[(&str, &str)] = &[
    ("libcudart.so", "libcudart.so.13"),
    ("libcublas.so", "libcublas.so.13"),
    ("libcublasLt.so", "libcublasLt.so.13"),
    ("libcurand.so", "libcurand.so.10"),
    ("libnvrtc.so", "libnvrtc.so.13"),
];

/// `CUDA_ERROR_STUB_LIBRARY`: what every function of the driver stub returns.
const CUDA_ERROR_STUB_LIBRARY: u32 = 34;

/// The cuDNN wheel for `--cudnn`.
const CUDNN_WHEEL: &str = "nvidia-cudnn-cu13~=9.0";

/// Arguments of `cargo xtask check-cuda`.
#[derive(clap::Args)]
pub struct CheckCudaArgs {
    /// GPU architecture the kernels are compiled for (`CUDA_COMPUTE_CAP`): 90 for H100/H200,
    /// 80 for A100, 89 for L4/L40/RTX 40xx, 86 for RTX 30xx.
    #[arg(long, default_value_t = 90)]
    pub compute_cap: u32,
    /// Python used to make the virtual environment.
    #[arg(long, default_value = "python3")]
    pub python: PathBuf,
    /// Also build candle's cuDNN convolutions (`--features cudnn`, the cuDNN wheel).
    #[arg(long)]
    pub cudnn: bool,
    /// Build only; skip the tests.
    #[arg(long)]
    pub no_tests: bool,
    /// Build with `--release` (what `docs/gpu.md`'s training commands use) instead of the test
    /// profile.
    #[arg(long)]
    pub release: bool,
}

/// The toolkit: the venv's `nvidia/cu13` folder.
struct Toolkit {
    root: PathBuf,
}

impl Toolkit {
    /// Makes the venv and installs the wheels when needed; finds the toolkit folder.
    fn install(python: &Path, venv: &Path, cudnn: bool) -> Result<Self> {
        let pip = venv.join("bin/pip");
        if !pip.exists() {
            run(
                Command::new(python).arg("-m").arg("venv").arg(venv),
                "making the virtual environment",
            )?;
        }
        let mut cmd = Command::new(&pip);
        cmd.args(["install", "--quiet", "--disable-pip-version-check"])
            .args(WHEELS);
        if cudnn {
            cmd.arg(CUDNN_WHEEL);
        }
        run(&mut cmd, "installing NVIDIA's CUDA wheels from PyPI")?;
        let lib = venv.join("lib");
        let root = std::fs::read_dir(&lib)
            .with_context(|| format!("reading {}", lib.display()))?
            .filter_map(|e| e.ok())
            .map(|e| e.path().join("site-packages/nvidia/cu13"))
            .find(|p| p.join("bin/nvcc").exists())
            .with_context(|| {
                format!(
                    "no nvidia/cu13/bin/nvcc under {}: the nvidia-cuda-nvcc wheel did not install",
                    lib.display()
                )
            })?;
        let tk = Self { root };
        tk.fix_layout()?;
        Ok(tk)
    }

    /// Wheels keep no executable bits on some pip versions, and carry only versioned
    /// libraries (`libcublas.so.13`, ...) where the linker looks for `libcublas.so`.
    fn fix_layout(&self) -> Result<()> {
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            for dir in ["bin", "nvvm/bin"] {
                let Ok(entries) = std::fs::read_dir(self.root.join(dir)) else {
                    continue;
                };
                for e in entries.flatten() {
                    let p = e.path();
                    if p.is_file() {
                        let mut perm = std::fs::metadata(&p)?.permissions();
                        perm.set_mode(perm.mode() | 0o755);
                        std::fs::set_permissions(&p, perm)?;
                    }
                }
            }
            let links = LINKED_LIBRARIES
                .iter()
                .map(|(n, v)| (self.root.join("lib"), *n, *v))
                .chain(
                    self.cudnn_lib()
                        .filter(|d| d.join("libcudnn.so.9").exists())
                        .map(|d| (d, "libcudnn.so", "libcudnn.so.9")),
                );
            for (dir, name, versioned) in links {
                let link = dir.join(name);
                if std::fs::symlink_metadata(&link).is_err() {
                    std::os::unix::fs::symlink(versioned, &link)
                        .with_context(|| format!("linking {}", link.display()))?;
                }
            }
        }
        Ok(())
    }

    /// cuDNN's wheel (`--cudnn`) has its own library folder beside `cu13`, when installed.
    fn cudnn_lib(&self) -> Option<PathBuf> {
        self.root
            .parent()
            .map(|p| p.join("cudnn/lib"))
            .filter(|d| d.exists())
    }

    /// The environment that points a build at the toolkit.
    fn env(&self, compute_cap: u32, target_dir: &Path, stub: &Path) -> Vec<(String, String)> {
        let s = |p: &Path| p.display().to_string();
        let bin = self.root.join("bin");
        let lib = self.root.join("lib");
        let path = std::env::var("PATH").unwrap_or_default();
        let mut libs = vec![s(&lib)];
        libs.extend(self.cudnn_lib().as_deref().map(s));
        vec![
            ("CUDA_HOME".into(), s(&self.root)),
            ("CUDA_PATH".into(), s(&self.root)),
            ("CUDA_ROOT".into(), s(&self.root)),
            ("NVCC".into(), s(&bin.join("nvcc"))),
            ("PATH".into(), format!("{}:{path}", s(&bin))),
            (
                "LIBRARY_PATH".into(),
                format!("{}:{}", libs.join(":"), s(stub)),
            ),
            ("LD_LIBRARY_PATH".into(), libs.join(":")),
            ("CUDA_COMPUTE_CAP".into(), compute_cap.to_string()),
            ("CARGO_TARGET_DIR".into(), s(target_dir)),
        ]
    }
}

/// A stand-in for NVIDIA's driver library, `libcuda.so.1`, which comes with the driver, not
/// with the toolkit or any wheel: candle links cudarc's driver API at build time
/// (`-lcuda`). Every function cudarc declares returns `CUDA_ERROR_STUB_LIBRARY`, as the
/// toolkit's own stub does. It is on the linker's path (`LIBRARY_PATH`) for the build and on
/// the loader's path only for the no-GPU check: on a machine with a driver the real library
/// is found first.
fn driver_stub(root: &Path, out: &Path) -> Result<PathBuf> {
    let meta = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .current_dir(root)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--locked",
            "--features",
            "xtask/cuda",
        ])
        .output()
        .context("running cargo metadata")?;
    if !meta.status.success() {
        bail!(
            "cargo metadata failed: {}",
            String::from_utf8_lossy(&meta.stderr)
        );
    }
    let meta: serde_json::Value = serde_json::from_slice(&meta.stdout)?;
    let manifest = meta["packages"]
        .as_array()
        .and_then(|ps| ps.iter().find(|p| p["name"] == "cudarc"))
        .and_then(|p| p["manifest_path"].as_str())
        .context("cudarc is not in the dependency graph of the cuda feature")?;
    let sys = Path::new(manifest)
        .parent()
        .context("cudarc's manifest path")?
        .join("src/driver/sys/mod.rs");
    let text =
        std::fs::read_to_string(&sys).with_context(|| format!("reading {}", sys.display()))?;
    let mut names: Vec<&str> = text
        .lines()
        .filter_map(|l| l.trim_start().strip_prefix("fn cu"))
        .filter_map(|rest| rest.split('(').next())
        .filter(|n| n.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'))
        .collect();
    names.sort_unstable();
    names.dedup();
    if names.len() < 100 {
        bail!(
            "{}: found only {} driver functions",
            sys.display(),
            names.len()
        );
    }
    std::fs::create_dir_all(out)?;
    let c: String = names
        .iter()
        .map(|n| format!("int cu{n}(void) {{ return {CUDA_ERROR_STUB_LIBRARY}; }}\n"))
        .collect();
    let src = out.join("libcuda_stub.c");
    std::fs::write(&src, c)?;
    let lib = out.join("libcuda.so.1");
    run(
        Command::new("cc")
            .args(["-shared", "-fPIC", "-Wl,-soname,libcuda.so.1", "-o"])
            .arg(&lib)
            .arg(&src),
        "compiling the driver stub",
    )?;
    let link = out.join("libcuda.so");
    if std::fs::symlink_metadata(&link).is_err() {
        #[cfg(unix)]
        std::os::unix::fs::symlink("libcuda.so.1", &link)?;
    }
    Ok(out.to_path_buf())
}

/// Runs `cmd`, failing with `what` when it cannot start or exits non-zero.
fn run(cmd: &mut Command, what: &str) -> Result<()> {
    let status = cmd
        .status()
        .with_context(|| format!("{what}: cannot run {:?}", cmd.get_program()))?;
    if !status.success() {
        bail!("{what} failed ({status})");
    }
    Ok(())
}

/// Writes `env` as a shell file to source before building or running the CUDA build (the
/// driver stub is left out of `LD_LIBRARY_PATH`: a machine with a GPU has the real driver).
fn write_env_file(path: &Path, env: &[(String, String)]) -> Result<()> {
    let mut text =
        String::from("# Written by `cargo xtask check-cuda`: the CUDA wheels' toolkit.\n");
    for (k, v) in env {
        text.push_str(&format!("export {k}='{v}'\n"));
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Runs `cargo xtask check-cuda`.
pub fn run_check(args: CheckCudaArgs) -> Result<()> {
    let root = crate::repo_root();
    let venv = root.join("target/cuda-venv");
    let target_dir = root.join("target/cuda");
    let mut timings: Vec<(&str, f64)> = Vec::new();

    let t = Instant::now();
    let tk = Toolkit::install(&args.python, &venv, args.cudnn)?;
    timings.push(("install the CUDA wheels", t.elapsed().as_secs_f64()));
    let stub = driver_stub(&root, &target_dir.join("driver-stub"))?;
    let env = tk.env(args.compute_cap, &target_dir, &stub);
    write_env_file(&target_dir.join("env.sh"), &env)?;
    eprintln!(
        "check-cuda: toolkit {} (sm_{})",
        tk.root.display(),
        args.compute_cap
    );

    let features = if args.cudnn { "cuda,cudnn" } else { "cuda" };
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let profile: &[&str] = if args.release { &["--release"] } else { &[] };
    // What runs the CUDA build's programs here: without NVIDIA's driver, the stub answers
    // for it (a machine with the driver keeps the real one).
    let has_driver = Command::new("sh")
        .args(["-c", "ldconfig -p | grep -q 'libcuda.so.1 '"])
        .status()
        .is_ok_and(|s| s.success());
    let mut run_env = env.clone();
    if !has_driver {
        for (k, v) in &mut run_env {
            if k == "LD_LIBRARY_PATH" {
                *v = format!("{v}:{}", stub.display());
            }
        }
    }
    let cargo_cmd = |sub: &[&str], env: &[(String, String)]| {
        let mut c = Command::new(&cargo);
        c.current_dir(&root).args(sub).args(profile);
        c.envs(env.iter().map(|(k, v)| (k.as_str(), v.as_str())));
        c
    };

    // One package set and feature set for the build and the tests, so the tests reuse the
    // build (another set would resolve other features and compile candle's kernels again).
    let packages = [
        "--locked",
        "-p",
        "linedet3d",
        "-p",
        "binpose-train",
        "-p",
        "binpose",
        "-p",
        "xtask",
        "--features",
        features,
    ];
    let with = |sub: &[&'static str], tail: &[&'static str]| -> Vec<&str> {
        sub.iter().chain(&packages).chain(tail).copied().collect()
    };
    let t = Instant::now();
    run(
        &mut cargo_cmd(&with(&["test", "--no-run"], &[]), &env),
        "building binpose and xtask (and their tests) with --features cuda",
    )?;
    timings.push((
        "build binpose + xtask + tests (cuda)",
        t.elapsed().as_secs_f64(),
    ));

    if !args.no_tests {
        let t = Instant::now();
        run(
            &mut cargo_cmd(&with(&["test"], &["--test", "device_generic"]), &run_env),
            "the device-generic op tests in the CUDA build",
        )?;
        run(
            &mut cargo_cmd(
                &with(&["test"], &["--lib", "--", "device::", "optim::"]),
                &run_env,
            ),
            "the device and optimiser unit tests in the CUDA build",
        )?;
        timings.push((
            "device-generic tests (cuda build)",
            t.elapsed().as_secs_f64(),
        ));
        let bin = target_dir
            .join(if args.release { "release" } else { "debug" })
            .join("binpose");
        check_no_gpu_message(&bin, &root, &run_env)?;
    }

    println!(
        "check-cuda: passed (environment for the CUDA build: source {})",
        target_dir.join("env.sh").display()
    );
    for (what, s) in timings {
        println!("  {what}: {s:.0} s");
    }
    Ok(())
}

/// The CUDA build's `binpose predict --device cuda` on a machine without a GPU: a non-zero
/// exit with one line that says so, not a panic. On a machine with a GPU it runs and prints
/// the pose.
fn check_no_gpu_message(bin: &Path, root: &Path, env: &[(String, String)]) -> Result<()> {
    let scan = root.join("fixtures/scans/synth_test_0000_scan_000_positions.exr");
    let out = Command::new(bin)
        .args(["predict"])
        .arg(&scan)
        .args(["--bin-height", "318.3", "--device", "cuda"])
        .envs(env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
        .output()
        .with_context(|| format!("running {}", bin.display()))?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    if out.status.success() {
        eprintln!("check-cuda: this machine has a GPU: `binpose predict --device cuda` ran");
        return Ok(());
    }
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    if stderr.contains("panicked") || lines.len() != 1 || !stderr.contains("cuda") {
        bail!(
            "`binpose predict --device cuda` without a GPU should fail in one line, got:\n{stderr}"
        );
    }
    eprintln!(
        "check-cuda: without a GPU the CUDA build says: {}",
        lines[0]
    );
    Ok(())
}
