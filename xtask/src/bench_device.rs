//! `cargo xtask bench-device`: the network's inference and training-step times and peak
//! memory on one device, for `docs/gpu.md` and `docs/performance.md`.
//!
//! A freshly initialised detector of a preset (random weights: time and memory do not depend
//! on the values) reads random inputs of the preset's size; targets are four random segments
//! per image. Inference is timed at batch 1; each training step (forward, Hungarian loss,
//! backward, AdamW with clipping) at every `--batch`. On CUDA the device is synchronised
//! before a clock is read and peak memory is the process's use that `nvidia-smi` reports,
//! sampled every 20 ms; on the CPU it is the peak resident set (`VmHWM`, the process's
//! whole peak so far, so batches run in rising order).

use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use binpose_train::trainer::layer_outputs;
use binpose_train::{AdamW, AdamWConfig, ParamGroup};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use hungarian_loss::{LossConfig, SetCriterion, Target};
use linedet3d::device::DeviceSpec;
use linedet3d::ops::generic::with_device_generic;
use linedet3d::{param_groups, Detector, DropoutRng};

/// Arguments of `cargo xtask bench-device`.
#[derive(clap::Args)]
pub struct BenchDeviceArgs {
    /// Where to run: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu", value_parser = DeviceSpec::parse_arg)]
    pub device: DeviceSpec,
    /// Network preset: `paper` (ResNet-50, 386 x 516, d 256, 6 + 6 layers) or `cpu`.
    #[arg(long, default_value = "paper")]
    pub preset: String,
    /// The network stage: 1 (coarse LETR) or 2 (with the fine stack).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub stage: u8,
    /// Batch sizes of the training steps, in rising order (empty: inference only).
    #[arg(long, value_delimiter = ',', default_value = "2,4,8")]
    pub batch: Vec<usize>,
    /// Timed repetitions per case (after one untimed warm-up).
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// On the CPU: run the device-generic ops (what a GPU runs) instead of the fast CPU ops.
    #[arg(long)]
    pub generic: bool,
    /// Only count, per batch size, the bytes of the tensors the autograd graph holds after a
    /// training forward pass and the loss (what backward needs, computed from the shapes; no
    /// timing, no backward). With `--generic` on the CPU: the graph a GPU would hold.
    #[arg(long)]
    pub graph_only: bool,
}

/// Bytes of the distinct storages behind the tracked tensors `loss` depends on (views of one
/// storage counted once, at their largest contiguous view), and of those that hold trained
/// variables.
fn graph_bytes(loss: &Tensor) -> (usize, usize) {
    let mut storages: std::collections::HashMap<usize, (usize, bool)> =
        std::collections::HashMap::new();
    for t in loss.sorted_nodes() {
        let (key, contiguous) = {
            let (storage, layout) = t.storage_and_layout();
            (
                std::ptr::from_ref(&*storage) as usize,
                layout.is_contiguous(),
            )
        };
        // A broadcast or strided view is not the size of its storage: only contiguous views
        // say how much it holds.
        let bytes = if contiguous {
            t.elem_count() * t.dtype().size_in_bytes()
        } else {
            0
        };
        let e = storages.entry(key).or_insert((0, false));
        e.0 = e.0.max(bytes);
        e.1 |= t.is_variable();
    }
    storages.values().fold((0, 0), |(all, vars), (b, is_var)| {
        (all + b, vars + if *is_var { *b } else { 0 })
    })
}

/// Samples a process-wide peak memory figure while alive.
struct MemoryProbe {
    peak_mb: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl MemoryProbe {
    fn start(device: &Device) -> Self {
        let peak_mb = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = device.is_cuda().then(|| {
            let (peak, stop) = (peak_mb.clone(), stop.clone());
            let pid = std::process::id();
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    if let Some(mb) = gpu_memory_mb(pid) {
                        peak.fetch_max(mb, Ordering::Relaxed);
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
            })
        });
        Self {
            peak_mb,
            stop,
            thread,
        }
    }

    /// Peak so far (MiB): the GPU's figure on CUDA, the resident set's on the CPU.
    fn peak_mb(&self) -> Option<u64> {
        if self.thread.is_some() {
            Some(self.peak_mb.load(Ordering::Relaxed))
        } else {
            resident_peak_mb()
        }
    }
}

impl Drop for MemoryProbe {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// This process's GPU memory (MiB) as `nvidia-smi` lists it.
fn gpu_memory_mb(pid: u32) -> Option<u64> {
    let out = Command::new("nvidia-smi")
        .args([
            "--query-compute-apps=pid,used_memory",
            "--format=csv,noheader,nounits",
        ])
        .output()
        .ok()?;
    String::from_utf8_lossy(&out.stdout).lines().find_map(|l| {
        let mut it = l.split(',').map(str::trim);
        (it.next()?.parse::<u32>().ok()? == pid).then_some(())?;
        it.next()?.parse().ok()
    })
}

/// `VmHWM` of this process (MiB).
fn resident_peak_mb() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: u64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb / 1024)
}

/// Median of `reps` timings (ms) of `f` after one warm-up, the device synchronised around it.
fn time_ms(device: &Device, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut ms = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        device.synchronize()?;
        let t = Instant::now();
        f()?;
        device.synchronize()?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    Ok(ms[ms.len() / 2])
}

/// Runs `cargo xtask bench-device`.
pub fn run(args: BenchDeviceArgs) -> Result<()> {
    if args.generic && args.device != DeviceSpec::Cpu {
        bail!("--generic is for the CPU (other devices always run the generic ops)");
    }
    if args.generic {
        with_device_generic(|| bench(&args))
    } else {
        bench(&args)
    }
}

fn bench(args: &BenchDeviceArgs) -> Result<()> {
    // The network as the preset's schedule trains it at this stage (the coarse model frozen
    // in stage 2 where the schedule freezes it).
    let schedule = match args.preset.as_str() {
        "paper" => binpose_train::TrainConfig::paper(),
        "cpu" => binpose_train::TrainConfig::cpu(),
        other => bail!("--preset {other}: use paper or cpu"),
    };
    let stage = schedule
        .stages
        .iter()
        .find(|s| s.network_stage() == args.stage)
        .context("the preset's schedule has no such stage")?;
    let cfg = schedule.network_for(stage);
    let device = args.device.open()?;
    let probe = MemoryProbe::start(&device);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &device);
    let model = Detector::new(&cfg, args.stage, &DropoutRng::new(1), vb)?;
    let (h, w) = (cfg.input_height, cfg.input_width);
    let ops = if args.generic || !device.is_cpu() {
        "device-generic ops"
    } else {
        "fast CPU ops"
    };
    println!(
        "bench-device: {} preset, stage {}, {h} x {w}, {} on {:?}",
        args.preset, args.stage, ops, args.device
    );
    if args.graph_only {
        let criterion = SetCriterion::new(LossConfig::default())?;
        println!("| batch | graph MiB | of which parameters MiB |");
        println!("|---|---|---|");
        for &b in &args.batch {
            let x = Tensor::randn(0f32, 1.0, (b, 3, h, w), &device)?;
            let out = model.forward(&x, true)?;
            let loss = criterion
                .compute(&layer_outputs(&out), &Target::placeholder_batch(b))
                .context("the loss")?;
            let (all, vars) = graph_bytes(&loss.total);
            let mib = |v: usize| v as f64 / (1024.0 * 1024.0);
            println!("| {b} | {:.0} | {:.0} |", mib(all), mib(vars));
        }
        return Ok(());
    }
    println!("| case | median ms | peak memory MiB |");
    println!("|---|---|---|");
    let x1 = Tensor::randn(0f32, 1.0, (1, 3, h, w), &device)?;
    let infer = time_ms(&device, args.reps, || {
        let out = model.forward(&x1, false)?;
        out.pred_lines.to_vec3::<f32>()?;
        Ok(())
    })?;
    let mem = |p: &MemoryProbe| p.peak_mb().map_or("-".to_string(), |m| m.to_string());
    println!("| inference, batch 1 | {infer:.1} | {} |", mem(&probe));

    let groups = param_groups(&vm, &cfg, args.stage)?;
    let named: Vec<(String, Var)> = groups.backbone.into_iter().chain(groups.rest).collect();
    let criterion = SetCriterion::new(LossConfig::default())?;
    let mut opt = AdamW::new(
        vec![ParamGroup {
            name: "all".into(),
            lr: 1e-5,
            vars: named,
        }],
        AdamWConfig::default(),
    )?;
    for &b in &args.batch {
        let x = Tensor::randn(0f32, 1.0, (b, 3, h, w), &device)?;
        let t = Target::placeholder_batch(b);
        let step = time_ms(&device, args.reps, || {
            let out = model.forward(&x, true)?;
            let loss = criterion
                .compute(&layer_outputs(&out), &t)
                .context("the loss")?;
            let grads = loss.total.backward()?;
            opt.step(&grads, 1.0, Some(0.1))?;
            Ok(())
        })
        .with_context(|| format!("training step at batch {b}"))?;
        println!("| training step, batch {b} | {step:.1} | {} |", mem(&probe));
    }
    Ok(())
}
