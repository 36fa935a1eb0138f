//! `dexdeform pipeline`: the main job on the embedded default configuration — a scripted
//! demonstration of the default task with renders and its score against the intended shape, then
//! the TrajOpt baseline from zero actions and DexDeform's refinement of the demonstration through
//! the differentiable simulator toward that shape, each scored the same way.

use std::path::PathBuf;

use anyhow::{Context, Result};
use dexdeform_core::io::ply;

use super::{demos, trajopt};

/// Arguments of `dexdeform pipeline`.
#[derive(clap::Args)]
pub struct Args {
    /// Output folder (a `pipeline/` folder is made inside).
    #[arg(long, default_value = "out")]
    pub out: PathBuf,
    /// Task.
    #[arg(long, default_value = "folding")]
    pub task: String,
    /// Variant.
    #[arg(long, default_value = "front")]
    pub variant: String,
    /// Particles per object of the demonstration (default: the task's).
    #[arg(long)]
    pub particles: Option<usize>,
    /// Particles per object for the optimisations (gradients through 250 steps cost time).
    #[arg(long, default_value_t = 2000)]
    pub opt_particles: usize,
    /// Adam iterations of the refinement.
    #[arg(long, default_value_t = 3)]
    pub iterations: usize,
    /// Adam iterations of the TrajOpt baseline (as `scripts/eval-trajopt.sh` runs it).
    #[arg(long, default_value_t = 20)]
    pub baseline_iterations: usize,
    /// Particles per object of the TrajOpt baseline's scene.
    #[arg(long, default_value_t = 500)]
    pub baseline_particles: usize,
    /// Environment steps the TrajOpt baseline optimises from zero actions.
    #[arg(long, default_value_t = 80)]
    pub baseline_steps: usize,
}

/// Run the pipeline.
pub fn run(a: Args) -> Result<()> {
    let dir = a.out.join("pipeline");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    println!("[1/3] scripted demonstration of {} / {}", a.task, a.variant);
    let d = demos::Args {
        task: a.task.clone(),
        variant: Some(a.variant.clone()),
        count: 1,
        first: 0,
        particles: a.particles,
        stride: 5,
        render: true,
        score_points: 3000,
        output: dir.join("demos"),
    };
    let demo = demos::make(&d)?.pop().context("no demonstration made")?;
    let example = dir.join("example.npz");
    std::fs::copy(&demo.file, &example).with_context(|| format!("copying to {}", example.display()))?;
    // The goal of the optimisations: the shape the demonstration intends, at the optimisation's
    // particle count (the same seed, so the same sampling).
    let kind = dexdeform_core::task::TaskKind::from_name(&a.task).context("task")?;
    let env = dexdeform_core::task::Env::<64>::new(
        kind,
        dexdeform_core::task::EnvParams { particles_per_object: Some(a.opt_particles), ..Default::default() },
    )?;
    let goal =
        dexdeform_core::task::demo::goal(kind, &a.variant, env.particles()).context("intended shape")?;
    let goal_path = dir.join("goal.ply");
    crate::util::write_atomic(&goal_path, &ply::write(&ply::PointCloud { points: goal, labels: vec![] }))?;
    println!(
        "[2/3] TrajOpt baseline from zero actions ({} iterations, {} steps, {} particles)",
        a.baseline_iterations, a.baseline_steps, a.baseline_particles
    );
    let base = trajopt::Args {
        task: a.task.clone(),
        goal: goal_path.clone(),
        init: None,
        steps: Some(a.baseline_steps),
        iterations: a.baseline_iterations,
        lr: 0.05,
        contact: 1.0,
        loss: "sinkhorn".into(),
        particles: Some(a.baseline_particles),
        seed: Some(0),
        output: dir.join("trajopt.npz"),
    };
    let baseline = trajopt::optimise(&base)?;
    println!("[3/3] refinement of the demonstration ({} iterations)", a.iterations);
    // The demonstration's actions at the optimisation's particle count. A small step: Adam moves every
    // action by about lr in its first iterations, and 250 steps of drift undo a delicate fold.
    // No contact term: the demonstration already touches, and the term would pull the fingertips
    // back to the dough when the script lifts the hand away.
    let refine = trajopt::Args {
        init: Some(demo.file.clone()),
        output: dir.join("refined.npz"),
        steps: None,
        iterations: a.iterations,
        lr: 0.002,
        contact: 0.0,
        particles: Some(a.opt_particles),
        ..base
    };
    let refined = trajopt::optimise(&refine)?;
    let summary = serde_json::json!({
        "task": a.task,
        "variant": a.variant,
        "demonstration": demo,
        "trajopt_baseline": baseline,
        "refined_demonstration": refined,
        "goal": goal_path,
        "example_for_the_page": example,
    });
    let path = dir.join("summary.json");
    crate::util::write_atomic(&path, &serde_json::to_vec_pretty(&summary)?)?;
    println!("\nnormalized improvement against the intended shape:");
    println!("  scripted demonstration  {:.3}  ({})", demo.normalized_improvement, demo.file.display());
    println!(
        "  TrajOpt baseline        {:.3}  ({}; {} particles, {} steps from zero actions)",
        baseline.normalized_improvement,
        dir.join("trajopt.npz").display(),
        a.baseline_particles,
        a.baseline_steps
    );
    println!(
        "  refined demonstration   {:.3}  ({}; unrefined, in the same {}-particle scene: {:.3})",
        refined.normalized_improvement,
        dir.join("refined.npz").display(),
        a.opt_particles,
        refined.initial_normalized_improvement
    );
    if let Some(g) = &demo.gif {
        println!("render: {}", g.display());
    }
    println!("summary: {}", path.display());
    Ok(())
}
