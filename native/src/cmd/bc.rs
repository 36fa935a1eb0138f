//! The behaviour-cloning baseline in closed loop: load the `bc` stage of a run folder
//! ([`load`]) and roll it out in an environment toward a goal ([`rollout`]); `dexdeform bc-rollout`
//! scores it on goal clouds (normalized improvement of the Sinkhorn distance).
//!
//! Each step observes the scene as the training data were made — every particle and
//! [`learn::HAND_POINTS_PER_HAND`] surface points per hand by forward kinematics — and builds the
//! policy input with [`BcInput::new`], the function training uses.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use candle_core::{DType, Device};
use candle_nn::VarMap;
use dexdeform_core::bc::{BcConfig, BcInput, BcPolicy};
use dexdeform_core::metric::NormalizedImprovement;
use dexdeform_core::perception::checkpoint;
use dexdeform_core::rng::Pcg32;
use dexdeform_core::task::{Env, EnvParams, HAND_LABEL};

use super::task::TaskArgs;
use crate::learn;

/// A trained BC policy and the run folder it came from.
#[derive(Debug)]
pub struct BcRun {
    /// The run folder.
    pub path: PathBuf,
    /// The policy.
    pub policy: BcPolicy,
}

impl BcRun {
    /// The policy's configuration (as `config.json` entry `bc.model` records it).
    pub fn config(&self) -> &BcConfig {
        self.policy.config()
    }
}

/// The `bc` stage of a run folder (`config.json` entry `bc`, weights `bc.safetensors`).
pub fn load(run: &Path) -> Result<BcRun> {
    let cfg: BcConfig = learn::stage_config(run, "bc", "model")?;
    let weights = run.join("bc.safetensors");
    ensure!(
        weights.exists(),
        "{}: missing; {} names a bc stage but it has no weights (train bc first)",
        weights.display(),
        run.join("config.json").display()
    );
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let policy = BcPolicy::new(cfg, checkpoint::seeded_var_builder(&vm, 0, DType::F32, &dev))
        .with_context(|| format!("{}: field `bc.model`", run.join("config.json").display()))?;
    checkpoint::load(&weights, &vm).with_context(|| format!("loading {}", weights.display()))?;
    Ok(BcRun { path: run.to_path_buf(), policy })
}

/// The seed of the observation and subsample of step `step` of a rollout seeded `seed`.
fn step_seed(seed: u64, step: usize) -> u64 {
    seed.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(step as u64)
}

/// The policy input of the environment's current scene toward `goal`: all particles (labels below
/// [`HAND_LABEL`]) and the hands' surface points, subsampled with a stream of `seed` and the step.
pub fn observe(env: &Env<64>, cfg: &BcConfig, goal: &[[f32; 3]], seed: u64) -> Result<BcInput> {
    let s = step_seed(seed, env.step_index());
    let obs = env.observe(learn::HAND_POINTS_PER_HAND, s);
    let (mut objects, mut hands) = (Vec::new(), Vec::new());
    for (p, &l) in obs.points.iter().zip(&obs.labels) {
        if l >= HAND_LABEL {
            hands.push(*p);
        } else {
            objects.push(*p);
        }
    }
    Ok(BcInput::new(&objects, &hands, goal, cfg, &mut Pcg32::new(s, 0xbc))?)
}

/// Roll the policy out from the environment's current state for at most `steps` steps (`None`: until
/// the task's horizon) toward `goal`; `on_step` sees the environment after each step and the action
/// taken. Returns the executed actions. Same state, goal and seed → same actions.
pub fn rollout_steps(
    env: &mut Env<64>,
    policy: &BcRun,
    goal: &[[f32; 3]],
    seed: u64,
    steps: Option<usize>,
    on_step: &mut dyn FnMut(&Env<64>, &[f32]),
) -> Result<Vec<Vec<f32>>> {
    let cfg = policy.config();
    ensure!(
        cfg.act_dim == env.action_dim(),
        "{}: the bc policy outputs {} action values, task {} needs {}",
        policy.path.join("config.json").display(),
        cfg.act_dim,
        env.spec().kind.name(),
        env.action_dim()
    );
    ensure!(!goal.is_empty(), "bc rollout: the goal has no points");
    let end = steps.map_or(env.horizon(), |s| (env.step_index() + s).min(env.horizon()));
    let dev = Device::Cpu;
    let mut actions = Vec::with_capacity(end.saturating_sub(env.step_index()));
    while env.step_index() < end {
        let step = env.step_index();
        let input = observe(env, cfg, goal, seed)?;
        let a = policy.policy.act(&input, &dev).with_context(|| format!("bc policy at step {step}"))?;
        // Within [−1, 1], the range of every recorded action, as the planner executes its actions.
        let a: Vec<f32> = a.into_iter().map(|x| x.clamp(-1.0, 1.0)).collect();
        env.step(&a)?;
        on_step(env, &a);
        actions.push(a);
    }
    Ok(actions)
}

/// Arguments of `dexdeform bc-rollout`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub task: TaskArgs,
    /// Run folder with a trained bc stage.
    #[arg(long)]
    pub model: PathBuf,
    /// Goals: `.ply` clouds or trajectory `.npz` files (final particles), or folders of `.ply`.
    #[arg(long, required = true, num_args = 1..)]
    pub goal: Vec<PathBuf>,
    /// Particles per object (default: the task's counts; 1 to 10^7).
    #[arg(long, value_parser = super::args::particles)]
    pub particles: Option<usize>,
    /// Seed of the initial particles and of the observations.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environment steps (default: the task's horizon; 1 to 10^6).
    #[arg(long, value_parser = super::args::steps)]
    pub steps: Option<usize>,
    /// Points per cloud for the score (seeded subsample; 0 = all particles; at most 10^7).
    #[arg(long, default_value_t = 0, value_parser = super::args::points_or_all)]
    pub score_points: usize,
    /// Write the per-goal scores here as JSON.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
}

/// Run `dexdeform bc-rollout`: per goal, reset with `--seed`, roll out, score.
pub fn run(a: Args) -> Result<()> {
    let kind = a.task.kind();
    let policy = load(&a.model)?;
    let mut files = Vec::new();
    for g in &a.goal {
        if g.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(g)
                .with_context(|| format!("listing {}", g.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "ply"))
                .collect();
            v.sort();
            ensure!(!v.is_empty(), "{}: no .ply goals", g.display());
            files.extend(v);
        } else {
            files.push(g.clone());
        }
    }
    if let Some(o) = &a.output {
        crate::util::ensure_output_file(o)?;
    }
    let params =
        EnvParams { particles_per_object: a.particles, score_points: a.score_points, ..EnvParams::default() };
    let mut env = Env::<64>::new(kind, params)?;
    let mut rows = Vec::new();
    for f in &files {
        let (goal, _) = super::plan::goal_points(f)?;
        env.reset(a.seed)?;
        env.set_goal(Some(goal.clone()))?;
        let d0 = env.score()?;
        // No goal during the rollout: the reward would compute the score every step.
        env.set_goal(None)?;
        let t0 = std::time::Instant::now();
        let pb = crate::util::progress(a.steps.unwrap_or(env.horizon()) as u64, "bc");
        let acts = rollout_steps(&mut env, &policy, &goal, a.seed, a.steps, &mut |_, _| pb.inc(1))?;
        pb.finish_and_clear();
        let secs = t0.elapsed().as_secs_f64();
        env.set_goal(Some(goal))?;
        let dt = env.score()?;
        let ni = NormalizedImprovement::new(d0, dt).value();
        println!(
            "{}: {} steps in {secs:.1} s; d0 {d0:.5} → dT {dt:.5}, normalized improvement {ni:.3}",
            f.display(),
            acts.len()
        );
        rows.push(serde_json::json!({
            "goal": f, "steps": acts.len(), "d0": d0, "d_final": dt, "normalized_improvement": ni,
            "seconds": secs,
        }));
    }
    let v: Vec<f64> = rows.iter().filter_map(|r| r["normalized_improvement"].as_f64()).collect();
    let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
    let std = (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / v.len().max(1) as f64).sqrt();
    println!("bc on {} goals: normalized improvement {mean:.3} ± {std:.3}", v.len());
    if let Some(o) = &a.output {
        let json = serde_json::json!({
            "model": a.model, "task": kind.name(), "particles": a.particles, "seed": a.seed,
            "score_points": a.score_points, "steps": a.steps,
            "normalized_improvement": { "mean": mean, "std": std }, "goals": rows,
        });
        crate::util::write_atomic(o, &serde_json::to_vec_pretty(&json)?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests;
