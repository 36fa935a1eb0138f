//! `dexdeform bench mpm` (being written; see the open issue).

/// Arguments of `dexdeform bench mpm`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object per case.
    #[arg(long)]
    pub json: bool,
}

/// Run the benchmark.
pub fn run(_a: Args) -> anyhow::Result<()> {
    anyhow::bail!("bench mpm is not built yet")
}
