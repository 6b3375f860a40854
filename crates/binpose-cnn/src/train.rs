//! Training: Adam on the 2022 loss over streamed synthetic scenes (optionally mixed with a
//! dataset's training split), per-epoch validation pose metrics, atomic checkpoints with
//! resumption, a JSON-lines log and the model bundle.
//!
//! Files in the output folder: `checkpoint.safetensors` (weights, Adam moments and a JSON
//! metadata entry: configuration, normalisation, epochs done, time), `train_log.jsonl` (one
//! [`CnnEpochRecord`] per line) and the bundle (`model.json`, `model.safetensors`), rewritten
//! after every epoch so the folder always holds the latest usable model.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::mpsc::sync_channel;
use std::time::Instant;

use bin_cloud::{Dataset, Normalization, Split};
use bin_synth::SynthConfig;
use binpose_train::data::epoch_samples;
use binpose_train::optim::{OptimizerState, ParamState};
use binpose_train::{AdamW, AdamWConfig, DatasetSource, LrSchedule, ParamGroup};
use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::bundle::{
    build_network, is_frozen_bn, load_into_varmap, save_bundle, CnnCard, TrainingRecord, CNN_FORMAT,
};
use crate::config::CnnConfig;
use crate::data::{
    load_scans, training_batch, Augmentation, DatasetPoseSource, PoseBatch, PoseSources,
    SynthPoseSource, ValScan,
};
use crate::error::{CnnError, Result};
use crate::eval::{evaluate, PoseMetrics};
use crate::loss::{cnn_loss, LossWeights};
use crate::model::CnnNet;

/// Format tag in a checkpoint's metadata.
pub const CHECKPOINT_FORMAT: &str = "binpose-cnn-checkpoint/1";
/// Checkpoint file name in the output folder.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// Log file name in the output folder.
pub const LOG_FILE: &str = "train_log.jsonl";
const META_KEY: &str = "binpose_cnn";
const EXP_AVG: &str = "optimizer.exp_avg.";
const EXP_AVG_SQ: &str = "optimizer.exp_avg_sq.";

/// Everything that defines a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CnnTrainConfig {
    /// Preset name recorded in the bundle (`cpu`, `paper`, `custom`).
    pub preset: String,
    /// The network.
    pub network: CnnConfig,
    /// Loss weights.
    pub loss: LossWeights,
    /// Adam hyper-parameters (weight decay 0: plain Adam, as the baseline).
    pub optimizer: AdamWConfig,
    /// Base learning rate (the baseline's 1e-3).
    pub lr: f64,
    /// Learning-rate schedule over the whole run.
    pub schedule: LrSchedule,
    /// Global gradient-norm clipping (`None`: off, as the baseline).
    pub max_grad_norm: Option<f64>,
    /// Epochs to train.
    pub epochs: usize,
    /// Samples per epoch (0: one pass over the dataset, dataset only).
    pub samples_per_epoch: usize,
    /// Samples per optimiser step.
    pub batch_size: usize,
    /// Master seed (weights, samples, augmentation).
    pub seed: u64,
    /// Stream fresh synthetic samples from this generator (`None`: dataset only).
    pub synth: Option<SynthConfig>,
    /// A dataset's training split to train on.
    pub dataset: Option<DatasetSource>,
    /// With both sources: fraction of samples from the dataset.
    pub dataset_fraction: f64,
    /// Augmentations of training samples.
    pub augmentation: Augmentation,
    /// Fixed normalisation; `None` computes it from the training data first.
    pub normalization: Option<Normalization>,
    /// Samples of each source the normalisation is computed from.
    pub normalization_samples: usize,
    /// A dataset whose validation split gives pose metrics after every epoch.
    pub validation: Option<DatasetSource>,
    /// At most this many validation scans.
    pub validation_scans: usize,
    /// Batches the data thread may prepare ahead.
    pub prefetch_batches: usize,
}

impl CnnTrainConfig {
    /// The baseline's own schedule: Adam at a constant 1e-3, batch 8, 250 epochs (its
    /// `train.py` defaults), on the full-width network at 516 x 386. Meant for a GPU.
    pub fn paper() -> Self {
        Self {
            preset: "paper".into(),
            network: CnnConfig::paper(),
            loss: LossWeights::default(),
            optimizer: AdamWConfig {
                weight_decay: 0.0,
                ..AdamWConfig::default()
            },
            lr: 1e-3,
            schedule: LrSchedule::Constant,
            max_grad_norm: None,
            epochs: 250,
            samples_per_epoch: 2000,
            batch_size: 8,
            seed: 42,
            synth: Some(SynthConfig::default()),
            dataset: None,
            dataset_fraction: 0.5,
            augmentation: Augmentation::default(),
            normalization: None,
            normalization_samples: 200,
            validation: None,
            validation_scans: 100,
            prefetch_batches: 4,
        }
    }

    /// The CPU preset: the CPU network (128 x 96, widths 16/32/64), batch 16 as the LeTR CPU
    /// preset, Adam at 1e-3 with a short warm-up and a cosine decay to 5% so that the run (50
    /// epochs of 2,000 streamed samples, about 25 minutes on this machine) ends at a low rate.
    pub fn cpu() -> Self {
        Self {
            preset: "cpu".into(),
            network: CnnConfig::cpu(),
            schedule: LrSchedule::WarmupCosine {
                warmup_steps: 100,
                min_factor: 0.05,
            },
            epochs: 50,
            batch_size: 16,
            ..Self::paper()
        }
    }

    /// Checks the settings.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(CnnError::Config(m));
        self.network.validate()?;
        self.schedule.validate()?;
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad(format!("lr must be positive, got {}", self.lr));
        }
        if self.batch_size == 0 {
            return bad("batch_size must be positive".into());
        }
        if self.synth.is_none() && self.dataset.is_none() {
            return bad("no training data: neither the synthetic stream nor a dataset".into());
        }
        if self.samples_per_epoch == 0 && self.synth.is_some() {
            return bad("samples_per_epoch 0 (one dataset pass) needs the dataset alone".into());
        }
        if !(0.0..=1.0).contains(&self.dataset_fraction) {
            return bad(format!(
                "dataset_fraction must be in [0, 1], got {}",
                self.dataset_fraction
            ));
        }
        for (name, v) in [
            (
                "translation_sigma_mm",
                self.augmentation.translation_sigma_mm,
            ),
            ("noise_sigma_mm", self.augmentation.noise_sigma_mm),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("{name} must be finite and >= 0, got {v}"));
            }
        }
        Ok(())
    }

    /// The sources of training data, in words (for the bundle).
    pub fn data_description(&self) -> String {
        match (&self.synth, &self.dataset) {
            (Some(_), None) => "bin-synth stream (a fresh scene per sample)".into(),
            (None, Some(d)) => format!("{} (train split)", d.dataset_json.display()),
            (Some(_), Some(d)) => format!(
                "bin-synth stream mixed with {} (train split, fraction {})",
                d.dataset_json.display(),
                self.dataset_fraction
            ),
            (None, None) => String::new(),
        }
    }
}

/// One epoch in the log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CnnEpochRecord {
    /// Epoch (0-based).
    pub epoch: usize,
    /// Mean total loss over the epoch's steps.
    pub loss: f64,
    /// Mean z-axis angle, radians.
    pub loss_z: f64,
    /// Mean y-axis angle, radians.
    pub loss_y: f64,
    /// Mean translation L1, normalised units.
    pub loss_t: f64,
    /// Learning rate at the epoch's last step.
    pub lr: f64,
    /// Wall time of the epoch (training and validation), s.
    pub seconds: f64,
    /// Training samples per second.
    pub samples_per_second: f64,
    /// Training time so far over all runs, s.
    pub total_seconds: f64,
    /// Validation pose metrics, if a validation split is configured.
    pub validation: Option<PoseMetrics>,
}

/// Progress reports of [`train`].
#[derive(Debug, Clone)]
pub enum CnnProgress {
    /// Training starts (or resumes at `start_epoch`).
    Start {
        /// Epochs of the run.
        epochs: usize,
        /// First epoch to train.
        start_epoch: usize,
        /// Optimiser steps per epoch.
        steps_per_epoch: usize,
        /// Trained parameters (scalars).
        trainable_params: usize,
    },
    /// One optimiser step done.
    Step {
        /// Epoch.
        epoch: usize,
        /// Step within the epoch (0-based).
        step: usize,
        /// Steps in the epoch.
        steps: usize,
        /// Loss of the step.
        loss: f64,
    },
    /// An epoch ended (and its checkpoint is written).
    EpochEnd(CnnEpochRecord),
}

/// What a run produced.
#[derive(Debug, Clone)]
pub struct CnnTrainSummary {
    /// The epochs trained in this run.
    pub epochs: Vec<CnnEpochRecord>,
    /// The bundle folder (the output folder).
    pub bundle_dir: PathBuf,
    /// Training time over all runs, s.
    pub train_seconds: f64,
    /// The normalisation of the model.
    pub normalization: Normalization,
    /// Training samples seen over all runs.
    pub samples_seen: u64,
}

/// A checkpoint's metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct CheckpointMeta {
    format: String,
    config: CnnTrainConfig,
    normalization: Normalization,
    epochs_done: usize,
    steps_done: u64,
    samples_seen: u64,
    train_seconds: f64,
    optimizer_steps: BTreeMap<String, u64>,
    last_validation: Option<PoseMetrics>,
}

/// Parameters the optimiser trains: every variable but the frozen batch-norm buffers.
pub fn trainable_vars(varmap: &VarMap) -> Result<Vec<(String, Var)>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| CnnError::Config("variable map lock poisoned".into()))?;
    let mut vars: Vec<(String, Var)> = data
        .iter()
        .filter(|(k, _)| !is_frozen_bn(k))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(vars)
}

/// Adam over the trainable variables of `varmap`.
pub fn make_optimizer(varmap: &VarMap, cfg: &CnnTrainConfig) -> Result<AdamW> {
    let group = ParamGroup {
        name: "all".into(),
        lr: cfg.lr,
        vars: trainable_vars(varmap)?,
    };
    Ok(AdamW::new(vec![group], cfg.optimizer)?)
}

/// Statistics of one optimiser step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepLoss {
    /// Total loss.
    pub total: f64,
    /// z angle, radians.
    pub z: f64,
    /// y angle, radians.
    pub y: f64,
    /// Translation L1, normalised units.
    pub t: f64,
}

/// One optimiser step on `batch` with the learning rate `cfg.lr * lr_factor`.
pub fn train_step(
    net: &CnnNet,
    opt: &mut AdamW,
    batch: PoseBatch,
    cfg: &CnnTrainConfig,
    lr_factor: f64,
    device: &Device,
) -> Result<StepLoss> {
    let (w, h) = (net.config().input_width, net.config().input_height);
    let b = batch.batch;
    let x = Tensor::from_vec(batch.inputs, (b, 3, h, w), device)?;
    let z = Tensor::from_vec(batch.z, (b, 3), device)?;
    let y = Tensor::from_vec(batch.y, (b, 3), device)?;
    let t = Tensor::from_vec(batch.t, (b, 3), device)?;
    let out = net.forward(&x)?;
    let loss = cnn_loss(&out, &z, &y, &t, &cfg.loss)?;
    let total = loss.total.to_scalar::<f32>()? as f64;
    if !total.is_finite() {
        return Err(CnnError::Output(format!("loss is not finite ({total})")));
    }
    let grads = loss.total.backward()?;
    opt.step(&grads, lr_factor, cfg.max_grad_norm)?;
    Ok(StepLoss {
        total,
        z: loss.z,
        y: loss.y,
        t: loss.t,
    })
}

fn f32_le(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn write_checkpoint(
    path: &Path,
    meta: &CheckpointMeta,
    varmap: &VarMap,
    opt: &AdamW,
) -> Result<()> {
    let mut entries: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, t) in binpose_train::checkpoint::varmap_tensors(varmap)? {
        let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
        entries.push((name, t.dims().to_vec(), f32_le(&v)));
    }
    for p in opt.state()?.params {
        entries.push((
            format!("{EXP_AVG}{}", p.name),
            p.shape.clone(),
            f32_le(&p.exp_avg),
        ));
        entries.push((
            format!("{EXP_AVG_SQ}{}", p.name),
            p.shape,
            f32_le(&p.exp_avg_sq),
        ));
    }
    let views = entries
        .iter()
        .map(|(n, s, b)| {
            TensorView::new(Dtype::F32, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| CnnError::format(path, format!("tensor {n}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let json = serde_json::to_string(meta)
        .map_err(|e| CnnError::format(path, format!("encoding metadata: {e}")))?;
    let info = HashMap::from([(META_KEY.to_string(), json)]);
    let bytes = safetensors::tensor::serialize(views, Some(info))
        .map_err(|e| CnnError::format(path, format!("serialising: {e}")))?;
    binpose_train::checkpoint::write_atomic(path, &bytes)?;
    Ok(())
}

/// Shape and the two moments of one parameter while a checkpoint is read.
type MomentParts = (Vec<usize>, Option<Vec<f32>>, Option<Vec<f32>>);

struct LoadedCheckpoint {
    meta: CheckpointMeta,
    tensors: HashMap<String, Tensor>,
    optimizer: OptimizerState,
}

fn read_checkpoint(path: &Path, device: &Device) -> Result<LoadedCheckpoint> {
    let bytes = std::fs::read(path).map_err(|e| CnnError::io(path, e))?;
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| CnnError::format(path, format!("not a safetensors file: {e}")))?;
    let json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| CnnError::format(path, "no training metadata: not a CNN checkpoint"))?;
    let meta: CheckpointMeta = serde_json::from_str(json)
        .map_err(|e| CnnError::format(path, format!("invalid metadata: {e}")))?;
    if meta.format != CHECKPOINT_FORMAT {
        return Err(CnnError::format(
            path,
            format!("format `{}`, expected `{CHECKPOINT_FORMAT}`", meta.format),
        ));
    }
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| CnnError::format(path, format!("not a safetensors file: {e}")))?;
    let mut tensors = HashMap::new();
    let mut moments: BTreeMap<String, MomentParts> = BTreeMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(CnnError::format(path, format!("tensor {name} is not f32")));
        }
        let values: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some(p) = name.strip_prefix(EXP_AVG_SQ) {
            moments
                .entry(p.to_string())
                .or_insert((view.shape().to_vec(), None, None))
                .2 = Some(values);
        } else if let Some(p) = name.strip_prefix(EXP_AVG) {
            moments
                .entry(p.to_string())
                .or_insert((view.shape().to_vec(), None, None))
                .1 = Some(values);
        } else {
            tensors.insert(name, Tensor::from_vec(values, view.shape(), device)?);
        }
    }
    let mut params = Vec::with_capacity(moments.len());
    for (name, (shape, m, v)) in moments {
        let (Some(exp_avg), Some(exp_avg_sq)) = (m, v) else {
            return Err(CnnError::format(
                path,
                format!("{name}: a moment is missing"),
            ));
        };
        let step =
            meta.optimizer_steps.get(&name).copied().ok_or_else(|| {
                CnnError::format(path, format!("{name}: no optimiser step count"))
            })?;
        params.push(ParamState {
            name,
            shape,
            step,
            exp_avg,
            exp_avg_sq,
        });
    }
    Ok(LoadedCheckpoint {
        meta,
        tensors,
        optimizer: OptimizerState { params },
    })
}

fn open_sources(cfg: &CnnTrainConfig) -> Result<PoseSources> {
    let (w, h) = (cfg.network.input_width, cfg.network.input_height);
    let synth = match &cfg.synth {
        Some(s) => Some(SynthPoseSource::new(
            s,
            w,
            h,
            binpose_train::seed::derive_seed(cfg.seed, &[crate::data::purpose::STREAM]),
        )?),
        None => None,
    };
    let dataset = match &cfg.dataset {
        Some(d) => Some(DatasetPoseSource::open(
            &d.dataset_json,
            &d.lines_dir,
            Split::Train,
            w,
            h,
        )?),
        None => None,
    };
    Ok(PoseSources { synth, dataset })
}

fn write_log(path: &Path, records: &[CnnEpochRecord]) -> Result<()> {
    let mut text = String::new();
    for r in records {
        let line = serde_json::to_string(r)
            .map_err(|e| CnnError::format(path, format!("encoding: {e}")))?;
        text.push_str(&line);
        text.push('\n');
    }
    binpose_train::checkpoint::write_atomic(path, text.as_bytes())?;
    Ok(())
}

/// Reads a `train_log.jsonl`.
pub fn read_log(path: &Path) -> Result<Vec<CnnEpochRecord>> {
    let text = std::fs::read_to_string(path).map_err(|e| CnnError::io(path, e))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| CnnError::format(path, format!("line {}: {e}", i + 1)))
        })
        .collect()
}

fn append_log(path: &Path, record: &CnnEpochRecord) -> Result<()> {
    let line = serde_json::to_string(record)
        .map_err(|e| CnnError::format(path, format!("encoding: {e}")))?;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| CnnError::io(path, e))?;
    writeln!(f, "{line}").map_err(|e| CnnError::io(path, e))?;
    Ok(())
}

/// Trains `cfg` into `out_dir` (see the module doc for the files). With `resume`, continues
/// from `out_dir/checkpoint.safetensors` (which must hold the same configuration but for
/// `epochs`, which may grow); without it, an existing checkpoint there is an error, so a run is
/// never overwritten by accident.
pub fn train(
    cfg: &CnnTrainConfig,
    out_dir: &Path,
    resume: bool,
    progress: &mut dyn FnMut(CnnProgress),
) -> Result<CnnTrainSummary> {
    let started = Instant::now();
    cfg.validate()?;
    std::fs::create_dir_all(out_dir).map_err(|e| CnnError::io(out_dir, e))?;
    let ckpt_path = out_dir.join(CHECKPOINT_FILE);
    let log_path = out_dir.join(LOG_FILE);
    let device = Device::Cpu;

    let (net, varmap) = build_network(&cfg.network, cfg.seed, &device)?;
    let mut opt = make_optimizer(&varmap, cfg)?;
    let mut sources = open_sources(cfg)?;

    let (
        normalization,
        mut epochs_done,
        mut steps_done,
        mut samples_seen,
        prior_seconds,
        mut last_val,
    ) = if resume {
        let ck = read_checkpoint(&ckpt_path, &device)?;
        let mut saved = ck.meta.config.clone();
        saved.epochs = cfg.epochs;
        if saved != *cfg {
            return Err(CnnError::Config(format!(
                    "{}: the checkpoint was written with another configuration (only `epochs` may change on resume)",
                    ckpt_path.display()
                )));
        }
        load_into_varmap(&varmap, &ck.tensors, &[], &ckpt_path)?;
        opt.load_state(&ck.optimizer)?;
        (
            ck.meta.normalization,
            ck.meta.epochs_done,
            ck.meta.steps_done,
            ck.meta.samples_seen,
            ck.meta.train_seconds,
            ck.meta.last_validation,
        )
    } else {
        if ckpt_path.exists() {
            return Err(CnnError::Config(format!(
                "{} exists: resume it or choose another output folder",
                ckpt_path.display()
            )));
        }
        let norm = match cfg.normalization {
            Some(n) => n,
            None => sources.normalization(cfg.seed, cfg.normalization_samples)?,
        };
        (norm, 0, 0, 0, 0.0, None)
    };

    // Keep the log consistent with the checkpoint (a run killed after the log line but before
    // the checkpoint would otherwise repeat an epoch).
    let mut history = if resume && log_path.exists() {
        read_log(&log_path)?
    } else {
        Vec::new()
    };
    history.retain(|r| r.epoch < epochs_done);
    write_log(&log_path, &history)?;

    let val_scans: Vec<ValScan> = match &cfg.validation {
        Some(v) => {
            let ds = Dataset::open(&v.dataset_json, &v.lines_dir)?;
            load_scans(&ds, Split::Val, cfg.validation_scans)?
        }
        None => Vec::new(),
    };

    let (w, h) = (cfg.network.input_width, cfg.network.input_height);
    let dataset_len = sources.dataset_len();
    let plan_len = if cfg.samples_per_epoch == 0 {
        dataset_len
    } else {
        cfg.samples_per_epoch
    };
    let steps_per_epoch = plan_len / cfg.batch_size;
    if steps_per_epoch == 0 {
        return Err(CnnError::Config(format!(
            "{plan_len} samples per epoch make no batch of {}",
            cfg.batch_size
        )));
    }
    let total_steps = steps_per_epoch * cfg.epochs;
    let trainable_params: usize = trainable_vars(&varmap)?
        .iter()
        .map(|(_, v)| v.elem_count())
        .sum();
    progress(CnnProgress::Start {
        epochs: cfg.epochs,
        start_epoch: epochs_done,
        steps_per_epoch,
        trainable_params,
    });

    let mut run_records = Vec::new();
    let first_epoch = epochs_done;
    for epoch in first_epoch..cfg.epochs {
        let epoch_start = Instant::now();
        let plan = epoch_samples(
            cfg.seed,
            1,
            epoch,
            cfg.samples_per_epoch,
            cfg.synth.is_some(),
            dataset_len,
            cfg.dataset_fraction,
        );
        let (mut sum, mut sz, mut sy, mut st) = (0.0, 0.0, 0.0, 0.0);
        let mut lr = cfg.lr;
        let src = &mut sources;
        std::thread::scope(|scope| -> Result<()> {
            let (tx, rx) = sync_channel(cfg.prefetch_batches.max(1));
            let plan = &plan;
            scope.spawn(move || {
                for k in 0..steps_per_epoch {
                    let b = training_batch(
                        src,
                        plan,
                        k,
                        cfg.batch_size,
                        &cfg.augmentation,
                        cfg.seed,
                        epoch,
                        &normalization,
                        w,
                        h,
                    );
                    let stop = b.is_err();
                    if tx.send(b).is_err() || stop {
                        break;
                    }
                }
            });
            for step in 0..steps_per_epoch {
                let batch = rx
                    .recv()
                    .map_err(|_| CnnError::Data("the data thread stopped".into()))??;
                let factor = cfg.schedule.factor(epoch, steps_done as usize, total_steps);
                lr = cfg.lr * factor;
                let l = train_step(&net, &mut opt, batch, cfg, factor, &device)?;
                steps_done += 1;
                sum += l.total;
                sz += l.z;
                sy += l.y;
                st += l.t;
                progress(CnnProgress::Step {
                    epoch,
                    step,
                    steps: steps_per_epoch,
                    loss: l.total,
                });
            }
            Ok(())
        })?;
        let train_secs = epoch_start.elapsed().as_secs_f64();
        samples_seen += (steps_per_epoch * cfg.batch_size) as u64;
        let validation =
            (!val_scans.is_empty()).then(|| evaluate(&net, &normalization, &val_scans));
        if validation.is_some() {
            last_val = validation;
        }
        epochs_done = epoch + 1;
        let total_seconds = prior_seconds + started.elapsed().as_secs_f64();
        let n = steps_per_epoch as f64;
        let record = CnnEpochRecord {
            epoch,
            loss: sum / n,
            loss_z: sz / n,
            loss_y: sy / n,
            loss_t: st / n,
            lr,
            seconds: epoch_start.elapsed().as_secs_f64(),
            samples_per_second: (steps_per_epoch * cfg.batch_size) as f64 / train_secs.max(1e-9),
            total_seconds,
            validation,
        };
        let meta = CheckpointMeta {
            format: CHECKPOINT_FORMAT.into(),
            config: cfg.clone(),
            normalization,
            epochs_done,
            steps_done,
            samples_seen,
            train_seconds: total_seconds,
            optimizer_steps: opt
                .state()?
                .params
                .iter()
                .map(|p| (p.name.clone(), p.step))
                .collect(),
            last_validation: last_val,
        };
        write_checkpoint(&ckpt_path, &meta, &varmap, &opt)?;
        append_log(&log_path, &record)?;
        let card = CnnCard {
            format: CNN_FORMAT.into(),
            config: cfg.network,
            normalization,
            training: TrainingRecord {
                preset: cfg.preset.clone(),
                seconds: Some(total_seconds),
                epochs: epochs_done,
                samples: samples_seen,
                batch_size: cfg.batch_size,
                seed: cfg.seed,
                data: cfg.data_description(),
                machine: binpose_train::machine(),
                validation: last_val,
            },
        };
        save_bundle(out_dir, &card, &varmap)?;
        progress(CnnProgress::EpochEnd(record.clone()));
        run_records.push(record);
    }

    Ok(CnnTrainSummary {
        epochs: run_records,
        bundle_dir: out_dir.to_path_buf(),
        train_seconds: prior_seconds + started.elapsed().as_secs_f64(),
        normalization,
        samples_seen,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixed_batch(cfg: &CnnConfig, n: usize, seed: u64) -> PoseBatch {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let per = 3 * cfg.input_width * cfg.input_height;
        let unit = |rng: &mut rand_chacha::ChaCha8Rng| {
            let v: [f32; 3] = [0, 1, 2].map(|_| rng.random_range(-1.0f32..1.0));
            let n = (v.iter().map(|x| x * x).sum::<f32>()).sqrt().max(1e-3);
            v.map(|x| x / n)
        };
        let mut b = PoseBatch {
            inputs: (0..n * per)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect(),
            z: Vec::new(),
            y: Vec::new(),
            t: Vec::new(),
            batch: n,
        };
        for _ in 0..n {
            b.z.extend(unit(&mut rng));
            b.y.extend(unit(&mut rng));
            b.t.extend([0, 1, 2].map(|_| rng.random_range(-1.0f32..1.0)));
        }
        b
    }

    fn tiny_train_config() -> CnnTrainConfig {
        CnnTrainConfig {
            preset: "custom".into(),
            network: CnnConfig::tiny(),
            ..CnnTrainConfig::cpu()
        }
    }

    #[test]
    fn every_trainable_parameter_gets_a_nonzero_gradient() {
        let cfg = tiny_train_config();
        let (net, varmap) = build_network(&cfg.network, 3, &Device::Cpu).unwrap();
        let b = fixed_batch(&cfg.network, 2, 1);
        let (w, h) = (cfg.network.input_width, cfg.network.input_height);
        let x = Tensor::from_vec(b.inputs, (2, 3, h, w), &Device::Cpu).unwrap();
        let z = Tensor::from_vec(b.z, (2, 3), &Device::Cpu).unwrap();
        let y = Tensor::from_vec(b.y, (2, 3), &Device::Cpu).unwrap();
        let t = Tensor::from_vec(b.t, (2, 3), &Device::Cpu).unwrap();
        let out = net.forward(&x).unwrap();
        let loss = cnn_loss(&out, &z, &y, &t, &cfg.loss).unwrap();
        let grads = loss.total.backward().unwrap();
        let vars = trainable_vars(&varmap).unwrap();
        assert!(vars.iter().any(|(n, _)| n.starts_with("backbone.conv1")));
        assert!(vars.iter().all(|(n, _)| !n.contains("running_")));
        for (name, var) in &vars {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            let m = g
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(m > 0.0 && m.is_finite(), "{name}: max |grad| = {m}");
        }
        // The frozen batch-norm buffers get none.
        let data = varmap.data().lock().unwrap();
        let bn = data.get("backbone.bn1.running_var").unwrap();
        assert!(grads.get(bn.as_tensor()).is_none());
    }

    #[test]
    fn adam_steps_reduce_the_loss_on_a_fixed_batch() {
        let cfg = tiny_train_config();
        let (net, varmap) = build_network(&cfg.network, 5, &Device::Cpu).unwrap();
        let mut opt = make_optimizer(&varmap, &cfg).unwrap();
        let batch = fixed_batch(&cfg.network, 4, 2);
        let losses: Vec<f64> = (0..40)
            .map(|_| {
                train_step(&net, &mut opt, batch.clone(), &cfg, 1.0, &Device::Cpu)
                    .unwrap()
                    .total
            })
            .collect();
        let (first, last) = (losses[0], losses[losses.len() - 1]);
        assert!(last < 0.6 * first, "loss {first} -> {last}: {losses:?}");
    }
}
