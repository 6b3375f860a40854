//! The scan -> pose pipeline on a tiny untrained network: bundle loading, input preparation,
//! detection in millimetres, both solvers, and clear errors for mismatched bundles.

#![allow(clippy::unwrap_used)]
use std::path::Path;

use bin_cloud::{Normalization, StructuredCloud};
use binpose::model::{ModelCard, MODEL_FORMAT};
use binpose::pipeline::{
    solve, solve_with_fallback, BinSize, Detections, Estimator, SolverKind, TopSource,
};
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
        flip_views: 1,
        training: serde_json::Value::Null,
    };
    card.write(&dir.join("model.json")).unwrap();
}

/// An estimator over a freshly written tiny untrained bundle ([`tiny_config`]); the folder
/// lives as long as the returned guard.
fn tiny_estimator() -> (tempfile::TempDir, Estimator) {
    let dir = tempfile::tempdir().unwrap();
    write_bundle(dir.path(), &tiny_config());
    let est = Estimator::load(dir.path()).unwrap();
    (dir, est)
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
    let cfg = tiny_config();
    let (dir, mut est) = tiny_estimator();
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
    // An untrained network's segments on a plane: with the fallback, a pose from some solver
    // (a rotation) or one error naming every solver's reason, never a panic.
    match solve_with_fallback(&dets, &size, SolverKind::Refined, &cloud) {
        Ok(e) => {
            let r = e.pose.rotation.matrix();
            assert!((r.determinant() - 1.0).abs() < 1e-6);
            assert!(
                !e.reliable,
                "a pose on a bare plane is never reliable: {:?}",
                e.fit
            );
        }
        Err(err) => {
            let msg = format!("{err:#}");
            for name in ["refined", "robust", "paper"] {
                assert!(msg.contains(&format!("{name} solver failed")), "{msg}");
            }
        }
    }
    // Every query of the same network on the same scan gives the same answer.
    let again = est.detect(&cloud).unwrap();
    assert_eq!(again.segments_mm, dets.segments_mm);
}

#[test]
fn empty_scan_is_an_error() {
    let (_dir, mut est) = tiny_estimator();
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

/// Weights of a larger network (here: two encoder layers) under a card that asks for fewer
/// would run with the extra layers dropped: `predict` refuses them, naming a left-over tensor.
#[test]
fn unused_tensors_are_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config();
    cfg.enc_layers = 2;
    write_bundle(dir.path(), &cfg);
    let mut card = ModelCard::read(&dir.path().join("model.json")).unwrap();
    card.config.enc_layers = 1;
    card.write(&dir.path().join("model.json")).unwrap();
    let err = match Estimator::load(dir.path()) {
        Ok(_) => panic!("weights with unused tensors must not load"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("not used by the configuration"), "{err}");
    assert!(err.contains("encoder.layers.1"), "{err}");
}

/// A card edited to another head count than its weights were trained with runs another
/// network on the same tensors: refused once the weights record their architecture.
#[test]
fn card_with_another_architecture_than_its_weights_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config();
    write_bundle(dir.path(), &cfg);
    binpose::model::stamp_weights(&dir.path().join("model.safetensors"), &cfg).unwrap();
    assert!(Estimator::load(dir.path()).is_ok());
    let mut card = ModelCard::read(&dir.path().join("model.json")).unwrap();
    card.config.nheads = 16;
    card.write(&dir.path().join("model.json")).unwrap();
    let err = match Estimator::load(dir.path()) {
        Ok(_) => panic!("a card with other heads than its weights must not load"),
        Err(e) => format!("{e:#}"),
    };
    assert!(
        err.contains("nheads = 2") && err.contains("says 16"),
        "{err}"
    );
}

/// Weights stored as integers are refused before a network is built from them.
#[test]
fn integer_weights_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    write_bundle(dir.path(), &tiny_config());
    let path = dir.path().join("model.safetensors");
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let relabelled: std::collections::HashMap<String, candle_core::Tensor> = tensors
        .into_iter()
        .map(|(k, v)| (k, v.to_dtype(DType::I64).unwrap()))
        .collect();
    candle_core::safetensors::save(&relabelled, &path).unwrap();
    let err = match Estimator::load(dir.path()) {
        Ok(_) => panic!("integer weights must not load"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("weights must be floating point"), "{err}");
}

/// The model built into the library is the repository's bundle, byte for byte in effect.
#[test]
fn shipped_model_equals_the_repository_bundle() {
    let cloud = plane_cloud();
    let mut a = Estimator::shipped().unwrap();
    let mut b = Estimator::load(&binpose::model::default_model_dir()).unwrap();
    assert_eq!(
        a.detect(&cloud).unwrap().segments_mm,
        b.detect(&cloud).unwrap().segments_mm
    );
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
    let (_dir, mut est) = tiny_estimator();
    assert!(!est.zoom(), "the card's default is off");
    let cloud = plane_cloud();
    let single = est.detect(&cloud).unwrap();
    est.set_zoom(true);
    let zoomed = est.detect(&cloud).unwrap();
    assert_eq!(zoomed.segments_mm.len(), single.segments_mm.len());
    assert!(zoomed.segments_mm.iter().flatten().all(|v| v.is_finite()));
}

/// Synthetic scans (516 x 386, the published layout's working size) and their truth.
fn synth_scans(n: usize, seed: u64) -> Vec<bin_synth::SynthSample> {
    use bin_synth::generator::{render_view, sample_scene};
    let cfg = bin_synth::SynthConfig::for_size(516, 386);
    let grid = bin_synth::render::PixelGrid::full(&cfg.intrinsics);
    (0..100u64)
        .filter_map(|i| {
            let scene = sample_scene(&cfg, seed * 1000 + i, 11, None);
            render_view(&scene, &cfg, &grid, seed * 7919 + i, true).unwrap()
        })
        .take(n)
        .collect()
}

/// The true edges with every endpoint moved by up to `noise_mm` on each axis (a fixed
/// pattern), as detections.
fn noisy_detections(truth: &[[f64; 6]; 4], noise_mm: f64, k: usize) -> Detections {
    let segments_mm: Vec<[f64; 6]> = truth
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let mut out = *s;
            for (j, v) in out.iter_mut().enumerate() {
                let phase = ((i * 6 + j + 7 * k) as f64 * 2.399).sin();
                *v += noise_mm * phase;
            }
            out
        })
        .collect();
    Detections {
        segments_mm,
        scores: vec![0.95, 0.9, 0.85, 0.8],
    }
}

fn errors_of(sample: &bin_synth::SynthSample, pose: &binpose_geom::Pose) -> (f64, f64) {
    let m = &sample.truth.transform_bin_to_camera;
    let r_gt = nalgebra::Matrix3::new(
        m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
    );
    let t_gt = nalgebra::Vector3::new(m[0][3], m[1][3], m[2][3]);
    let e = pose_metrics::pose_errors(&r_gt, &t_gt, pose.rotation.matrix(), &pose.translation_mm)
        .unwrap();
    (e.e_te_cm, e.e_re_deg)
}

/// On rendered scans with segments 15 mm off (a good detector), every solver finds the pose;
/// the refined solver to a few millimetres with the full size and with the height alone
/// (then the top it estimates is the bin's), and its poses are flagged reliable.
#[test]
fn every_solver_finds_the_pose_from_noisy_segments() {
    let scans = synth_scans(4, 3);
    assert_eq!(scans.len(), 4);
    let mut reliable = 0usize;
    for (k, s) in scans.iter().enumerate() {
        let [l, w, h] = s.truth.bin_dims_mm;
        let full = BinSize {
            height_mm: h,
            top_mm: Some([l.max(w), l.min(w)]),
        };
        let height_only = BinSize {
            height_mm: h,
            top_mm: None,
        };
        let dets = noisy_detections(&s.truth.segments_camera_mm, 15.0, k);
        for solver in [SolverKind::Paper, SolverKind::Robust, SolverKind::Refined] {
            let e = solve(&dets, &full, solver, &s.cloud)
                .unwrap_or_else(|e| panic!("scan {k} {}: {e:#}", solver.name()));
            let (te, re) = errors_of(s, &e.pose);
            let (max_te, max_re) = match solver {
                SolverKind::Refined => (0.5, 0.5),
                _ => (3.0, 5.0),
            };
            assert!(
                te < max_te && re < max_re,
                "scan {k} {}: {te:.2} cm {re:.2} deg",
                solver.name()
            );
            if solver == SolverKind::Refined {
                // The flag is conservative (a noisy sensor's correct rim can score under the
                // threshold); most of these correct poses pass it.
                reliable += usize::from(e.reliable);
                assert!(
                    e.fit.is_some_and(|f| f.coverage > 0.9),
                    "scan {k}: {:?}",
                    e.fit
                );
                assert_eq!(e.top_source, TopSource::Given);
            } else {
                assert!(!e.reliable, "scan {k} {}: an unrefined pose", solver.name());
            }
        }
        let e = solve(&dets, &height_only, SolverKind::Refined, &s.cloud)
            .unwrap_or_else(|e| panic!("scan {k} height only: {e:#}"));
        let (te, re) = errors_of(s, &e.pose);
        let top = e.top_mm.unwrap();
        assert!(
            te < 1.0 && re < 1.0,
            "scan {k} height only: {te:.2} cm {re:.2} deg, top {top:?} of {:?}",
            s.truth.bin_dims_mm
        );
        assert!(
            matches!(e.top_source, TopSource::Scan { .. }),
            "{:?}",
            e.top_source
        );
        // An axis measured on the scan is the bin's outer rim to 2 cm (a flange up to 25 mm
        // wide just below the rim may count into it).
        if let TopSource::Scan { measured } = e.top_source {
            let want = [l.max(w), l.min(w)];
            for a in 0..2 {
                if measured[a] {
                    assert!(
                        (top[a] - want[a]).abs() < 20.0,
                        "scan {k}: top {top:?}, bin {want:?}"
                    );
                }
            }
        }
    }
    assert!(
        reliable >= 3,
        "{reliable} of 4 correct refined poses flagged reliable"
    );
}

/// A lost detector (the four edges of a rectangle 0.4 m beside the bin, on no rim): the
/// starts from its segments fit weakly, and the refined solver starts again from the scan's
/// own rim at the bin's height, with the full size and with the height alone, and says so.
#[test]
fn lost_segments_give_way_to_the_scans_rim() {
    let scans = synth_scans(4, 5);
    assert_eq!(scans.len(), 4);
    let mut from_scan = 0usize;
    for (k, s) in scans.iter().enumerate() {
        let [l, w, h] = s.truth.bin_dims_mm;
        let mut dets = noisy_detections(&s.truth.segments_camera_mm, 5.0, k);
        for seg in &mut dets.segments_mm {
            seg[0] += 400.0;
            seg[3] += 400.0;
            seg[1] -= 150.0;
            seg[4] -= 150.0;
        }
        for top_mm in [Some([l.max(w), l.min(w)]), None] {
            let size = BinSize {
                height_mm: h,
                top_mm,
            };
            let e = solve(&dets, &size, SolverKind::Refined, &s.cloud)
                .unwrap_or_else(|e| panic!("scan {k} top {top_mm:?}: {e:#}"));
            let (te, re) = errors_of(s, &e.pose);
            let (max_te, max_re) = if top_mm.is_some() {
                (0.5, 0.5)
            } else {
                (1.0, 1.0)
            };
            assert!(
                te < max_te && re < max_re,
                "scan {k} top {top_mm:?}: {te:.2} cm {re:.2} deg, note {:?}",
                e.note
            );
            assert_eq!(e.solver, SolverKind::Refined, "scan {k}");
            let said = e.note.as_deref().unwrap_or("");
            from_scan += usize::from(said.contains("scan's own rim"));
        }
    }
    // (A start 0.4 m off may still reach the rim by the weak fit's search.)
    assert!(from_scan >= 6, "{from_scan} of 8 poses from the scan's rim");
}

/// Four segments, all at one point of the first true edge: no pose from them.
fn degenerate_detections(s: &bin_synth::SynthSample) -> Detections {
    let c = s.truth.segments_camera_mm[0];
    Detections {
        segments_mm: vec![[c[0], c[1], c[2], c[0], c[1], c[2]]; 4],
        scores: vec![0.9; 4],
    }
}

/// Segments that give no pose (all at one point) and a height no rim in the scan has (3 m):
/// the fallback names every solver's reason, the refined one's from the segments and from
/// the scan's rim.
#[test]
fn fallback_reports_every_solver() {
    let s = &synth_scans(1, 4)[0];
    let dets = degenerate_detections(s);
    let size = BinSize {
        height_mm: 3000.0,
        top_mm: None,
    };
    let msg = format!(
        "{:#}",
        solve_with_fallback(&dets, &size, SolverKind::Refined, &s.cloud).unwrap_err()
    );
    for name in ["refined", "robust", "paper"] {
        assert!(msg.contains(&format!("{name} solver failed")), "{msg}");
    }
    assert!(msg.contains("no starting pose"), "{msg}");
    assert!(msg.contains("from the scan's own rim"), "{msg}");
}

/// The same segments with the bin's own height: no start from them, but the scan's rim gives
/// the refined pose (height only and full size), and the note says so.
#[test]
fn no_start_from_the_segments_is_not_the_end() {
    let s = &synth_scans(1, 4)[0];
    let dets = degenerate_detections(s);
    let [l, w, h] = s.truth.bin_dims_mm;
    for top_mm in [None, Some([l.max(w), l.min(w)])] {
        let size = BinSize {
            height_mm: h,
            top_mm,
        };
        let e = solve_with_fallback(&dets, &size, SolverKind::Refined, &s.cloud)
            .unwrap_or_else(|e| panic!("top {top_mm:?}: {e:#}"));
        assert_eq!(e.solver, SolverKind::Refined);
        let (te, re) = errors_of(s, &e.pose);
        assert!(
            te < 1.0 && re < 1.0,
            "top {top_mm:?}: {te:.2} cm {re:.2} deg"
        );
        let note = e.note.unwrap_or_default();
        assert!(note.contains("gave no starting pose"), "{note}");
    }
}

/// The flip views' batch: view 1 reverses the columns and negates x, view 2 reverses the rows
/// and negates y, view 3 both; z is never negated; missing points (zeros) stay zeros.
#[test]
#[allow(clippy::needless_range_loop)]
fn flipped_batch_mirrors_the_input() {
    use binpose::pipeline::{flip_segment, flipped_batch};
    let (h, w) = (2usize, 3usize);
    // value = 100 * channel + 10 * row + col + 1, one missing point (zeros) at (1, 2).
    let mut data = vec![0f32; 3 * h * w];
    for c in 0..3 {
        for r in 0..h {
            for k in 0..w {
                if (r, k) != (1, 2) {
                    data[c * h * w + r * w + k] = (100 * c + 10 * r + k + 1) as f32;
                }
            }
        }
    }
    let x = candle_core::Tensor::from_vec(data.clone(), (1, 3, h, w), &Device::Cpu).unwrap();
    let b = flipped_batch(&x, 4).unwrap();
    assert_eq!(b.dims(), &[4, 3, h, w]);
    let v: Vec<Vec<Vec<Vec<f32>>>> = (0..4)
        .map(|i| b.get(i).unwrap().to_vec3::<f32>().unwrap())
        .collect();
    let at = |c: usize, r: usize, k: usize| data[c * h * w + r * w + k];
    for r in 0..h {
        for k in 0..w {
            for c in 0..3 {
                assert_eq!(v[0][c][r][k], at(c, r, k));
                let s1 = if c == 0 { -1.0 } else { 1.0 };
                assert_eq!(v[1][c][r][k], s1 * at(c, r, w - 1 - k));
                let s2 = if c == 1 { -1.0 } else { 1.0 };
                assert_eq!(v[2][c][r][k], s2 * at(c, h - 1 - r, k));
                let s3 = if c < 2 { -1.0 } else { 1.0 };
                assert_eq!(v[3][c][r][k], s3 * at(c, h - 1 - r, w - 1 - k));
            }
        }
    }
    assert_eq!(v[3][0][0][0], 0.0, "the missing point stays missing");
    let s = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    assert_eq!(flip_segment(&s, 1), [-1.0, 2.0, 3.0, -4.0, 5.0, 6.0]);
    assert_eq!(flip_segment(&s, 2), [1.0, -2.0, 3.0, 4.0, -5.0, 6.0]);
    for view in 0..4 {
        assert_eq!(flip_segment(&flip_segment(&s, view), view), s);
    }
    assert!(flipped_batch(&x, 3).is_err());
}

/// Fusing views matches each segment of the first view to its counterpart in the others
/// (whatever their order and endpoint order) and averages them.
#[test]
fn fuse_views_averages_matched_segments() {
    use binpose::pipeline::fuse_views;
    let a = [0.0, 0.0, 1.0, 1.0, 0.0, 1.0];
    let b = [1.0, 0.0, 1.0, 1.0, 1.0, 1.0];
    let c = [1.0, 1.0, 1.0, 0.0, 1.0, 1.0];
    let shift = |s: [f64; 6], d: f64| s.map(|v| v + d);
    let swap = |s: [f64; 6]| [s[3], s[4], s[5], s[0], s[1], s[2]];
    let first = vec![(a, 0.9), (b, 0.8), (c, 0.1)];
    // The second view: other order, b's endpoints swapped, every coordinate 0.02 off.
    let second = vec![
        (shift(c, 0.02), 0.3),
        (swap(shift(b, 0.02)), 0.6),
        (shift(a, 0.02), 0.7),
    ];
    let fused = fuse_views(&[first.clone(), second]);
    assert_eq!(fused.len(), 3);
    let expect = [
        (shift(a, 0.01), 0.8),
        (shift(b, 0.01), 0.7),
        (shift(c, 0.01), 0.2),
    ];
    for ((s, p), (es, ep)) in fused.iter().zip(expect) {
        assert!((p - ep).abs() < 1e-12, "score {p} != {ep}");
        for (x, y) in s.iter().zip(es) {
            assert!((x - y).abs() < 1e-12, "{s:?} != {es:?}");
        }
    }
    // One view is that view.
    assert_eq!(fuse_views(std::slice::from_ref(&first)), first);
    assert!(fuse_views(&[]).is_empty());
}

/// Flip views run through the estimator (one batch), and a card or a setting with a number
/// of views other than 1, 2 or 4 is refused.
#[test]
fn flip_views_run_and_bad_counts_are_refused() {
    let (dir, mut est) = tiny_estimator();
    assert_eq!(est.flip_views(), 1, "the card's default");
    let cloud = plane_cloud();
    let single = est.detect(&cloud).unwrap();
    for views in [2, 4] {
        est.set_flip_views(views).unwrap();
        let fused = est.detect(&cloud).unwrap();
        assert_eq!(fused.segments_mm.len(), single.segments_mm.len());
        assert!(fused.segments_mm.iter().flatten().all(|v| v.is_finite()));
        assert_ne!(fused.segments_mm, single.segments_mm, "{views} views");
    }
    let err = est.set_flip_views(3).unwrap_err().to_string();
    assert!(err.contains("1, 2 or 4"), "{err}");
    assert_eq!(est.flip_views(), 4, "a refused setting changes nothing");
    let card_path = dir.path().join("model.json");
    let text = std::fs::read_to_string(&card_path).unwrap();
    let mut card: serde_json::Value = serde_json::from_str(&text).unwrap();
    card["flip_views"] = serde_json::json!(3);
    std::fs::write(&card_path, card.to_string()).unwrap();
    let err = format!("{:#}", Estimator::load(dir.path()).err().unwrap());
    assert!(
        err.contains("flip_views") && err.contains("1, 2 or 4"),
        "{err}"
    );
}

/// Flanged bins (every bin, the flange 20-30 mm wide and 6 mm or more below the rim) whose
/// segments outline the flange (each corner out by its width and down by its drop, as a
/// detector that took the flange's edge for the rim's gives), with the height alone: the pose
/// rests on the support beside the bin, not in it, and is the bin's (the flange, wider than
/// the rim's top face, holds more points than it; a pose on the flange sinks into the support
/// by the flange's drop).
#[test]
fn height_only_poses_rest_on_the_support_not_in_it() {
    use bin_synth::generator::{render_view, sample_scene};
    let mut cfg = bin_synth::SynthConfig::for_size(516, 386);
    cfg.construction = bin_synth::bin_model::Construction {
        flange_probability: 1.0,
        flange_width_mm: (20.0, 30.0),
        ..Default::default()
    };
    let grid = bin_synth::render::PixelGrid::full(&cfg.intrinsics);
    let mut tried = 0usize;
    for i in 0..200u64 {
        let scene = sample_scene(&cfg, 41_000 + i, 11, None);
        let Some(f) = scene.bin.flange.filter(|f| f.drop_mm >= 6.0) else {
            continue;
        };
        let Some(s) = render_view(&scene, &cfg, &grid, 53 + i, true).unwrap() else {
            continue;
        };
        let m = &s.truth.transform_bin_to_camera;
        let truth = binpose_geom::Pose::from_matrix4_row_major(m).unwrap();
        let (to_bin, to_cam) = (truth.isometry().inverse(), truth.isometry());
        let mut dets = noisy_detections(&s.truth.segments_camera_mm, 3.0, i as usize);
        for seg in &mut dets.segments_mm {
            for e in [0, 3] {
                let p = to_bin * nalgebra::Point3::new(seg[e], seg[e + 1], seg[e + 2]);
                let q = to_cam
                    * nalgebra::Point3::new(
                        p.x + p.x.signum() * f.width_mm,
                        p.y + p.y.signum() * f.width_mm,
                        p.z - f.drop_mm,
                    );
                seg[e..e + 3].copy_from_slice(&[q.x, q.y, q.z]);
            }
        }
        let size = BinSize {
            height_mm: s.truth.bin_dims_mm[2],
            top_mm: None,
        };
        let e = solve(&dets, &size, SolverKind::Refined, &s.cloud)
            .unwrap_or_else(|e| panic!("scene {i}: {e:#}"));
        let (te, re) = errors_of(&s, &e.pose);
        assert!(
            te < 0.5 && re < 0.5,
            "scene {i} (flange {f:?}): {te:.2} cm {re:.2} deg, top {:?} of {:?}, support {:?}",
            e.top_mm,
            s.truth.bin_dims_mm,
            e.support_mm
        );
        assert!(
            e.support_mm.is_some_and(|h| h > -3.0),
            "scene {i}: support {:?}",
            e.support_mm
        );
        tried += 1;
        if tried == 4 {
            break;
        }
    }
    assert_eq!(tried, 4);
    // (Before the free-size fit looked for the rim's face a step up inside a flange's outline,
    // `topsize`'s ledge step, at least one of these four fits sat on the flange and was lifted
    // out of the support; the ledge step now takes them onto the rim first.)
}

/// A bin height given 25 mm too large: the refined pose finds the rim, but its bottom lies
/// 25 mm below the floor beside the bin; lifting it finds no rim 25 mm above the real one, so
/// the pose is flagged and its note names the height as a possible cause.
#[test]
fn a_height_too_large_sinks_the_pose_and_says_so() {
    let scans = synth_scans(3, 3);
    for (k, s) in scans.iter().enumerate() {
        let [l, w, h] = s.truth.bin_dims_mm;
        let size = BinSize {
            height_mm: h + 25.0,
            top_mm: Some([l.max(w), l.min(w)]),
        };
        let dets = noisy_detections(&s.truth.segments_camera_mm, 5.0, k);
        let e = solve(&dets, &size, SolverKind::Refined, &s.cloud)
            .unwrap_or_else(|e| panic!("scan {k}: {e:#}"));
        let sunk = e
            .support_mm
            .unwrap_or_else(|| panic!("scan {k}: no support seen"));
        assert!((sunk + 25.0).abs() < 5.0, "scan {k}: support {sunk:.1} mm");
        assert!(!e.reliable, "scan {k}");
        let note = e.note.as_deref().unwrap_or("");
        assert!(note.contains("height given"), "scan {k}: note {note:?}");
    }
}
