//! The classical baseline and refinement on a few rendered synthetic scans.
#![allow(clippy::unwrap_used)]

use bin_synth::{render_view, sample_scene, PixelGrid, SynthConfig};
use binpose_classic::{classic_pose, ClassicConfig, ClassicError};
use binpose_geom::refine::{refine_pose, RefineConfig};
use binpose_geom::{BinDimensions, Pose};

fn scans(n: usize) -> Vec<bin_synth::SynthSample> {
    let cfg = SynthConfig::default();
    let grid = PixelGrid::full(&cfg.intrinsics);
    let mut out = Vec::new();
    let mut seed = 100;
    while out.len() < n {
        let scene = sample_scene(&cfg, seed, 20, None);
        if let Some(s) = render_view(&scene, &cfg, &grid, seed * 31 + 1, false).unwrap() {
            out.push(s);
        }
        seed += 1;
    }
    out
}

fn errors(gt: &Pose, p: &Pose) -> (f64, f64) {
    let e = pose_metrics::pose_errors(
        gt.rotation.matrix(),
        &gt.translation_mm,
        p.rotation.matrix(),
        &p.translation_mm,
    )
    .unwrap();
    (e.e_te_cm, e.e_re_deg)
}

#[test]
fn classic_then_refine_on_rendered_scans() {
    let samples = scans(4);
    let (mut solved, mut good) = (0, 0);
    for s in &samples {
        let gt = Pose::from_matrix4_row_major(&s.truth.transform_bin_to_camera).unwrap();
        let [l, w, _] = s.truth.bin_dims_mm;
        let bin = BinDimensions::new(l, w, s.truth.bin_height_mm).unwrap();
        let Ok(fit) = classic_pose(
            s.cloud.points(),
            s.cloud.width(),
            s.cloud.height(),
            &bin,
            &ClassicConfig::default(),
        ) else {
            continue;
        };
        solved += 1;
        let (te, re) = errors(&gt, &fit.pose);
        // The classical pose is coarse but in the refinement's basin.
        assert!(te < 8.0 && re < 15.0, "classic {te} cm {re} deg");
        let r = refine_pose(s.cloud.points(), &fit.pose, &bin, &RefineConfig::default()).unwrap();
        let (te_r, re_r) = errors(&gt, &r.pose);
        eprintln!("{l:.1} x {w:.1}: classic {te:.3} cm {re:.3} deg -> refined {te_r:.3} cm {re_r:.3} deg, hyp {} score {:.3} start {:.3}", r.hypothesis, r.fit.score, r.start_fit.score);
        if te_r < 0.5 && re_r < 0.5 {
            good += 1;
        }
    }
    assert!(solved >= 3, "classic solved {solved} of 4");
    assert!(
        good >= 3,
        "refined to < 0.5 cm / 0.5 deg: {good} of {solved}"
    );
}

#[test]
fn classic_rejects_bad_inputs() {
    let bin = BinDimensions::new(600.0, 400.0, 200.0).unwrap();
    let cfg = ClassicConfig::default();
    assert!(matches!(
        classic_pose(&[[0.0; 3]; 10], 4, 4, &bin, &cfg),
        Err(ClassicError::GridMismatch { .. })
    ));
    assert!(matches!(
        classic_pose(&[[0.0; 3]; 16], 4, 4, &bin, &cfg),
        Err(ClassicError::TooFewPoints { .. })
    ));
    // A flat floor and nothing else: no rim.
    let floor: Vec<[f32; 3]> = (0..100 * 100)
        .map(|i| {
            [
                (i % 100) as f32 * 10.0 - 500.0,
                (i / 100) as f32 * 10.0 - 500.0,
                1500.0,
            ]
        })
        .collect();
    assert!(matches!(
        classic_pose(&floor, 100, 100, &bin, &cfg),
        Err(ClassicError::NoRim { .. })
    ));
}
