//! Snapshots of the shipped model's predicted segments (rounded to 0.1 mm) on three committed
//! scans of the synthetic test split, and the poses both solvers make of them. A change to the
//! network, the weights, the input preparation or the solvers shows up here as a diff.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use binpose::model::default_model_dir;
use binpose::pipeline::{solve, BinSize, Estimator, SolverKind};
use serde::Deserialize;

#[derive(Deserialize)]
struct ScanList {
    scans: Vec<ScanInfo>,
}

#[derive(Deserialize)]
struct ScanInfo {
    scan: String,
    bin_height_mm: f64,
    bin_top_mm: [f64; 2],
}

/// `v` rounded to `decimals` places, as the shortest decimal (so snapshots read 15.6, not
/// 15.600000000000001).
fn round(v: f64, decimals: usize) -> f64 {
    let r: f64 = format!("{v:.decimals$}").parse().unwrap();
    if r == 0.0 {
        0.0
    } else {
        r
    }
}

#[test]
fn shipped_model_segments_on_fixture_scans() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/scans");
    let list: ScanList =
        serde_json::from_str(&std::fs::read_to_string(dir.join("scans.json")).unwrap()).unwrap();
    assert_eq!(list.scans.len(), 3);
    let mut est = Estimator::load(&default_model_dir()).unwrap();
    for info in &list.scans {
        let cloud = bin_cloud::read_exr(&dir.join(&info.scan)).unwrap().cloud;
        let dets = est.detect(&cloud).unwrap();
        let segments: Vec<serde_json::Value> = dets
            .segments_mm
            .iter()
            .zip(&dets.scores)
            .map(|(s, p)| {
                serde_json::json!({
                    "p1_mm": [round(s[0], 1), round(s[1], 1), round(s[2], 1)],
                    "p2_mm": [round(s[3], 1), round(s[4], 1), round(s[5], 1)],
                    "score": round(*p, 3),
                })
            })
            .collect();
        let size = BinSize {
            height_mm: info.bin_height_mm,
            top_mm: Some(info.bin_top_mm),
        };
        let mut poses = serde_json::Map::new();
        for solver in [SolverKind::Paper, SolverKind::Robust, SolverKind::Refined] {
            let v = match solve(&dets, &size, solver, &cloud) {
                Ok(e) => {
                    let t = e.pose.translation_mm;
                    let q = e.pose.quaternion_wxyz();
                    serde_json::json!({
                        "translation_mm": [round(t.x, 1), round(t.y, 1), round(t.z, 1)],
                        "quaternion_wxyz": q.map(|c| round(c, 3)),
                    })
                }
                Err(e) => serde_json::json!({ "error": format!("{e:#}") }),
            };
            poses.insert(solver.name().to_string(), v);
        }
        insta::assert_json_snapshot!(
            info.scan.trim_end_matches("_positions.exr").to_string(),
            serde_json::json!({ "segments": segments, "poses": poses })
        );
    }
}
