#![allow(clippy::unwrap_used)]
//! Method-agnostic evaluation on a tiny synthetic dataset in the published layout.

use bin_cloud::{Dataset, Split};
use bin_synth::{write_dataset, DatasetSpec, SynthConfig};
use binpose::evaluate::{
    evaluate_method, method_csv, method_report, reliability_rates, MethodRun, Quality, SizeInput,
    SolverOutcome,
};
use binpose_geom::Pose;

fn tiny_dataset(root: &std::path::Path) -> Dataset {
    let spec = DatasetSpec {
        root: root.to_path_buf(),
        train_scenes: 1,
        val_scenes: 1,
        test_scenes: 1,
        views_per_scene: 3,
        seed: 7,
        test_seed: None,
        config: SynthConfig::for_size(128, 96),
        previews: false,
        exr_compression: bin_cloud::ExrCompression::Zip16,
    };
    write_dataset(&spec, &|| {}).unwrap();
    Dataset::open(&root.join("dataset.json"), &root.join("lines")).unwrap()
}

#[test]
fn poses_are_scored_failures_counted_and_bad_scans_reported() {
    let dir = tempfile::tempdir().unwrap();
    let ds = tiny_dataset(dir.path());
    let n = ds.len(Split::Test);
    assert_eq!(n, 3);
    // Corrupt the last test scan: it must become a loading failure, not a panic.
    let bad = ds.infos(Split::Test)[2].scan_path.clone();
    std::fs::write(&bad, b"not an EXR").unwrap();

    // The truth, shifted 2 cm along the camera x axis on the first scan and failing on the second.
    let mut calls = 0usize;
    let scans = evaluate_method(
        &ds,
        Split::Test,
        |s| {
            calls += 1;
            let mut p = Pose::from_matrix4_row_major(&s.transform_bin_to_camera)?;
            match s.info.index {
                0 => p.translation_mm.x += 20.0,
                1 => anyhow::bail!("no rim found"),
                _ => {}
            }
            Ok((p, 1.5))
        },
        |_| {},
    );
    assert_eq!(calls, 2, "the corrupt scan is never handed to the method");
    assert_eq!(scans.len(), 3);
    match &scans[0].outcome {
        SolverOutcome::Solved {
            errors,
            residual_mm,
            quality,
        } => {
            assert!(
                !quality.reliable && quality.fit_score.is_none(),
                "{quality:?}"
            );
            assert!((errors.e_te_cm - 2.0).abs() < 1e-9, "{errors:?}");
            assert!(errors.e_re_deg < 1e-6);
            assert_eq!(*residual_mm, 1.5);
        }
        o => panic!("{o:?}"),
    }
    assert!(matches!(&scans[1].outcome, SolverOutcome::Failed(w) if w.contains("no rim found")));
    assert!(matches!(&scans[2].outcome, SolverOutcome::Failed(w) if w.starts_with("loading")));
    assert!(scans[0].ms.is_finite() && scans[2].ms.is_nan());

    let run = MethodRun {
        name: "shifted".to_string(),
        scans,
    };
    let rep = method_report(std::slice::from_ref(&run), Split::Test, "none", "tiny");
    let s = &rep.solvers["shifted"];
    assert_eq!(s.failures, 2);
    assert!((s.mean_ete_cm.unwrap() - 2.0).abs() < 1e-9);
    // 1 of 3 scans within (5 cm, 5 deg), none within (1 cm, 1 deg).
    assert!((s.within[0].fraction - 0.0).abs() < 1e-12);
    assert!((s.within[2].fraction - 1.0 / 3.0).abs() < 1e-12);
    let csv = method_csv(&[run]);
    assert_eq!(csv.lines().count(), 4);
    assert!(csv.lines().nth(2).unwrap().ends_with("no rim found"));
}

/// The reliability rates count what they say: reliable poses within 1 cm and 1 deg, and gross
/// errors (over 5 cm or 5 deg) flagged.
#[test]
fn reliability_rates_count_reliable_and_flagged_poses() {
    let e = |te: f64, re: f64| pose_metrics::PoseErrors {
        e_te_cm: te,
        e_re_deg: re,
        e_re_nosym_deg: re,
    };
    let q = |reliable: bool| Quality {
        reliable,
        ..Quality::default()
    };
    let solved = [
        (e(0.2, 0.3), q(true)),
        (e(0.5, 1.5), q(true)),
        (e(8.0, 1.0), q(false)),
        (e(1.0, 9.0), q(true)),
        (e(2.0, 2.0), q(false)),
    ];
    let (flagged, precision, recall) = reliability_rates(&solved);
    assert_eq!(flagged, 2);
    assert!((precision.unwrap() - 1.0 / 3.0).abs() < 1e-12);
    assert!((recall.unwrap() - 0.5).abs() < 1e-12);
    assert_eq!(reliability_rates(&[]), (0, None, None));
}

/// Nominal sizes are off by the error with every sign combination; height only gives no top.
#[test]
fn size_inputs() {
    let top = Some([600.0, 400.0]);
    assert_eq!(SizeInput::Full.top(top, 3), top);
    assert_eq!(SizeInput::HeightOnly.top(top, 0), None);
    let n = SizeInput::Nominal { error_mm: 10.0 };
    let tops: Vec<[f64; 2]> = (0..4).map(|i| n.top(top, i).unwrap()).collect();
    assert_eq!(
        tops,
        vec![
            [610.0, 410.0],
            [590.0, 410.0],
            [610.0, 390.0],
            [590.0, 390.0]
        ]
    );
}
