//! `dexdeform`: the command-line front end of dexdeform-rs.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod cmd;
mod learn;
mod picture;
mod util;

/// DexDeform in Rust: differentiable soft-body physics, Shadow hands, demonstrations and scoring.
#[derive(Parser)]
#[command(name = "dexdeform", version, about, long_about = None)]
struct Cli {
    /// Worker threads for parallel kernels (default: all cores; 1 to 4 × the cores). Results do not
    /// depend on it.
    #[arg(long, global = true, value_parser = cmd::args::threads)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Sample a task's initial object particles and write them as a PLY point cloud.
    Sample(cmd::sample::Args),
    /// The main job: a scripted demonstration, the TrajOpt baseline and a refinement, scored.
    Pipeline(cmd::pipeline::Args),
    /// Scripted demonstrations of a task's variants (trajectory files, renders, scores).
    Demos(cmd::demos::Args),
    /// Optimise actions through the differentiable simulator toward a goal (baseline or refinement).
    Trajopt(cmd::trajopt::Args),
    /// Evaluation goals: final shapes of held-out demonstrations, optionally augmented.
    Goals(cmd::goals::Args),
    /// Evaluate a method (dexdeform, skill-only, nn-trajopt, trajopt, bc) on a task's held-out goals
    /// under the paper's protocol: normalized improvement, mean ± std (JSON + markdown).
    Eval(cmd::eval::Args),
    /// DexDeform's exploration (Algorithm 2): plan toward augmented goals, refine, keep what
    /// succeeds, fine-tune the skill model; resumable.
    Explore(cmd::explore::Args),
    /// Render a point cloud (PNG) or a trajectory (GIF + key frames) with the software renderer.
    Render(cmd::render::Args),
    /// Sinkhorn score (geomloss p=1, blur 1e-4) between two PLY point clouds.
    Emd(cmd::emd::Args),
    /// Benchmarks (`--json` prints one object per case).
    #[command(subcommand)]
    Bench(cmd::bench::Bench),
    /// Train the scene model, the scene VAE or the skill model into a run folder.
    #[command(subcommand)]
    Train(cmd::train::Stage),
    /// Plan in skill space with a trained run and write the decoded actions (`.npz`).
    Plan(cmd::plan::Args),
    /// Roll out a trained BC policy (`train bc`) toward goal clouds and score it.
    BcRollout(cmd::bc::Args),
    /// The paper's Table 1 with our evaluations beside it (markdown, JSON, a bar chart per task).
    Table(cmd::table::Args),
    /// Shadow hands: inspect kinematics and colliders (`hand pose`).
    #[command(subcommand)]
    Hand(cmd::hand::Hand),
    /// Retarget human hand keypoints (JSON lines) to a task's action trajectory (.npz).
    Retarget(cmd::retarget::Args),
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global()?;
    }
    dispatch(cli.command)
}

/// Run one `dexdeform` command line (the arguments after the program's name) in this process, as the
/// shell would run it; `pipeline` runs its steps this way.
pub(crate) fn run_command_line(args: &[String]) -> Result<()> {
    let cli = Cli::try_parse_from(std::iter::once("dexdeform".to_string()).chain(args.iter().cloned()))?;
    dispatch(cli.command)
}

fn dispatch(command: Command) -> Result<()> {
    match command {
        Command::Sample(a) => cmd::sample::run(a),
        Command::Pipeline(a) => cmd::pipeline::run(a),
        Command::Demos(a) => cmd::demos::run(a),
        Command::Trajopt(a) => cmd::trajopt::run(a),
        Command::Goals(a) => cmd::goals::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Explore(a) => cmd::explore::run(a),
        Command::Render(a) => cmd::render::run(a),
        Command::Emd(a) => cmd::emd::run(a),
        Command::Bench(b) => cmd::bench::run(b),
        Command::Train(s) => cmd::train::run(s),
        Command::Plan(a) => cmd::plan::run(a),
        Command::BcRollout(a) => cmd::bc::run(a),
        Command::Table(a) => cmd::table::run(a),
        Command::Hand(h) => cmd::hand::run(h),
        Command::Retarget(a) => cmd::retarget::run(a),
    }
}
