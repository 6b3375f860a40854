//! Project automation for binpose: synthetic data, dataset splits by scene, the staged training
//! schedule and evaluation. Run it as `cargo xtask <command>`; every command has `--help`.
//!
//! This binary only wires the library crates together; the algorithms live in `crates/`.

use clap::{Parser, Subcommand};

mod bench_device;
mod bench_torch;
mod check_cuda;
mod compare;
mod defaults;
mod eval;
mod methods;
mod split;
mod synth;
mod train;
mod train_cnn;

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
    /// Train the detector with the paper's staged schedule (CPU or paper preset).
    Train(train::TrainArgs),
    /// Evaluate a model on a dataset split (both pose solvers, report, CSV, pictures).
    Eval(eval::EvalArgs),
    /// Every method (LeTR 3D with each solver, the CNN and classical baselines) on one split:
    /// writes docs/results.md.
    Compare(compare::CompareArgs),
    /// Time candle against PyTorch on the same network (benches/torch/letr_bench.py), interleaved.
    BenchTorch(bench_torch::BenchTorchArgs),
    /// Fuzz the binpose CLI: replay fixtures/fuzz/regressions, then mutate the seeds of
    /// fixtures/fuzz/seeds for --seconds (each case a child process with time and memory
    /// limits); exits 1 on any failure, saved under target/fuzz.
    Fuzz(binpose_fuzz::FuzzArgs),
    /// Time inference and training steps of a preset's network on one device (cpu, cuda),
    /// with peak memory, as docs/gpu.md reports them.
    BenchDevice(bench_device::BenchDeviceArgs),
    /// Build binpose and xtask with `--features cuda` here, without a GPU or a system CUDA
    /// toolkit (NVIDIA's PyPI wheels into target/cuda-venv), and run the device-generic op
    /// tests in that build (docs/gpu.md).
    CheckCuda(check_cuda::CheckCudaArgs),
    /// Record a bundle's architecture (the card's fields the weights' shapes do not show, such
    /// as nheads) in its weights' metadata, for bundles made before `train` recorded it.
    StampModel {
        /// The model bundle folder (model.json + model.safetensors).
        bundle: std::path::PathBuf,
    },
}

/// The repository root (xtask lives in `ROOT/xtask`).
pub(crate) fn repo_root() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(std::path::Path::to_path_buf)
        .unwrap_or_else(|| std::path::PathBuf::from("."))
}

fn main() -> anyhow::Result<()> {
    linedet3d::parallel::configure_threads();
    let cli = Cli::parse();
    match cli.command {
        Command::Synth(args) => synth::run(args),
        Command::Split(args) => split::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Train(args) => train::run(args),
        Command::Compare(args) => compare::run(args),
        Command::BenchTorch(args) => bench_torch::run(args),
        Command::CheckCuda(args) => check_cuda::run_check(args),
        Command::BenchDevice(args) => bench_device::run(args),
        Command::Fuzz(args) => binpose_fuzz::run(&args).map(|_| ()),
        Command::StampModel { bundle } => {
            let paths = binpose::model::BundlePaths::resolve(&bundle)?;
            let card = binpose::model::ModelCard::read(&paths.card)?;
            binpose::model::stamp_weights(&paths.weights, &card.config)?;
            println!("{}: architecture recorded", paths.weights.display());
            Ok(())
        }
    }
}
