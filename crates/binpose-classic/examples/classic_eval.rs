//! The classical baseline on a dataset split, alone and with refinement on top.
//!
//! `cargo run --release -p binpose-classic --example classic_eval -- DATASET_JSON LINES_DIR
//! [SPLIT]` (defaults: data/synth/dataset.json data/synth/lines test).

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use bin_cloud::dataset::Split;
use bin_cloud::Dataset;
use binpose_classic::{classic_pose, ClassicConfig};
use binpose_geom::refine::{refine_pose, RefineConfig};
use binpose_geom::{BinDimensions, Pose};

struct Stats {
    te: Vec<f64>,
    re: Vec<f64>,
    failed: usize,
    time_s: f64,
}

impl Stats {
    fn new() -> Self {
        Self {
            te: vec![],
            re: vec![],
            failed: 0,
            time_s: 0.0,
        }
    }

    fn report(&self, name: &str, n: usize) {
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let median = |v: &[f64]| {
            let mut w = v.to_vec();
            w.sort_by(f64::total_cmp);
            w.get(w.len() / 2).copied().unwrap_or(f64::NAN)
        };
        let under = |a: f64, b: f64| {
            self.te
                .iter()
                .zip(&self.re)
                .filter(|(t, r)| **t < a && **r < b)
                .count() as f64
                / n.max(1) as f64
        };
        println!(
            "# {name}: solved {}/{n}; mean e_TE {:.3} cm median {:.3}; mean e_RE {:.3} deg median {:.3}; \
             <(1cm,1deg) {:.3} of all; <(0.5cm,0.5deg) {:.3}; <(2cm,2deg) {:.3}; {:.1} ms/scan",
            self.te.len(),
            mean(&self.te),
            median(&self.te),
            mean(&self.re),
            median(&self.re),
            under(1.0, 1.0),
            under(0.5, 0.5),
            under(2.0, 2.0),
            self.time_s / n.max(1) as f64 * 1e3
        );
    }
}

fn errors(gt: &Pose, p: &Pose) -> Result<(f64, f64)> {
    let e = pose_metrics::pose_errors(
        gt.rotation.matrix(),
        &gt.translation_mm,
        p.rotation.matrix(),
        &p.translation_mm,
    )?;
    Ok((e.e_te_cm, e.e_re_deg))
}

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
    let ds = Dataset::open(Path::new(json), Path::new(lines))?;
    let (ccfg, rcfg) = (ClassicConfig::default(), RefineConfig::default());
    let (mut classic, mut refined) = (Stats::new(), Stats::new());
    let n = ds.len(split);
    println!("scan,classic_e_te_cm,classic_e_re_deg,refined_e_te_cm,refined_e_re_deg,classic_ms,refine_ms,note");
    for i in 0..n {
        let s = ds.load(split, i)?;
        let gt = Pose::from_matrix4_row_major(&s.transform_bin_to_camera)?;
        let d = &s.info.bin_dimensions;
        let bin = BinDimensions::new(d.length_mm(), d.width_mm(), s.bin_height_mm)?;
        let t0 = Instant::now();
        let fit = classic_pose(
            s.cloud.points(),
            s.cloud.width(),
            s.cloud.height(),
            &bin,
            &ccfg,
        );
        let dt = t0.elapsed().as_secs_f64();
        classic.time_s += dt;
        let fit = match fit {
            Ok(f) => f,
            Err(e) => {
                classic.failed += 1;
                refined.failed += 1;
                println!("{i},,,,,{:.1},,{e}", dt * 1e3);
                continue;
            }
        };
        let (te, re) = errors(&gt, &fit.pose)?;
        classic.te.push(te);
        classic.re.push(re);
        let t1 = Instant::now();
        let r = refine_pose(s.cloud.points(), &fit.pose, &bin, &rcfg);
        let dt_r = t1.elapsed().as_secs_f64();
        refined.time_s += dt + dt_r;
        let pose = r.as_ref().map(|r| r.pose).unwrap_or(fit.pose);
        let (te_r, re_r) = errors(&gt, &pose)?;
        refined.te.push(te_r);
        refined.re.push(re_r);
        println!(
            "{i},{te:.4},{re:.4},{te_r:.4},{re_r:.4},{:.1},{:.1},{}",
            dt * 1e3,
            dt_r * 1e3,
            match &r {
                Ok(r) if r.improved => "refined".to_string(),
                Ok(_) => "kept".to_string(),
                Err(e) => e.to_string(),
            }
        );
    }
    classic.report("classic", n);
    refined.report("classic + refine", n);
    Ok(())
}
