//! Project automation for binpose: synthetic data, dataset splits by scene, the staged training
//! schedule and evaluation. Run it as `cargo xtask <command>`; every command has `--help`.
//!
//! This binary only wires the library crates together; the algorithms live in `crates/`.

use clap::{Parser, Subcommand};

mod split;
mod synth;

/// binpose project tasks.
#[derive(Parser)]
#[command(name = "cargo xtask", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render a synthetic dataset in the published layout (bin-synth).
    Synth(synth::SynthArgs),
    /// Re-split a dataset.json by scene into train/val/test.
    Split(split::SplitArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Synth(args) => synth::run(args),
        Command::Split(args) => split::run(args),
    }
}
