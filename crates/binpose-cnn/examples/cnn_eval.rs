//! Evaluates a CNN bundle on a dataset split: mean/median e_TE (cm) and symmetric e_RE (deg),
//! threshold fractions and the inference time per scan (load and resize included, EXR read
//! excluded).
//!
//! ```text
//! RAYON_NUM_THREADS=1 cargo run --release -p binpose-cnn --example cnn_eval -- \
//!     [MODEL_DIR] [DATASET_JSON LINES_DIR] [SPLIT] [LIMIT]
//! ```
//! Defaults: the shipped model, `data/synth/dataset.json` with `data/synth/lines`, `test`,
//! 100 scans.

#![allow(clippy::unwrap_used, missing_docs)]

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use bin_cloud::{Dataset, Split};
use binpose_cnn::{default_model_dir, CnnEstimator};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let model = args
        .first()
        .map(PathBuf::from)
        .unwrap_or_else(default_model_dir);
    let json = args
        .get(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("data/synth/dataset.json"));
    let lines = args
        .get(2)
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("data/synth/lines"));
    let split = match args.get(3).map(String::as_str).unwrap_or("test") {
        "train" => Split::Train,
        "val" => Split::Val,
        _ => Split::Test,
    };
    let limit: usize = args.get(4).map_or(Ok(100), |s| s.parse())?;

    let est = CnnEstimator::load(&model).with_context(|| format!("loading {}", model.display()))?;
    let ds = Dataset::open(&json, &lines)?;
    let n = ds.len(split).min(limit);
    let (mut te, mut re, mut ms, mut failures) = (Vec::new(), Vec::new(), Vec::new(), 0usize);
    for i in 0..n {
        let s = ds.load(split, i)?;
        let m = s.transform_bin_to_camera;
        let r_gt = nalgebra::Matrix3::from_fn(|r, c| m[r][c]);
        let t_gt = nalgebra::Vector3::new(m[0][3], m[1][3], m[2][3]);
        let start = Instant::now();
        let pose = est.estimate(&s.cloud);
        ms.push(start.elapsed().as_secs_f64() * 1e3);
        match pose {
            Ok(p) => {
                let e = pose_metrics::pose_errors(
                    &r_gt,
                    &t_gt,
                    p.rotation.matrix(),
                    &p.translation_mm,
                )?;
                te.push(e.e_te_cm);
                re.push(e.e_re_deg);
            }
            Err(e) => {
                eprintln!("scan {i}: {e}");
                failures += 1;
            }
        }
    }
    let stats = |v: &[f64]| pose_metrics::Stats::of(v).unwrap();
    let (t, r, m) = (stats(&te), stats(&re), stats(&ms));
    let within = |cm: f64, deg: f64| {
        te.iter()
            .zip(&re)
            .filter(|(a, b)| **a <= cm && **b <= deg)
            .count() as f64
            / n as f64
    };
    println!(
        "model {} on {} {} ({n} scans, {failures} failures)",
        model.display(),
        json.display(),
        split.name()
    );
    println!("e_TE cm : mean {:.3}  median {:.3}", t.mean, t.median);
    println!("e_RE deg: mean {:.3}  median {:.3}", r.mean, r.median);
    println!(
        "within 1 cm & 1 deg {:.0}%, 2 cm & 2 deg {:.0}%, 5 cm & 5 deg {:.0}%, 10 cm & 10 deg {:.0}%",
        100.0 * within(1.0, 1.0),
        100.0 * within(2.0, 2.0),
        100.0 * within(5.0, 5.0),
        100.0 * within(10.0, 10.0)
    );
    println!(
        "inference ms/scan: mean {:.2}  median {:.2}",
        m.mean, m.median
    );
    if let Some(s) = est.training_seconds() {
        println!("training time {:.1} min", s / 60.0);
    }
    Ok(())
}
