//! `binpose pose-from-lines`: the geometry on its own, from segments in a JSON file.

use std::path::PathBuf;

use anyhow::{Context, Result};
use binpose_geom::cases::{solve_cases, CasesFile, Solver};

use crate::io::write_atomic;

/// Which pose solver to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SolverArg {
    /// The paper's procedure, exactly as the reference computes it.
    Paper,
    /// Consensus plane + rectangle fit of the bin's size over all scored segments.
    Robust,
}

/// Arguments of `binpose pose-from-lines`.
///
/// Input: `{"cases": [{"lines": [[x1,y1,z1,x2,y2,z2], ...], "scores": [...], "bin_height": H,
/// "normalized": {"means": [..], "stds": [..]}}]}` (`normalized` optional: the lines are then
/// normalised network outputs, mapped back to mm as `line * std + mean`; `bin_length` /
/// `bin_width` optional, used by the robust solver). Output: `{"poses": [{"R": 3x3, "t": [3]} |
/// {"error": "..."}]}`, one entry per case, in order.
#[derive(clap::Args)]
pub struct PoseArgs {
    /// The cases (JSON).
    #[arg(long)]
    pub input: PathBuf,
    /// Where to write the poses (JSON).
    #[arg(long)]
    pub output: PathBuf,
    /// The pose solver.
    #[arg(long, value_enum, default_value_t = SolverArg::Paper)]
    pub solver: SolverArg,
}

/// Runs `binpose pose-from-lines`.
pub fn run(args: PoseArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.input)
        .with_context(|| format!("reading {}", args.input.display()))?;
    let cases: CasesFile = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: not a cases file of the form {{\"cases\": [{{\"lines\": [[x1,y1,z1,x2,y2,z2], ...], \"scores\": [...], \"bin_height\": H}}]}}",
            args.input.display()
        )
    })?;
    let solver = match args.solver {
        SolverArg::Paper => Solver::Paper,
        SolverArg::Robust => Solver::Robust(Default::default()),
    };
    let poses = solve_cases(&cases, &solver);
    let failed = poses
        .poses
        .iter()
        .filter(|p| matches!(p, binpose_geom::cases::PoseEntry::Error { .. }))
        .count();
    let json = serde_json::to_string_pretty(&poses)?;
    write_atomic(&args.output, json.as_bytes())?;
    note!(
        "binpose: {} case(s), {} solved, {} with errors -> {}",
        cases.cases.len(),
        cases.cases.len() - failed,
        failed,
        args.output.display()
    );
    Ok(())
}
