//! `binpose-fuzz`: see the library's documentation (`cargo xtask fuzz` runs the same).

use std::process::ExitCode;

use clap::Parser;

/// Structured fuzzing of the binpose CLI: replays fixtures/fuzz/regressions, then mutates the
/// seeds of fixtures/fuzz/seeds for --seconds, each case in a child process with time and
/// memory limits. Exits 1 when any case failed (the cases are saved under target/fuzz).
#[derive(Parser)]
#[command(name = "binpose-fuzz", version, about, long_about)]
struct Cli {
    #[command(flatten)]
    args: binpose_fuzz::FuzzArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match binpose_fuzz::run(&cli.args) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("binpose-fuzz: {e:#}");
            ExitCode::FAILURE
        }
    }
}
