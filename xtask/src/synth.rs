//! `cargo xtask synth` (being written).

/// Arguments of `cargo xtask synth`.
#[derive(clap::Args)]
pub struct SynthArgs {}

/// Runs `cargo xtask synth`.
pub fn run(_args: SynthArgs) -> anyhow::Result<()> {
    anyhow::bail!("cargo xtask synth is not available yet")
}
