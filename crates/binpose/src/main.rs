//! `binpose`: 6DoF pose of industrial bins from structured point clouds.
//!
//! Every command exits 0 on success; on bad input it prints one line on stderr naming the file
//! and what is wrong, and exits non-zero. Outputs are written to a temporary file first and
//! renamed into place, so a failed run never leaves a half-written file behind or destroys an
//! earlier one.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Writes a line to standard output and returns the write's error (a closed pipe, a full
/// device) instead of panicking as `println!` does.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
            .map_err(|e| anyhow::anyhow!("writing to standard output: {e}"))
    }};
}

/// Writes a line to standard error, ignoring a failed write (there is nowhere left to report
/// it) instead of panicking as `eprintln!` does.
macro_rules! note {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr().lock(), $($arg)*);
    }};
}

mod cmd;

use binpose::io;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Estimate the 6DoF pose of an industrial bin from a structured point cloud.
///
/// Scans are H x W images of camera-frame X, Y, Z in millimetres (x right, y down, z forward),
/// as OpenEXR (channels B,G,R or X,Y,Z, float or half) or PLY. A missing point is (0, 0, 0).
#[derive(Parser)]
#[command(name = "binpose", version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print a scan's size, valid and NaN/Inf point counts, and XYZ ranges and means.
    Info(cmd::info::InfoArgs),
    /// Convert a scan between EXR and PLY (by the output's extension).
    Convert(cmd::convert::ConvertArgs),
    /// Solve bin poses from 3D line segments given in a JSON file (the geometry interface).
    PoseFromLines(cmd::pose::PoseArgs),
    /// Run the network on a raw, already normalised input tensor (the network interface).
    DetectRaw(cmd::detect_raw::DetectRawArgs),
    /// Estimate the bin's pose in a scan (or a folder of scans) with a trained model.
    Predict(cmd::predict::PredictArgs),
}

fn main() -> ExitCode {
    linedet3d::parallel::configure_threads();
    // A bug must still end in one readable line, not a backtrace.
    std::panic::set_hook(Box::new(|info| {
        note!(
            "binpose: internal error: {}",
            bin_cloud::error::printable(&info.to_string().replace('\n', " "))
        );
    }));
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(a) => cmd::info::run(a),
        Command::Convert(a) => cmd::convert::run(a),
        Command::PoseFromLines(a) => cmd::pose::run(a),
        Command::DetectRaw(a) => cmd::detect_raw::run(a),
        Command::Predict(a) => cmd::predict::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One printable line, whatever a file put into the message.
            let msg = bin_cloud::error::printable(&format!("{e:#}").replace('\n', " "));
            note!("binpose: error: {msg}");
            ExitCode::FAILURE
        }
    }
}
