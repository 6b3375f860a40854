//! Training configuration: the network, the losses, the optimiser, the staged schedule and
//! the data, with the paper's preset and a CPU preset.

use std::path::PathBuf;

use bin_cloud::augment::CutoutParams;
use bin_cloud::Normalization;
use bin_synth::SynthConfig;
use hungarian_loss::LossConfig;
use linedet3d::LetrConfig;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::optim::AdamWConfig;
use crate::schedule::LrSchedule;

/// One stage of the paper's schedule.
///
/// * Stage 1: the coarse model (`LETR`).
/// * Stage 2: the fine model (`LETRstack`) on the stage-1 network (frozen with
///   `freeze_coarse`), initialised from it.
/// * Stage 3: the stage-2 model fine-tuned with the focal label loss, a fresh optimiser
///   (the reference's `--no_opt`) and, in the paper, a fixed low learning rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageConfig {
    /// 1, 2 or 3.
    pub stage: u8,
    /// Epochs of this stage.
    pub epochs: usize,
    /// Base learning rate of everything but the backbone.
    pub lr: f64,
    /// Base learning rate of the backbone (0 freezes it).
    pub lr_backbone: f64,
    /// Learning-rate schedule within the stage.
    pub schedule: LrSchedule,
}

impl StageConfig {
    /// The network stage (1 coarse, 2 fine) this training stage trains.
    pub fn network_stage(&self) -> u8 {
        if self.stage == 1 {
            1
        } else {
            2
        }
    }

    /// Whether the label loss is the focal loss (stage 3).
    pub fn focal(&self) -> bool {
        self.stage == 3
    }
}

/// A dataset in the published layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetSource {
    /// `ROOT/dataset.json`.
    pub dataset_json: PathBuf,
    /// The line annotation directory (`lines/`).
    pub lines_dir: PathBuf,
}

/// Where training samples come from and how they are augmented.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DataConfig {
    /// Stream fresh synthetic samples from this generator (rendered at the network's input
    /// size); `None` trains on the dataset alone.
    pub synth: Option<SynthConfig>,
    /// The training split of a dataset on disk, mixed with the stream.
    pub dataset: Option<DatasetSource>,
    /// With both sources: the fraction of samples taken from the dataset (the rest stream).
    pub dataset_fraction: f64,
    /// Samples per epoch; 0 means one pass over the dataset (dataset only).
    pub samples_per_epoch: usize,
    /// Cutout augmentation (`None`: off).
    pub cutout: Option<CutoutParams>,
    /// Batches the pipeline thread may prepare ahead.
    pub prefetch_batches: usize,
    /// Fixed normalisation; `None` computes it from the training data before training.
    pub normalization: Option<Normalization>,
    /// Streamed samples used to compute the normalisation (added to the dataset's).
    pub normalization_samples: usize,
    /// Fixed validation samples streamed with their own seed (0: no validation loss).
    pub validation_samples: usize,
    /// Per-scan centring: normalise each sample by its median valid point and this scale in
    /// mm instead of the global mean and std (`None`: global, as the reference).
    pub centre_scale_mm: Option<f64>,
    /// Samples whose batch statistics set the running statistics of trainable batch norms
    /// after every epoch (fixed, streamed with their own seed, or the first dataset entries).
    pub bn_calibration_samples: usize,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            synth: Some(SynthConfig::default()),
            dataset: None,
            dataset_fraction: 0.5,
            samples_per_epoch: 2000,
            cutout: Some(CutoutParams::paper()),
            prefetch_batches: 4,
            normalization: None,
            normalization_samples: 200,
            validation_samples: 0,
            centre_scale_mm: None,
            bn_calibration_samples: 128,
        }
    }
}

/// Everything that defines a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    /// The network.
    pub network: LetrConfig,
    /// Matching and loss weights (stage 3 switches `focal` on by itself).
    pub loss: LossConfig,
    /// AdamW hyper-parameters.
    pub optimizer: AdamWConfig,
    /// The stages to run, in order (a subset of 1, 2, 3 in increasing order).
    pub stages: Vec<StageConfig>,
    /// Samples per optimiser step.
    pub batch_size: usize,
    /// Global gradient-norm clipping (the reference's `clip_max_norm`, 0.1); 0 disables it.
    pub clip_max_norm: f64,
    /// Freeze the coarse model in stages 2 and 3 (the reference's `--layer1_frozen`).
    pub freeze_coarse: bool,
    /// Master seed of every random decision.
    pub seed: u64,
    /// Training data.
    pub data: DataConfig,
    /// Run the validation loss every this many epochs (0: never).
    pub validate_every: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl TrainConfig {
    /// The paper's schedule (reference `train_final.sh`): ResNet-50 network, batch 2, AdamW
    /// (lr 1e-4, backbone 1e-5, weight decay 1e-4), clipping 0.1, cutout p 0.5 in [0.2, 0.8),
    /// auxiliary losses; stage 1 300 epochs with the rate divided by 10 every 150, stage 2
    /// 100 epochs dropping every 30, stage 3 20 epochs of focal loss at a fixed 1e-5. Meant
    /// for a GPU: on a 2-core CPU one epoch of 2,000 samples takes over an hour.
    pub fn paper() -> Self {
        let step = |n| LrSchedule::Step {
            step_epochs: n,
            gamma: 0.1,
        };
        Self {
            network: LetrConfig::paper(),
            loss: LossConfig::default(),
            optimizer: AdamWConfig::default(),
            stages: vec![
                StageConfig {
                    stage: 1,
                    epochs: 300,
                    lr: 1e-4,
                    lr_backbone: 1e-5,
                    schedule: step(150),
                },
                StageConfig {
                    stage: 2,
                    epochs: 100,
                    lr: 1e-4,
                    lr_backbone: 1e-5,
                    schedule: step(30),
                },
                StageConfig {
                    stage: 3,
                    epochs: 20,
                    lr: 1e-5,
                    lr_backbone: 1e-5,
                    schedule: LrSchedule::Constant,
                },
            ],
            batch_size: 2,
            clip_max_norm: 0.1,
            freeze_coarse: true,
            seed: 42,
            data: DataConfig {
                synth: Some(SynthConfig::for_size(516, 386)),
                ..DataConfig::default()
            },
            validate_every: 5,
        }
    }

    /// A schedule scaled to a 2-core CPU: the network's CPU preset (96 x 128 input, about
    /// 0.4 M parameters), trained from scratch, so the backbone learns at the full rate;
    /// batch 16, lr 3e-4 with a 300-step linear warm-up then cosine decay (better than the
    /// paper's 1e-4 from scratch in the measurements of `docs/training-notes`), stage 1 100
    /// epochs, stage 2 30, stage 3 10 focal epochs at a fixed 1e-5; 2,000 fresh synthetic
    /// samples an epoch. At about 20-25 s an epoch (measured for this network size with
    /// batch 8) the three stages take roughly an hour and a half; the epoch counts are a
    /// starting point to tune with measured learning curves.
    ///
    /// The levers measured on the validation split (`docs/training.md`): trainable batch norm
    /// (the network preset), per-scan centring at 250 mm, the endpoint-order-invariant
    /// matching and L1 loss, and streamed views that include close ones (camera from 550 mm,
    /// up to 35% of the rim outside the frame).
    pub fn cpu() -> Self {
        let cosine = |warmup| LrSchedule::WarmupCosine {
            warmup_steps: warmup,
            min_factor: 0.05,
        };
        let mut synth = SynthConfig::for_size(516, 386);
        synth.view.distance_mm.0 = 550.0;
        synth.view.max_rim_outside_fraction = 0.35;
        Self {
            network: LetrConfig::cpu(),
            loss: LossConfig {
                endpoint_order_invariant: true,
                ..LossConfig::default()
            },
            optimizer: AdamWConfig::default(),
            stages: vec![
                StageConfig {
                    stage: 1,
                    epochs: 100,
                    lr: 3e-4,
                    lr_backbone: 3e-4,
                    schedule: cosine(300),
                },
                StageConfig {
                    stage: 2,
                    epochs: 30,
                    lr: 1e-4,
                    lr_backbone: 1e-4,
                    schedule: cosine(100),
                },
                StageConfig {
                    stage: 3,
                    epochs: 10,
                    lr: 1e-5,
                    lr_backbone: 1e-5,
                    schedule: LrSchedule::Constant,
                },
            ],
            batch_size: 16,
            clip_max_norm: 0.1,
            freeze_coarse: true,
            seed: 42,
            data: DataConfig {
                synth: Some(synth),
                validation_samples: 64,
                centre_scale_mm: Some(250.0),
                ..DataConfig::default()
            },
            validate_every: 1,
        }
    }

    /// Checks the whole configuration.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(TrainError::Config(m));
        self.loss.validate()?;
        if self.stages.is_empty() {
            return bad("no stage to train".into());
        }
        let mut last = 0;
        for s in &self.stages {
            if !(1..=3).contains(&s.stage) || s.stage <= last {
                return bad(format!(
                    "stages must be a subset of 1, 2, 3 in increasing order, got {:?}",
                    self.stages.iter().map(|s| s.stage).collect::<Vec<_>>()
                ));
            }
            last = s.stage;
            if !(s.lr.is_finite()
                && s.lr >= 0.0
                && s.lr_backbone.is_finite()
                && s.lr_backbone >= 0.0)
            {
                return bad(format!(
                    "stage {}: learning rates must be finite and >= 0",
                    s.stage
                ));
            }
            s.schedule.validate()?;
            self.network.validate(s.network_stage())?;
        }
        if self.batch_size == 0 {
            return bad("batch_size must be > 0".into());
        }
        if !(self.clip_max_norm.is_finite() && self.clip_max_norm >= 0.0) {
            return bad(format!(
                "clip_max_norm must be >= 0, got {}",
                self.clip_max_norm
            ));
        }
        let d = &self.data;
        if let Some(s) = d.centre_scale_mm {
            if !(s.is_finite() && s > 0.0) {
                return bad(format!(
                    "centre_scale_mm must be a positive number of mm, got {s}"
                ));
            }
        }
        if d.synth.is_none() && d.dataset.is_none() {
            return bad("no training data: enable the synthetic stream or give a dataset".into());
        }
        if !(0.0..=1.0).contains(&d.dataset_fraction) {
            return bad(format!(
                "dataset_fraction must be in [0, 1], got {}",
                d.dataset_fraction
            ));
        }
        if d.samples_per_epoch == 0 && (d.synth.is_some() || d.dataset.is_none()) {
            return bad("samples_per_epoch must be > 0 when samples stream".into());
        }
        if d.samples_per_epoch != 0 && d.samples_per_epoch < self.batch_size {
            return bad(format!(
                "samples_per_epoch {} is less than one batch of {}",
                d.samples_per_epoch, self.batch_size
            ));
        }
        Ok(())
    }

    /// The loss configuration of `stage` (focal in stage 3, auxiliary losses as the network).
    pub fn loss_for(&self, stage: &StageConfig) -> LossConfig {
        LossConfig {
            focal: stage.focal() || self.loss.focal,
            aux_loss: self.network.aux_loss && self.loss.aux_loss,
            ..self.loss.clone()
        }
    }

    /// The network configuration of `stage` (its backbone rate; coarse model frozen in
    /// stages 2 and 3 with `freeze_coarse`).
    pub fn network_for(&self, stage: &StageConfig) -> LetrConfig {
        LetrConfig {
            lr_backbone: stage.lr_backbone,
            layer1_frozen: stage.stage >= 2 && self.freeze_coarse,
            ..self.network.clone()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_follow_the_paper() {
        let p = TrainConfig::paper();
        p.validate().unwrap();
        assert_eq!(
            p.stages
                .iter()
                .map(|s| (s.stage, s.epochs))
                .collect::<Vec<_>>(),
            vec![(1, 300), (2, 100), (3, 20)]
        );
        assert_eq!(p.batch_size, 2);
        assert_eq!(p.clip_max_norm, 0.1);
        assert!(p.loss_for(&p.stages[2]).focal);
        assert!(!p.loss_for(&p.stages[0]).focal);
        assert!(p.network_for(&p.stages[1]).layer1_frozen);
        assert!(!p.network_for(&p.stages[0]).layer1_frozen);
        TrainConfig::cpu().validate().unwrap();
    }

    #[test]
    fn json_round_trip_and_partial_input() {
        let c = TrainConfig::cpu();
        let text = serde_json::to_string(&c).unwrap();
        let back: TrainConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(back, c);
        let partial: TrainConfig = serde_json::from_str(r#"{"batch_size": 4}"#).unwrap();
        assert_eq!(partial.batch_size, 4);
        assert_eq!(partial.stages, TrainConfig::paper().stages);
    }

    #[test]
    fn bad_configurations_are_rejected() {
        let mut c = TrainConfig::cpu();
        c.stages.swap(0, 1);
        assert!(c.validate().is_err());
        let mut c = TrainConfig::cpu();
        c.data.synth = None;
        assert!(c.validate().is_err());
        let mut c = TrainConfig::cpu();
        c.batch_size = 0;
        assert!(c.validate().is_err());
        let mut c = TrainConfig::cpu();
        c.data.samples_per_epoch = 3;
        assert!(c.validate().is_err());
    }
}
