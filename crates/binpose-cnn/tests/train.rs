//! End-to-end training on the synthetic stream with a tiny network: checkpoints, the log,
//! resumption and determinism.

#![allow(clippy::unwrap_used)]

use binpose_cnn::train::{read_log, CHECKPOINT_FILE, LOG_FILE};
use binpose_cnn::{train, CnnConfig, CnnEstimator, CnnProgress, CnnTrainConfig};
use binpose_train::LrSchedule;

fn tiny_run(epochs: usize) -> CnnTrainConfig {
    CnnTrainConfig {
        preset: "custom".into(),
        network: CnnConfig::tiny(),
        schedule: LrSchedule::Constant,
        epochs,
        samples_per_epoch: 8,
        batch_size: 4,
        normalization_samples: 4,
        prefetch_batches: 1,
        augmentation: binpose_cnn::data::Augmentation {
            translation_sigma_mm: 20.0,
            noise_sigma_mm: 1.0,
        },
        ..CnnTrainConfig::cpu()
    }
}

#[test]
fn resumed_run_equals_uninterrupted_run() {
    let a = tempfile::tempdir().unwrap();
    let mut steps = 0;
    let mut epochs_seen = Vec::new();
    let summary = train(&tiny_run(2), a.path(), false, &mut |p| match p {
        CnnProgress::Step { .. } => steps += 1,
        CnnProgress::EpochEnd(r) => epochs_seen.push(r.epoch),
        CnnProgress::Start { .. } => {}
    })
    .unwrap();
    assert_eq!(steps, 4);
    assert_eq!(epochs_seen, vec![0, 1]);
    assert_eq!(summary.samples_seen, 16);
    assert!(summary.train_seconds > 0.0);

    // The same run interrupted after one epoch and resumed.
    let b = tempfile::tempdir().unwrap();
    train(&tiny_run(1), b.path(), false, &mut |_| {}).unwrap();
    // Starting over into a folder with a checkpoint is refused.
    assert!(train(&tiny_run(1), b.path(), false, &mut |_| {}).is_err());
    // Resuming with another configuration is refused.
    let mut other = tiny_run(2);
    other.batch_size = 2;
    let e = train(&other, b.path(), true, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(CHECKPOINT_FILE) && e.contains("configuration"),
        "{e}"
    );
    let resumed = train(&tiny_run(2), b.path(), true, &mut |_| {}).unwrap();
    assert_eq!(resumed.epochs.len(), 1);
    assert_eq!(resumed.samples_seen, 16);

    let wa = std::fs::read(a.path().join("model.safetensors")).unwrap();
    let wb = std::fs::read(b.path().join("model.safetensors")).unwrap();
    assert!(
        wa == wb,
        "resumed weights differ from the uninterrupted run's"
    );
    let la = read_log(&a.path().join(LOG_FILE)).unwrap();
    let lb = read_log(&b.path().join(LOG_FILE)).unwrap();
    assert_eq!(la.len(), 2);
    assert_eq!(lb.len(), 2);
    for (x, y) in la.iter().zip(&lb) {
        assert_eq!(
            (x.epoch, x.loss, x.loss_z, x.loss_y),
            (y.epoch, y.loss, y.loss_z, y.loss_y)
        );
        assert!(x.loss.is_finite() && x.loss > 0.0);
    }

    // The bundle loads and records its training.
    let est = CnnEstimator::load(b.path()).unwrap();
    assert_eq!(est.card().training.epochs, 2);
    assert_eq!(est.card().training.samples, 16);
    assert!(est.training_seconds().unwrap() > 0.0);
}
