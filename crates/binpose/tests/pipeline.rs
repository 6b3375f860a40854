//! The scan -> pose pipeline on a tiny untrained network: bundle loading, input preparation,
//! detection in millimetres, both solvers, and clear errors for mismatched bundles.

#![allow(clippy::unwrap_used)]
use std::path::Path;

use bin_cloud::{Normalization, StructuredCloud};
use binpose::model::{ModelCard, MODEL_FORMAT};
use binpose::pipeline::{solve, BinSize, Estimator, SolverKind};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use linedet3d::{Detector, DropoutRng, LetrConfig};

fn tiny_config() -> LetrConfig {
    let mut cfg = LetrConfig::cpu();
    cfg.hidden_dim = 16;
    cfg.second_hidden_dim = 16;
    cfg.dim_feedforward = 32;
    cfg.nheads = 2;
    cfg.enc_layers = 1;
    cfg.dec_layers = 1;
    cfg.backbone_width = 8;
    cfg.input_width = 64;
    cfg.input_height = 48;
    cfg
}

fn write_bundle(dir: &Path, cfg: &LetrConfig) {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    Detector::new(cfg, 1, &DropoutRng::default(), vb).unwrap();
    linedet3d::checkpoint::save_safetensors(&varmap, &dir.join("model.safetensors")).unwrap();
    let card = ModelCard {
        format: MODEL_FORMAT.to_string(),
        stage: 1,
        config: cfg.clone(),
        normalization: Normalization::new([0.0, 0.0, 1200.0], [300.0, 250.0, 400.0]).unwrap(),
        zoom_pass: false,
        training: serde_json::Value::Null,
    };
    card.write(&dir.join("model.json")).unwrap();
}

/// A tilted plane of points in front of the camera, 160 x 120.
fn plane_cloud() -> StructuredCloud {
    let (w, h) = (160usize, 120usize);
    let mut pts = vec![[0.0f32; 3]; w * h];
    for v in 0..h {
        for u in 0..w {
            let z = 1100.0 + 0.5 * v as f32;
            pts[v * w + u] = [
                (u as f32 - 80.0) / 150.0 * z,
                (v as f32 - 60.0) / 150.0 * z,
                z,
            ];
        }
    }
    StructuredCloud::new(w, h, pts).unwrap()
}

#[test]
fn untrained_bundle_runs_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config();
    write_bundle(dir.path(), &cfg);
    let mut est = Estimator::load(dir.path()).unwrap();
    let cloud = plane_cloud();
    let (x, norm) = est.input_tensor(&cloud).unwrap();
    assert_eq!(
        norm,
        est.card().normalization,
        "no centring: the card's constants"
    );
    assert_eq!(x.dims(), &[1, 3, 48, 64]);
    let dets = est.detect(&cloud).unwrap();
    assert_eq!(dets.segments_mm.len(), cfg.num_queries);
    assert!(
        dets.scores.windows(2).all(|w| w[0] >= w[1]),
        "sorted by score"
    );
    assert!(dets.scores.iter().all(|s| (0.0..=1.0).contains(s)));
    // Outputs are the network's lines mapped back to mm (line * std + mean), best score first.
    let (det, _) =
        Detector::load(&cfg, 1, &dir.path().join("model.safetensors"), &Device::Cpu).unwrap();
    let raw = det.infer(&x).unwrap();
    let lines: Vec<Vec<f32>> = raw.pred_lines.squeeze(0).unwrap().to_vec2().unwrap();
    for l in &lines {
        let want: Vec<f64> = (0..6)
            .map(|k| l[k] as f64 * norm.std_mm[k % 3] + norm.mean_mm[k % 3])
            .collect();
        assert!(
            dets.segments_mm
                .iter()
                .any(|s| s.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-3)),
            "{want:?} not among {:?}",
            dets.segments_mm
        );
    }
    let size = BinSize {
        height_mm: 200.0,
        top_mm: Some([600.0, 400.0]),
    };
    for solver in [SolverKind::Paper, SolverKind::Robust, SolverKind::Refined] {
        // An untrained network may give degenerate segments: either a pose or a typed error,
        // never a panic.
        if let Ok(e) = solve(&dets, &size, solver, &cloud) {
            let r = e.pose.rotation.matrix();
            assert!((r.determinant() - 1.0).abs() < 1e-6);
        }
    }
    // Every query of the same network on the same scan gives the same answer.
    let again = est.detect(&cloud).unwrap();
    assert_eq!(again.segments_mm, dets.segments_mm);
}

#[test]
fn empty_scan_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    write_bundle(dir.path(), &tiny_config());
    let mut est = Estimator::load(dir.path()).unwrap();
    let err = est.detect(&StructuredCloud::zeros(40, 30)).unwrap_err();
    assert!(format!("{err:#}").contains("no valid points"));
}

#[test]
fn mismatched_bundle_names_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config();
    write_bundle(dir.path(), &cfg);
    // The card now claims a wider transformer than the weights hold.
    let mut card = ModelCard::read(&dir.path().join("model.json")).unwrap();
    card.config.hidden_dim = 32;
    card.config.second_hidden_dim = 32;
    card.write(&dir.path().join("model.json")).unwrap();
    let err = match Estimator::load(dir.path()) {
        Ok(_) => panic!("a mismatched checkpoint must not load"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("model.safetensors"), "{err}");

    let missing = tempfile::tempdir().unwrap();
    let err = match Estimator::load(&missing.path().join("nothing")) {
        Ok(_) => panic!("a missing model must not load"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("nothing"), "{err}");
}

/// The zoom pass's crop: the pixels whose points lie near the segments, grown by the margin;
/// nothing when no point is near or the crop would be the whole frame.
#[test]
fn zoom_box_frames_the_points_near_the_segments() {
    use bin_cloud::resize::Region;
    use binpose::pipeline::zoom_box;
    use binpose_geom::Segment3;
    use nalgebra::Point3;
    let cloud = plane_cloud();
    let at = |u: usize, v: usize| {
        let p = cloud.get(v, u).unwrap();
        Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
    };
    // Two segments along rows 40 and 80, columns 50 to 110; the radius is below one pixel's
    // spacing (about 7.4 mm at 1.1 m), so only those rows' pixels between the ends are near.
    let segs = [
        Segment3::new(at(50, 40), at(110, 40)),
        Segment3::new(at(50, 80), at(110, 80)),
    ];
    let region = |row, col, height, width| Region {
        row,
        col,
        height,
        width,
    };
    assert_eq!(
        zoom_box(&cloud, &segs, 3.0, 0.0),
        Some(region(40, 50, 41, 61))
    );
    // A margin grows the box on every side (ceil(41 / 2) rows, ceil(61 / 2) columns), within
    // the image.
    assert_eq!(
        zoom_box(&cloud, &segs, 3.0, 0.5),
        Some(region(19, 19, 83, 123))
    );
    // Grown past the image on every side: clamped to the whole frame, so no crop.
    assert_eq!(zoom_box(&cloud, &segs, 3.0, 2.0), None);
    // Far from every point: no box.
    let far = Segment3::new(
        Point3::new(0.0, 0.0, 5000.0),
        Point3::new(10.0, 0.0, 5000.0),
    );
    assert!(zoom_box(&cloud, &[far], 20.0, 0.1).is_none());
    // Segments along the frame's borders: the crop is the whole frame, so none.
    let border = [
        Segment3::new(at(0, 0), at(159, 0)),
        Segment3::new(at(0, 119), at(159, 119)),
    ];
    assert!(zoom_box(&cloud, &border, 10.0, 0.0).is_none());
}

/// The zoom pass runs the network a second time on a crop and still gives segments in mm.
#[test]
fn zoom_pass_runs_on_the_crop() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config();
    write_bundle(dir.path(), &cfg);
    let mut est = Estimator::load(dir.path()).unwrap();
    assert!(!est.zoom(), "the card's default is off");
    let cloud = plane_cloud();
    let single = est.detect(&cloud).unwrap();
    est.set_zoom(true);
    let zoomed = est.detect(&cloud).unwrap();
    assert_eq!(zoomed.segments_mm.len(), single.segments_mm.len());
    assert!(zoomed.segments_mm.iter().flatten().all(|v| v.is_finite()));
}
