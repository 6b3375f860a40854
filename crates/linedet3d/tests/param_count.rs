//! Trainable-parameter counts of the presets (documented in docs/presets.md).
#![allow(clippy::unwrap_used, missing_docs)]

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use linedet3d::{param_groups, Detector, DropoutRng, LetrConfig};

fn count(cfg: &LetrConfig, stage: u8) -> usize {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let _ = Detector::new(cfg, stage, &DropoutRng::new(0), vb).unwrap();
    let n = param_groups(&vm, cfg, stage).unwrap().num_params();
    println!("stage {stage} {}: {n} trainable", cfg.backbone);
    n
}

#[test]
fn cpu_preset_is_small_and_paper_preset_is_detr_sized() {
    let cpu = count(&LetrConfig::cpu(), 1);
    assert!((300_000..600_000).contains(&cpu), "{cpu}");
    let paper = count(&LetrConfig::paper(), 1);
    // DETR-R50 is 41.3 M parameters with 100 queries and 92 classes; ours has 4 queries and
    // 2 classes, and the frozen stem + layer1 (0.2 M) are not counted.
    assert!((38_000_000..45_000_000).contains(&paper), "{paper}");
}
