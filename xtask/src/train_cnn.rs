//! `cargo xtask train --method cnn`: the 2022 CNN baseline (crate `binpose-cnn`) trained on the
//! same data as the detector, with validation pose metrics every epoch; the output folder ends
//! up a bundle (`model.json`, `model.safetensors`) with `train_log.jsonl`.

use anyhow::{bail, Context, Result};
use binpose::progress::say;
use binpose_cnn::{train, CnnProgress, CnnTrainConfig};
use binpose_train::DatasetSource;

use crate::defaults::{ensure_default_dataset, DEFAULT_DATASET_DIR};
use crate::train::{Preset, TrainArgs};

/// The training configuration the arguments ask for.
fn config(args: &TrainArgs) -> Result<CnnTrainConfig> {
    let mut cfg = match args.preset {
        Preset::Cpu => CnnTrainConfig::cpu(),
        Preset::Paper => CnnTrainConfig::paper(),
    };
    if let Some(epochs) = &args.epochs {
        match epochs.as_slice() {
            [e] => cfg.epochs = *e,
            _ => bail!("--epochs takes one value with --method cnn, got {epochs:?}"),
        }
    }
    if args.stages.is_some() || args.init.is_some() {
        bail!("--stages and --init apply to --method letr only");
    }
    if let Some(n) = args.samples_per_epoch {
        cfg.samples_per_epoch = n;
    }
    if let Some(b) = args.batch_size {
        cfg.batch_size = b;
    }
    if let Some(seed) = args.seed {
        cfg.seed = seed;
    }
    let user_dataset = match (&args.dataset, &args.lines_dir) {
        (Some(d), Some(l)) => Some(DatasetSource {
            dataset_json: d.clone(),
            lines_dir: l.clone(),
        }),
        (Some(_), None) => bail!("--dataset needs --lines-dir"),
        _ => None,
    };
    if let Some(ds) = &user_dataset {
        cfg.dataset = Some(ds.clone());
        cfg.dataset_fraction = if args.no_synth {
            1.0
        } else {
            args.dataset_fraction
        };
        if args.no_synth {
            cfg.synth = None;
            cfg.samples_per_epoch = args.samples_per_epoch.unwrap_or(0);
        }
    }
    // Validation pose metrics: the user's dataset's val split, else the default synthetic
    // held-out scenes (as the detector's training).
    if args.pose_every > 0 {
        cfg.validation = Some(match user_dataset {
            Some(ds) => ds,
            None => {
                let root = crate::repo_root().join(DEFAULT_DATASET_DIR);
                ensure_default_dataset(&root)?;
                DatasetSource {
                    dataset_json: root.join("dataset.json"),
                    lines_dir: root.join("lines"),
                }
            }
        });
        cfg.validation_scans = args.pose_scans;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Runs `cargo xtask train --method cnn`.
pub fn run(args: &TrainArgs) -> Result<()> {
    let cfg = config(args)?;
    if args.print_config {
        println!("{}", serde_json::to_string_pretty(&cfg)?);
        return Ok(());
    }
    let out = args.out.clone().unwrap_or_else(|| {
        crate::repo_root()
            .join("target/train")
            .join(format!("cnn-{}", args.preset.name()))
    });
    let bar = binpose::progress::bar(1, "{bar:30} {pos}/{len} steps ({per_sec}, eta {eta}) {msg}");
    let mut on_progress = |p: CnnProgress| match p {
        CnnProgress::Start {
            epochs,
            start_epoch,
            steps_per_epoch,
            trainable_params,
        } => {
            say(
                &bar,
                format!(
                    "cnn {}: epochs {start_epoch}..{epochs}, {steps_per_epoch} steps/epoch, {trainable_params} trainable parameters",
                    args.preset.name()
                ),
            );
            bar.set_length(steps_per_epoch as u64);
            bar.set_position(0);
        }
        CnnProgress::Step {
            epoch,
            step,
            steps,
            loss,
        } => {
            bar.set_length(steps as u64);
            bar.set_position(step as u64 + 1);
            bar.set_message(format!("epoch {epoch} loss {loss:.4}"));
        }
        CnnProgress::EpochEnd(r) => {
            let mut line = format!(
                "epoch {:>3}: loss {:.4} (z {:.4} rad, y {:.4} rad, t {:.4})  lr {:.2e}  {:.1} samples/s  {:.0} s",
                r.epoch, r.loss, r.loss_z, r.loss_y, r.loss_t, r.lr, r.samples_per_second, r.seconds
            );
            if let Some(v) = r.validation {
                line.push_str(&format!(
                    "  val {:.2} cm / {:.2} deg (median {:.2} cm / {:.2} deg)",
                    v.mean_ete_cm, v.mean_ere_deg, v.median_ete_cm, v.median_ere_deg
                ));
            }
            say(&bar, line);
        }
    };
    let summary = train(&cfg, &out, args.resume, &mut on_progress)
        .with_context(|| format!("training the CNN baseline into {}", out.display()))?;
    bar.finish_and_clear();
    println!(
        "trained in {:.1} min in total ({} samples); model bundle {} (model.json, model.safetensors, train_log.jsonl)",
        summary.train_seconds / 60.0,
        summary.samples_seen,
        out.display()
    );
    Ok(())
}
