//! `dexdeform trajopt`: Adam over a task's action sequence through the differentiable simulator,
//! toward a goal shape; from zero actions (the TrajOpt baseline) or from a trajectory (refinement).
//! Writes the optimised trajectory, its loss curve (PNG + JSON) and the scores.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use dexdeform_core::io::{
    ply,
    trajectory::{Recorder, Source},
};
use dexdeform_core::metric::sinkhorn::{self, SinkhornParams};
use dexdeform_core::metric::NormalizedImprovement;
use dexdeform_core::task::trajopt::{self, Objective, TrajOptParams};
use dexdeform_core::task::{Env, EnvParams};

use super::task::TaskArgs;
use super::traj;

/// Arguments of `dexdeform trajopt`.
#[derive(clap::Args, Clone)]
pub struct Args {
    #[command(flatten)]
    pub task: TaskArgs,
    /// Goal shape: a `.ply` cloud or a trajectory `.npz` (its final particles).
    #[arg(long)]
    pub goal: PathBuf,
    /// Start from this trajectory's actions (refinement); zero actions when omitted (baseline).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Environment steps to optimise (default: the init's length, or the task's horizon; 1 to 10^6).
    #[arg(long, value_parser = super::args::steps)]
    pub steps: Option<usize>,
    /// Adam iterations (0 to 10^6; 0 scores the initial actions only).
    #[arg(long, default_value_t = TrajOptParams::default().iterations, value_parser = super::args::iterations)]
    pub iterations: usize,
    /// Adam learning rate, finite and > 0 (PlasticineLab's).
    #[arg(long, default_value_t = TrajOptParams::default().lr, value_parser = super::args::positive_f32)]
    pub lr: f32,
    /// Loss on the final particles.
    #[arg(long, value_enum, default_value_t = Loss::Sinkhorn)]
    pub loss: Loss,
    /// Weight of the fingertip contact term (loss per metre of mean fingertip-to-dough gap; finite,
    /// ≥ 0; 0 = off).
    #[arg(long, default_value_t = TrajOptParams::default().contact, value_parser = super::args::non_negative_f64)]
    pub contact: f64,
    /// Particles per object (default: the task's counts; 1 to 10^7).
    #[arg(long, value_parser = super::args::particles)]
    pub particles: Option<usize>,
    /// Seed of the initial particles (default: the init's, else 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Output trajectory `.npz` (a `_loss.png`, `_loss.json` and `.json` go beside it).
    #[arg(short, long)]
    pub output: PathBuf,
}

/// `trajopt --loss`: what the final particles are scored against the goal with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Loss {
    /// The score itself: the Sinkhorn divergence on 3,000-point subsamples (its envelope gradient).
    Sinkhorn,
    /// PlasticineLab's grid density + SDF loss.
    Shape,
}

/// Points per cloud of the reported Sinkhorn scores (seeded subsamples, as `dexdeform demos`).
const SCORE_POINTS: usize = 3000;

/// Read goal particles from a `.ply` or a trajectory `.npz`.
pub fn read_goal(path: &Path) -> Result<Vec<[f32; 3]>> {
    if path.extension().is_some_and(|e| e == "npz") {
        Ok(traj::read(path)?.final_state.x)
    } else {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        Ok(ply::read(&bytes).with_context(|| format!("reading goal {}", path.display()))?.points)
    }
}

/// What an optimisation produced.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct Outcome {
    /// Shape loss before and after.
    pub loss: [f64; 2],
    /// Sinkhorn distance to the goal before optimising (initial shape) and after (final shape).
    pub sinkhorn: [f64; 2],
    /// Sinkhorn distance of the initial (undeformed) shape to the goal.
    pub d0: f64,
    /// Normalized improvement of the optimised trajectory.
    pub normalized_improvement: f64,
    /// Normalized improvement of the initial actions (zero actions, or the init trajectory's) in
    /// the same scene, for comparison.
    pub initial_normalized_improvement: f64,
    /// Files written.
    pub files: Vec<PathBuf>,
}

/// Optimise and write the outputs.
pub fn optimise(a: &Args) -> Result<Outcome> {
    let kind = a.task.kind();
    let goal = read_goal(&a.goal)?;
    let init = a.init.as_deref().map(traj::read).transpose()?;
    let seed = a.seed.or(init.as_ref().map(|t| t.meta.seed)).unwrap_or(0);
    let objective = match a.loss {
        Loss::Sinkhorn => Objective::Sinkhorn { points: SCORE_POINTS },
        Loss::Shape => Objective::Shape,
    };
    let p = TrajOptParams {
        lr: a.lr,
        iterations: a.iterations,
        contact: a.contact,
        objective,
        ..TrajOptParams::default()
    };
    p.validate().context("trajopt settings")?;
    crate::util::ensure_output_file(&a.output)?;
    let params = EnvParams { particles_per_object: a.particles, ..EnvParams::default() };
    let mut env = Env::<64>::new(kind, params)?;
    env.reset(seed)?;
    let dim = env.action_dim();
    let mut actions = match &init {
        Some(t) => {
            anyhow::ensure!(
                t.meta.task == kind.name(),
                "init trajectory is of task {}, not {}",
                t.meta.task,
                kind.name()
            );
            t.actions.clone()
        }
        None => vec![0.0; env.horizon() * dim],
    };
    if let Some(s) = a.steps {
        actions.resize(s * dim, 0.0);
    }
    // Score of the initial actions in this scene (the baseline every optimisation is compared to).
    let sp = SinkhornParams::default();
    let score = |x: &[[f32; 3]]| sinkhorn::score_against(x, &goal, SCORE_POINTS, &sp);
    let d0 = score(env.particles())?;
    for act in actions.chunks(dim) {
        env.step(act)?;
    }
    let d_init = score(env.particles())?;
    env.reset(seed)?;
    let pb = crate::util::progress(a.iterations as u64, "trajopt");
    let r = trajopt::optimise(&mut env, &goal, &actions, &p, |it| {
        pb.set_message(format!("loss {:.4}", it.loss));
        pb.inc(1);
    })?;
    pb.finish_and_clear();
    // Replay the best actions to record the trajectory and score it.
    env.reset(seed)?;
    let source = if init.is_some() { Source::Refined } else { Source::Trajopt };
    let meta = serde_json::json!({
        "lr": a.lr, "iterations": a.iterations, "contact": a.contact, "loss": a.loss, "init": a.init,
        "goal": a.goal,
    });
    let variant = init.as_ref().map_or("default".to_string(), |t| t.meta.variant.clone());
    let mut rec = Recorder::new(&env, &variant, seed, source, meta, 5);
    for act in r.actions.chunks(dim) {
        env.step(act)?;
        rec.record(&env, act);
    }
    let t = rec.finish(&env);
    let d_final = score(env.particles())?;
    traj::write(&a.output, &t)?;
    let losses: Vec<f64> = r.history.iter().map(|h| h.loss).collect();
    let shape: Vec<f64> = r.history.iter().map(|h| h.shape_loss).collect();
    let contact: Vec<f64> = r.history.iter().map(|h| h.contact_loss).collect();
    let png = a.output.with_file_name(format!("{}_loss.png", stem(&a.output)));
    // Red: total loss; blue: its shape part; green: its contact part (per iteration).
    let img = crate::picture::line_plot(
        &[
            crate::picture::Series { values: &losses, color: [200, 40, 40] },
            crate::picture::Series { values: &shape, color: [40, 80, 200] },
            crate::picture::Series { values: &contact, color: [40, 160, 60] },
        ],
        false,
        480,
        300,
    );
    crate::picture::save_png(&img, &png)?;
    let json = a.output.with_file_name(format!("{}_loss.json", stem(&a.output)));
    crate::util::write_atomic(&json, &serde_json::to_vec_pretty(&r.history)?)?;
    let first = losses.first().copied().unwrap_or(r.loss);
    Ok(Outcome {
        loss: [first, r.loss],
        sinkhorn: [d0, d_final],
        d0,
        normalized_improvement: NormalizedImprovement::new(d0, d_final).value(),
        initial_normalized_improvement: NormalizedImprovement::new(d0, d_init).value(),
        files: vec![a.output.clone(), png, json],
    })
}

fn stem(p: &Path) -> String {
    p.file_stem().unwrap_or_default().to_string_lossy().into_owned()
}

/// Run `dexdeform trajopt`.
pub fn run(a: Args) -> Result<()> {
    let o = optimise(&a)?;
    println!("{}", serde_json::to_string_pretty(&o)?);
    Ok(())
}
