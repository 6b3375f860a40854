//! Bundle save/load round trip and the errors of a bad bundle.

#![allow(clippy::unwrap_used)]

use bin_cloud::{Normalization, StructuredCloud};
use binpose_cnn::bundle::{build_network, save_bundle, CnnCard, TrainingRecord, CNN_FORMAT};
use binpose_cnn::{CnnConfig, CnnError, CnnEstimator};
use candle_core::{Device, Tensor};

fn card(cfg: CnnConfig) -> CnnCard {
    CnnCard {
        format: CNN_FORMAT.into(),
        config: cfg,
        normalization: Normalization::new([0.0, 0.0, 1000.0], [300.0, 300.0, 400.0]).unwrap(),
        training: TrainingRecord {
            seconds: Some(12.5),
            ..TrainingRecord::default()
        },
    }
}

/// A 64 x 48 scan of a tilted plane at about 1 m, with a few missing points.
fn scan() -> StructuredCloud {
    let (w, h) = (64usize, 48usize);
    let pts = (0..w * h)
        .map(|i| {
            let (r, c) = ((i / w) as f32, (i % w) as f32);
            if i % 17 == 0 {
                [0.0; 3]
            } else {
                [(c - 32.0) * 8.0, (r - 24.0) * 8.0, 1000.0 + 2.0 * c + r]
            }
        })
        .collect();
    StructuredCloud::new(w, h, pts).unwrap()
}

#[test]
fn save_load_round_trip_gives_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = CnnConfig::tiny();
    let (net, varmap) = build_network(&cfg, 11, &Device::Cpu).unwrap();
    let c = card(cfg);
    save_bundle(dir.path(), &c, &varmap).unwrap();

    let est = CnnEstimator::load(dir.path()).unwrap();
    assert_eq!(est.training_seconds(), Some(12.5));
    assert_eq!(est.card(), &c);
    let x = Tensor::randn(0f32, 1.0, (2, 3, 24, 32), &Device::Cpu).unwrap();
    let a = net.forward_inference(&x).unwrap();
    let b = est.network().forward_inference(&x).unwrap();
    for (u, v) in [(&a.z, &b.z), (&a.y, &b.y), (&a.t, &b.t)] {
        assert_eq!(u.to_vec2::<f32>().unwrap(), v.to_vec2::<f32>().unwrap());
    }
    // A scan at another resolution gives a proper, finite pose.
    let pose = est.estimate(&scan()).unwrap();
    let m = pose.rotation.matrix();
    assert!((m.determinant() - 1.0).abs() < 1e-9);
    assert!(
        ((m.transpose() * m) - nalgebra::Matrix3::identity())
            .abs()
            .max()
            < 1e-9
    );
    assert!(pose.translation_mm.iter().all(|v| v.is_finite()));
    // The estimate is the bundle's network on the resized scan, nothing else.
    let again = est.estimate(&scan()).unwrap();
    assert_eq!(pose, again);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let (_, varmap) = build_network(&CnnConfig::tiny(), 1, &Device::Cpu).unwrap();
    save_bundle(dir.path(), &card(CnnConfig::tiny()), &varmap).unwrap();
    let est = CnnEstimator::load(dir.path()).unwrap();
    let empty = StructuredCloud::zeros(40, 30);
    assert!(matches!(est.estimate(&empty), Err(CnnError::Input(_))));
    let nan = StructuredCloud::new(4, 3, vec![[f32::NAN, 1.0, 2.0]; 12]).unwrap();
    assert!(matches!(est.estimate(&nan), Err(CnnError::Input(_))));
    let none = StructuredCloud::new(0, 0, Vec::new()).unwrap();
    assert!(est.estimate(&none).is_err());
}

#[test]
fn load_errors_name_the_file_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = CnnConfig::tiny();
    let (_, varmap) = build_network(&cfg, 2, &Device::Cpu).unwrap();
    save_bundle(dir.path(), &card(cfg), &varmap).unwrap();

    // Missing folder.
    let missing = dir.path().join("nope");
    let e = CnnEstimator::load(&missing).err().unwrap().to_string();
    assert!(e.contains("nope"), "{e}");

    // Missing weights.
    let only_card = tempfile::tempdir().unwrap();
    card(cfg)
        .write(&only_card.path().join("model.json"))
        .unwrap();
    let e = CnnEstimator::load(only_card.path())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("model.safetensors") && e.contains("no such file"),
        "{e}"
    );

    // Wrong format tag (e.g. a LeTR bundle's card).
    let wrong = tempfile::tempdir().unwrap();
    std::fs::copy(
        dir.path().join("model.safetensors"),
        wrong.path().join("model.safetensors"),
    )
    .unwrap();
    std::fs::write(
        wrong.path().join("model.json"),
        r#"{"format": "binpose-model/1", "stage": 1}"#,
    )
    .unwrap();
    let e = CnnEstimator::load(wrong.path()).err().unwrap().to_string();
    assert!(
        e.contains("model.json") && e.contains("binpose-model/1") && e.contains(CNN_FORMAT),
        "{e}"
    );
    std::fs::write(wrong.path().join("model.json"), "{not json").unwrap();
    let e = CnnEstimator::load(wrong.path()).err().unwrap().to_string();
    assert!(
        e.contains("model.json") && e.contains("invalid JSON"),
        "{e}"
    );

    // A card whose configuration does not match the weights: the first tensor's shape differs.
    let mismatch = tempfile::tempdir().unwrap();
    std::fs::copy(
        dir.path().join("model.safetensors"),
        mismatch.path().join("model.safetensors"),
    )
    .unwrap();
    let wider = CnnConfig {
        backbone_width: 8,
        ..cfg
    };
    card(wider)
        .write(&mismatch.path().join("model.json"))
        .unwrap();
    let e = CnnEstimator::load(mismatch.path())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("model.safetensors") && e.contains("has shape") && e.contains("needs"),
        "{e}"
    );

    // A weights file that is not safetensors.
    let garbage = tempfile::tempdir().unwrap();
    card(cfg).write(&garbage.path().join("model.json")).unwrap();
    std::fs::write(garbage.path().join("model.safetensors"), b"hello").unwrap();
    let e = CnnEstimator::load(garbage.path())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("model.safetensors") && e.contains("safetensors"),
        "{e}"
    );

    // Extra tensors (another network's weights) are refused, not half-loaded.
    let fewer = CnnConfig {
        num_stages: 1,
        ..cfg
    };
    let e = {
        let d = tempfile::tempdir().unwrap();
        std::fs::copy(
            dir.path().join("model.safetensors"),
            d.path().join("model.safetensors"),
        )
        .unwrap();
        card(fewer).write(&d.path().join("model.json")).unwrap();
        CnnEstimator::load(d.path()).err().unwrap().to_string()
    };
    assert!(e.contains("model.safetensors"), "{e}");
}
