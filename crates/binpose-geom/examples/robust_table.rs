//! Prints the paper-vs-robust comparison table of docs/robust-solver.md.
//!
//! `cargo run --release -p binpose-geom --example robust_table [trials] [noise_mm]`
#![allow(clippy::unwrap_used, missing_docs)]

#[path = "../tests/common/mod.rs"]
mod common;

use binpose_geom::robust::{robust_pose_from_segments, robust_pose_with_dimensions};
use binpose_geom::{pose_from_segments, RobustConfig};
use common::*;
use rand::SeedableRng;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let trials: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let noise: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2.0);
    let cfg = RobustConfig::default();
    println!("{trials} trials per scenario, endpoint noise uniform +-{noise} mm per coordinate, seed 7\n");
    println!("| scenario | solver | mean e_TE (mm) | median e_TE (mm) | mean e_RE (deg) | median e_RE (deg) | within 1 cm & 1 deg | failures |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|");
    for sc in Scenario::ALL {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut paper, mut robust, mut estimated) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..trials {
            let t = make_trial(&mut rng, sc, noise);
            paper.push(
                pose_from_segments(&t.segments, &t.scores, t.dims.height_mm)
                    .ok()
                    .map(|p| pose_error(&p, &t.pose)),
            );
            robust.push(
                robust_pose_with_dimensions(&t.segments, &t.scores, &t.dims, &cfg)
                    .ok()
                    .map(|f| pose_error(&f.pose, &t.pose)),
            );
            estimated.push(
                robust_pose_from_segments(&t.segments, &t.scores, t.dims.height_mm, None, &cfg)
                    .ok()
                    .map(|f| pose_error(&f.pose, &t.pose)),
            );
        }
        for (name, e) in [
            ("paper", &paper),
            ("robust, size given", &robust),
            ("robust, size estimated", &estimated),
        ] {
            let s = tally(e);
            println!(
                "| {} | {name} | {:.2} | {:.2} | {:.3} | {:.3} | {:.1}% | {} |",
                sc.name(),
                s.mean_te_mm,
                s.median_te_mm,
                s.mean_re_deg,
                s.median_re_deg,
                100.0 * s.within_1cm_1deg,
                s.failures
            );
        }
    }
}
