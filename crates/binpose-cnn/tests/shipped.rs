//! The shipped CPU-preset model (fixtures/models/cnn-cpu) on the three committed scans.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use binpose_cnn::{default_model_dir, CnnEstimator};
use nalgebra::{Matrix3, Vector3};

/// Loose bounds on the mean errors over the three scans. The shipped model measured 5.8 cm and
/// 5.0 deg there (8.0 / 6.3 / 3.1 cm, 4.2 / 4.2 / 6.5 deg; docs/cnn-baseline.md), an
/// untrained network about 35 cm and 50 deg: a retrained model of similar quality passes, a
/// broken one (wrong axes, units or normalisation) does not.
const MAX_MEAN_ETE_CM: f64 = 15.0;
const MAX_MEAN_ERE_DEG: f64 = 30.0;

#[test]
fn shipped_model_gives_proper_poses_on_the_committed_scans() {
    let est = CnnEstimator::load(&default_model_dir()).unwrap();
    assert_eq!(est.card().config, binpose_cnn::CnnConfig::cpu());
    assert!(est.training_seconds().unwrap() > 60.0);
    let scans_dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/scans");
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scans_dir.join("scans.json")).unwrap())
            .unwrap();
    let scans = index["scans"].as_array().unwrap();
    assert_eq!(scans.len(), 3);
    let (mut te, mut re) = (0.0, 0.0);
    for s in scans {
        let cloud = bin_cloud::read_exr(&scans_dir.join(s["scan"].as_str().unwrap()))
            .unwrap()
            .cloud;
        let m: Vec<Vec<f64>> = serde_json::from_value(s["transform"].clone()).unwrap();
        let r_gt = Matrix3::from_fn(|r, c| m[r][c]);
        let t_gt = Vector3::new(m[0][3], m[1][3], m[2][3]);
        let pose = est.estimate(&cloud).unwrap();
        let r = pose.rotation.matrix();
        assert!((r.determinant() - 1.0).abs() < 1e-9);
        assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-9);
        let e = pose_metrics::pose_errors(&r_gt, &t_gt, r, &pose.translation_mm).unwrap();
        eprintln!(
            "{}: e_TE {:.2} cm, e_RE {:.2} deg",
            s["scan"], e.e_te_cm, e.e_re_deg
        );
        te += e.e_te_cm / 3.0;
        re += e.e_re_deg / 3.0;
    }
    assert!(te < MAX_MEAN_ETE_CM, "mean e_TE {te} cm");
    assert!(re < MAX_MEAN_ERE_DEG, "mean e_RE {re} deg");
}
