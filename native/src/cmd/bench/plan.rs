//! `dexdeform bench plan`: one closed-loop plan (Algorithm 1) of a task's horizon with the planner's
//! settings, timed, and the cost of one Adam iteration of the planner split into its parts (skill
//! dynamics chain, VAE decoder, occupancy decoder, backward, optimiser step) on 1 and 2 threads.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::VarMap;
use dexdeform_core::metric::NormalizedImprovement;
use dexdeform_core::perception::checkpoint::{self, Adam};
use dexdeform_core::perception::decoder::{Queries, OBJECT};
use dexdeform_core::perception::{PerceptionConfig, ScenePerception, SceneVae};
use dexdeform_core::plan::{closed_loop, ClosedLoopConfig, Planner};
use dexdeform_core::rng::Pcg32;
use dexdeform_core::skill::{SkillConfig, SkillModel};
use dexdeform_core::task::{demo, Env, EnvParams, TaskKind};

use crate::cmd::plan::{goal_points, load_models, PlannerArgs};
use crate::cmd::task::Task;
use crate::learn;

/// Arguments of `dexdeform bench plan`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Task.
    #[arg(long, value_enum, default_value_t = Task(TaskKind::Folding))]
    pub task: Task,
    /// Run folder with trained perception, vae and skill stages (default: the small preset's sizes
    /// with seeded random weights; the time per iteration is the same, the plan's quality is not).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Particles per object (1 to 10^7).
    #[arg(long, default_value_t = 2000, value_parser = crate::cmd::args::particles)]
    pub particles: usize,
    /// Goal: a `.ply` point cloud or a trajectory `.npz` (default: the intended shape of the task's
    /// first variant's scripted demonstration, from the initial particles).
    #[arg(long)]
    pub goal: Option<PathBuf>,
    /// Seed of the initial particles, the skills and the subsamples.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environment steps to run (default: the task's horizon; 1 to 10^6).
    #[arg(long, value_parser = crate::cmd::args::steps)]
    pub steps: Option<usize>,
    /// The planner's settings (as `dexdeform plan`).
    #[command(flatten)]
    pub planner: PlannerArgs,
    /// Timed repetitions of each part of one iteration (after one warm-up); the fastest is reported
    /// (on a shared host the minimum is the stable statistic: medians of 5 gave a backward of −0.6 ms).
    /// 1 to 10000.
    #[arg(long, default_value_t = 7, value_parser = crate::cmd::args::usize_in::<1, { crate::cmd::args::MAX_REPEAT }>)]
    pub reps: usize,
    /// Skip the closed-loop plan (only the per-iteration split).
    #[arg(long)]
    pub parts_only: bool,
}

fn best_ms(reps: usize, f: &mut dyn FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut v = Vec::with_capacity(reps.max(1));
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(v.into_iter().fold(f64::INFINITY, f64::min))
}

/// The cost of one planner iteration, split into parts (ms, the fastest of `reps`).
fn iteration_split(
    planner: &Planner<'_>,
    s0: &Tensor,
    goal: &[[f32; 3]],
    candidates: usize,
    skills: usize,
    reps: usize,
) -> Result<serde_json::Value> {
    let dev = Device::Cpu;
    let dcfg = planner.occupancy.config();
    let goals: Vec<Vec<[f32; 3]>> = (0..candidates).map(|_| goal.to_vec()).collect();
    let q = Queries::new(&goals, dcfg.plane_reso, dcfg.padding, &dev)?;
    let zdim = planner.skill.config().latent_dim;
    let mut rng = Pcg32::new(0, 0x504c414e);
    let init: Vec<f32> = (0..candidates * skills * zdim).map(|_| rng.normal_f32()).collect();
    let z = Var::from_tensor(&Tensor::from_vec(init, (candidates, skills, zdim), &dev)?)?;
    let chain = |z: &Tensor| -> Result<Tensor> {
        let mut h = s0.broadcast_as((candidates, s0.dim(1)?))?.contiguous()?;
        for i in 0..skills {
            h = planner.skill.dynamics.forward(&h, &z.narrow(1, i, 1)?.squeeze(1)?)?;
        }
        Ok(h)
    };
    let h = chain(z.as_tensor())?;
    let planes = planner.vae.decode(&h)?;
    let dynamics = best_ms(reps, &mut || {
        chain(z.as_tensor())?;
        Ok(())
    })?;
    let vae = best_ms(reps, &mut || {
        planner.vae.decode(&h)?;
        Ok(())
    })?;
    let occupancy = best_ms(reps, &mut || {
        let logits = planner.occupancy.forward(&planes, &q)?;
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        logp.narrow(2, OBJECT as usize, 1)?.squeeze(2)?.mean(1)?.neg()?;
        Ok(())
    })?;
    let forward = best_ms(reps, &mut || {
        planner.objective(s0, z.as_tensor(), &q)?;
        Ok(())
    })?;
    let forward_backward = best_ms(reps, &mut || {
        planner.objective(s0, z.as_tensor(), &q)?.sum_all()?.backward()?;
        Ok(())
    })?;
    let grads = planner.objective(s0, z.as_tensor(), &q)?.sum_all()?.backward()?;
    let mut opt = Adam::from_vars(vec![("z".into(), z.clone())], 0.1)?;
    let step = best_ms(reps, &mut || {
        opt.step(&grads)?;
        Ok(())
    })?;
    let total = best_ms(reps, &mut || {
        let grads = planner.objective(s0, z.as_tensor(), &q)?.sum_all()?.backward()?;
        opt.step(&grads)?;
        Ok(())
    })?;
    Ok(serde_json::json!({
        "threads": rayon::current_num_threads(),
        "ms_dynamics_chain": dynamics,
        "ms_vae_decoder": vae,
        "ms_occupancy_decoder": occupancy,
        "ms_forward": forward,
        "ms_forward_backward": forward_backward,
        // By difference of two minima: an estimate, not a measurement of its own.
        "ms_backward": forward_backward - forward,
        "ms_optimiser_step": step,
        "ms_iteration": total,
    }))
}

/// Run the benchmark.
pub fn run(a: Args) -> Result<()> {
    let dev = Device::Cpu;
    let kind = a.task.0;
    let params = EnvParams { particles_per_object: Some(a.particles), ..EnvParams::default() };
    let mut env = Env::<64>::new(kind, params)?;
    env.reset(a.seed)?;
    let (perc, vae, skill) = match &a.model {
        Some(run) => load_models(run, &dev)?,
        None => {
            let pcfg = PerceptionConfig::small();
            let mut scfg = SkillConfig::small(env.action_dim());
            scfg.state_dim = pcfg.vae.z_dim;
            let vm = VarMap::new();
            let vb = checkpoint::seeded_var_builder(&vm, 0, DType::F32, &dev);
            (
                ScenePerception::new(&pcfg, vb.pp("perception"))?,
                SceneVae::new(pcfg.vae.clone(), vb.pp("vae"))?,
                SkillModel::new(scfg, vb.pp("skill"))?,
            )
        }
    };
    anyhow::ensure!(
        skill.config().act_dim == env.action_dim(),
        "the skill model decodes {} action values, task {} needs {}",
        skill.config().act_dim,
        kind.name(),
        env.action_dim()
    );
    let goal_all = match &a.goal {
        Some(p) => goal_points(p)?.0,
        None => {
            let variant = kind.variants().first().copied().unwrap_or("default");
            demo::goal(kind, variant, env.particles()).unwrap_or_else(|| env.particles().to_vec())
        }
    };
    let mut rng = Pcg32::new(a.seed, 1);
    let goal: Vec<[f32; 3]> =
        (0..a.planner.goal_points).map(|_| goal_all[rng.below(goal_all.len() as u32) as usize]).collect();
    let planner = Planner { vae: &vae, occupancy: &perc.decoder, skill: &skill };
    let oc = crate::cmd::train::occupancy_config();
    let cfg: ClosedLoopConfig = a.planner.config(a.seed, learn::HAND_POINTS_PER_HAND, a.steps);

    // One iteration, split, at 1 and 2 threads.
    let s0 = dexdeform_core::plan::scene_latent(&env, &perc.encoder, &vae, &oc, cfg.hand_points, a.seed)?;
    // "tracked": the weights are autodiff variables, so backward also computes every weight's
    // gradient (the planner before issue 29); "frozen": detached weights, the skills' gradient only
    // (what `plan` and `closed_loop` run now).
    let frozen = planner.frozen();
    let mut split = Vec::new();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        for (weights, p) in [("tracked", planner), ("frozen", frozen.planner())] {
            let mut v = pool
                .install(|| iteration_split(&p, &s0, &goal, cfg.plan.candidates, cfg.plan.skills, a.reps))?;
            v["weights"] = serde_json::json!(weights);
            split.push(v);
        }
    }

    let mut out = serde_json::json!({
        "bench": "plan",
        "task": kind.name(),
        "particles": env.particles().len(),
        "model": a.model.as_ref().map_or_else(
            || "small preset, seeded random weights (same time per iteration as trained weights; \
                plan quality meaningless)".to_string(),
            |p| p.display().to_string()),
        "goal": a.goal.as_ref().map_or_else(|| "scripted intended shape".to_string(), |p| p.display().to_string()),
        "goal_points": goal.len(),
        "config": cfg,
        "iteration_split": split,
    });
    if !a.parts_only {
        env.set_goal(Some(goal_all.clone()))?;
        let d0 = env.score()?;
        // Scored at the ends only: with a goal set, every executed step would pay a Sinkhorn score.
        env.set_goal(None)?;
        let t = Instant::now();
        let library = match &a.model {
            Some(m) => crate::cmd::plan::load_library(m)?,
            None => Default::default(),
        };
        let rounds =
            closed_loop(&mut env, &perc.encoder, &planner, &goal, &oc, &cfg, &library, &mut |_, _| {})?;
        let wall = t.elapsed().as_secs_f64();
        env.set_goal(Some(goal_all))?;
        let dt = env.score()?;
        let iterations: usize = rounds.iter().map(|r| r.iterations).sum();
        out["threads"] = serde_json::json!(rayon::current_num_threads());
        out["wall_s"] = serde_json::json!(wall);
        out["steps"] = serde_json::json!(env.step_index());
        out["plans"] = serde_json::json!(rounds.len());
        out["adam_iterations"] = serde_json::json!(iterations);
        out["candidates"] = serde_json::json!(cfg.plan.candidates);
        out["final_objective_per_plan"] =
            serde_json::json!(rounds.iter().map(|r| r.objective.1).collect::<Vec<_>>());
        out["iterations_per_plan"] =
            serde_json::json!(rounds.iter().map(|r| r.iterations).collect::<Vec<_>>());
        out["d0"] = serde_json::json!(d0);
        out["dT"] = serde_json::json!(dt);
        out["normalized_improvement"] = serde_json::json!(NormalizedImprovement::new(d0, dt).value());
    }
    if a.json {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}
