//! Training end to end on the real synthetic stream (tiny network, a few samples).
#![allow(clippy::unwrap_used)]

use bin_synth::SynthConfig;
use binpose_train::data::{SampleSource, SynthSource};
use binpose_train::{LrSchedule, NoHooks, StageConfig, TrainConfig, TrainOptions, Trainer};
mod common;

use common::tiny_network;

#[test]
fn synthetic_samples_arrive_at_the_input_size() {
    let mut source = SynthSource::new(&SynthConfig::default(), 32, 24, 3).unwrap();
    assert_eq!(source.entries(), None);
    let a = source.sample(5).unwrap();
    assert_eq!((a.cloud.width(), a.cloud.height()), (32, 24));
    assert_eq!(a.segments_camera_mm.len(), 4);
    assert!(a.cloud.valid_count() > 0);
    let again = source.sample(5).unwrap();
    assert_eq!(a.cloud.points(), again.cloud.points());
    assert_ne!(source.sample(6).unwrap().cloud.points(), a.cloud.points());
}

#[test]
fn one_epoch_on_the_stream() {
    let mut cfg = TrainConfig::cpu();
    cfg.network = tiny_network();
    cfg.stages = vec![StageConfig {
        stage: 1,
        epochs: 1,
        lr: 1e-3,
        lr_backbone: 1e-3,
        schedule: LrSchedule::Constant,
    }];
    cfg.batch_size = 2;
    cfg.data.synth = Some(SynthConfig::default());
    cfg.data.samples_per_epoch = 4;
    cfg.data.normalization_samples = 2;
    cfg.data.validation_samples = 2;
    let dir = tempfile::tempdir().unwrap();
    let mut trainer = Trainer::new(cfg, TrainOptions::new(dir.path())).unwrap();
    let n = *trainer.normalization();
    // Camera-frame scans: the bin is in front of the camera, a metre or two away.
    assert!(n.mean_mm[2] > 300.0 && n.mean_mm[2] < 3000.0, "{n:?}");
    let summary = trainer.run(&mut NoHooks).unwrap();
    assert_eq!(summary.epochs.len(), 1);
    assert!(summary.epochs[0].loss.is_finite());
    assert!(summary.epochs[0].val_loss.is_some());
    assert!(summary.model_path.exists());
    assert!(dir.path().join("checkpoint.safetensors").exists());
    assert!(dir.path().join("train_log.jsonl").exists());
}

#[test]
fn dataset_on_disk_alone_and_mixed_with_the_stream() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let spec = bin_synth::DatasetSpec {
        root: root.clone(),
        train_scenes: 2,
        val_scenes: 1,
        test_scenes: 1,
        views_per_scene: 2,
        seed: 5,
        test_seed: None,
        config: SynthConfig::for_size(64, 48),
        previews: false,
        exr_compression: bin_cloud::ExrCompression::Rle,
    };
    let report = bin_synth::write_dataset(&spec, &|| {}).unwrap();
    let train_scans = report.train.scans as usize;
    assert!(train_scans >= 2);
    let source = binpose_train::DatasetSource {
        dataset_json: root.join("dataset.json"),
        lines_dir: root.join(bin_synth::dataset::LINES_DIR_NAME),
    };
    let mut cfg = TrainConfig::cpu();
    cfg.network = tiny_network();
    cfg.stages = vec![StageConfig {
        stage: 1,
        epochs: 1,
        lr: 1e-3,
        lr_backbone: 1e-3,
        schedule: LrSchedule::Constant,
    }];
    cfg.batch_size = 1;
    cfg.data.dataset = Some(source);
    cfg.data.validation_samples = 0;
    cfg.data.normalization_samples = 2;

    // Dataset alone, one pass: as many steps as training scans.
    let mut alone = cfg.clone();
    alone.data.synth = None;
    alone.data.samples_per_epoch = 0;
    let out = dir.path().join("alone");
    let summary = Trainer::new(alone, TrainOptions::new(&out))
        .unwrap()
        .run(&mut NoHooks)
        .unwrap();
    assert_eq!(summary.epochs[0].steps, train_scans);
    assert!(summary.epochs[0].loss.is_finite());

    // Mixed with the stream.
    let mut mixed = cfg;
    mixed.data.samples_per_epoch = 6;
    mixed.data.dataset_fraction = 0.5;
    let out = dir.path().join("mixed");
    let summary = Trainer::new(mixed, TrainOptions::new(&out))
        .unwrap()
        .run(&mut NoHooks)
        .unwrap();
    assert_eq!(summary.epochs[0].steps, 6);
}
