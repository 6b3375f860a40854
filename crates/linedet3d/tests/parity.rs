//! Parity with PyTorch: both stages on ResNet-50 (width 8) with a small transformer, against
//! the forward passes recorded by `fixtures/linedet3d/make_parity.py`; and `.pth` loading.
#![allow(clippy::unwrap_used, missing_docs)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use linedet3d::checkpoint::{read_checkpoint, strict_from_tensors};
use linedet3d::position::PositionEmbeddingSine;
use linedet3d::{Detector, DropoutRng, ImageMask, LetrConfig, LetrOutput};

/// Largest allowed `max |ours - torch| / max |torch|` per tensor.
const REL_TOL: f32 = 1e-4;

/// The committed fixtures, or the directory in `LINEDET3D_PARITY_DIR` (e.g. the full-width
/// ResNet-50 written by `make_parity.py DIR --width 64`).
fn fixtures() -> PathBuf {
    match std::env::var_os("LINEDET3D_PARITY_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/linedet3d"),
    }
}

fn io() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join("parity_io.safetensors"), &Device::Cpu).unwrap()
}

fn config() -> LetrConfig {
    LetrConfig::from_json_file(&fixtures().join("parity_config.json")).unwrap()
}

/// `max |a - b| / max |b|`.
fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let diff = (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let scale = b
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    diff / scale.max(1e-12)
}

fn model(stage: u8) -> Detector {
    let path = fixtures().join("parity_weights.safetensors");
    let mut tensors = read_checkpoint(&path, &Device::Cpu).unwrap();
    if stage == 1 {
        tensors = tensors
            .into_iter()
            .filter_map(|(k, v)| k.strip_prefix("letr.").map(|k| (k.to_string(), v)))
            .collect();
    }
    let strict = strict_from_tensors(tensors, &path, &Device::Cpu);
    let m = Detector::new(&config(), stage, &DropoutRng::new(0), strict.vb.clone()).unwrap();
    let report = strict.finish().unwrap();
    assert!(report.unexpected.is_empty(), "{}", report.summary());
    m
}

fn mask_of(io: &HashMap<String, Tensor>, case: &str) -> Option<ImageMask> {
    let m = io.get(&format!("{case}_mask"))?;
    let (b, h, w) = m.dims3().unwrap();
    let padded = m
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| *v > 0.5)
        .collect();
    Some(ImageMask {
        batch: b,
        height: h,
        width: w,
        padded,
    })
}

fn check_case(io: &HashMap<String, Tensor>, case: &str, stage: u8, out: &LetrOutput) -> f32 {
    let p = format!("{case}_s{stage}");
    let mut worst = 0f32;
    let mut cmp = |name: String, t: &Tensor| {
        let e = rel_err(t, &io[&name]);
        println!("{name}: rel err {e:.2e}");
        assert!(e < REL_TOL, "{name}: relative error {e}");
        worst = worst.max(e);
    };
    cmp(format!("{p}_pred_logits"), &out.pred_logits);
    cmp(format!("{p}_pred_lines"), &out.pred_lines);
    let n_aux = io
        .keys()
        .filter(|k| k.starts_with(&format!("{p}_aux")) && k.ends_with("_pred_lines"))
        .count();
    assert_eq!(out.aux.len(), n_aux);
    assert!(n_aux >= 1);
    for (i, a) in out.aux.iter().enumerate() {
        cmp(format!("{p}_aux{i}_pred_logits"), &a.pred_logits);
        cmp(format!("{p}_aux{i}_pred_lines"), &a.pred_lines);
    }
    worst
}

#[test]
fn both_stages_match_pytorch_on_resnet50() {
    let io = io();
    for stage in [1u8, 2] {
        let m = model(stage);
        for case in ["even", "odd", "masked"] {
            let x = &io[&format!("{case}_input")];
            let mask = mask_of(&io, case);
            let out = m.forward_masked(x, mask.as_ref(), false).unwrap();
            let worst = check_case(&io, case, stage, &out);
            println!("stage {stage} case {case}: worst relative error {worst:.2e}");
        }
    }
}

#[test]
fn sine_encoding_matches_pytorch() {
    let io = io();
    let pe = PositionEmbeddingSine::new(config().hidden_dim);
    for case in ["even", "odd", "masked"] {
        for lvl in [2, 3] {
            let want = &io[&format!("{case}_pos_l{lvl}")];
            let (b, _, h, w) = want.dims4().unwrap();
            let got = match mask_of(&io, case) {
                None => pe.encode_unpadded(b, h, w, &Device::Cpu).unwrap(),
                Some(m) => {
                    let small =
                        linedet3d::position::resize_mask(&m.padded, b, (m.height, m.width), (h, w))
                            .unwrap();
                    pe.encode(&small, b, h, w, &Device::Cpu).unwrap()
                }
            };
            let diff = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(diff < 1e-5, "{case} level {lvl}: max abs diff {diff}");
        }
    }
}

#[test]
fn detect_raw_writes_the_pytorch_outputs() {
    let io = io();
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("x.safetensors");
    let mut inp = HashMap::new();
    inp.insert("input".to_string(), io["odd_input"].clone());
    inp.insert(
        "ignored".to_string(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&inp, &input).unwrap();
    let out = dir.path().join("y.safetensors");
    let s = linedet3d::infer::detect_raw(
        &fixtures().join("parity_weights.safetensors"),
        &fixtures().join("parity_config.json"),
        2,
        &input,
        &out,
    )
    .unwrap();
    assert_eq!(s.input_shape, vec![1, 3, 61, 83]);
    let y = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    assert!(rel_err(&y["pred_logits"], &io["odd_s2_pred_logits"]) < REL_TOL);
    assert!(rel_err(&y["pred_lines"], &io["odd_s2_pred_lines"]) < REL_TOL);
    assert_eq!(y.len(), 2);
    // Missing input tensor: a clear error.
    let bad = dir.path().join("bad.safetensors");
    candle_core::safetensors::save(
        &HashMap::from([("x".to_string(), io["odd_input"].clone())]),
        &bad,
    )
    .unwrap();
    let err = linedet3d::infer::detect_raw(
        &fixtures().join("parity_weights.safetensors"),
        &fixtures().join("parity_config.json"),
        2,
        &bad,
        &out,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("input"), "{err}");
}

#[test]
fn wrong_preset_or_stage_gives_a_listed_mismatch_error() {
    let w = fixtures().join("parity_weights.safetensors");
    let err = Detector::load(&LetrConfig::cpu(), 2, &w, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("shape mismatches") && err.contains("letr."),
        "{err}"
    );
    // A stage-2 file offered to stage 1: everything is missing, with a hint.
    let err = Detector::load(&config(), 1, &w, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("stage-2 checkpoint"), "{err}");
}

#[test]
fn zip_pth_loads_and_matches_pytorch_and_legacy_pth_is_refused() {
    let cfg = LetrConfig::from_json_file(&fixtures().join("tiny_config.json")).unwrap();
    let (m, report) =
        Detector::load(&cfg, 1, &fixtures().join("tiny_zip.pth"), &Device::Cpu).unwrap();
    assert!(report.unexpected.is_empty(), "{}", report.summary());
    let io = candle_core::safetensors::load(fixtures().join("tiny_io.safetensors"), &Device::Cpu)
        .unwrap();
    let out = m.infer(&io["input"]).unwrap();
    assert!(rel_err(&out.pred_logits, &io["pred_logits"]) < REL_TOL);
    assert!(rel_err(&out.pred_lines, &io["pred_lines"]) < REL_TOL);
    let err = Detector::load(&cfg, 1, &fixtures().join("tiny_legacy.pth"), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("_use_new_zipfile_serialization=True"), "{err}");
}
