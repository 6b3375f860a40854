//! `cargo xtask split` (being written).

/// Arguments of `cargo xtask split`.
#[derive(clap::Args)]
pub struct SplitArgs {}

/// Runs `cargo xtask split`.
pub fn run(_args: SplitArgs) -> anyhow::Result<()> {
    anyhow::bail!("cargo xtask split is not available yet")
}
