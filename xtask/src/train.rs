//! `cargo xtask train`: the staged training schedule (crate `binpose-train`), validation pose
//! metrics, learning curves, and the model bundle that `binpose predict` and `cargo xtask eval`
//! load.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use bin_cloud::{Dataset, Normalization, Split, StructuredCloud};
use binpose::model::{ModelCard, CARD_FILE, MODEL_FORMAT, WEIGHTS_FILE};
use binpose::pipeline::{detections_from_input, input_tensor, solve, BinSize, SolverKind};
use binpose::progress::say;
use binpose_train::{
    train, DatasetSource, EpochRecord, Progress, TrainConfig, TrainHooks, TrainOptions,
};
use binpose_viz::plot::LinePlot;
use candle_core::Device;
use indicatif::ProgressBar;
use linedet3d::Detector;
use nalgebra::{Matrix3, Vector3};

use crate::defaults::{ensure_default_dataset, DEFAULT_DATASET_DIR};

/// Training presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// The CPU preset (96 x 128 input, small ResNet-18, d = 64; see `TrainConfig::cpu`).
    Cpu,
    /// The paper's schedule and network (ResNet-50, 386 x 516; meant for a GPU).
    Paper,
}

impl Preset {
    /// The preset's name on the command line (and in default output folders).
    pub fn name(self) -> &'static str {
        match self {
            Preset::Cpu => "cpu",
            Preset::Paper => "paper",
        }
    }
}

/// Which method `cargo xtask train` trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    /// The LeTR 3D line-segment detector (the paper's method).
    Letr,
    /// The direct-regression CNN baseline of Gajdosech et al. 2022.
    Cnn,
}

/// Arguments of `cargo xtask train`.
///
/// Runs the paper's staged schedule: stage 1 the coarse model, stage 2 the fine model on the
/// frozen stage-1 network, stage 3 focal-loss fine-tuning at a fixed low rate. Training samples
/// stream from bin-synth (a fresh scene for every sample) unless `--dataset` adds a dataset in
/// the published layout (mixed at `--dataset-fraction`, or alone with `--no-synth`). Every
/// epoch writes an atomic checkpoint; `--resume` continues a killed run where it stopped.
/// The output folder ends up a model bundle (model.json + model.safetensors) with the log
/// (train_log.jsonl) and the learning curves (curves.png).
#[derive(clap::Args)]
pub struct TrainArgs {
    /// Which method to train: the LeTR 3D detector or the 2022 CNN baseline (binpose-cnn;
    /// it uses --preset, --out, --resume, --dataset/--lines-dir, --dataset-fraction,
    /// --no-synth, --epochs (one value), --samples-per-epoch, --batch-size, --seed, --pose-scans).
    #[arg(long, value_enum, default_value_t = Method::Letr)]
    pub method: Method,
    /// Preset of network and schedule.
    #[arg(long, value_enum, default_value_t = Preset::Cpu)]
    pub preset: Preset,
    /// Output folder (default: target/train/PRESET).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from OUT/checkpoint.safetensors.
    #[arg(long)]
    pub resume: bool,
    /// Initialise from a DETR or LETR3D checkpoint (.pth zip format or .safetensors): every
    /// tensor whose name and shape match is taken.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Where LeTR 3D trains: cpu, cuda or cuda:N (CUDA: a build with `--features cuda`,
    /// docs/gpu.md; the data pipeline and the matching stay on the CPU). The CNN baseline
    /// trains on the CPU.
    #[arg(long, default_value = "cpu", value_parser = linedet3d::device::DeviceSpec::parse_arg)]
    pub device: linedet3d::device::DeviceSpec,
    /// A dataset in the published layout to train on (its train split).
    #[arg(long, requires = "lines_dir")]
    pub dataset: Option<PathBuf>,
    /// Line annotations folder of --dataset.
    #[arg(long)]
    pub lines_dir: Option<PathBuf>,
    /// With --dataset and the stream: fraction of samples from the dataset.
    #[arg(long, default_value_t = 0.5)]
    pub dataset_fraction: f64,
    /// Train on --dataset alone (no synthetic stream).
    #[arg(long, requires = "dataset")]
    pub no_synth: bool,
    /// Stages to run, e.g. `1` or `1,2,3` (default: all of the preset's).
    #[arg(long, value_delimiter = ',')]
    pub stages: Option<Vec<u8>>,
    /// Override the epochs of each stage run, in order (e.g. `60,20,5`).
    #[arg(long, value_delimiter = ',')]
    pub epochs: Option<Vec<usize>>,
    /// Override the peak learning rate of each stage run, in order (e.g. `1e-4`); the backbone's
    /// rate keeps its ratio to the rest. For a continuation with `--init`, where the preset's
    /// warm-up to its full rate would undo part of the trained state.
    #[arg(long, value_delimiter = ',')]
    pub lr: Option<Vec<f64>>,
    /// Override the samples per epoch.
    #[arg(long)]
    pub samples_per_epoch: Option<usize>,
    /// Override the batch size.
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Master seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Validation pose metrics every N epochs on the validation split (0: never).
    #[arg(long, default_value_t = 5)]
    pub pose_every: usize,
    /// At most this many validation scans for the pose metrics.
    #[arg(long, default_value_t = 100)]
    pub pose_scans: usize,
    /// Write the training configuration as JSON and exit.
    #[arg(long)]
    pub print_config: bool,
    /// The backbone's batch norms: `frozen` (DETR's, identity when trained from scratch) or
    /// `batch` (trainable; batch statistics in training, calibrated running statistics in
    /// inference). Default: the preset's.
    #[arg(long, value_enum)]
    pub norm: Option<NormArg>,
    /// Per-scan centring: normalise each scan by its median valid point and this scale (mm)
    /// instead of the training data's mean and std; 0 turns it off. Default: the preset's.
    #[arg(long, value_name = "MM")]
    pub centre_scale_mm: Option<f64>,
    /// Endpoint-order-invariant matching cost and L1 loss (`on`/`off`). Default: the preset's.
    #[arg(long, value_name = "on|off")]
    pub order_invariant: Option<OnOff>,
    /// Largest fraction of the rim a streamed training view may leave outside the image
    /// (close views, the frame cutting the rim). Default: the preset's.
    #[arg(long, value_name = "FRACTION")]
    pub max_rim_outside: Option<f64>,
    /// Nearest camera-to-rim distance of streamed training views, mm. Default: the preset's.
    #[arg(long, value_name = "MM")]
    pub min_distance_mm: Option<f64>,
}

/// `--norm`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum NormArg {
    /// Frozen batch norm (the reference's).
    Frozen,
    /// Trainable batch norm.
    Batch,
}

/// A switch on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum OnOff {
    /// On.
    On,
    /// Off.
    Off,
}

/// A validation scan held in memory.
struct ValScan {
    cloud: StructuredCloud,
    size: BinSize,
    r_gt: Matrix3<f64>,
    t_gt: Vector3<f64>,
}

struct Hooks {
    bar: ProgressBar,
    val: Vec<ValScan>,
    pose_every: usize,
    epoch_in_run: usize,
    width: usize,
    height: usize,
    /// Where the network runs (the validation inputs go there).
    device: Device,
}

impl TrainHooks for Hooks {
    fn progress(&mut self, event: &Progress<'_>) {
        match event {
            Progress::StageStart {
                stage,
                epochs,
                start_epoch,
                steps_per_epoch,
                trainable_params,
            } => {
                say(&self.bar, format!(
                    "stage {stage}: epochs {start_epoch}..{epochs}, {steps_per_epoch} steps/epoch, {trainable_params} trainable parameters"
                ));
                self.bar.set_length(*steps_per_epoch as u64);
                self.bar.set_position(0);
            }
            Progress::Step {
                stage,
                epoch,
                step,
                steps,
                loss,
                ..
            } => {
                self.bar.set_length(*steps as u64);
                self.bar.set_position(*step as u64 + 1);
                self.bar
                    .set_message(format!("stage {stage} epoch {epoch} loss {loss:.4}"));
            }
            Progress::EpochEnd(rec) => {
                self.epoch_in_run += 1;
                say(&self.bar, epoch_line(rec));
            }
        }
    }

    fn validate(
        &mut self,
        _stage: u8,
        epoch: usize,
        detector: &Detector,
        normalization: &Normalization,
    ) -> binpose_train::Result<Option<serde_json::Value>> {
        if self.pose_every == 0 || self.val.is_empty() || (epoch + 1) % self.pose_every != 0 {
            return Ok(None);
        }
        Ok(Some(self.pose_metrics(detector, normalization)))
    }
}

impl Hooks {
    fn pose_metrics(
        &self,
        detector: &Detector,
        normalization: &Normalization,
    ) -> serde_json::Value {
        let mut scratch = Vec::new();
        let mut out = serde_json::Map::new();
        for solver in [SolverKind::Paper, SolverKind::Robust] {
            let (mut te, mut re, mut failed) = (Vec::new(), Vec::new(), 0usize);
            for v in &self.val {
                let errs = input_tensor(
                    &v.cloud,
                    normalization,
                    self.width,
                    self.height,
                    &mut scratch,
                    &self.device,
                )
                .and_then(|(x, norm)| detections_from_input(detector, &x, &norm))
                .and_then(|d| solve(&d, &v.size, solver, &v.cloud))
                .and_then(|e| {
                    Ok(pose_metrics::pose_errors(
                        &v.r_gt,
                        &v.t_gt,
                        e.pose.rotation.matrix(),
                        &e.pose.translation_mm,
                    )?)
                });
                match errs {
                    Ok(e) => {
                        te.push(e.e_te_cm);
                        re.push(e.e_re_deg);
                    }
                    Err(_) => failed += 1,
                }
            }
            let mean = |v: &[f64]| {
                if v.is_empty() {
                    f64::NAN
                } else {
                    v.iter().sum::<f64>() / v.len() as f64
                }
            };
            let median = |v: &[f64]| pose_metrics::Stats::of(v).map_or(f64::NAN, |s| s.median);
            out.insert(
                solver.name().to_string(),
                serde_json::json!({
                    "mean_ete_cm": mean(&te), "median_ete_cm": median(&te),
                    "mean_ere_deg": mean(&re), "median_ere_deg": median(&re),
                    "failures": failed,
                }),
            );
        }
        serde_json::Value::Object(out)
    }
}

fn epoch_line(rec: &EpochRecord) -> String {
    let mut line = format!(
        "stage {} epoch {:>3}: loss {:.4}  val {}  {:.1} samples/s  {:.0} s",
        rec.stage,
        rec.epoch,
        rec.loss,
        rec.val_loss.map_or("-".to_string(), |v| format!("{v:.4}")),
        rec.samples_per_second,
        rec.seconds
    );
    if let Some(v) = &rec.validation {
        for s in ["paper", "robust"] {
            if let (Some(te), Some(re)) =
                (v[s]["mean_ete_cm"].as_f64(), v[s]["mean_ere_deg"].as_f64())
            {
                line.push_str(&format!("  {s} {te:.2} cm / {re:.2} deg"));
            }
        }
    }
    line
}

fn load_val(dataset: &Dataset, limit: usize) -> Result<Vec<ValScan>> {
    let mut out = Vec::new();
    let n = dataset.len(Split::Val).min(limit);
    // Spread the chosen scans over the split's scenes.
    let step = (dataset.len(Split::Val) / n.max(1)).max(1);
    for i in (0..dataset.len(Split::Val)).step_by(step).take(n) {
        let s = dataset.load(Split::Val, i)?;
        let m = s.transform_bin_to_camera;
        let d = &s.info.bin_dimensions;
        let (l, w) = (d.length_mm(), d.width_mm());
        out.push(ValScan {
            size: BinSize {
                height_mm: s.bin_height_mm,
                top_mm: (l > 0.0 && w > 0.0).then_some([l.max(w), l.min(w)]),
            },
            r_gt: Matrix3::new(
                m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
            ),
            t_gt: Vector3::new(m[0][3], m[1][3], m[2][3]),
            cloud: s.cloud,
        });
    }
    Ok(out)
}

/// The training configuration the arguments ask for.
fn config(args: &TrainArgs) -> Result<TrainConfig> {
    let mut cfg = match args.preset {
        Preset::Cpu => TrainConfig::cpu(),
        Preset::Paper => TrainConfig::paper(),
    };
    if let Some(stages) = &args.stages {
        cfg.stages.retain(|s| stages.contains(&s.stage));
        if cfg.stages.is_empty() {
            bail!("--stages {stages:?}: the preset has stages 1, 2 and 3");
        }
    }
    if let Some(epochs) = &args.epochs {
        if epochs.len() != cfg.stages.len() {
            bail!(
                "--epochs has {} values for {} stages",
                epochs.len(),
                cfg.stages.len()
            );
        }
        for (s, &e) in cfg.stages.iter_mut().zip(epochs) {
            s.epochs = e;
        }
    }
    if let Some(lrs) = &args.lr {
        if lrs.len() != cfg.stages.len() {
            bail!(
                "--lr has {} values for {} stages",
                lrs.len(),
                cfg.stages.len()
            );
        }
        for (s, &lr) in cfg.stages.iter_mut().zip(lrs) {
            if !(lr.is_finite() && lr > 0.0 && lr < 1.0) {
                bail!("--lr {lr}: a learning rate is a positive number below 1");
            }
            let ratio = s.lr_backbone / s.lr;
            s.lr = lr;
            s.lr_backbone = lr * ratio;
        }
    }
    if let Some(n) = args.samples_per_epoch {
        cfg.data.samples_per_epoch = n;
    }
    if let Some(b) = args.batch_size {
        cfg.batch_size = b;
    }
    if let Some(seed) = args.seed {
        cfg.seed = seed;
    }
    if let Some(norm) = args.norm {
        cfg.network.backbone_norm = match norm {
            NormArg::Frozen => linedet3d::backbone::BackboneNorm::Frozen,
            NormArg::Batch => linedet3d::backbone::BackboneNorm::Batch,
        };
    }
    if let Some(scale) = args.centre_scale_mm {
        cfg.data.centre_scale_mm = (scale != 0.0).then_some(scale);
    }
    if let Some(sw) = args.order_invariant {
        cfg.loss.endpoint_order_invariant = sw == OnOff::On;
    }
    if let Some(synth) = cfg.data.synth.as_mut() {
        if let Some(f) = args.max_rim_outside {
            if !(0.0..1.0).contains(&f) {
                bail!("--max-rim-outside must be in [0, 1), got {f}");
            }
            synth.view.max_rim_outside_fraction = f;
        }
        if let Some(d) = args.min_distance_mm {
            if !(d.is_finite() && d > 0.0 && d < synth.view.distance_mm.1) {
                bail!(
                    "--min-distance-mm must be positive and below the farthest distance {} mm, got {d}",
                    synth.view.distance_mm.1
                );
            }
            synth.view.distance_mm.0 = d;
        }
    }
    if let Some(ds) = &args.dataset {
        let lines = args
            .lines_dir
            .clone()
            .context("--dataset needs --lines-dir")?;
        cfg.data.dataset = Some(DatasetSource {
            dataset_json: ds.clone(),
            lines_dir: lines,
        });
        cfg.data.dataset_fraction = if args.no_synth {
            1.0
        } else {
            args.dataset_fraction
        };
        if args.no_synth {
            cfg.data.synth = None;
        }
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Runs `cargo xtask train`.
pub fn run(args: TrainArgs) -> Result<()> {
    if args.method == Method::Cnn && args.device != linedet3d::device::DeviceSpec::Cpu {
        bail!(
            "--device {}: the CNN baseline trains on the CPU only; leave --device out",
            args.device
        );
    }
    let device = args.device.open()?;
    if args.method == Method::Cnn {
        return crate::train_cnn::run(&args);
    }
    let cfg = config(&args)?;
    if args.print_config {
        println!("{}", serde_json::to_string_pretty(&cfg)?);
        return Ok(());
    }
    let out = args.out.clone().unwrap_or_else(|| {
        crate::repo_root()
            .join("target/train")
            .join(args.preset.name())
    });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;

    // Validation scans for the pose metrics: the user's dataset's val split, else the default
    // synthetic held-out scenes.
    let val_dataset = match (&args.dataset, &args.lines_dir) {
        (Some(d), Some(l)) => Dataset::open(d, l)?,
        _ => {
            let root = crate::repo_root().join(DEFAULT_DATASET_DIR);
            ensure_default_dataset(&root)?;
            Dataset::open(&root.join("dataset.json"), &root.join("lines"))?
        }
    };
    let val = if args.pose_every > 0 {
        load_val(&val_dataset, args.pose_scans)?
    } else {
        Vec::new()
    };

    let bar = binpose::progress::bar(1, "{bar:30} {pos}/{len} steps ({per_sec}, eta {eta}) {msg}");
    let mut hooks = Hooks {
        bar,
        val,
        pose_every: args.pose_every,
        epoch_in_run: 0,
        width: cfg.network.input_width,
        height: cfg.network.input_height,
        device: device.clone(),
    };
    let mut opts = TrainOptions::new(&out);
    opts.device = device;
    opts.resume = args.resume;
    opts.init = args.init.clone();
    let start = Instant::now();
    let summary = train(cfg.clone(), opts, &mut hooks)
        .with_context(|| format!("training into {}", out.display()))?;
    hooks.bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();

    let last_stage = cfg.stages.last().map_or(1, |s| s.network_stage());
    let card = ModelCard {
        format: MODEL_FORMAT.to_string(),
        stage: last_stage,
        config: cfg.network_for(cfg.stages.last().context("no stages")?),
        normalization: summary.normalization,
        zoom_pass: false,
        flip_views: 1,
        training: serde_json::json!({
            "preset": args.preset.name(),
            "stages": cfg.stages,
            "batch_size": cfg.batch_size,
            "samples_per_epoch": cfg.data.samples_per_epoch,
            "seed": cfg.seed,
            "loss": cfg.loss,
            "synth_view": cfg.data.synth.as_ref().map(|s| s.view.clone()),
            "epochs_logged": summary.epochs.len(),
            "wall_seconds_this_run": seconds,
            "machine": binpose_train::machine(),
        }),
    };
    if summary.model_path != out.join(WEIGHTS_FILE) {
        std::fs::copy(&summary.model_path, out.join(WEIGHTS_FILE))?;
    }
    // The architecture the weights' shapes do not show goes into their metadata, so a card
    // edited later to another one is refused (see binpose::model::check_architecture).
    binpose::model::stamp_weights(&out.join(WEIGHTS_FILE), &card.config)?;
    card.write(&out.join(CARD_FILE))?;
    plot_curves(&summary.epochs, &out.join("curves.png"))?;
    println!(
        "trained in {:.1} min; model bundle {} (model.json, model.safetensors, train_log.jsonl, curves.png)",
        seconds / 60.0,
        out.display()
    );
    Ok(())
}

/// Training loss, validation loss and validation pose error per epoch, as a PNG.
pub fn plot_curves(epochs: &[EpochRecord], path: &Path) -> Result<()> {
    let x = |i: usize| i as f64 + 1.0;
    let loss: Vec<(f64, f64)> = epochs
        .iter()
        .enumerate()
        .map(|(i, r)| (x(i), r.loss))
        .collect();
    let val: Vec<(f64, f64)> = epochs
        .iter()
        .enumerate()
        .filter_map(|(i, r)| r.val_loss.map(|v| (x(i), v)))
        .collect();
    let losses = LinePlot {
        log_y: true,
        ..LinePlot::new("training", "epoch (all stages)", "loss")
    }
    .with_series("train loss", loss)
    .with_series("val loss", val);
    let pick = |solver: &str, key: &str| -> Vec<(f64, f64)> {
        epochs
            .iter()
            .enumerate()
            .filter_map(|(i, r)| {
                r.validation
                    .as_ref()
                    .and_then(|v| v[solver][key].as_f64())
                    .filter(|v| v.is_finite())
                    .map(|v| (x(i), v))
            })
            .collect()
    };
    let pose = LinePlot::new("validation pose error", "epoch (all stages)", "cm / deg")
        .with_series("paper e_TE cm", pick("paper", "mean_ete_cm"))
        .with_series("paper e_RE deg", pick("paper", "mean_ere_deg"))
        .with_series("robust e_TE cm", pick("robust", "mean_ete_cm"))
        .with_series("robust e_RE deg", pick("robust", "mean_ere_deg"));
    let a = losses.render(720, 360)?;
    let b = pose.render(720, 360)?;
    let mut img = binpose_viz::RgbImage::new(720, 720, binpose_viz::Rgb::WHITE)?;
    for (off, part) in [(0usize, &a), (360usize, &b)] {
        for y in 0..part.height() {
            for xx in 0..part.width() {
                if let Some(c) = part.get(xx, y) {
                    img.put(xx as i64, (y + off) as i64, c);
                }
            }
        }
    }
    img.save_png(path)?;
    Ok(())
}
