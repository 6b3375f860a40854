//! `cargo xtask split`: re-split a `dataset.json` by scene into train/val/test.
//!
//! Every entry of the input (either layout; the old list layout's positional split is
//! discarded) is regrouped by scene (`dir`); the scenes are shuffled with the seed and dealt to
//! test, val and train, so no scene is in two splits. Entries keep every key they had.

use std::path::PathBuf;

use anyhow::{bail, Context};
use bin_cloud::dataset::{
    read_dataset_json, scenes, shared_scenes, split_by_scene, write_dataset_json, DatasetFile,
    SceneSplit,
};

/// Arguments of `cargo xtask split`.
#[derive(clap::Args)]
pub struct SplitArgs {
    /// dataset.json to read (current or old list layout).
    #[arg(long)]
    pub input: PathBuf,
    /// dataset.json to write (current layout). Scan paths are relative to the dataset root, so
    /// write it beside the input for the result to load.
    #[arg(long)]
    pub output: PathBuf,
    /// Number of scenes for the test split.
    #[arg(long, default_value_t = 1)]
    pub test_scenes: usize,
    /// Number of scenes for the val split.
    #[arg(long, default_value_t = 1)]
    pub val_scenes: usize,
    /// Seed of the scene shuffle (same seed, same split).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Runs `cargo xtask split`.
pub fn run(args: SplitArgs) -> anyhow::Result<()> {
    let file = read_dataset_json(&args.input)
        .with_context(|| format!("reading {}", args.input.display()))?;
    let entries = match file {
        DatasetFile::Splits(s) => s.train.into_iter().chain(s.val).chain(s.test).collect(),
        DatasetFile::List(list) => list,
    };
    let total = entries.len();
    let split = SceneSplit {
        test_scenes: args.test_scenes,
        val_scenes: args.val_scenes,
        seed: args.seed,
    };
    let out = split_by_scene(entries, split)
        .with_context(|| format!("splitting {} by scene", args.input.display()))?;
    let shared = shared_scenes(&out);
    if !shared.is_empty() {
        bail!("internal error: scenes in two splits: {shared:?}");
    }
    if args.output.exists() && args.output.canonicalize().ok() == args.input.canonicalize().ok() {
        bail!(
            "refusing to overwrite the input {}; write the split to another file",
            args.input.display()
        );
    }
    write_dataset_json(&args.output, &out)
        .with_context(|| format!("writing {}", args.output.display()))?;
    for (name, list) in out.splits() {
        println!(
            "{name:>5}: {:>6} scans, scenes: {}",
            list.len(),
            scenes(list).join(", ")
        );
    }
    println!(
        "{total} scans split by scene (seed {}) into {}",
        args.seed,
        args.output.display()
    );
    Ok(())
}
