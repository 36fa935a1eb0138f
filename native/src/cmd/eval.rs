//! `dexdeform eval`: one method on a task's evaluation goals under one protocol, the paper's
//! (Table 1): the task's full horizon in the task's full scene (every particle), goals = final
//! shapes of held-out demonstrations, score = normalized improvement of the Sinkhorn distance on all
//! particles, mean ± std over the goals. Methods:
//! - `dexdeform`: closed-loop planning in skill space (Algorithm 1) with the model after exploration
//!   (`dexdeform explore`), then the executed actions refined through the differentiable simulator;
//! - `skill-only`: the same planning with the model trained on the demonstrations alone, no refinement;
//! - `nn-trajopt`: the demonstration whose final shape is nearest the goal, refined;
//! - `trajopt`: refinement from zero actions with the Sinkhorn loss alone (the paper's TrajOpt);
//!   `trajopt-contact` adds the fingertip contact term (our variant, not the paper's);
//! - `bc`: a goal-conditioned point-cloud policy trained on the demonstrations, rolled out closed loop.
//!
//! Gradients of the refinement are taken in a scene of `--refine-particles` per object (the budget's
//! reduction, written into the JSON); the refined actions are replayed and scored in the full scene.
//! One outcome file per goal, keyed by the goal file's content and the settings: a rerun resumes
//! what is the same, and redoes a goal whose file changed.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use dexdeform_core::io::trajectory::Source;
use dexdeform_core::perception::ScenePerception;
use dexdeform_core::perception::SceneVae;
use dexdeform_core::plan::{closed_loop, ClosedLoopConfig, Planner};
use dexdeform_core::rng::Pcg32;
use dexdeform_core::skill::SkillModel;
use dexdeform_core::task::{Env, TaskKind};

use super::protocol::{self, RefineParams, Score};
use super::task::{TaskArgs, TaskVariantArgs};
use super::{goals, traj};
use crate::learn;

/// The methods of the paper's Table 1 that `eval` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Plan with the explored skill model, then refine through the simulator.
    Dexdeform,
    /// Plan with the skill model trained on the demonstrations; no refinement.
    SkillOnly,
    /// Refine the demonstration whose final shape is nearest the goal.
    NnTrajopt,
    /// Refine zero actions with the Sinkhorn loss alone (the paper's TrajOpt).
    Trajopt,
    /// TrajOpt with the fingertip contact term (a variant of ours).
    TrajoptContact,
    /// Behaviour cloning: a goal-conditioned point-cloud policy, closed loop.
    Bc,
}

impl Method {
    /// The name used on the command line and in file names.
    pub fn name(self) -> &'static str {
        match self {
            Method::Dexdeform => "dexdeform",
            Method::SkillOnly => "skill-only",
            Method::NnTrajopt => "nn-trajopt",
            Method::Trajopt => "trajopt",
            Method::TrajoptContact => "trajopt-contact",
            Method::Bc => "bc",
        }
    }

    fn refines(self) -> bool {
        matches!(self, Method::Dexdeform | Method::NnTrajopt | Method::Trajopt | Method::TrajoptContact)
    }

    fn learned(self) -> bool {
        matches!(self, Method::Dexdeform | Method::SkillOnly | Method::Bc)
    }
}

pub use super::plan::PlannerArgs;

/// The refinement's settings on the command line.
#[derive(clap::Args, Clone, Debug)]
pub struct RefineArgs {
    /// Adam iterations of the refinement through the simulator (0 to 10^6).
    #[arg(long, default_value_t = 10, value_parser = super::args::iterations)]
    pub refine_iterations: usize,
    /// Adam learning rate of the refinement (default: 0.1 from zero actions, as PlasticineLab's
    /// TrajOpt; 1e-4 from planned or demonstrated actions: from a Folding plan at 10,000 particles
    /// Adam's first step raised the loss at 0.01 (0.0084 → 0.051) and 0.001 (→ 0.028) and lowered
    /// it at 1e-4 (→ 0.0082, then 0.0076), since every one of the 250 × 26 velocity actions moves by
    /// about the rate and the base integrates them; finite, > 0).
    #[arg(long, value_parser = super::args::positive_f32)]
    pub refine_lr: Option<f32>,
    /// Particles per object of the scene the refinement's gradients are taken in (0: the task's;
    /// at most 10^7).
    #[arg(long, default_value_t = 1000, value_parser = super::args::usize_in::<0, { super::args::MAX_PARTICLES }>)]
    pub refine_particles: usize,
    /// Points per cloud of the refinement's Sinkhorn loss (1 to 10^7).
    #[arg(long, default_value_t = 3000, value_parser = super::args::points)]
    pub loss_points: usize,
}

impl RefineArgs {
    /// The refinement parameters; `from_zero` picks the learning-rate default.
    pub fn params(&self, from_zero: bool, contact: f64) -> RefineParams {
        RefineParams {
            iterations: self.refine_iterations,
            lr: self.refine_lr.unwrap_or(if from_zero { 0.1 } else { 1e-4 }),
            particles: (self.refine_particles > 0).then_some(self.refine_particles),
            loss_points: self.loss_points,
            contact,
        }
    }
}

/// Arguments of `dexdeform eval`.
#[derive(clap::Args)]
pub struct Args {
    /// Method.
    #[arg(long, value_enum, default_value_t = Method::Trajopt)]
    pub method: Method,
    #[command(flatten)]
    pub task: TaskArgs,
    /// Folder of goals made by `dexdeform goals` (`goals.json`; made there with the defaults — 5
    /// held-out demonstrations from index 1000 — when it has none).
    #[arg(long)]
    pub goals: PathBuf,
    /// Run folder of the learned methods: trained perception, vae and skill stages (dexdeform: the
    /// `model/` of an exploration; skill-only: the run trained on the demonstrations), or a `bc` stage.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Demonstrations for `nn-trajopt` (default: the data folder the `--model` run was trained on).
    #[arg(long)]
    pub demos: Option<PathBuf>,
    /// Particles per object of the evaluation scene (default: the task's full counts; 1 to 10^7).
    #[arg(long, value_parser = super::args::particles)]
    pub particles: Option<usize>,
    /// Environment steps (default: the task's horizon; 1 to 10^6).
    #[arg(long, value_parser = super::args::steps)]
    pub steps: Option<usize>,
    /// Seed of the planner's and the policy's subsamples and initial skills.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub planner: PlannerArgs,
    #[command(flatten)]
    pub refine: RefineArgs,
    /// Evaluate only goal K of `goals.json` (0-based; repeatable): its per-goal files are written
    /// (or resumed) and the merged `eval_<method>_<task>.json` is not. For parallel sweeps: runs for
    /// different goals may share the output folder (every file is written atomically), and a last
    /// run without `--goal` resumes all of them and writes the merged files, as a serial run would.
    #[arg(long = "goal", value_name = "K")]
    pub only_goals: Vec<usize>,
    /// Output folder.
    #[arg(short, long)]
    pub output: PathBuf,
}

/// One goal's result.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct GoalOutcome {
    /// The method's final score (all particles of the evaluation scene); for refining methods the
    /// better of the episodes before and after refinement (see `before_refinement`).
    pub score: Score,
    /// Before refinement (the planned, nearest or zero actions replayed), for refining methods.
    pub before_refinement: Option<Score>,
    /// Refinement loss before and after (the Sinkhorn loss in the refinement scene).
    pub refinement_loss: Option<[f64; 2]>,
    /// The demonstration the nearest-neighbour method started from.
    pub nearest: Option<PathBuf>,
    /// For refining methods: whether the refined actions were kept (false: the refinement did not
    /// bring the evaluation scene closer, and `score` is `before_refinement`).
    #[serde(default)]
    pub refined_kept: Option<bool>,
    /// For the planning methods: the planner's rounds (step, objective, the pool's simulated
    /// distances, the chosen candidate, the library episodes that started candidates).
    #[serde(default)]
    pub planner_rounds: Option<Vec<dexdeform_core::plan::Round>>,
    /// Seconds this goal took.
    pub wall_s: f64,
    /// The executed trajectory.
    pub trajectory: PathBuf,
}

/// The trained models a learned method plans with.
pub struct SkillModels {
    /// Scene encoder + occupancy decoder.
    pub perception: ScenePerception,
    /// Scene VAE.
    pub vae: SceneVae,
    /// Skill model.
    pub skill: SkillModel,
    /// The skill library of the run's training episodes.
    pub library: dexdeform_core::plan::SkillLibrary,
}

impl SkillModels {
    /// Load a run folder's stages, checking that its action decoder fits `kind`.
    pub fn load(run: &Path, kind: TaskKind) -> Result<Self> {
        for stage in ["perception", "vae", "skill"] {
            let f = run.join(format!("{stage}.safetensors"));
            anyhow::ensure!(
                f.is_file(),
                "{}: no trained `{stage}` stage ({} is missing; run `dexdeform train {stage}`)",
                run.display(),
                f.display()
            );
        }
        let (perception, vae, skill) = super::plan::load_models(run, &Device::Cpu)?;
        let dim = kind.spec().action_dim();
        anyhow::ensure!(
            skill.config().act_dim == dim,
            "{}: the skill model decodes {} action values, task {} needs {dim}",
            run.join("skill.safetensors").display(),
            skill.config().act_dim,
            kind.name()
        );
        let library = super::plan::load_library(run)?;
        Ok(Self { perception, vae, skill, library })
    }
}

/// Plan toward `goal` in closed loop (Algorithm 1) from `env`'s current state; returns the executed
/// actions, flattened, and the planner's rounds. The planner scores a seeded subsample of
/// `goal_points` goal points.
pub fn plan_episode(
    env: &mut Env<64>,
    models: &SkillModels,
    goal: &[[f32; 3]],
    goal_points: usize,
    cfg: &ClosedLoopConfig,
    seed: u64,
) -> Result<(Vec<f32>, Vec<dexdeform_core::plan::Round>)> {
    let mut rng = Pcg32::new(seed, 1);
    let sub: Vec<[f32; 3]> = (0..goal_points).map(|_| goal[rng.below(goal.len() as u32) as usize]).collect();
    let planner = Planner { vae: &models.vae, occupancy: &models.perception.decoder, skill: &models.skill };
    let oc = super::train::occupancy_config();
    let total = cfg.steps.unwrap_or(env.horizon()).min(env.horizon());
    let pb = crate::util::progress(total as u64, "plan");
    let mut actions = Vec::with_capacity(total * env.action_dim());
    let rounds = closed_loop(
        env,
        &models.perception.encoder,
        &planner,
        &sub,
        &oc,
        cfg,
        &models.library,
        &mut |_, a| {
            actions.extend_from_slice(a);
            pb.inc(1);
        },
    )?;
    pb.finish_and_clear();
    Ok((actions, rounds))
}

/// The recorded demonstrations of `kind` in `dir` (its `*.npz` trajectory files), with their final
/// particles.
pub fn demonstrations(
    dir: &Path,
    kind: TaskKind,
) -> Result<Vec<(PathBuf, dexdeform_core::io::trajectory::Trajectory)>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("listing demonstrations in {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "npz") && p.is_file())
        .collect();
    files.sort();
    let mut out = Vec::new();
    for f in files {
        let t = traj::read(&f)?;
        protocol::actions_of(&t, kind, &f)?;
        out.push((f, t));
    }
    anyhow::ensure!(!out.is_empty(), "{}: no demonstrations (*.npz) of task {}", dir.display(), kind.name());
    Ok(out)
}

/// Points per cloud when choosing the nearest demonstration (a selection, not a score).
const NEAREST_POINTS: usize = 2000;

/// The demonstration whose final shape is nearest `goal` (Sinkhorn on seeded subsamples).
pub fn nearest<'a>(
    demos: &'a [(PathBuf, dexdeform_core::io::trajectory::Trajectory)],
    goal: &[[f32; 3]],
) -> Result<&'a (PathBuf, dexdeform_core::io::trajectory::Trajectory)> {
    let sp = dexdeform_core::metric::sinkhorn::SinkhornParams::default();
    let mut best: Option<(f64, usize)> = None;
    for (i, (_, t)) in demos.iter().enumerate() {
        let d = dexdeform_core::metric::sinkhorn::score_against(&t.final_state.x, goal, NEAREST_POINTS, &sp)?;
        if best.is_none_or(|b| d < b.0) {
            best = Some((d, i));
        }
    }
    Ok(&demos[best.context("no demonstrations")?.1])
}

/// The goals of a `goals.json`, checked against `kind`.
pub fn read_goals(dir: &Path, kind: TaskKind) -> Result<Vec<goals::Goal>> {
    let index = dir.join("goals.json");
    let bytes = std::fs::read(&index).with_context(|| format!("reading {}", index.display()))?;
    let list: Vec<goals::Goal> =
        serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", index.display()))?;
    anyhow::ensure!(!list.is_empty(), "{}: no goals", index.display());
    for g in &list {
        anyhow::ensure!(
            g.task == kind.name(),
            "{}: goal {} is of task {}, not {}",
            index.display(),
            g.file.display(),
            g.task,
            kind.name()
        );
        anyhow::ensure!(
            g.demonstration >= goals::FIRST_HELD_OUT,
            "{}: goal {} comes from demonstration {}, a training index (held-out goals start at {})",
            index.display(),
            g.file.display(),
            g.demonstration,
            goals::FIRST_HELD_OUT
        );
    }
    Ok(list)
}

/// Mean and (population) standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    (mean, (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n).sqrt())
}

/// Run `dexdeform eval`.
pub fn run(a: Args) -> Result<()> {
    evaluate(&a).map(|_| ())
}

/// Evaluate and write the per-goal files, `eval_<method>_<task>.json` and `.md`; returns the JSON.
pub fn evaluate(a: &Args) -> Result<serde_json::Value> {
    let kind = a.task.kind();
    let m = a.method;
    if matches!(m, Method::Dexdeform | Method::SkillOnly) {
        a.planner
            .config(a.seed, learn::HAND_POINTS_PER_HAND, a.steps)
            .validate()
            .context("planner settings")?;
    }
    // Everything a method needs is loaded and checked before the first goal runs.
    let models = match m {
        Method::Dexdeform | Method::SkillOnly => {
            let run = a.model.as_ref().with_context(|| format!("--method {} needs --model RUN", m.name()))?;
            Some(SkillModels::load(run, kind)?)
        }
        _ => None,
    };
    let bc = match m {
        Method::Bc => {
            let run = a.model.as_ref().context("--method bc needs --model RUN (with a trained bc stage)")?;
            Some(super::bc::load(run)?)
        }
        _ => None,
    };
    let demos = match m {
        Method::NnTrajopt => {
            let dir = match (&a.demos, &a.model) {
                (Some(d), _) => d.clone(),
                (None, Some(run)) => PathBuf::from(
                    learn::read_config(run)?
                        .get("skill")
                        .and_then(|s| s.get("data"))
                        .and_then(|d| d.as_str())
                        .with_context(|| {
                            format!(
                                "{}: no skill.data to find the demonstrations; pass --demos",
                                run.display()
                            )
                        })?,
                ),
                (None, None) => {
                    bail!("--method nn-trajopt needs --demos DIR (or --model RUN trained on them)")
                }
            };
            Some(demonstrations(&dir, kind)?)
        }
        _ => None,
    };
    // The output folder before any long work (the goals are made below when missing).
    crate::util::ensure_writable_dir(&a.output)?;
    if !a.goals.join("goals.json").exists() {
        goals::make(&goals::Args {
            task: TaskVariantArgs::new(kind, None),
            count: 5,
            first: goals::FIRST_HELD_OUT,
            translate: 0.0,
            rotate: 0.0,
            particles: a.particles,
            output: a.goals.clone(),
        })?;
    }
    let list = read_goals(&a.goals, kind)?;
    if let Some(&k) = a.only_goals.iter().find(|&&k| k >= list.len()) {
        bail!(
            "--goal {k}: {} has {} goals (0 to {})",
            a.goals.join("goals.json").display(),
            list.len(),
            list.len() - 1
        );
    }
    let contact = if m == Method::TrajoptContact { 1.0 } else { 0.0 };
    let rp = a.refine.params(matches!(m, Method::Trajopt | Method::TrajoptContact), contact);
    let mut env = protocol::scene(kind, a.particles, protocol::SCENE_SEED)?;
    let steps = a.steps.unwrap_or(env.horizon()).min(env.horizon());
    let dim = env.action_dim();
    let model_digest = match &a.model {
        Some(run) if m.learned() => {
            let f = if m == Method::Bc { "bc.safetensors" } else { "skill.safetensors" };
            Some(protocol::file_digest(&run.join(f))?)
        }
        _ => None,
    };
    let settings = serde_json::json!({
        "method": m.name(),
        "task": kind.name(),
        "particles_per_object": a.particles,
        "particles": env.particles().len(),
        "steps": steps,
        "seed": a.seed,
        "scene_seed": protocol::SCENE_SEED,
        "score": "Sinkhorn divergence (p = 1, blur 1e-4) on all particles of the final shape and all goal points",
        "planner": if matches!(m, Method::Dexdeform | Method::SkillOnly) {
            serde_json::to_value(a.planner.config(a.seed, learn::HAND_POINTS_PER_HAND, Some(steps)))?
        } else { serde_json::Value::Null },
        "planner_goal_points": a.planner.goal_points,
        "refinement": if m.refines() { serde_json::to_value(rp)? } else { serde_json::Value::Null },
        "refinement_kept": if m.refines() {
            serde_json::json!("only when the evaluation scene's final distance is no larger than before it")
        } else { serde_json::Value::Null },
        "model": a.model.as_ref().filter(|_| m.learned()).map(|p| p.display().to_string()),
        "model_digest": model_digest,
    });
    let start = Instant::now();
    let mut rows = Vec::new();
    for (k, g) in list.iter().enumerate() {
        if !a.only_goals.is_empty() && !a.only_goals.contains(&k) {
            continue;
        }
        let goal = super::trajopt::read_goal(&g.file)?;
        let key = serde_json::json!({ "goal_digest": protocol::file_digest(&g.file)?, "settings": settings });
        let stem = format!("{}_{}_{k:02}", m.name(), kind.name());
        let done = a.output.join(format!("{stem}.json"));
        let previous: Option<GoalOutcome> = std::fs::read(&done)
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .filter(|v| v["key"] == key)
            .and_then(|v| serde_json::from_value(v["outcome"].clone()).ok());
        let o = match previous {
            Some(o) => {
                eprintln!("goal {k}: already done with the same goal and settings ({})", done.display());
                o
            }
            None => {
                eprintln!("goal {k}/{}: {} on {}", list.len(), m.name(), g.file.display());
                let t0 = Instant::now();
                let traj_path = a.output.join(format!("{stem}.npz"));
                let params = serde_json::json!({ "method": m.name(), "goal": g.file, "settings": settings });
                let source = match m {
                    Method::Dexdeform | Method::SkillOnly => Source::Planned,
                    Method::Bc => Source::Cloned,
                    Method::NnTrajopt => Source::Refined,
                    Method::Trajopt | Method::TrajoptContact => Source::Trajopt,
                };
                // The actions before refinement.
                let mut planner_rounds = None;
                let (init, nearest_file) = match m {
                    Method::Dexdeform | Method::SkillOnly => {
                        env.reset(protocol::SCENE_SEED)?;
                        let cfg = a.planner.config(a.seed, learn::HAND_POINTS_PER_HAND, Some(steps));
                        let models = models.as_ref().expect("loaded");
                        let (acts, rounds) =
                            plan_episode(&mut env, models, &goal, a.planner.goal_points, &cfg, a.seed)?;
                        planner_rounds = Some(rounds);
                        (acts, None)
                    }
                    Method::Bc => {
                        env.reset(protocol::SCENE_SEED)?;
                        let policy = bc.as_ref().expect("loaded");
                        let acts = super::bc::rollout_steps(
                            &mut env,
                            policy,
                            &goal,
                            a.seed,
                            Some(steps),
                            &mut |_, _| {},
                        )?;
                        (acts.concat(), None)
                    }
                    Method::NnTrajopt => {
                        let (f, t) = nearest(demos.as_ref().expect("loaded"), &goal)?;
                        eprintln!("goal {k}: nearest demonstration {}", f.display());
                        let mut acts = t.actions.clone();
                        acts.resize(steps * dim, 0.0);
                        (acts, Some(f.clone()))
                    }
                    Method::Trajopt | Method::TrajoptContact => (vec![0.0; steps * dim], None),
                };
                let (before, before_traj) = protocol::replay(
                    &mut env,
                    protocol::SCENE_SEED,
                    &init,
                    &goal,
                    &g.variant,
                    source,
                    params.clone(),
                )?;
                let (score, loss, t, refined_kept) = if m.refines() {
                    let pb = crate::util::progress(rp.iterations as u64, "refine");
                    let kept = protocol::refine_kept(
                        kind,
                        &mut env,
                        protocol::SCENE_SEED,
                        &goal,
                        &init,
                        &before,
                        &rp,
                        &g.variant,
                        source,
                        params,
                        |it| {
                            pb.set_message(format!("loss {:.4}", it.loss));
                            pb.inc(1);
                        },
                    )?;
                    pb.finish_and_clear();
                    let best = kept.history.iter().map(|h| h.shape_loss).fold(f64::INFINITY, f64::min);
                    let loss = kept.history.first().map(|h| [h.shape_loss, best]);
                    (kept.score, loss, kept.trajectory, Some(kept.refined))
                } else {
                    // Nothing refined: the episode is the one just replayed.
                    (before.clone(), None, before_traj, None)
                };
                traj::write(&traj_path, &t)?;
                let o = GoalOutcome {
                    score,
                    before_refinement: m.refines().then_some(before),
                    refinement_loss: loss,
                    nearest: nearest_file,
                    refined_kept,
                    planner_rounds,
                    wall_s: t0.elapsed().as_secs_f64(),
                    trajectory: traj_path,
                };
                let rec = serde_json::json!({ "key": key, "goal": g, "outcome": o });
                crate::util::write_atomic(&done, &serde_json::to_vec_pretty(&rec)?)?;
                o
            }
        };
        println!(
            "goal {k}: normalized improvement {:.3} (d0 {:.4} → {:.4}){}",
            o.score.normalized_improvement,
            o.score.d0,
            o.score.d_final,
            o.before_refinement
                .as_ref()
                .map_or(String::new(), |b| format!("; before refinement {:.3}", b.normalized_improvement))
        );
        rows.push((g.clone(), o));
    }
    let v: Vec<f64> = rows.iter().map(|r| r.1.score.normalized_improvement).collect();
    if !a.only_goals.is_empty() {
        // Part of a sweep: the per-goal files are the result; the merge is a run without --goal.
        return Ok(serde_json::json!({
            "method": m.name(),
            "task": kind.name(),
            "goal_indices": a.only_goals,
            "normalized_improvement": { "per_goal": v },
            "outcomes": rows.iter().map(|r| &r.1).collect::<Vec<_>>(),
        }));
    }
    let (mean, std) = mean_std(&v);
    let json = serde_json::json!({
        "method": m.name(),
        "task": kind.name(),
        "normalized_improvement": { "mean": mean, "std": std, "per_goal": v },
        "settings": settings,
        "goals": rows.iter().map(|r| &r.0).collect::<Vec<_>>(),
        "outcomes": rows.iter().map(|r| &r.1).collect::<Vec<_>>(),
        "wall_s": rows.iter().map(|r| r.1.wall_s).sum::<f64>(),
        "wall_s_this_run": start.elapsed().as_secs_f64(),
        "git_commit": protocol::git_commit(),
    });
    let jp = a.output.join(format!("eval_{}_{}.json", m.name(), kind.name()));
    crate::util::write_atomic(&jp, &serde_json::to_vec_pretty(&json)?)?;
    let md = format!(
        "| method | {task} |\n|---|---|\n| {name} | {mean:.3} ± {std:.3} |\n\n{n} goals; {steps} steps; {parts} \
         particles scored (all of them){refine}.\n",
        task = kind.name(),
        name = m.name(),
        n = v.len(),
        parts = env.particles().len(),
        refine = if m.refines() {
            format!(
                "; refinement: {} Adam iterations, lr {}, gradients at {} particles per object, Sinkhorn loss on \
                 {}-point subsamples, contact weight {}",
                rp.iterations,
                rp.lr,
                rp.particles.map_or("the task's".into(), |p| p.to_string()),
                rp.loss_points,
                rp.contact
            )
        } else {
            String::new()
        },
    );
    let mp = a.output.join(format!("eval_{}_{}.md", m.name(), kind.name()));
    crate::util::write_atomic(&mp, md.as_bytes())?;
    println!("{md}wrote {} and {}", jp.display(), mp.display());
    Ok(json)
}
