//! The training loop: the stages of the paper's schedule, each epoch's batches from the data
//! pipeline, the set criterion, AdamW with clipping, a JSON-lines log and an atomic
//! checkpoint after every epoch, and resumption from it.
//!
//! Files in the output directory:
//! * `checkpoint.safetensors`: the latest [`crate::checkpoint`] (weights, optimiser state,
//!   position, configuration, normalisation);
//! * `stage{1,2,3}.safetensors`: the weights at the end of each stage (plain weights files
//!   for `linedet3d`), and `model.safetensors`, the last stage's;
//! * `train_log.jsonl`: one [`EpochRecord`] per line;
//! * `config.json` and `normalization.json`.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use bin_cloud::Normalization;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use hungarian_loss::SetCriterion;
use linedet3d::checkpoint::{init_stack_from_coarse, load_into_varmap, rename_legacy_keys};
use linedet3d::{param_groups, Detector, DropoutRng};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{
    read_checkpoint, varmap_tensors, write_atomic, write_checkpoint, write_tensors, write_weights,
    Checkpoint, CheckpointMeta, RngState, CHECKPOINT_FORMAT,
};
use crate::config::{StageConfig, TrainConfig};
use crate::data::{
    compute_normalization, epoch_samples, BatchPlan, DataPipeline, DatasetSampleSource, SampleRef,
    Sources, SynthSource,
};
use crate::error::{Result, TrainError};
use crate::init::seeded_var_builder;
use crate::optim::{AdamW, ParamGroup};
use crate::seed::{derive_seed, purpose};

/// File name of the latest checkpoint in the output directory.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// File name of the JSON-lines log.
pub const LOG_FILE: &str = "train_log.jsonl";
/// File name of the final weights.
pub const MODEL_FILE: &str = "model.safetensors";

/// How to run.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Output directory.
    pub out_dir: PathBuf,
    /// Continue from `out_dir/checkpoint.safetensors` if it exists.
    pub resume: bool,
    /// Initial weights of the first stage (a DETR/LETR3D `.pth` or safetensors): every
    /// tensor whose name and shape match is taken. Ignored when resuming.
    pub init: Option<PathBuf>,
    /// Device to train on.
    pub device: Device,
}

impl TrainOptions {
    /// Fresh training into `out_dir` on the CPU.
    pub fn new(out_dir: impl Into<PathBuf>) -> Self {
        Self {
            out_dir: out_dir.into(),
            resume: false,
            init: None,
            device: Device::Cpu,
        }
    }
}

/// One epoch's line in the log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// Index into the configuration's stages.
    pub stage_index: usize,
    /// Training stage (1-3).
    pub stage: u8,
    /// Epoch within the stage (0-based).
    pub epoch: usize,
    /// Optimiser steps in the epoch.
    pub steps: usize,
    /// Mean weighted total loss over the epoch's steps.
    pub loss: f64,
    /// Mean unweighted value of every loss term.
    pub terms: BTreeMap<String, f64>,
    /// Learning rate of each parameter group at the epoch's last step.
    pub lr: BTreeMap<String, f64>,
    /// Mean global gradient norm before clipping.
    pub grad_norm: f64,
    /// Fraction of steps whose gradients were clipped.
    pub clipped_fraction: f64,
    /// Wall time of the epoch, s.
    pub seconds: f64,
    /// Training samples per second.
    pub samples_per_second: f64,
    /// Mean weighted validation loss, when computed this epoch.
    pub val_loss: Option<f64>,
    /// Whatever [`TrainHooks::validate`] returned (e.g. pose metrics).
    pub validation: Option<serde_json::Value>,
}

/// Progress reports of [`Trainer::run`].
#[derive(Debug, Clone)]
pub enum Progress<'a> {
    /// A stage starts (or resumes) at `start_epoch`.
    StageStart {
        /// Training stage (1-3).
        stage: u8,
        /// Epochs of the stage.
        epochs: usize,
        /// First epoch that will run.
        start_epoch: usize,
        /// Optimiser steps per epoch.
        steps_per_epoch: usize,
        /// Trainable scalars.
        trainable_params: usize,
    },
    /// An optimiser step finished.
    Step {
        /// Training stage.
        stage: u8,
        /// Epoch within the stage.
        epoch: usize,
        /// Step within the epoch (0-based).
        step: usize,
        /// Steps in the epoch.
        steps: usize,
        /// Weighted total loss of the step.
        loss: f32,
        /// Learning rate of the non-backbone parameters at this step.
        lr: f64,
        /// Global gradient norm before clipping.
        grad_norm: f64,
    },
    /// An epoch finished and its checkpoint was written.
    EpochEnd(&'a EpochRecord),
}

/// Callbacks of the training loop; both have do-nothing defaults.
pub trait TrainHooks {
    /// Called on every [`Progress`] event.
    fn progress(&mut self, _event: &Progress<'_>) {}

    /// Called after each epoch whose number (1-based) is a multiple of `validate_every`
    /// with the current model (inference mode) and the normalisation; the value returned
    /// is stored in the epoch's log line.
    fn validate(
        &mut self,
        _stage: u8,
        _epoch: usize,
        _detector: &Detector,
        _normalization: &Normalization,
    ) -> Result<Option<serde_json::Value>> {
        Ok(None)
    }
}

/// Hooks that ignore everything.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoHooks;

impl TrainHooks for NoHooks {}

/// Hooks that pass progress events to a closure.
pub struct ProgressFn<F>(pub F);

impl<F: FnMut(&Progress<'_>)> TrainHooks for ProgressFn<F> {
    fn progress(&mut self, event: &Progress<'_>) {
        (self.0)(event)
    }
}

/// The result of a finished run.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// The last stage's weights (`out_dir/model.safetensors`).
    pub model_path: PathBuf,
    /// The normalisation the model expects.
    pub normalization: Normalization,
    /// Every epoch of the run (read back from the log, resumed parts included).
    pub epochs: Vec<EpochRecord>,
}

/// A training run: configuration, options, the data pipeline.
pub struct Trainer {
    cfg: TrainConfig,
    opts: TrainOptions,
    pipeline: DataPipeline,
    has_synth: bool,
    dataset_len: usize,
    normalization: Normalization,
    resume_from: Option<Checkpoint>,
}

impl Trainer {
    /// A run with the sources of `cfg.data` (the synthetic stream and/or the dataset's
    /// training split). Computes the normalisation unless it is fixed or resumed.
    pub fn new(cfg: TrainConfig, opts: TrainOptions) -> Result<Self> {
        let (w, h) = (cfg.network.input_width, cfg.network.input_height);
        let mut sources = Sources::default();
        if let Some(synth) = &cfg.data.synth {
            sources.synth = Some(Box::new(SynthSource::new(synth, w, h, cfg.seed)?));
        }
        if let Some(d) = &cfg.data.dataset {
            sources.dataset = Some(Box::new(DatasetSampleSource::open(
                &d.dataset_json,
                &d.lines_dir,
                bin_cloud::Split::Train,
                w,
                h,
            )?));
        }
        Self::with_sources(cfg, opts, sources)
    }

    /// A run with the given sources (tests, custom data).
    pub fn with_sources(
        cfg: TrainConfig,
        opts: TrainOptions,
        mut sources: Sources,
    ) -> Result<Self> {
        cfg.validate()?;
        let has_synth = sources.synth.is_some();
        let ckpt_path = opts.out_dir.join(CHECKPOINT_FILE);
        let resume_from = if opts.resume && ckpt_path.exists() {
            let ck = read_checkpoint(&ckpt_path, &opts.device)?;
            check_same_config(&ckpt_path, &ck.meta.config, &cfg)?;
            Some(ck)
        } else {
            None
        };
        let normalization = match (&resume_from, cfg.data.normalization) {
            (Some(ck), _) => ck.meta.normalization,
            (None, Some(n)) => n.with_centring(cfg.data.centre_scale_mm)?,
            (None, None) => {
                compute_normalization(&mut sources, cfg.seed, cfg.data.normalization_samples)?
                    .with_centring(cfg.data.centre_scale_mm)?
            }
        };
        let pipeline = DataPipeline::spawn(sources, cfg.data.prefetch_batches)?;
        let dataset_len = pipeline.dataset_len()?;
        Ok(Self {
            cfg,
            opts,
            pipeline,
            has_synth,
            dataset_len,
            normalization,
            resume_from,
        })
    }

    /// The normalisation of inputs and targets.
    pub fn normalization(&self) -> &Normalization {
        &self.normalization
    }

    /// Runs every remaining stage.
    pub fn run(&mut self, hooks: &mut dyn TrainHooks) -> Result<TrainSummary> {
        let out = self.opts.out_dir.clone();
        std::fs::create_dir_all(&out).map_err(|e| TrainError::io(&out, e))?;
        write_json(&out.join("config.json"), &self.cfg)?;
        write_json(&out.join("normalization.json"), &self.normalization)?;
        let log_path = out.join(LOG_FILE);

        // Where to start, and the weights the first stage to run starts from.
        let resume = self.resume_from.take();
        let (mut start_stage, mut start_epoch) = (0usize, 0usize);
        let mut prev: Option<(u8, HashMap<String, Tensor>)> = None;
        let mut resume_state = None;
        match resume {
            Some(ck) => {
                truncate_log(&log_path, ck.meta.stage_index, ck.meta.epochs_done)?;
                let done_stage = self
                    .cfg
                    .stages
                    .get(ck.meta.stage_index)
                    .map_or(0, |s| s.epochs);
                if ck.meta.epochs_done >= done_stage {
                    start_stage = ck.meta.stage_index + 1;
                    prev = Some((ck.meta.network_stage, ck.weights));
                } else {
                    start_stage = ck.meta.stage_index;
                    start_epoch = ck.meta.epochs_done;
                    resume_state = Some(ck);
                }
            }
            None => {
                if log_path.exists() {
                    std::fs::remove_file(&log_path).map_err(|e| TrainError::io(&log_path, e))?;
                }
            }
        }

        let stages = self.cfg.stages.clone();
        for (si, stage) in stages.iter().enumerate().skip(start_stage) {
            let first_epoch = if si == start_stage { start_epoch } else { 0 };
            let resumed = if si == start_stage {
                resume_state.take()
            } else {
                None
            };
            let init = if si == 0 {
                self.opts.init.clone()
            } else {
                None
            };
            let (varmap, _) =
                self.run_stage(si, stage, first_epoch, resumed, prev.take(), init, hooks)?;
            let weights: HashMap<String, Tensor> = varmap_tensors(&varmap)?.into_iter().collect();
            write_weights(
                &out.join(format!("stage{}.safetensors", stage.stage)),
                &varmap,
            )?;
            write_weights(&out.join(MODEL_FILE), &varmap)?;
            prev = Some((stage.network_stage(), weights));
        }
        // Killed after the last checkpoint but before the final weights were written.
        if let Some((_, weights)) = &prev {
            if !out.join(MODEL_FILE).exists() {
                let mut sorted: Vec<(String, Tensor)> = weights
                    .iter()
                    .map(|(k, v)| (k.clone(), v.clone()))
                    .collect();
                sorted.sort_by(|a, b| a.0.cmp(&b.0));
                write_tensors(&out.join(MODEL_FILE), &sorted)?;
            }
        }
        Ok(TrainSummary {
            model_path: out.join(MODEL_FILE),
            normalization: self.normalization,
            epochs: read_log(&log_path)?,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn run_stage(
        &mut self,
        si: usize,
        stage: &StageConfig,
        first_epoch: usize,
        resumed: Option<Checkpoint>,
        prev: Option<(u8, HashMap<String, Tensor>)>,
        init: Option<PathBuf>,
        hooks: &mut dyn TrainHooks,
    ) -> Result<(VarMap, usize)> {
        let cfg = &self.cfg;
        let device = self.opts.device.clone();
        let net_cfg = cfg.network_for(stage);
        let net_stage = stage.network_stage();
        let criterion = SetCriterion::new(cfg.loss_for(stage))?;
        let varmap = VarMap::new();
        let dropout = DropoutRng::new(0);
        let vb = seeded_var_builder(
            &varmap,
            derive_seed(cfg.seed, &[purpose::INIT, u64::from(stage.stage)]),
            DType::F32,
            &device,
        );
        let detector = Detector::new(&net_cfg, net_stage, &dropout, vb)?;

        // Initial weights.
        if let Some(ck) = &resumed {
            let report = load_into_varmap(&varmap, &ck.weights, "", &[])?;
            if !report.is_complete() {
                return Err(TrainError::Checkpoint {
                    path: self.opts.out_dir.join(CHECKPOINT_FILE),
                    message: format!(
                        "does not fit the stage-{} model: {}",
                        stage.stage,
                        report.summary()
                    ),
                });
            }
        } else if let Some((prev_stage, weights)) = &prev {
            if *prev_stage == 1 && net_stage == 2 {
                let (coarse, _) = init_stack_from_coarse(&varmap, weights)?;
                if !coarse.missing.iter().all(|k| !k.starts_with("letr."))
                    || !coarse.mismatched.is_empty()
                {
                    return Err(TrainError::Config(format!(
                        "stage {}: the stage-1 weights do not fit the coarse model: {}",
                        stage.stage,
                        coarse.summary()
                    )));
                }
            } else {
                let report = load_into_varmap(&varmap, weights, "", &[])?;
                if !report.is_complete() {
                    return Err(TrainError::Config(format!(
                        "stage {}: the previous stage's weights do not fit: {}",
                        stage.stage,
                        report.summary()
                    )));
                }
            }
        } else if let Some(path) = &init {
            let tensors =
                rename_legacy_keys(linedet3d::checkpoint::read_checkpoint(path, &device)?);
            let report = if net_stage == 2 && !tensors.keys().any(|k| k.starts_with("letr.")) {
                init_stack_from_coarse(&varmap, &tensors)?.0
            } else {
                load_into_varmap(&varmap, &tensors, "", &[])?
            };
            tracing::info!("initialised from {}: {}", path.display(), report.summary());
        } else if net_stage == 2 {
            tracing::warn!(
                "stage {} starts from random weights: no stage-1 weights or --init",
                stage.stage
            );
        }

        // Optimiser: backbone and the rest, frozen parameters left out.
        let groups = param_groups(&varmap, &net_cfg, net_stage)?;
        let trainable_params = groups.num_params();
        let mut opt = AdamW::new(
            vec![
                ParamGroup {
                    name: "backbone".into(),
                    lr: stage.lr_backbone,
                    vars: groups.backbone,
                },
                ParamGroup {
                    name: "rest".into(),
                    lr: stage.lr,
                    vars: groups.rest,
                },
            ],
            cfg.optimizer,
        )?;
        if let Some(ck) = &resumed {
            opt.load_state(&ck.optimizer)?;
        }
        let train_vars: Vec<candle_core::Var> = opt.vars().map(|(_, v)| v.clone()).collect();

        let samples_per_epoch = if cfg.data.samples_per_epoch == 0 {
            self.dataset_len
        } else {
            cfg.data.samples_per_epoch
        };
        let steps_per_epoch = samples_per_epoch / cfg.batch_size;
        let total_steps = steps_per_epoch * stage.epochs;
        let clip = (cfg.clip_max_norm > 0.0).then_some(cfg.clip_max_norm);
        let (w, h) = (cfg.network.input_width, cfg.network.input_height);
        let stage_key = u64::from(stage.stage);
        hooks.progress(&Progress::StageStart {
            stage: stage.stage,
            epochs: stage.epochs,
            start_epoch: first_epoch,
            steps_per_epoch,
            trainable_params,
        });
        let mut stage_steps = resumed.as_ref().map_or(0, |c| c.meta.stage_steps);
        for epoch in first_epoch..stage.epochs {
            let started = Instant::now();
            let plan = BatchPlan {
                samples: epoch_samples(
                    cfg.seed,
                    stage.stage,
                    epoch,
                    samples_per_epoch,
                    self.has_synth,
                    self.dataset_len,
                    cfg.data.dataset_fraction,
                ),
                batch_size: cfg.batch_size,
                cutout: cfg.data.cutout.map(|c| {
                    (
                        c,
                        derive_seed(cfg.seed, &[purpose::AUGMENT, stage_key, epoch as u64]),
                    )
                }),
                normalization: self.normalization,
                width: w,
                height: h,
            };
            let batches = self.pipeline.run(plan)?;
            let mut sums = Sums::default();
            let mut last_factor = 1.0;
            for (step, batch) in batches.into_iter().enumerate() {
                let batch = batch?;
                let step_seed = derive_seed(
                    cfg.seed,
                    &[purpose::DROPOUT, stage_key, epoch as u64, step as u64],
                );
                let x = batch.input_tensor(&device)?;
                // Shards run on CPU threads; one GPU takes the batch whole.
                let shards = if device.is_cpu() {
                    rayon::current_num_threads().min(batch.batch).max(1)
                } else {
                    1
                };
                let (grads, losses) = batch_step(
                    &detector,
                    &dropout,
                    &criterion,
                    &x,
                    &batch.targets,
                    shards,
                    &train_vars,
                    net_cfg.num_queries,
                    step_seed,
                )?;
                if !losses.total_value.is_finite() {
                    return Err(TrainError::NonFiniteLoss {
                        stage: stage.stage,
                        epoch,
                        step,
                        value: losses.total_value,
                    });
                }
                let global_step = epoch * steps_per_epoch + step;
                last_factor = stage.schedule.factor(epoch, global_step, total_steps);
                let stats = opt.step(&grads, last_factor, clip)?;
                stage_steps += 1;
                sums.add(&losses, stats.grad_norm, stats.clip_scale < 1.0);
                hooks.progress(&Progress::Step {
                    stage: stage.stage,
                    epoch,
                    step,
                    steps: steps_per_epoch,
                    loss: losses.total_value,
                    lr: stage.lr * last_factor,
                    grad_norm: stats.grad_norm,
                });
            }
            if sums.steps != steps_per_epoch {
                return Err(TrainError::Data(format!(
                    "stage {} epoch {epoch}: {} of {steps_per_epoch} batches arrived",
                    stage.stage, sums.steps
                )));
            }
            // Running statistics of trainable batch norms, before anything runs inference.
            self.calibrate_batch_norm(&detector)?;
            let validate_now = cfg.validate_every > 0 && (epoch + 1) % cfg.validate_every == 0;
            let val_loss = if validate_now {
                self.validation_loss(&detector, &criterion)?
            } else {
                None
            };
            let validation = if validate_now {
                hooks.validate(stage.stage, epoch, &detector, &self.normalization)?
            } else {
                None
            };
            let seconds = started.elapsed().as_secs_f64();
            let record = EpochRecord {
                stage_index: si,
                stage: stage.stage,
                epoch,
                steps: sums.steps,
                loss: sums.mean_total(),
                terms: sums.mean_terms(),
                lr: opt
                    .group_lrs()
                    .into_iter()
                    .map(|(n, lr)| (n, lr * last_factor))
                    .collect(),
                grad_norm: sums.grad_norm / sums.steps.max(1) as f64,
                clipped_fraction: sums.clipped as f64 / sums.steps.max(1) as f64,
                seconds,
                samples_per_second: (sums.steps * cfg.batch_size) as f64 / seconds.max(1e-9),
                val_loss,
                validation,
            };
            append_log(&self.opts.out_dir.join(LOG_FILE), &record)?;
            let state = opt.state()?;
            let meta = CheckpointMeta {
                format: CHECKPOINT_FORMAT.into(),
                stage_index: si,
                stage: stage.stage,
                network_stage: net_stage,
                epochs_done: epoch + 1,
                stage_steps,
                rng: RngState {
                    seed: cfg.seed,
                    stage: stage.stage,
                    next_epoch: epoch + 1,
                },
                config: cfg.clone(),
                normalization: self.normalization,
                optimizer_steps: state
                    .params
                    .iter()
                    .map(|p| (p.name.clone(), p.step))
                    .collect(),
            };
            write_checkpoint(
                &self.opts.out_dir.join(CHECKPOINT_FILE),
                &meta,
                &varmap,
                &opt,
            )?;
            hooks.progress(&Progress::EpochEnd(&record));
        }
        Ok((varmap, trainable_params))
    }

    /// A plan over fixed samples without augmentation, in batches of the training batch size
    /// (or fewer samples).
    fn fixed_plan(&self, samples: Vec<SampleRef>) -> BatchPlan {
        BatchPlan {
            batch_size: self.cfg.batch_size.min(samples.len()).max(1),
            samples,
            cutout: None,
            normalization: self.normalization,
            width: self.cfg.network.input_width,
            height: self.cfg.network.input_height,
        }
    }

    /// Sets the running statistics of the detector's trainable batch norms from the fixed
    /// calibration samples (see [`Detector::calibrate_batch_norm`]); nothing without them.
    fn calibrate_batch_norm(&self, detector: &Detector) -> Result<()> {
        let n = self.cfg.data.bn_calibration_samples;
        if !detector.has_trainable_norm() || n == 0 {
            return Ok(());
        }
        let samples = (0..n)
            .map(|k| {
                if self.has_synth {
                    SampleRef::Synthetic(derive_seed(
                        self.cfg.seed,
                        &[purpose::BN_CALIBRATION, k as u64],
                    ))
                } else {
                    SampleRef::Dataset(k % self.dataset_len.max(1))
                }
            })
            .collect();
        let inputs = self
            .pipeline
            .run(self.fixed_plan(samples))?
            .into_iter()
            .map(|b| b.and_then(|b| b.input_tensor(&self.opts.device)))
            .collect::<Result<Vec<_>>>()?;
        detector.calibrate_batch_norm(&inputs)?;
        Ok(())
    }

    /// Mean weighted loss over the fixed validation samples (inference mode).
    fn validation_loss(
        &self,
        detector: &Detector,
        criterion: &SetCriterion,
    ) -> Result<Option<f64>> {
        let n = self.cfg.data.validation_samples;
        if n == 0 || !self.has_synth {
            return Ok(None);
        }
        let samples = (0..n)
            .map(|k| {
                SampleRef::Synthetic(derive_seed(self.cfg.seed, &[purpose::VALIDATION, k as u64]))
            })
            .collect();
        let (mut sum, mut count) = (0.0, 0usize);
        for batch in self.pipeline.run(self.fixed_plan(samples))? {
            let batch = batch?;
            let x = batch.input_tensor(&self.opts.device)?;
            let out = detector.infer(&x)?;
            let losses = criterion.compute(&layer_outputs(&out), &batch.targets)?;
            sum += f64::from(losses.total_value) * batch.batch as f64;
            count += batch.batch;
        }
        Ok((count > 0).then(|| sum / count as f64))
    }
}

/// Trains `cfg` with `opts`, reporting to `hooks`.
pub fn train(
    cfg: TrainConfig,
    opts: TrainOptions,
    hooks: &mut dyn TrainHooks,
) -> Result<TrainSummary> {
    Trainer::new(cfg, opts)?.run(hooks)
}

/// One step's gradients and loss terms: the whole batch as one graph on one shard (its
/// dropout reseeded from `step_seed`), else [`sharded_step`].
#[allow(clippy::too_many_arguments)]
fn batch_step(
    detector: &Detector,
    dropout: &DropoutRng,
    criterion: &SetCriterion,
    x: &Tensor,
    targets: &[hungarian_loss::Target],
    shards: usize,
    vars: &[candle_core::Var],
    queries: usize,
    step_seed: u64,
) -> Result<(
    candle_core::backprop::GradStore,
    hungarian_loss::LossBreakdown,
)> {
    if shards > 1 {
        return sharded_step(
            detector, criterion, x, targets, shards, vars, queries, step_seed,
        );
    }
    dropout.reseed(step_seed)?;
    let out = detector.forward(x, true)?;
    let losses = criterion.compute(&layer_outputs(&out), targets)?;
    Ok((losses.total.backward()?, losses))
}

/// One step's gradients with the batch split into `shards` that run forward, loss and
/// backward at the same time (`linedet3d::parallel`): each shard's loss is scaled to its share
/// of the batch's loss, so the summed gradients are the batch's (up to rounding); each shard
/// draws its dropout masks from its own stream seeded from `step_seed` and its first index, so
/// the step is reproducible for a thread count. Returns the gradients and the batch's loss
/// terms (the shards' scaled terms summed).
#[allow(clippy::too_many_arguments)]
fn sharded_step(
    detector: &Detector,
    criterion: &SetCriterion,
    x: &Tensor,
    targets: &[hungarian_loss::Target],
    shards: usize,
    vars: &[candle_core::Var],
    queries: usize,
    step_seed: u64,
) -> Result<(
    candle_core::backprop::GradStore,
    hungarian_loss::LossBreakdown,
)> {
    let (grads, parts) = linedet3d::parallel::sharded_backward(x, shards, vars, |xs, r| {
        let seed = derive_seed(step_seed, &[r.start as u64]);
        DropoutRng::with_stream(seed, || {
            let out = detector.forward(xs, true)?;
            let shard = targets.get(r.clone()).unwrap_or(&[]);
            let scale = criterion.shard_scale(shard, targets, queries);
            let loss = criterion
                .compute_shard(&layer_outputs(&out), shard, scale)
                .map_err(|e| linedet3d::LinedetError::Config(format!("loss: {e}")))?;
            Ok((loss.total.clone(), loss))
        })
    })?;
    let mut merged: Option<hungarian_loss::LossBreakdown> = None;
    for part in parts {
        merged = Some(match merged {
            None => part,
            Some(mut m) => {
                m.total_value += part.total_value;
                for (t, p) in m.terms.iter_mut().zip(&part.terms) {
                    t.value += p.value;
                }
                for (layer, extra) in m.matches.iter_mut().zip(part.matches) {
                    layer.extend(extra);
                }
                m
            }
        });
    }
    let mut merged = merged.ok_or_else(|| TrainError::Data("an empty batch".into()))?;
    merged.total = Tensor::new(merged.total_value, x.device())?;
    Ok((grads, merged))
}

/// The criterion's input: the last decoder layer first, then the auxiliary layers in order.
pub fn layer_outputs(out: &linedet3d::LetrOutput) -> Vec<(Tensor, Tensor)> {
    std::iter::once((out.pred_logits.clone(), out.pred_lines.clone()))
        .chain(
            out.aux
                .iter()
                .map(|p| (p.pred_logits.clone(), p.pred_lines.clone())),
        )
        .collect()
}

#[derive(Default)]
struct Sums {
    steps: usize,
    total: f64,
    terms: BTreeMap<String, f64>,
    grad_norm: f64,
    clipped: usize,
}

impl Sums {
    fn add(&mut self, l: &hungarian_loss::LossBreakdown, grad_norm: f64, clipped: bool) {
        self.steps += 1;
        self.total += f64::from(l.total_value);
        for t in &l.terms {
            *self.terms.entry(t.name.clone()).or_insert(0.0) += f64::from(t.value);
        }
        self.grad_norm += grad_norm;
        self.clipped += usize::from(clipped);
    }

    fn mean_total(&self) -> f64 {
        self.total / self.steps.max(1) as f64
    }

    fn mean_terms(&self) -> BTreeMap<String, f64> {
        let n = self.steps.max(1) as f64;
        self.terms.iter().map(|(k, v)| (k.clone(), v / n)).collect()
    }
}

fn check_same_config(path: &Path, saved: &TrainConfig, now: &TrainConfig) -> Result<()> {
    if saved == now {
        return Ok(());
    }
    let a = serde_json::to_value(saved).unwrap_or_default();
    let b = serde_json::to_value(now).unwrap_or_default();
    let mut differing = Vec::new();
    if let (Some(a), Some(b)) = (a.as_object(), b.as_object()) {
        for (k, v) in a {
            if b.get(k) != Some(v) {
                differing.push(k.clone());
            }
        }
    }
    Err(TrainError::Checkpoint {
        path: path.to_path_buf(),
        message: format!(
            "written with a different configuration (differs in: {}); resume with the same configuration or start a new output directory",
            differing.join(", ")
        ),
    })
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| TrainError::Config(format!("encoding {}: {e}", path.display())))?;
    write_atomic(path, text.as_bytes())
}

fn append_log(path: &Path, record: &EpochRecord) -> Result<()> {
    let line = serde_json::to_string(record)
        .map_err(|e| TrainError::Config(format!("encoding log line: {e}")))?;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| TrainError::io(path, e))?;
    writeln!(f, "{line}").map_err(|e| TrainError::io(path, e))?;
    f.sync_data().map_err(|e| TrainError::io(path, e))
}

/// Every record of the log at `path` (none if it does not exist).
pub fn read_log(path: &Path) -> Result<Vec<EpochRecord>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| TrainError::Data(format!("{} line {}: {e}", path.display(), i + 1)))
        })
        .collect()
}

/// Drops the log lines of epochs after the checkpoint (written after it, then killed).
fn truncate_log(path: &Path, stage_index: usize, epochs_done: usize) -> Result<()> {
    let kept: Vec<EpochRecord> = read_log(path)?
        .into_iter()
        .filter(|r| {
            r.stage_index < stage_index || (r.stage_index == stage_index && r.epoch < epochs_done)
        })
        .collect();
    let mut text = String::new();
    for r in &kept {
        let line = serde_json::to_string(r)
            .map_err(|e| TrainError::Config(format!("encoding log line: {e}")))?;
        text.push_str(&line);
        text.push('\n');
    }
    write_atomic(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::tests::plane_sources;
    use crate::schedule::LrSchedule;
    use linedet3d::LetrConfig;

    fn tiny_config() -> TrainConfig {
        let network = LetrConfig {
            backbone: "resnet18".into(),
            backbone_width: 8,
            num_stages: 2,
            layer1_num: 1,
            layer2_num: 0,
            enc_layers: 1,
            dec_layers: 2,
            dim_feedforward: 32,
            hidden_dim: 16,
            nheads: 2,
            num_queries: 4,
            second_enc_layers: 1,
            second_dec_layers: 2,
            second_dim_feedforward: 32,
            second_hidden_dim: 16,
            second_nheads: 2,
            input_height: 24,
            input_width: 32,
            ..LetrConfig::cpu()
        };
        let mut cfg = TrainConfig::cpu();
        cfg.network = network;
        cfg.stages = vec![
            StageConfig {
                stage: 1,
                epochs: 2,
                lr: 1e-3,
                lr_backbone: 1e-3,
                schedule: LrSchedule::WarmupCosine {
                    warmup_steps: 2,
                    min_factor: 0.1,
                },
            },
            StageConfig {
                stage: 2,
                epochs: 1,
                lr: 1e-3,
                lr_backbone: 1e-3,
                schedule: LrSchedule::Step {
                    step_epochs: 1,
                    gamma: 0.1,
                },
            },
            StageConfig {
                stage: 3,
                epochs: 1,
                lr: 1e-4,
                lr_backbone: 1e-4,
                schedule: LrSchedule::Constant,
            },
        ];
        cfg.batch_size = 2;
        cfg.data.samples_per_epoch = 4;
        cfg.data.dataset_fraction = 0.5;
        cfg.data.normalization = None;
        cfg.data.normalization_samples = 2;
        cfg.data.validation_samples = 2;
        cfg.validate_every = 1;
        cfg.seed = 7;
        cfg
    }

    fn trainer(cfg: &TrainConfig, dir: &Path, resume: bool) -> Trainer {
        let opts = TrainOptions {
            resume,
            ..TrainOptions::new(dir)
        };
        let (w, h) = (cfg.network.input_width, cfg.network.input_height);
        Trainer::with_sources(cfg.clone(), opts, plane_sources(w, h, Some(3))).unwrap()
    }

    /// Fails validation at (stage, epoch), as a run killed there would stop.
    struct FailAt(u8, usize);

    impl TrainHooks for FailAt {
        fn validate(
            &mut self,
            stage: u8,
            epoch: usize,
            _: &Detector,
            _: &Normalization,
        ) -> Result<Option<serde_json::Value>> {
            if (stage, epoch) == (self.0, self.1) {
                return Err(TrainError::Data("stopped by the test".into()));
            }
            Ok(Some(serde_json::json!({ "stage": stage, "epoch": epoch })))
        }
    }

    /// The parts of a log that must not depend on timing or hooks.
    fn numbers(log: &[EpochRecord]) -> Vec<serde_json::Value> {
        log.iter()
            .map(|r| {
                serde_json::json!([
                    r.stage_index,
                    r.epoch,
                    r.loss,
                    r.terms,
                    r.lr,
                    r.grad_norm,
                    r.val_loss
                ])
            })
            .collect()
    }

    fn weights(path: &Path) -> Vec<(String, Vec<f32>)> {
        let t = candle_core::safetensors::load(path, &Device::Cpu).unwrap();
        let mut v: Vec<(String, Vec<f32>)> = t
            .into_iter()
            .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    #[test]
    fn staged_training_is_deterministic_and_resumes_exactly() {
        let cfg = tiny_config();
        let dir = tempfile::tempdir().unwrap();
        let (a, b, c) = (
            dir.path().join("a"),
            dir.path().join("b"),
            dir.path().join("c"),
        );

        let mut events = Vec::new();
        let summary = trainer(&cfg, &a, false)
            .run(&mut ProgressFn(|e: &Progress<'_>| {
                events.push(match e {
                    Progress::StageStart { stage, .. } => format!("start {stage}"),
                    Progress::Step { .. } => "step".into(),
                    Progress::EpochEnd(r) => format!("end {} {}", r.stage, r.epoch),
                })
            }))
            .unwrap();
        assert_eq!(summary.epochs.len(), 4);
        assert_eq!(
            events.iter().filter(|e| e.as_str() == "step").count(),
            4 * 2,
            "{events:?}"
        );
        assert_eq!(events[0], "start 1");
        assert!(events.contains(&"end 3 0".to_string()));
        for r in &summary.epochs {
            assert!(r.loss.is_finite() && r.loss > 0.0, "{r:?}");
            assert!(r.val_loss.is_some_and(f64::is_finite));
            assert!(r.terms.contains_key("loss_ce_0") && r.terms.contains_key("loss_line"));
        }
        // Clipping at 0.1 is active for a freshly initialised network.
        assert!(summary.epochs[0].clipped_fraction > 0.0);
        // Stage 2 froze the coarse model: its `letr.` weights are the stage-1 weights.
        let s1 = weights(&a.join("stage1.safetensors"));
        let s2: HashMap<String, Vec<f32>> =
            weights(&a.join("stage2.safetensors")).into_iter().collect();
        let mut compared = 0;
        for (k, v) in &s1 {
            assert_eq!(s2.get(&format!("letr.{k}")), Some(v), "letr.{k}");
            compared += 1;
        }
        assert!(compared > 10);
        // The fine stage's own heads did train.
        assert!(s2.keys().any(|k| k.starts_with("class_embed.")));

        // Same seed, same run.
        let again = trainer(&cfg, &b, false).run(&mut NoHooks).unwrap();
        assert_eq!(numbers(&again.epochs), numbers(&summary.epochs));
        assert_eq!(weights(&a.join(MODEL_FILE)), weights(&b.join(MODEL_FILE)));

        // Killed in the middle of stage 1, then inside stage 2: resuming gives the same run.
        assert!(trainer(&cfg, &c, false).run(&mut FailAt(1, 1)).is_err());
        let ck = read_checkpoint(&c.join(CHECKPOINT_FILE), &Device::Cpu).unwrap();
        assert_eq!((ck.meta.stage, ck.meta.epochs_done), (1, 1));
        assert!(trainer(&cfg, &c, true).run(&mut FailAt(2, 0)).is_err());
        let ck = read_checkpoint(&c.join(CHECKPOINT_FILE), &Device::Cpu).unwrap();
        assert_eq!((ck.meta.stage, ck.meta.epochs_done), (1, 2));
        let resumed = trainer(&cfg, &c, true).run(&mut NoHooks).unwrap();
        assert_eq!(numbers(&resumed.epochs), numbers(&summary.epochs));
        assert_eq!(weights(&a.join(MODEL_FILE)), weights(&c.join(MODEL_FILE)));

        // Resuming a finished run only restores a missing final weights file.
        std::fs::remove_file(c.join(MODEL_FILE)).unwrap();
        let finished = trainer(&cfg, &c, true).run(&mut NoHooks).unwrap();
        assert_eq!(numbers(&finished.epochs), numbers(&summary.epochs));
        assert_eq!(weights(&a.join(MODEL_FILE)), weights(&c.join(MODEL_FILE)));

        // A different configuration does not resume silently.
        let mut other = cfg.clone();
        other.seed = 8;
        let opts = TrainOptions {
            resume: true,
            ..TrainOptions::new(&c)
        };
        let err = Trainer::with_sources(other, opts, plane_sources(32, 24, Some(3)));
        assert!(matches!(err, Err(TrainError::Checkpoint { .. })));
    }

    #[test]
    fn every_network_parameter_is_updated_in_place() {
        let cfg = tiny_config();
        let net = cfg.network_for(&cfg.stages[0]);
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, 1, DType::F32, &Device::Cpu);
        let detector = Detector::new(&net, 1, &DropoutRng::new(0), vb).unwrap();
        let groups = param_groups(&varmap, &net, 1).unwrap();
        let n_vars = groups.backbone.len() + groups.rest.len();
        let mut opt = AdamW::new(
            vec![ParamGroup {
                name: "all".into(),
                lr: 1e-3,
                vars: groups.backbone.into_iter().chain(groups.rest).collect(),
            }],
            cfg.optimizer,
        )
        .unwrap();
        let mut sources = plane_sources(32, 24, None);
        let plan = BatchPlan {
            samples: epoch_samples(1, 1, 0, 2, true, 0, 0.0),
            batch_size: 2,
            cutout: None,
            normalization: Normalization::new([0.0, 0.0, 1000.0], [200.0, 200.0, 50.0]).unwrap(),
            width: 32,
            height: 24,
        };
        let batch = crate::data::make_batch(&mut sources, &plan, 0).unwrap();
        let out = detector
            .forward(&batch.input_tensor(&Device::Cpu).unwrap(), true)
            .unwrap();
        let criterion = SetCriterion::new(cfg.loss_for(&cfg.stages[0])).unwrap();
        let losses = criterion
            .compute(&layer_outputs(&out), &batch.targets)
            .unwrap();
        let stats = opt
            .step(&losses.total.backward().unwrap(), 1.0, Some(0.1))
            .unwrap();
        assert!(n_vars > 20);
        assert_eq!(stats.updated, stats.in_place);
        // Every trainable variable is in the graph and gets a gradient.
        assert_eq!(stats.updated, n_vars);
    }

    /// The sharded step: its gradients and loss equal the whole batch's (dropout off), and
    /// with dropout on it is reproducible (each shard has its own dropout stream). Frozen
    /// batch norm: trainable batch norms normalise each shard with its own statistics (as
    /// batch norm on several GPUs without synchronisation), so there the shards' sum is not
    /// the whole batch's; with them a run is reproducible for a given shard count, which
    /// `staged_training_is_deterministic_and_resumes_exactly` (the CPU preset's trainable
    /// batch norm, per-scan centring and order-invariant loss) checks.
    #[test]
    fn sharded_step_matches_the_whole_batch_and_is_reproducible() {
        let grads_of = |dropout: f64, shards: usize| {
            let mut cfg = tiny_config();
            cfg.network.dropout = dropout;
            cfg.network.backbone_norm = linedet3d::backbone::BackboneNorm::Frozen;
            let net = cfg.network_for(&cfg.stages[0]);
            let varmap = VarMap::new();
            let vb = seeded_var_builder(&varmap, 3, DType::F32, &Device::Cpu);
            let rng = DropoutRng::new(0);
            let detector = Detector::new(&net, 1, &rng, vb).unwrap();
            let groups = param_groups(&varmap, &net, 1).unwrap();
            let vars: Vec<candle_core::Var> = groups
                .backbone
                .iter()
                .chain(&groups.rest)
                .map(|(_, v)| v.clone())
                .collect();
            let mut sources = plane_sources(32, 24, None);
            let plan = BatchPlan {
                samples: epoch_samples(1, 1, 0, 5, true, 0, 0.0),
                batch_size: 5,
                cutout: None,
                normalization: Normalization::new([0.0, 0.0, 1000.0], [200.0, 200.0, 50.0])
                    .unwrap(),
                width: 32,
                height: 24,
            };
            let batch = crate::data::make_batch(&mut sources, &plan, 0).unwrap();
            let x = batch.input_tensor(&Device::Cpu).unwrap();
            let criterion = SetCriterion::new(cfg.loss_for(&cfg.stages[0])).unwrap();
            let (g, loss) = batch_step(
                &detector,
                &rng,
                &criterion,
                &x,
                &batch.targets,
                shards,
                &vars,
                net.num_queries,
                11,
            )
            .unwrap();
            let flat: Vec<f32> = vars
                .iter()
                .flat_map(|v| {
                    g.get(v.as_tensor())
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                })
                .collect();
            (flat, loss.total_value, loss.terms.len())
        };
        let (whole, l1, n1) = grads_of(0.0, 1);
        for shards in [2, 3] {
            let (part, l, n) = grads_of(0.0, shards);
            assert_eq!(n, n1);
            assert!((l - l1).abs() <= 1e-5 * l1.abs().max(1.0), "{l} vs {l1}");
            let scale = whole.iter().fold(0f32, |m, v| m.max(v.abs()));
            for (a, b) in whole.iter().zip(&part) {
                assert!((a - b).abs() <= 1e-4 * scale, "{shards} shards: {a} vs {b}");
            }
        }
        let (a, la, _) = grads_of(0.1, 2);
        let (b, lb, _) = grads_of(0.1, 2);
        assert_eq!(la, lb);
        assert_eq!(a, b);
        assert_ne!(a, whole, "dropout is active in the sharded step");
    }
}
