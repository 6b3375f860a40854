//! Refinement on a dataset split: start from the ground truth perturbed by random errors of a
//! given size, refine against the scan's points, report e_TE / e_RE and the time per scan.
//!
//! `cargo run --release -p binpose-classic --example refine_eval -- DATASET_JSON LINES_DIR
//! [SPLIT] [T_MM] [R_DEG] [SEED]` (defaults: test, 50, 12, 0).

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use bin_cloud::dataset::Split;
use bin_cloud::Dataset;
use binpose_geom::refine::{refine_pose, RefineConfig};
use binpose_geom::{BinDimensions, Pose};
use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let json = args
        .get(1)
        .map_or("data/synth/dataset.json", |s| s.as_str());
    let lines = args.get(2).map_or("data/synth/lines", |s| s.as_str());
    let split = match args.get(3).map(|s| s.as_str()) {
        Some("train") => Split::Train,
        Some("val") => Split::Val,
        _ => Split::Test,
    };
    let t_mm: f64 = args.get(4).map_or(Ok(50.0), |s| s.parse())?;
    let r_deg: f64 = args.get(5).map_or(Ok(12.0), |s| s.parse())?;
    let seed: u64 = args.get(6).map_or(Ok(0), |s| s.parse())?;
    let ds = Dataset::open(Path::new(json), Path::new(lines))?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let cfg = RefineConfig::default();
    let (mut te, mut re, mut te0, mut re0) = (vec![], vec![], vec![], vec![]);
    let (mut time_s, mut improved, mut failed) = (0.0, 0usize, 0usize);
    println!("scan,e_te_start_cm,e_re_start_deg,e_te_cm,e_re_deg,improved,score,ms");
    let only: Option<usize> = args.get(7).map(|s| s.parse()).transpose()?;
    for i in 0..ds.len(split) {
        if only.is_some_and(|k| k != i) {
            continue;
        }
        let s = ds.load(split, i)?;
        let gt = Pose::from_matrix4_row_major(&s.transform_bin_to_camera)
            .with_context(|| format!("scan {i}: ground truth"))?;
        let d = &s.info.bin_dimensions;
        let bin = BinDimensions::new(d.length_mm(), d.width_mm(), s.bin_height_mm)?;
        // Random error of exactly t_mm and r_deg in random directions.
        let mut unit = || {
            Vector3::new(
                rng.random::<f64>() - 0.5,
                rng.random::<f64>() - 0.5,
                rng.random::<f64>() - 0.5,
            )
            .normalize()
        };
        let (axis, dir) = (unit(), unit());
        let start = Pose::new(
            gt.rotation * Rotation3::new(axis * r_deg.to_radians()),
            gt.translation_mm + dir * t_mm,
        );
        let t0 = Instant::now();
        let out = refine_pose(s.cloud.points(), &start, &bin, &cfg);
        let dt = t0.elapsed().as_secs_f64();
        time_s += dt;
        let pose = match &out {
            Ok(r) => {
                improved += usize::from(r.improved);
                r.pose
            }
            Err(e) => {
                eprintln!("scan {i}: {e}");
                failed += 1;
                start
            }
        };
        let e = pose_metrics::pose_errors(
            gt.rotation.matrix(),
            &gt.translation_mm,
            pose.rotation.matrix(),
            &pose.translation_mm,
        )?;
        let e0 = pose_metrics::pose_errors(
            gt.rotation.matrix(),
            &gt.translation_mm,
            start.rotation.matrix(),
            &start.translation_mm,
        )?;
        println!(
            "{i},{:.3},{:.3},{:.4},{:.4},{},{:.3},{:.1}",
            e0.e_te_cm,
            e0.e_re_deg,
            e.e_te_cm,
            e.e_re_deg,
            out.as_ref().map(|r| r.improved).unwrap_or(false),
            out.as_ref().map(|r| r.fit.score).unwrap_or(0.0),
            dt * 1e3
        );
        if std::env::var_os("REFINE_EVAL_BIN_FRAME").is_some() {
            let d = gt.rotation.inverse() * (pose.translation_mm - gt.translation_mm);
            eprintln!(
                "scan {i}: translation error in the bin frame {:.2?} mm",
                d.as_slice()
            );
        }
        te.push(e.e_te_cm);
        re.push(e.e_re_deg);
        te0.push(e0.e_te_cm);
        re0.push(e0.e_re_deg);
    }
    let n = te.len().max(1) as f64;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let median = |v: &[f64]| {
        let mut w = v.to_vec();
        w.sort_by(f64::total_cmp);
        w.get(w.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let under = |a: f64, b: f64| {
        te.iter()
            .zip(&re)
            .filter(|(t, r)| **t < a && **r < b)
            .count() as f64
            / n
    };
    println!(
        "# split {} scans {} start {t_mm} mm / {r_deg} deg seed {seed}",
        split.name(),
        te.len()
    );
    println!(
        "# start: mean e_TE {:.3} cm, mean e_RE {:.3} deg",
        mean(&te0),
        mean(&re0)
    );
    println!(
        "# refined: mean e_TE {:.3} cm median {:.3} cm; mean e_RE {:.3} deg median {:.3} deg",
        mean(&te),
        median(&te),
        mean(&re),
        median(&re)
    );
    println!(
        "# under (1 cm, 1 deg): {:.3}; under (0.5 cm, 0.5 deg): {:.3}; under (2 cm, 2 deg): {:.3}",
        under(1.0, 1.0),
        under(0.5, 0.5),
        under(2.0, 2.0)
    );
    println!(
        "# improved {improved}, errors {failed}, mean time {:.1} ms per scan",
        time_s / n * 1e3
    );
    Ok(())
}
