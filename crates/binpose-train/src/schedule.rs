//! Learning-rate schedules: a factor applied to every group's base learning rate.

use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// How the learning rate evolves within a stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LrSchedule {
    /// The base learning rate throughout (the paper's stage 3).
    Constant,
    /// `torch.optim.lr_scheduler.StepLR` stepped once per epoch: the rate is multiplied by
    /// `gamma` every `step_epochs` epochs (the paper: 0.1 every 150 epochs in stage 1, every
    /// 30 in stage 2).
    Step {
        /// Epochs between drops.
        step_epochs: usize,
        /// Factor of each drop.
        gamma: f64,
    },
    /// Linear warm-up from 0 over `warmup_steps` optimiser steps, then cosine decay to
    /// `min_factor` at the stage's last step (the CPU preset).
    WarmupCosine {
        /// Steps of linear warm-up.
        warmup_steps: usize,
        /// Final factor, relative to the base rate.
        min_factor: f64,
    },
}

impl LrSchedule {
    /// Checks the parameters.
    pub fn validate(&self) -> Result<()> {
        match *self {
            Self::Constant => Ok(()),
            Self::Step { step_epochs, gamma } => {
                if step_epochs == 0 || !gamma.is_finite() || gamma <= 0.0 {
                    return Err(TrainError::Config(format!(
                        "step schedule needs step_epochs > 0 and gamma > 0, got {step_epochs} / {gamma}"
                    )));
                }
                Ok(())
            }
            Self::WarmupCosine { min_factor, .. } => {
                if !(0.0..=1.0).contains(&min_factor) {
                    return Err(TrainError::Config(format!(
                        "cosine schedule min_factor must be in [0, 1], got {min_factor}"
                    )));
                }
                Ok(())
            }
        }
    }

    /// The factor for optimiser step `step` (0-based, counted from the stage's start) taken
    /// in epoch `epoch` (0-based) of a stage of `total_steps` steps.
    pub fn factor(&self, epoch: usize, step: usize, total_steps: usize) -> f64 {
        match *self {
            Self::Constant => 1.0,
            Self::Step { step_epochs, gamma } => {
                let drops = epoch / step_epochs.max(1);
                gamma.powi(drops.min(i32::MAX as usize) as i32)
            }
            Self::WarmupCosine {
                warmup_steps,
                min_factor,
            } => {
                if step < warmup_steps {
                    return (step + 1) as f64 / warmup_steps as f64;
                }
                let decay_steps = total_steps.saturating_sub(warmup_steps).max(1);
                let progress = ((step - warmup_steps) as f64 / decay_steps as f64).min(1.0);
                let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
                min_factor + (1.0 - min_factor) * cosine
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_drops_as_steplr() {
        let s = LrSchedule::Step {
            step_epochs: 150,
            gamma: 0.1,
        };
        assert_eq!(s.factor(0, 0, 0), 1.0);
        assert_eq!(s.factor(149, 10_000, 0), 1.0);
        assert!((s.factor(150, 0, 0) - 0.1).abs() < 1e-15);
        assert!((s.factor(299, 0, 0) - 0.1).abs() < 1e-15);
        assert!((s.factor(300, 0, 0) - 0.01).abs() < 1e-15);
    }

    #[test]
    fn warmup_then_cosine() {
        let s = LrSchedule::WarmupCosine {
            warmup_steps: 10,
            min_factor: 0.05,
        };
        assert!((s.factor(0, 0, 110) - 0.1).abs() < 1e-12);
        assert!((s.factor(0, 9, 110) - 1.0).abs() < 1e-12);
        assert!((s.factor(0, 10, 110) - 1.0).abs() < 1e-12);
        assert!((s.factor(0, 60, 110) - (0.05 + 0.95 * 0.5)).abs() < 1e-12);
        assert!((s.factor(0, 110, 110) - 0.05).abs() < 1e-12);
        assert!((s.factor(0, 500, 110) - 0.05).abs() < 1e-12);
        let mut last = f64::INFINITY;
        for step in 10..=110 {
            let f = s.factor(0, step, 110);
            assert!(f <= last + 1e-15);
            last = f;
        }
    }

    #[test]
    fn invalid_parameters_are_rejected() {
        assert!(LrSchedule::Step {
            step_epochs: 0,
            gamma: 0.1
        }
        .validate()
        .is_err());
        assert!(LrSchedule::WarmupCosine {
            warmup_steps: 1,
            min_factor: 2.0
        }
        .validate()
        .is_err());
        assert!(LrSchedule::Constant.validate().is_ok());
    }
}
