//! `dexdeform bench …`: benchmarks that print one JSON object per measured case (`--json`).

pub mod emd;
pub mod env;
pub mod learn;
pub mod mpm;
pub mod plan;

/// Which benchmark to run.
#[derive(clap::Subcommand)]
pub enum Bench {
    /// MLS-MPM forward and backward time per substep on the task scenes.
    Mpm(mpm::Args),
    /// Sinkhorn divergence between point clouds of several sizes.
    Emd(emd::Args),
    /// Environment steps per second of a task scene (full and reduced), natively.
    Env(env::Args),
    /// One training step of each learning model at its default size, single-threaded.
    Learn(learn::Args),
    /// One closed-loop plan of a task's horizon, and one planner iteration split into its parts.
    Plan(plan::Args),
}

/// Run the chosen benchmark.
pub fn run(b: Bench) -> anyhow::Result<()> {
    match b {
        Bench::Mpm(a) => mpm::run(a),
        Bench::Emd(a) => emd::run(a),
        Bench::Learn(a) => learn::run(a),
        Bench::Env(a) => env::run(a),
        Bench::Plan(a) => plan::run(a),
    }
}
