//! `dexdeform plan`: closed-loop planning in skill space with a trained run (the paper's
//! Algorithm 1): observe the simulated scene, encode it, optimise J skill sequences toward the goal,
//! decode the first M skills into M·K actions, execute them in the simulator, re-observe and re-plan
//! until the horizon. Writes the episode as a trajectory `.npz` (source `planned`; the rounds in
//! `meta.parameters`) and prints the score against the goal.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use candle_core::{DType, Device};
use candle_nn::VarMap;
use dexdeform_core::io::trajectory::{Recorder, Source};
use dexdeform_core::metric::NormalizedImprovement;
use dexdeform_core::perception::checkpoint;
use dexdeform_core::perception::{PerceptionConfig, ScenePerception, SceneVae};
use dexdeform_core::plan::{
    closed_loop, execute_sequence, ClosedLoopConfig, PlanConfig, Planner, SkillLibrary,
};
use dexdeform_core::rng::Pcg32;
use dexdeform_core::skill::{SkillConfig, SkillModel};
use dexdeform_core::task::{Env, EnvParams};

use super::task::TaskArgs;
use crate::learn;

/// Arguments of `dexdeform plan`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub task: TaskArgs,
    /// Goal: a `.ply` point cloud, or a trajectory `.npz` whose final particles are the goal.
    #[arg(long)]
    pub goal: PathBuf,
    /// Run folder with trained perception, vae and skill stages.
    #[arg(long)]
    pub model: PathBuf,
    /// Particles per object (default: the task's counts; 1 to 10^7).
    #[arg(long, value_parser = super::args::particles)]
    pub particles: Option<usize>,
    /// Seed of the initial particles, the skills and the subsamples.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environment steps to run (default: the task's horizon; 1 to 10^6).
    #[arg(long, value_parser = super::args::steps)]
    pub steps: Option<usize>,
    /// The planner's settings.
    #[command(flatten)]
    pub planner: PlannerArgs,
    /// Points per cloud for the score (seeded subsample; 0 = all particles; at most 10^7).
    #[arg(long, default_value_t = 3000, value_parser = super::args::points_or_all)]
    pub score_points: usize,
    /// Environment steps between stored particle frames (1 to 10^6).
    #[arg(long, default_value_t = 5, value_parser = super::args::steps)]
    pub stride: usize,
    /// Output trajectory `.npz`.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Diagnostic: instead of planning, execute training episode N's recorded skills from the run's
    /// library (decoded as the planner decodes a chosen candidate): how closely the skill model
    /// reproduces that demonstration, the ceiling of plans made of recorded skills.
    #[arg(long, value_name = "N")]
    pub replay_library: Option<usize>,
}

/// The planner's settings, shared by `dexdeform plan` and `dexdeform bench plan`. The defaults are
/// `ClosedLoopConfig::default()` (fast: warm-started re-plans, early stop). The released planner is
/// `--iterations 1000 --replan-iterations 1000 --tolerance 0 --no-warm-start` (J = 10, 5 skills,
/// one skill executed per plan, lr 0.1 are the defaults of both).
#[derive(clap::Args, Clone, Debug)]
pub struct PlannerArgs {
    /// Candidate skill sequences J (released: 10; 1 to 1024).
    #[arg(long, default_value_t = ClosedLoopConfig::default().plan.candidates, value_parser = super::args::plan_count)]
    pub candidates: usize,
    /// Skills per planned sequence (released: 5; 1 to 1024).
    #[arg(long, default_value_t = ClosedLoopConfig::default().plan.skills, value_parser = super::args::plan_count)]
    pub skills: usize,
    /// Skills executed before re-planning (M; released: 1; 1 to 1024, at most --skills run).
    #[arg(long, default_value_t = ClosedLoopConfig::default().execute, value_parser = super::args::plan_count)]
    pub execute: usize,
    /// Most Adam iterations of the first (cold) plan (released: 1000 for every plan; 0 to 10^6).
    #[arg(long, default_value_t = ClosedLoopConfig::default().plan.iterations, value_parser = super::args::iterations)]
    pub iterations: usize,
    /// Most Adam iterations of a warm-started re-plan (released: no warm start, 1000; 0 to 10^6).
    #[arg(long, default_value_t = ClosedLoopConfig::default().replan_iterations.unwrap_or(ClosedLoopConfig::default().plan.iterations), value_parser = super::args::iterations)]
    pub replan_iterations: usize,
    /// Early stop: end a plan once the mean objective fell by less than this fraction over the last
    /// `--window` iterations (0: never; released: 0; finite, ≥ 0).
    #[arg(long, default_value_t = ClosedLoopConfig::default().plan.tolerance, value_parser = super::args::non_negative_f64)]
    pub tolerance: f64,
    /// Iterations over which `--tolerance` is judged (0 to 10^6; 0: never stop early).
    #[arg(long, default_value_t = ClosedLoopConfig::default().plan.window, value_parser = super::args::iterations)]
    pub window: usize,
    /// Start every re-plan from fresh N(0, I) skills only (the released planner) instead of
    /// warm-starting one candidate from the previous plan's remaining skills.
    #[arg(long)]
    pub no_warm_start: bool,
    /// Adam learning rate (released: 0.1; finite, > 0).
    #[arg(long, default_value_t = ClosedLoopConfig::default().plan.lr, value_parser = super::args::positive_f64)]
    pub lr: f64,
    /// Goal points used by the planner (a seeded subsample; 1 to 10^7).
    #[arg(long, default_value_t = 1024, value_parser = super::args::points)]
    pub goal_points: usize,
    /// Skills of every candidate simulated to choose the executed one by its Sinkhorn distance to
    /// the goal (released: all, 5; 0: choose by the latent objective alone; at most 1024).
    #[arg(long, default_value_t = ClosedLoopConfig::default().select_skills, value_parser = super::args::usize_in::<0, { super::args::MAX_PLAN_COUNT }>)]
    pub select_skills: usize,
    /// Re-encode the observed scene every this many steps and decode the actions at it (released:
    /// 1; 0: open loop at the latents the dynamics predict; at most 10^6).
    #[arg(long, default_value_t = ClosedLoopConfig::default().observe_every, value_parser = super::args::usize_in::<0, { super::args::MAX_STEPS }>)]
    pub observe_every: usize,
    /// Start every candidate from N(0, I) (the released planner) instead of starting some from the
    /// run's skill library (the training episodes' skills at the step planned from).
    #[arg(long)]
    pub no_library: bool,
    /// Plan the whole episode once: as many skills as fill the horizon, all executed, the candidate
    /// chosen by simulating each over all of them (unless `--select-skills 0`); `--skills` and
    /// `--execute` are then unused. J simulated episodes per plan instead of J per executed skill.
    #[arg(long)]
    pub whole_horizon: bool,
}

impl PlannerArgs {
    /// The closed-loop configuration these flags ask for.
    pub fn config(&self, seed: u64, hand_points: usize, steps: Option<usize>) -> ClosedLoopConfig {
        ClosedLoopConfig {
            plan: PlanConfig {
                candidates: self.candidates,
                skills: self.skills,
                iterations: self.iterations,
                lr: self.lr,
                seed,
                tolerance: self.tolerance,
                window: self.window,
            },
            execute: self.execute,
            hand_points,
            steps,
            warm_start: !self.no_warm_start,
            replan_iterations: Some(self.replan_iterations),
            select_skills: self.select_skills,
            observe_every: self.observe_every,
            library: !self.no_library,
            whole_horizon: self.whole_horizon,
        }
    }
}

/// The goal points of a `.ply` file or a trajectory (recorded: its final state, and its variant;
/// learning form: its last frame).
pub fn goal_points(p: &Path) -> Result<(Vec<[f32; 3]>, Option<String>)> {
    let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
    let (pts, variant) = if p.extension().is_some_and(|e| e == "ply") {
        let c = dexdeform_core::io::ply::read(&bytes).with_context(|| format!("parsing {}", p.display()))?;
        (c.points, None)
    } else if let Ok(t) = dexdeform_core::io::trajectory::Trajectory::from_npz(&bytes) {
        (t.final_state.x, Some(t.meta.variant))
    } else {
        (learn::read_trajectory(p, None, 0)?.particles.last().cloned().unwrap_or_default(), None)
    };
    anyhow::ensure!(!pts.is_empty(), "{}: no goal points", p.display());
    Ok((pts, variant))
}

/// The skill library beside a run's skill model (written by `dexdeform train skill`).
pub const LIBRARY_FILE: &str = "skill-library.safetensors";

/// The skill library of a run folder (see [`SkillLibrary`]); empty, with a note, for a run trained
/// before libraries were written.
pub fn load_library(run: &Path) -> Result<SkillLibrary> {
    let p = run.join(LIBRARY_FILE);
    if !p.exists() {
        eprintln!(
            "note: {} is missing (a run trained before skill libraries): candidates start from N(0, I) \
             only; `dexdeform train skill --resume` on the run writes it",
            p.display()
        );
        return Ok(SkillLibrary::default());
    }
    let m = learn::load_tensors(&p)?;
    let mut names: Vec<(usize, &String)> = m
        .keys()
        .map(|k| {
            k.strip_prefix("episode")
                .and_then(|n| n.parse().ok())
                .map(|n| (n, k))
                .with_context(|| format!("{}: unexpected tensor `{k}`", p.display()))
        })
        .collect::<Result<_>>()?;
    names.sort();
    let episodes = names
        .into_iter()
        .map(|(_, k)| m[k].to_vec2::<f32>().with_context(|| format!("{}: tensor `{k}`", p.display())))
        .collect::<Result<_>>()?;
    Ok(SkillLibrary { episodes })
}

/// The trained models of a run folder.
pub fn load_models(run: &Path, dev: &Device) -> Result<(ScenePerception, SceneVae, SkillModel)> {
    let pcfg: PerceptionConfig = learn::stage_config(run, "perception", "model")?;
    let scfg: SkillConfig = learn::stage_config(run, "skill", "model")?;
    let (pvm, vvm, svm) = (VarMap::new(), VarMap::new(), VarMap::new());
    let perc = ScenePerception::new(&pcfg, checkpoint::seeded_var_builder(&pvm, 0, DType::F32, dev))?;
    let vae = SceneVae::new(pcfg.vae.clone(), checkpoint::seeded_var_builder(&vvm, 0, DType::F32, dev))?;
    let skill = SkillModel::new(scfg, checkpoint::seeded_var_builder(&svm, 0, DType::F32, dev))?;
    checkpoint::load(&run.join("perception.safetensors"), &pvm)?;
    checkpoint::load(&run.join("vae.safetensors"), &vvm)?;
    checkpoint::load(&run.join("skill.safetensors"), &svm)?;
    Ok((perc, vae, skill))
}

/// Run the planner in closed loop.
pub fn run(a: Args) -> Result<()> {
    let dev = Device::Cpu;
    let kind = a.task.kind();
    a.planner.config(a.seed, learn::HAND_POINTS_PER_HAND, a.steps).validate().context("planner settings")?;
    let (perc, vae, skill) = load_models(&a.model, &dev)?;
    let (goal_all, goal_variant) = goal_points(&a.goal)?;
    crate::util::ensure_output_file(&a.output)?;
    let params =
        EnvParams { particles_per_object: a.particles, score_points: a.score_points, ..EnvParams::default() };
    let mut env = Env::<64>::new(kind, params)?;
    env.reset(a.seed)?;
    anyhow::ensure!(
        skill.config().act_dim == env.action_dim(),
        "{}: the skill model decodes {} action values, task {} needs {}",
        a.model.display(),
        skill.config().act_dim,
        kind.name(),
        env.action_dim()
    );
    let mut rng = Pcg32::new(a.seed, 1);
    let goal: Vec<[f32; 3]> =
        (0..a.planner.goal_points).map(|_| goal_all[rng.below(goal_all.len() as u32) as usize]).collect();
    env.set_goal(Some(goal_all.clone()))?;
    let d0 = env.score()?;
    // Scored at the end only: with a goal set, every step would pay a full Sinkhorn score.
    env.set_goal(None)?;
    let cfg = a.planner.config(a.seed, learn::HAND_POINTS_PER_HAND, a.steps);
    let planner = Planner { vae: &vae, occupancy: &perc.decoder, skill: &skill };
    let oc = crate::cmd::train::occupancy_config();
    // The variant label: the goal demonstration's, else the task's first.
    let variant =
        goal_variant.unwrap_or_else(|| kind.variants().first().copied().unwrap_or("default").into());
    let mut rec = Recorder::new(&env, &variant, a.seed, Source::Planned, serde_json::json!({}), a.stride);
    let total = cfg.steps.unwrap_or(env.horizon()).min(env.horizon());
    let pb = crate::util::progress(total as u64, "plan");
    let library = load_library(&a.model)?;
    let mut on_step = |e: &Env<64>, act: &[f32]| {
        rec.record(e, act);
        pb.inc(1);
    };
    let rounds = match a.replay_library {
        Some(n) => {
            let zs = library.episodes.get(n).with_context(|| {
                format!(
                    "--replay-library {n}: {} holds {} episodes",
                    a.model.join(LIBRARY_FILE).display(),
                    library.episodes.len()
                )
            })?;
            replay_diagnostics(&a, n, zs, &env, &perc, &planner, &oc, &cfg)?;
            execute_sequence(&mut env, &perc.encoder, &planner, zs, &oc, &cfg, &mut on_step)?;
            Vec::new()
        }
        None => closed_loop(&mut env, &perc.encoder, &planner, &goal, &oc, &cfg, &library, &mut on_step)?,
    };
    pb.finish_and_clear();
    let mut t = rec.finish(&env);
    t.meta.parameters = serde_json::json!({
        "model": a.model.display().to_string(),
        "goal": a.goal.display().to_string(),
        "closed_loop": cfg,
        "rounds": rounds,
        "replay_library": a.replay_library,
    });
    crate::cmd::traj::write(&a.output, &t)?;
    env.set_goal(Some(goal_all))?;
    let dt = env.score()?;
    println!(
        "plan: {} rounds, {} steps; score d0 {d0:.4} → dT {dt:.4}, normalized improvement {:.3}; \
         trajectory {}",
        rounds.len(),
        env.step_index(),
        NormalizedImprovement::new(d0, dt).value(),
        a.output.display()
    );
    Ok(())
}

/// Before a `--replay-library N` rollout: the decoder's teacher-forced action error on episode
/// `n` (its recorded skills decoded at the training latents of its frames, when the run's latents
/// cache is present and `--goal` is that episode's trajectory) and the planner's view of the first
/// scene against the cached one (standardised latent distance; action change of skill 0).
#[allow(clippy::too_many_arguments)]
fn replay_diagnostics(
    a: &Args,
    n: usize,
    zs: &[Vec<f32>],
    env: &Env<64>,
    perc: &ScenePerception,
    planner: &Planner<'_>,
    oc: &dexdeform_core::perception::data::OccupancyConfig,
    cfg: &ClosedLoopConfig,
) -> Result<()> {
    use candle_core::Tensor;
    let dev = Device::Cpu;
    let cache = std::fs::read_dir(&a.model)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.file_name().is_some_and(|f| f.to_string_lossy().starts_with("latents-")));
    let Some(cache) = cache else {
        eprintln!("replay: no latents cache in {}: teacher-forced error skipped", a.model.display());
        return Ok(());
    };
    let lat = learn::load_tensors(&cache)?;
    let Some(lat) = lat.get(&format!("traj{n}")) else { return Ok(()) };
    let lat = lat.to_vec2::<f32>()?;
    let Ok(t) = learn::read_trajectory(&a.goal, None, 0) else {
        eprintln!("replay: --goal {} is not a trajectory: teacher-forced error skipped", a.goal.display());
        return Ok(());
    };
    let hold = t.frame_of_step();
    let sc = planner.skill.config();
    let (k, sd) = (sc.horizon, sc.state_dim);
    let std = if sc.state_std.is_empty() { vec![1.0; sd] } else { sc.state_std.clone() };
    let (mut se, mut cnt) = (0.0f64, 0usize);
    for (i, z) in zs.iter().enumerate() {
        if (i + 1) * k > t.actions.len() {
            break;
        }
        let sts: Vec<f32> = (i * k..(i + 1) * k).flat_map(|s| lat[hold[s]].iter().copied()).collect();
        let st = Tensor::from_vec(sts, (1, k, sd), &dev)?;
        let zt = Tensor::from_slice(z, (1, z.len()), &dev)?;
        let p = if planner.skill.decoder.takes_proprio() && t.proprio.len() > (i + 1) * k {
            let v: Vec<f32> = t.proprio[i * k..(i + 1) * k].iter().flatten().copied().collect();
            Some(Tensor::from_vec(v, (1, k, sc.proprio_dim), &dev)?)
        } else {
            None
        };
        let acts = planner.skill.decode_actions(&zt, &st, p.as_ref())?.squeeze(0)?.to_vec2::<f32>()?;
        for (s, row) in acts.iter().enumerate() {
            for (x, y) in row.iter().zip(&t.actions[i * k + s]) {
                se += f64::from(x - y).powi(2);
                cnt += 1;
            }
        }
    }
    let s_obs = dexdeform_core::plan::scene_latent(
        env,
        &perc.encoder,
        planner.vae,
        oc,
        cfg.hand_points,
        cfg.plan.seed,
    )?;
    let s_obs_v = s_obs.squeeze(0)?.to_vec1::<f32>()?;
    let dist: f64 =
        s_obs_v.iter().zip(&lat[0]).zip(&std).map(|((x, y), s)| f64::from((x - y) / s).powi(2)).sum::<f64>()
            / sd as f64;
    let z0 = Tensor::from_slice(&zs[0], (1, zs[0].len()), &dev)?;
    let s_cached = Tensor::from_slice(&lat[0], (1, sd), &dev)?;
    let p0 = match planner.skill.decoder.takes_proprio() {
        true => Some(Tensor::from_vec(
            dexdeform_core::skill::proprioception(env.hands()),
            (1, sc.proprio_dim),
            &dev,
        )?),
        false => None,
    };
    let a_obs =
        planner.skill.decoder.forward(&s_obs, &z0, &[0], p0.as_ref())?.squeeze(0)?.to_vec1::<f32>()?;
    let a_cached =
        planner.skill.decoder.forward(&s_cached, &z0, &[0], p0.as_ref())?.squeeze(0)?.to_vec1::<f32>()?;
    let da: f64 =
        a_obs.iter().zip(&a_cached).map(|(x, y)| f64::from(x - y).powi(2)).sum::<f64>() / a_obs.len() as f64;
    let ra: f64 = t.actions[0].iter().map(|x| f64::from(*x).powi(2)).sum::<f64>() / a_obs.len() as f64;
    eprintln!(
        "replay {n}: teacher-forced action rms error {:.4} over {cnt} values; first scene: \
         standardised latent rms distance {:.3} from the cached one, skill-0 action change rms {:.4} \
         (recorded first action rms {:.4})",
        (se / cnt.max(1) as f64).sqrt(),
        dist.sqrt(),
        da.sqrt(),
        ra.sqrt()
    );
    Ok(())
}
