//! A short stage-1 run of the CPU preset on the synthetic stream, printing every epoch's
//! record: a check that the whole engine runs and learns, and a throughput measurement.
//!
//! `RAYON_NUM_THREADS=1 cargo run --release -p binpose-train --example train_smoke -- OUT_DIR [EPOCHS] [SAMPLES]`
#![allow(clippy::unwrap_used, missing_docs)]

use binpose_train::{Progress, ProgressFn, TrainConfig, TrainOptions, Trainer};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = args.get(1).cloned().unwrap_or_else(|| "train-smoke".into());
    let epochs: usize = args.get(2).map_or(5, |s| s.parse().unwrap());
    let samples: usize = args.get(3).map_or(480, |s| s.parse().unwrap());
    let mut cfg = TrainConfig::cpu();
    cfg.stages.truncate(1);
    cfg.stages[0].epochs = epochs;
    cfg.data.samples_per_epoch = samples;
    cfg.data.validation_samples = 32;
    let started = std::time::Instant::now();
    let mut trainer = Trainer::new(cfg, TrainOptions::new(&out)).unwrap();
    println!(
        "normalisation {:?} ({:.1} s)",
        trainer.normalization(),
        started.elapsed().as_secs_f64()
    );
    trainer
        .run(&mut ProgressFn(|e: &Progress<'_>| {
            if let Progress::EpochEnd(r) = e {
                println!(
                    "epoch {} loss {:.4} (ce {:.4} line {:.4}) val {:.4} grad {:.3} clipped {:.2} lr {:.2e} {:.1} s {:.1} samples/s",
                    r.epoch,
                    r.loss,
                    r.terms.get("loss_ce").copied().unwrap_or(f64::NAN),
                    r.terms.get("loss_line").copied().unwrap_or(f64::NAN),
                    r.val_loss.unwrap_or(f64::NAN),
                    r.grad_norm,
                    r.clipped_fraction,
                    r.lr.get("rest").copied().unwrap_or(f64::NAN),
                    r.seconds,
                    r.samples_per_second
                );
            }
        }))
        .unwrap();
    println!("total {:.1} s", started.elapsed().as_secs_f64());
}
