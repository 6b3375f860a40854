//! The pose-from-lines JSON interface.

use binpose_geom::cases::{solve_cases, CasesFile, PoseEntry, PosesFile, Solver};
use binpose_geom::RobustConfig;

const INPUT: &str = r#"{"cases": [
 {"lines": [[300,200,1000,-300,200,1000],[-300,200,1000,-300,-200,1000],[-300,-200,1000,300,-200,1000],[300,-200,1000,300,200,1000]],
  "scores": [0.9,0.8,0.7,0.6], "bin_height": 200},
 {"lines": [[1,2,3,4,5,6]], "scores": [0.9], "bin_height": 200},
 {"lines": [[300,200,1000,-300,200,1000],[-300,200,1000,-300,-200,1000]], "scores": [0.9], "bin_height": 200},
 {"lines": [[3,2,0,-3,2,0],[-3,2,0,-3,-2,0],[-3,-2,0,3,-2,0],[3,-2,0,3,2,0]],
  "scores": [0.9,0.8,0.7,0.6], "bin_height": 200, "normalized": {"means": [0,0,1000], "stds": [100,100,1]}},
 {"lines": [[300,200,1000,-300,200,1000],[-300,200,1000,-300,-200,1000],[-300,-200,1000,300,-200,1000],[300,-200,1000,300,200]],
  "scores": [0.9,0.8,0.7,0.6], "bin_height": 200},
 {"lines": [[300,200,1000,-300,200,1000],[-300,200,1000,-300,-200,1000],[-300,-200,1000,300,-200,1000],[300,-200,1000,300,200,1000]],
  "scores": [0.9,0.8,0.7,0.6], "bin_height": -1},
 {"lines": [[300,200,1000,-300,200,1000],[-300,200,1000,-300,-200,1000],[-300,-200,1000,300,-200,1000],[300,-200,1000,300,200,1000]],
  "scores": [0.9,0.8,0.7,0.6], "bin_height": 200, "normalized": {"means": [0,0], "stds": [1,1,1]}}
]}"#;

#[test]
fn bad_cases_get_their_own_error_entries() {
    let cases: CasesFile = serde_json::from_str(INPUT).unwrap();
    for solver in [Solver::Paper, Solver::Robust(RobustConfig::default())] {
        let out = solve_cases(&cases, &solver);
        assert_eq!(out.poses.len(), 7);
        let t = |k: usize| match &out.poses[k] {
            PoseEntry::Pose { translation_mm, .. } => *translation_mm,
            PoseEntry::Error { error } => panic!("case {k} failed: {error}"),
        };
        for k in [0, 3] {
            let tk = t(k);
            assert!(
                (tk[0]).abs() < 1e-9 && (tk[1]).abs() < 1e-9 && (tk[2] - 1100.0).abs() < 1e-9,
                "{solver:?} case {k}: {tk:?}"
            );
        }
        let err = |k: usize| match &out.poses[k] {
            PoseEntry::Error { error } => error.clone(),
            PoseEntry::Pose { .. } => panic!("case {k} should fail"),
        };
        assert!(
            err(1).starts_with("case 1:") && err(1).contains("segment"),
            "{}",
            err(1)
        );
        assert!(err(2).contains("score"), "{}", err(2));
        assert!(err(4).contains("line 3 has 5 values"), "{}", err(4));
        assert!(err(5).contains("bin height"), "{}", err(5));
        assert!(err(6).contains("normalization"), "{}", err(6));
    }
}

#[test]
fn output_shape_is_stable() {
    let out = PosesFile {
        poses: vec![
            PoseEntry::Pose {
                rotation_rows: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                translation_mm: [1.0, 2.0, 3.5],
            },
            PoseEntry::Error {
                error: "case 1: bad".into(),
            },
        ],
    };
    let s = serde_json::to_string(&out).unwrap();
    assert_eq!(
        s,
        r#"{"poses":[{"R":[[1.0,0.0,0.0],[0.0,1.0,0.0],[0.0,0.0,1.0]],"t":[1.0,2.0,3.5]},{"error":"case 1: bad"}]}"#
    );
    let back: PosesFile = serde_json::from_str(&s).unwrap();
    assert_eq!(back, out);
}

#[test]
fn malformed_file_fails_as_a_whole() {
    assert!(
        serde_json::from_str::<CasesFile>(r#"{"cases": [{"lines": [], "scores": []}]}"#).is_err()
    );
    assert!(serde_json::from_str::<CasesFile>(r#"{"case": []}"#).is_err());
    assert!(serde_json::from_str::<CasesFile>("not json").is_err());
}

/// Lines kilometres away, and normalisations that mirror or blow up the lines, are errors, not
/// poses: the range limit (`MAX_RANGE_MM`) and the normalisation's bounds.
#[test]
fn out_of_range_lines_and_bad_normalisations_are_refused() {
    let text = r#"{"cases": [
 {"lines": [[300,200,1000,-300,200,1000],[-300,200,1000,-300,-200,1000],[-300,-200,1000,300,-200,1000],[300,-200,1000,300,200,1000000]],
  "scores": [0.9,0.8,0.7,0.6], "bin_height": 200},
 {"lines": [[3,2,0,-3,2,0],[-3,2,0,-3,-2,0],[-3,-2,0,3,-2,0],[3,-2,0,3,2,0]],
  "scores": [0.9,0.8,0.7,0.6], "bin_height": 200, "normalized": {"means": [0,0,1000], "stds": [-100,100,1]}},
 {"lines": [[3,2,0,-3,2,0],[-3,2,0,-3,-2,0],[-3,-2,0,3,-2,0],[3,-2,0,3,2,0]],
  "scores": [0.9,0.8,0.7,0.6], "bin_height": 200, "normalized": {"means": [0,0,1000], "stds": [1e30,1e30,1e30]}}
]}"#;
    let cases: CasesFile = serde_json::from_str(text).unwrap();
    for solver in [Solver::Paper, Solver::Robust(RobustConfig::default())] {
        let out = solve_cases(&cases, &solver);
        let err = |k: usize| match &out.poses[k] {
            PoseEntry::Error { error } => error.clone(),
            PoseEntry::Pose { .. } => panic!("{solver:?}: case {k} should fail"),
        };
        assert!(err(0).contains("beyond the 100000 mm"), "{}", err(0));
        assert!(err(1).contains("stds must be in"), "{}", err(1));
        assert!(err(2).contains("stds must be in"), "{}", err(2));
    }
}
