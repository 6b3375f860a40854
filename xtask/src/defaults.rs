//! The project's default synthetic dataset: where it lives and the recipe that makes it.
//!
//! `cargo xtask synth` with the README's arguments writes the full dataset (1,500 training
//! scans plus held-out scenes). `cargo xtask eval` and `cargo xtask train` need only the
//! held-out validation and test scenes (training streams fresh scenes); when the folder is
//! absent they write just those, with the same seed, so the scenes are the same ones.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use bin_synth::{write_dataset, DatasetSpec, SynthConfig};

/// The default dataset's folder, relative to the repository root (git-ignored).
pub const DEFAULT_DATASET_DIR: &str = "data/synth";
/// Validation scenes.
pub const VAL_SCENES: u32 = 5;
/// Test scenes.
pub const TEST_SCENES: u32 = 5;
/// Views per scene.
pub const VIEWS: u32 = 20;
/// Master seed (training stream, validation scenes).
pub const SEED: u64 = 0;
/// Seed of the test scenes: never used in development (the test split was regenerated with
/// it once every threshold had been tuned on the validation split; see docs/results.md).
pub const TEST_SEED: u64 = 20_261_217;
/// Scan size (the reference's working size).
pub const SIZE: (u32, u32) = (516, 386);

/// Writes the held-out scenes of the default dataset into `root` unless a `dataset.json` is
/// already there.
pub fn ensure_default_dataset(root: &Path) -> Result<()> {
    if root.join("dataset.json").is_file() {
        return Ok(());
    }
    eprintln!(
        "{} is absent: rendering the default held-out scenes ({VAL_SCENES} val + {TEST_SCENES} test scenes x {VIEWS} views, seed {SEED}, test seed {TEST_SEED})",
        root.display()
    );
    let spec = DatasetSpec {
        root: root.to_path_buf(),
        train_scenes: 0,
        val_scenes: VAL_SCENES,
        test_scenes: TEST_SCENES,
        views_per_scene: VIEWS,
        seed: SEED,
        test_seed: Some(TEST_SEED),
        config: SynthConfig::for_size(SIZE.0, SIZE.1),
        previews: false,
        exr_compression: bin_synth::dataset::DEFAULT_EXR_COMPRESSION,
    };
    let bar = binpose::progress::bar(
        u64::from((VAL_SCENES + TEST_SCENES) * VIEWS),
        "synth {bar:40} {pos}/{len} scans ({per_sec}, eta {eta})",
    );
    let start = Instant::now();
    let report = write_dataset(&spec, &|| bar.inc(1))
        .with_context(|| format!("writing the default dataset to {}", root.display()))?;
    bar.finish_and_clear();
    eprintln!(
        "wrote {} scans in {:.1} s",
        report.total_scans(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
