//! Agreement with the reference implementation's own pose code on the committed cases
//! (fixtures/geom, produced by fixtures/geom/make_reference_cases.py).

use binpose_geom::cases::{solve_case, solve_cases, CasesFile, PoseEntry, PosesFile, Solver};

const CASES: &str = include_str!("../../../fixtures/geom/reference_cases.json");
const POSES: &str = include_str!("../../../fixtures/geom/reference_poses.json");

/// Rotation entries must agree to this.
const ROTATION_TOL: f64 = 1e-6;
/// Translations must agree to this (mm).
const TRANSLATION_TOL_MM: f64 = 1e-3;

#[test]
fn paper_solver_matches_the_reference() {
    let cases: CasesFile = serde_json::from_str(CASES).unwrap();
    let expected: PosesFile = serde_json::from_str(POSES).unwrap();
    assert_eq!(cases.cases.len(), expected.poses.len());
    assert!(cases.cases.len() >= 200, "{} cases", cases.cases.len());
    let got = solve_cases(&cases, &Solver::Paper);
    let (mut max_r, mut max_t, mut compared, mut errors) = (0.0f64, 0.0f64, 0, 0);
    for (i, (g, e)) in got.poses.iter().zip(&expected.poses).enumerate() {
        match (g, e) {
            (
                PoseEntry::Pose {
                    rotation_rows: rg,
                    translation_mm: tg,
                },
                PoseEntry::Pose {
                    rotation_rows: re,
                    translation_mm: te,
                },
            ) => {
                for r in 0..3 {
                    for c in 0..3 {
                        max_r = max_r.max((rg[r][c] - re[r][c]).abs());
                    }
                    max_t = max_t.max((tg[r] - te[r]).abs());
                }
                let dr = (0..3)
                    .flat_map(|r| (0..3).map(move |c| (r, c)))
                    .map(|(r, c)| (rg[r][c] - re[r][c]).abs())
                    .fold(0.0, f64::max);
                if dr > ROTATION_TOL {
                    println!("case {i}: rotation entries differ by {dr}");
                }
                compared += 1;
            }
            (PoseEntry::Error { .. }, PoseEntry::Error { .. }) => errors += 1,
            (PoseEntry::Pose { rotation_rows, .. }, PoseEntry::Error { error }) => {
                // The reference needs 4 segments; 2 or 3 are an extension here.
                let n = cases.cases[i].lines.len();
                assert!(
                    (2..4).contains(&n),
                    "case {i}: reference failed ({error}) but we solved it"
                );
                let p = binpose_geom::Pose::from_rotation_rows(*rotation_rows, [0.0; 3]);
                assert!(p.is_ok(), "case {i}: not a rotation");
            }
            (PoseEntry::Error { error }, PoseEntry::Pose { .. }) => {
                panic!("case {i}: we failed ({error}) where the reference solved it")
            }
        }
    }
    println!("compared {compared} poses, {errors} shared errors: max |dR| = {max_r:e}, max |dt| = {max_t:e} mm");
    assert!(compared >= 190, "only {compared} cases compared");
    assert!(
        max_r < ROTATION_TOL,
        "max rotation entry difference {max_r:e}"
    );
    assert!(
        max_t < TRANSLATION_TOL_MM,
        "max translation difference {max_t:e} mm"
    );
}

#[test]
fn robust_solver_is_close_on_the_reference_cases() {
    // The reference cases hold duplicates, bottom edges and random distractors; the robust
    // solver, given the bin size, should land near the truth the cases were built from, which
    // the paper's pose approximates on the clean and noisy kinds.
    let cases: CasesFile = serde_json::from_str(CASES).unwrap();
    let kinds: serde_json::Value = serde_json::from_str(CASES).unwrap();
    let expected: PosesFile = serde_json::from_str(POSES).unwrap();
    let solver = Solver::Robust(Default::default());
    let mut checked = 0;
    for (i, case) in cases.cases.iter().enumerate() {
        let kind = kinds["cases"][i]["kind"].as_str().unwrap_or("");
        if kind != "clean" {
            continue;
        }
        let PoseEntry::Pose {
            translation_mm: te, ..
        } = &expected.poses[i]
        else {
            continue;
        };
        let got = solve_case(case, &solver).unwrap();
        let d = (got.translation_mm - nalgebra::Vector3::from(*te)).norm();
        assert!(
            d < 1e-6,
            "case {i}: robust differs by {d} mm on a clean case"
        );
        checked += 1;
    }
    assert!(checked >= 10, "{checked}");
}
