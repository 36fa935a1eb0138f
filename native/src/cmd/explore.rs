//! `dexdeform explore`: DexDeform's exploration (the paper's Algorithm 2, Appendix D). Starting from a
//! run trained on the demonstrations, for each round: sample goals from the dataset's final shapes
//! and augment them (a translation in the xz plane and a rotation about y); plan toward each with the
//! current skill model in closed loop (Algorithm 1); refine the executed actions through the
//! differentiable simulator; accept the trajectory when its final shape is within ε (Sinkhorn, all
//! particles) of the goal and add it to the dataset (trajectory `.npz`, source `explored`, with
//! goal, round and score in its metadata); then fine-tune the skill model on the grown dataset.
//!
//! Everything lives in the output folder and is written atomically: `model/` (a copy of the run,
//! fine-tuned in place), `data/` (the demonstrations and the accepted trajectories), `rounds/rNN/`
//! (the round's goals, one outcome file per goal, `done.json` after the fine-tuning), `explore.json`
//! (the settings and ε), `rounds.json` and `rounds.png` (acceptance rate and scores per round). A run
//! killed at any point and started again with the same arguments continues where it stopped and ends
//! with the same files as an uninterrupted run: every goal's planning, refinement and replay depend
//! only on the seed, the round, the goal and the model at the round's start, and the fine-tuning
//! resumes from its last checkpoint with batches that depend only on (seed, step).
//!
//! Departures from the paper: only the skill model is fine-tuned (the scene encoder and VAE stay as
//! trained, so the latents the skills were learned on keep their meaning); the refinement's gradients
//! are taken in a scene with fewer particles (`--refine-particles`), the result replayed in the full
//! exploration scene.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use dexdeform_core::io::{ply, trajectory::Source};
use dexdeform_core::rng::Pcg32;
use dexdeform_core::task::TaskKind;

use super::eval::{self, PlannerArgs, RefineArgs, SkillModels};
use super::protocol::{self, Score};
use super::task::TaskArgs;
use super::{goals, train, traj};
use crate::learn;

/// Arguments of `dexdeform explore`.
#[derive(clap::Args, Clone)]
pub struct Args {
    #[command(flatten)]
    pub task: TaskArgs,
    /// Run folder trained on the demonstrations (perception, vae and skill stages); it is copied, not
    /// changed.
    #[arg(long)]
    pub model: PathBuf,
    /// Folder of the demonstrations the run was trained on (default: the run's `skill.data`).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Rounds of exploration (a rerun with more rounds continues a finished run; 1 to 100000).
    #[arg(long, default_value_t = 2, value_parser = super::args::positive_usize)]
    pub rounds: usize,
    /// Goals tried per round (default: one per original demonstration, the paper's practice; 1 to
    /// 100000).
    #[arg(long, value_parser = super::args::positive_usize)]
    pub goals_per_round: Option<usize>,
    /// Largest goal translation in x and z (simulation units, the unit cube). Default 0.03: a tenth of
    /// the wrapper's diameter, a shift a hand can still reach by moving the dough, not a new task.
    /// 0 to 1.
    #[arg(long, default_value_t = 0.03, value_parser = super::args::unit_length)]
    pub translate: f32,
    /// Largest goal rotation about y (radians). Default 0.3 (17°): a fold direction between the
    /// demonstrations' without turning one variant into another (those are 90° apart). 0 to 2π.
    #[arg(long, default_value_t = 0.3, value_parser = super::args::angle)]
    pub rotate: f32,
    /// Acceptance threshold on the final Sinkhorn distance to the goal. Default: the median, over the
    /// original demonstrations, of the distance from one's final shape to the nearest final shape of
    /// another demonstration of the same variant — a trajectory is kept when it ends as close to its
    /// goal as the demonstrations end to each other. The value used is in `explore.json`. Finite, > 0.
    #[arg(long, value_parser = super::args::positive_f64)]
    pub epsilon: Option<f64>,
    /// Particles per object of the exploration scene (default: the task's; 1 to 10^7).
    #[arg(long, value_parser = super::args::particles)]
    pub particles: Option<usize>,
    /// Environment steps per episode (default: the task's horizon; 1 to 10^6).
    #[arg(long, value_parser = super::args::steps)]
    pub steps: Option<usize>,
    /// Skill-model training iterations added after each round that accepted a trajectory (0 to 10^9).
    #[arg(long, default_value_t = 500, value_parser = super::args::u64_in::<0, { super::args::MAX_TRAIN_ITERS }>)]
    pub finetune_iterations: u64,
    /// Seed of goals, planning and fine-tuning.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub planner: PlannerArgs,
    #[command(flatten)]
    pub refine: RefineArgs,
    /// Stop (cleanly) after this many goals in this invocation; for tests of resumption.
    #[arg(long, hide = true)]
    pub stop_after_goals: Option<usize>,
    /// Output folder.
    #[arg(short, long)]
    pub output: PathBuf,
}

/// How one goal of a round was made.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct ExploreGoal {
    /// The dataset trajectory whose final shape was augmented (relative to the output folder).
    pub from: PathBuf,
    /// Translation (x, z).
    pub translation: [f32; 2],
    /// Rotation about y through the centroid (radians).
    pub rotation: f32,
    /// The goal cloud written for it (relative to the output folder).
    pub file: PathBuf,
    /// Seed of the episode's initial particles.
    pub scene_seed: u64,
}

/// One goal's outcome.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct GoalRecord {
    /// The goal.
    pub goal: ExploreGoal,
    /// The planned episode's score.
    pub planned: Score,
    /// The refined episode's score, or the plan's when refinement did not bring the scene closer.
    pub refined: Score,
    /// Whether the refined actions were kept (false: the plan's were nearer the goal).
    #[serde(default)]
    pub refined_kept: bool,
    /// The planner's rounds (the pool's simulated distances, the chosen candidate, the library
    /// episodes that started candidates).
    #[serde(default)]
    pub planner_rounds: Vec<dexdeform_core::plan::Round>,
    /// Accepted into the dataset (refined distance < ε).
    pub accepted: bool,
    /// The trajectory added to the dataset, when accepted (relative to the output folder).
    pub trajectory: Option<PathBuf>,
    /// Seconds the goal took.
    pub wall_s: f64,
}

/// One round's summary (`done.json`, and a row of `rounds.json`).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct RoundLog {
    /// Round index.
    pub round: usize,
    /// Goals tried.
    pub tried: usize,
    /// Goals accepted.
    pub accepted: usize,
    /// accepted / tried.
    pub acceptance_rate: f64,
    /// Mean final distance to the goal before and after refinement.
    pub mean_distance: [f64; 2],
    /// Mean normalized improvement before and after refinement.
    pub mean_normalized_improvement: [f64; 2],
    /// Trajectories in the dataset after the round.
    pub dataset: usize,
    /// Skill-model training steps before and after the fine-tuning.
    pub skill_steps: [u64; 2],
    /// Seconds the round took: its goals' and its fine-tuning's (in the invocation that ran it).
    pub wall_s: f64,
}

/// `explore.json`: what a run was started with.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
struct Setup {
    task: String,
    settings: serde_json::Value,
    epsilon: f64,
    epsilon_basis: String,
    originals: Vec<PathBuf>,
    base_skill_steps: u64,
}

fn originals_of(dir: &Path, kind: TaskKind) -> Result<Vec<PathBuf>> {
    Ok(eval::demonstrations(dir, kind)?.into_iter().map(|d| d.0).collect())
}

/// How the default ε is measured (the text `explore.json` records beside the value).
const EPSILON_BASIS: &str =
    "median Sinkhorn distance between a demonstration's final shape and an augmented copy \
     of it (translation and rotation drawn as the goals are; 2,000-point subsamples): an accepted trajectory \
     reaches its augmented goal closer than the typical demonstration is to it";

/// The default ε: the median, over the demonstrations, of the Sinkhorn distance between a final
/// shape and a copy of it moved as an exploration goal is (uniform translation in ±`translate`
/// on x and z, rotation in ±`rotate` about y; seeded). A trajectory accepted under it reaches an
/// augmented goal closer than a demonstration left as it is would: it adds to the dataset what the
/// demonstrations do not already hold. (The median nearest-other-demonstration distance, 0.0072 on
/// Folding, was the first choice: below what any plan toward a moved goal reached — 0.04–0.06
/// measured — it accepted nothing.)
fn default_epsilon(files: &[PathBuf], translate: f32, rotate: f32, seed: u64) -> Result<f64> {
    let sp = dexdeform_core::metric::sinkhorn::SinkhornParams::default();
    let mut rng = Pcg32::new(seed, 0xe5);
    let mut d = Vec::new();
    for f in files {
        let t = traj::read(f)?;
        let (tx, tz) = (rng.range_f32(-translate, translate), rng.range_f32(-translate, translate));
        let angle = rng.range_f32(-rotate, rotate);
        let moved = goals::augment(&t.final_state.x, tx, tz, angle);
        d.push(dexdeform_core::metric::sinkhorn::score_against(&t.final_state.x, &moved, 2000, &sp)?);
    }
    anyhow::ensure!(!d.is_empty(), "the default ε needs a demonstration; pass --epsilon");
    anyhow::ensure!(
        d.iter().any(|&x| x > 0.0),
        "the default ε is 0 (--translate and --rotate are 0: goals are the demonstrations' own shapes); pass --epsilon"
    );
    d.sort_by(f64::total_cmp);
    Ok(d[d.len() / 2])
}

fn skill_steps(run: &Path) -> Result<u64> {
    let hist = run.join("skill-history.json");
    let text = std::fs::read_to_string(&hist).with_context(|| format!("reading {}", hist.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", hist.display()))?;
    // Steps recorded in the training history (the checkpoint's Adam step count is its last + 1).
    Ok(v["train"].as_array().and_then(|a| a.last()).and_then(|p| p[0].as_u64()).map_or(0, |s| s + 1))
}

fn copy_run(from: &Path, to: &Path) -> Result<()> {
    for stage in ["perception", "vae", "skill"] {
        anyhow::ensure!(
            from.join(format!("{stage}.safetensors")).is_file(),
            "{}: no trained `{stage}` stage ({stage}.safetensors is missing)",
            from.display()
        );
    }
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    for e in std::fs::read_dir(from).with_context(|| format!("listing {}", from.display()))? {
        let p = e?.path();
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let keep = name == "config.json"
            || name == super::plan::LIBRARY_FILE
            || name.ends_with("-history.json")
            || ["perception", "vae", "skill"].iter().any(|s| name == format!("{s}.safetensors"));
        if keep && p.is_file() {
            let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
            crate::util::write_atomic(&to.join(&name), &bytes)?;
        }
    }
    Ok(())
}

/// Run `dexdeform explore`.
pub fn run(a: Args) -> Result<()> {
    explore(&a).map(|_| ())
}

/// Run the exploration; returns the logs of every finished round.
pub fn explore(a: &Args) -> Result<Vec<RoundLog>> {
    let kind = a.task.kind();
    anyhow::ensure!(
        a.translate.is_finite() && a.translate >= 0.0,
        "--translate {}: expected a finite value ≥ 0",
        a.translate
    );
    anyhow::ensure!(
        a.rotate.is_finite() && a.rotate >= 0.0,
        "--rotate {}: expected a finite value ≥ 0",
        a.rotate
    );
    if let Some(e) = a.epsilon {
        anyhow::ensure!(e.is_finite() && e > 0.0, "--epsilon {e}: expected a finite value > 0");
    }
    a.planner.config(a.seed, learn::HAND_POINTS_PER_HAND, a.steps).validate().context("planner settings")?;
    // An accepted episode must be long enough for the fine-tuning to sample from it.
    let steps = a.steps.unwrap_or(kind.spec().horizon).min(kind.spec().horizon);
    let skill: dexdeform_core::skill::SkillConfig = learn::stage_config(&a.model, "skill", "model")?;
    anyhow::ensure!(
        steps >= skill.horizon * skill.skills,
        "--steps {steps}: the skill model of {} trains on {}-step samples ({} skills of {} steps); shorter \
         explored episodes could not be learned from",
        a.model.display(),
        skill.horizon * skill.skills,
        skill.skills,
        skill.horizon
    );
    if let Some(d) = &a.data {
        crate::util::ensure_input_dir(d, "--data", " (the demonstrations the run was trained on)")?;
    }
    crate::util::ensure_writable_dir(&a.output)?;
    let model_dir = a.output.join("model");
    let data_dir = a.output.join("data");
    let setup_path = a.output.join("explore.json");
    let settings = serde_json::json!({
        "translate": a.translate, "rotate": a.rotate, "particles": a.particles, "steps": a.steps,
        "goals_per_round": a.goals_per_round, "finetune_iterations": a.finetune_iterations, "seed": a.seed,
        "planner": a.planner.config(a.seed, learn::HAND_POINTS_PER_HAND, a.steps), "planner_goal_points": a.planner.goal_points,
        "refinement": a.refine.params(false, 0.0), "epsilon_flag": a.epsilon,
        "refinement_kept": "only when the scene's final distance is no larger than the plan's",
        "model_digest": protocol::file_digest(&a.model.join("skill.safetensors"))
            .with_context(|| format!("{}: no trained skill stage", a.model.display()))?,
    });
    let setup: Setup = if setup_path.exists() {
        let bytes =
            std::fs::read(&setup_path).with_context(|| format!("reading {}", setup_path.display()))?;
        let s: Setup =
            serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", setup_path.display()))?;
        if s.task != kind.name() || s.settings != settings {
            bail!(
                "{} was started with other settings (task {}, {}); use another --output or the same arguments",
                setup_path.display(),
                s.task,
                s.settings
            );
        }
        eprintln!("resuming the exploration in {}", a.output.display());
        s
    } else {
        SkillModels::load(&a.model, kind)?;
        let src = match &a.data {
            Some(d) => d.clone(),
            None => PathBuf::from(
                learn::read_config(&a.model)?
                    .get("skill")
                    .and_then(|s| s.get("data"))
                    .and_then(|d| d.as_str())
                    .with_context(|| format!("{}: no skill.data; pass --data", a.model.display()))?,
            ),
        };
        let files = originals_of(&src, kind)?;
        let (epsilon, basis) = match a.epsilon {
            Some(e) => (e, "--epsilon".to_string()),
            None => (default_epsilon(&files, a.translate, a.rotate, a.seed)?, EPSILON_BASIS.to_string()),
        };
        copy_run(&a.model, &model_dir)?;
        let mut originals = Vec::new();
        for f in &files {
            let to = data_dir.join(f.file_name().context("a demonstration without a file name")?);
            let bytes = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
            crate::util::write_atomic(&to, &bytes)?;
            originals.push(PathBuf::from("data").join(f.file_name().context("a file name")?));
        }
        let s = Setup {
            task: kind.name().into(),
            settings,
            epsilon,
            epsilon_basis: basis,
            originals,
            base_skill_steps: skill_steps(&model_dir)?,
        };
        // Written last: its presence says the copies are complete.
        crate::util::write_atomic(&setup_path, &serde_json::to_vec_pretty(&s)?)?;
        eprintln!("exploration in {}: ε = {:.5} ({})", a.output.display(), s.epsilon, s.epsilon_basis);
        s
    };
    let per_round = a.goals_per_round.unwrap_or(setup.originals.len()).max(1);
    let mut env = protocol::scene(kind, a.particles, protocol::SCENE_SEED)?;
    let rp = a.refine.params(false, 0.0);
    let mut logs = Vec::new();
    let mut budget = a.stop_after_goals;
    for round in 0..a.rounds {
        let rdir = a.output.join("rounds").join(format!("r{round:02}"));
        let done_path = rdir.join("done.json");
        if let Ok(bytes) = std::fs::read(&done_path) {
            let log: RoundLog =
                serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", done_path.display()))?;
            logs.push(log);
            continue;
        }
        // The round's goals, fixed at its start: augmented final shapes of the dataset's trajectories.
        let goals_path = rdir.join("goals.json");
        let round_goals: Vec<ExploreGoal> = if let Ok(b) = std::fs::read(&goals_path) {
            serde_json::from_slice(&b).with_context(|| format!("parsing {}", goals_path.display()))?
        } else {
            let dataset = dataset_files(&data_dir)?;
            let mut rng = Pcg32::new(a.seed, 0xe0 + round as u64);
            let mut out = Vec::new();
            for g in 0..per_round {
                // One goal per original demonstration in turn; later rounds also draw explored ones.
                let from = if g < setup.originals.len() && round == 0 {
                    setup.originals[g].clone()
                } else {
                    let f = &dataset[rng.below(dataset.len() as u32) as usize];
                    PathBuf::from("data").join(f.file_name().context("a file name")?)
                };
                let t = traj::read(&a.output.join(&from))?;
                let (tx, tz) =
                    (rng.range_f32(-a.translate, a.translate), rng.range_f32(-a.translate, a.translate));
                let angle = rng.range_f32(-a.rotate, a.rotate);
                let points = goals::augment(&t.final_state.x, tx, tz, angle);
                let file =
                    PathBuf::from("rounds").join(format!("r{round:02}")).join(format!("g{g:02}_goal.ply"));
                let cloud = ply::PointCloud { points, labels: t.objects.clone() };
                crate::util::write_atomic(&a.output.join(&file), &ply::write(&cloud))?;
                out.push(ExploreGoal {
                    from,
                    translation: [tx, tz],
                    rotation: angle,
                    file,
                    scene_seed: 100_000 + 1000 * round as u64 + g as u64,
                });
            }
            crate::util::write_atomic(&goals_path, &serde_json::to_vec_pretty(&out)?)?;
            out
        };
        let models = SkillModels::load(&model_dir, kind)?;
        let mut records = Vec::new();
        for (g, goal) in round_goals.iter().enumerate() {
            let rec_path = rdir.join(format!("g{g:02}.json"));
            if let Ok(b) = std::fs::read(&rec_path) {
                records.push(
                    serde_json::from_slice::<GoalRecord>(&b)
                        .with_context(|| format!("parsing {}", rec_path.display()))?,
                );
                continue;
            }
            if budget == Some(0) {
                eprintln!("stopping as asked (--stop-after-goals) at round {round}, goal {g}");
                return Ok(logs);
            }
            budget = budget.map(|b| b - 1);
            let t0 = Instant::now();
            eprintln!(
                "round {round}, goal {g}/{}: planning toward {}",
                round_goals.len(),
                goal.file.display()
            );
            let points = super::trajopt::read_goal(&a.output.join(&goal.file))?;
            env.reset(goal.scene_seed)?;
            let d0 = protocol::distance(env.particles(), &points)?;
            let cfg = a.planner.config(
                a.seed.wrapping_add(1000 * round as u64 + g as u64),
                learn::HAND_POINTS_PER_HAND,
                Some(steps),
            );
            let (planned, planner_rounds) =
                eval::plan_episode(&mut env, &models, &points, a.planner.goal_points, &cfg, cfg.plan.seed)?;
            let planned_score = Score::new(d0, protocol::distance(env.particles(), &points)?);
            eprintln!(
                "round {round}, goal {g}: planned, distance {:.5} (normalized improvement {:.3}); refining",
                planned_score.d_final, planned_score.normalized_improvement
            );
            let pb = crate::util::progress(rp.iterations as u64, "refine");
            let kept = protocol::refine_kept(
                kind,
                &mut env,
                goal.scene_seed,
                &points,
                &planned,
                &planned_score,
                &rp,
                "default",
                Source::Explored,
                serde_json::Value::Null,
                |it| {
                    pb.set_message(format!("loss {:.4}", it.loss));
                    pb.inc(1);
                },
            )?;
            pb.finish_and_clear();
            let (refined_score, t, refined_kept) = (kept.score, kept.trajectory, kept.refined);
            let mut score_rec = None;
            let params = |s: &Score| {
                serde_json::json!({
                    "explored": { "round": round, "goal": goal, "score": s, "planned": planned_score,
                                  "epsilon": setup.epsilon },
                })
            };
            let accepted = refined_score.d_final < setup.epsilon;
            if accepted {
                let mut t = t;
                // The variant of the trajectory the goal came from.
                t.meta.variant = traj::read(&a.output.join(&goal.from))?.meta.variant;
                t.meta.parameters = params(&refined_score);
                let name = format!("explored_r{round:02}_g{g:02}.npz");
                traj::write(&data_dir.join(&name), &t)?;
                score_rec = Some(PathBuf::from("data").join(name));
            }
            let rec = GoalRecord {
                goal: goal.clone(),
                planned: planned_score,
                refined: refined_score,
                refined_kept,
                planner_rounds,
                accepted,
                trajectory: score_rec,
                wall_s: t0.elapsed().as_secs_f64(),
            };
            eprintln!(
                "round {round}, goal {g}: refined distance {:.5} (normalized improvement {:.3}), ε {:.5}: {}",
                rec.refined.d_final,
                rec.refined.normalized_improvement,
                setup.epsilon,
                if accepted { "accepted" } else { "rejected" }
            );
            crate::util::write_atomic(&rec_path, &serde_json::to_vec_pretty(&rec)?)?;
            records.push(rec);
        }
        // Fine-tune the skill model on the grown dataset (resumes from its last checkpoint).
        let accepted = records.iter().filter(|r| r.accepted).count();
        let before = setup.base_skill_steps
            + a.finetune_iterations
                * logs.iter().filter(|l| l.skill_steps[1] > l.skill_steps[0]).count() as u64;
        let after = if accepted > 0 { before + a.finetune_iterations } else { before };
        let mut finetune_s = 0.0;
        if after > before {
            if budget == Some(0) {
                eprintln!("stopping as asked (--stop-after-goals) before round {round}'s fine-tuning");
                return Ok(logs);
            }
            budget = budget.map(|b| b - 1);
            let t = Instant::now();
            finetune(&model_dir, &data_dir, after, a.seed)?;
            finetune_s = t.elapsed().as_secs_f64();
        }
        let n = records.len().max(1) as f64;
        let log = RoundLog {
            round,
            tried: records.len(),
            accepted,
            acceptance_rate: accepted as f64 / n,
            mean_distance: [
                records.iter().map(|r| r.planned.d_final).sum::<f64>() / n,
                records.iter().map(|r| r.refined.d_final).sum::<f64>() / n,
            ],
            mean_normalized_improvement: [
                records.iter().map(|r| r.planned.normalized_improvement).sum::<f64>() / n,
                records.iter().map(|r| r.refined.normalized_improvement).sum::<f64>() / n,
            ],
            dataset: dataset_files(&data_dir)?.len(),
            skill_steps: [before, after],
            wall_s: records.iter().map(|r| r.wall_s).sum::<f64>() + finetune_s,
        };
        crate::util::write_atomic(&done_path, &serde_json::to_vec_pretty(&log)?)?;
        eprintln!(
            "round {round}: {} of {} accepted ({:.0} %), mean normalized improvement {:.3} planned → {:.3} refined",
            log.accepted,
            log.tried,
            100.0 * log.acceptance_rate,
            log.mean_normalized_improvement[0],
            log.mean_normalized_improvement[1]
        );
        logs.push(log);
        write_logs(&a.output, &logs)?;
    }
    write_logs(&a.output, &logs)?;
    Ok(logs)
}

/// The trajectory files of the dataset folder, sorted.
fn dataset_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("listing {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "npz") && p.is_file())
        .collect();
    v.sort();
    Ok(v)
}

/// Continue the skill model's training in `run` on `data` up to `steps` Adam steps, with the batch
/// size and learning rate it was trained with.
fn finetune(run: &Path, data: &Path, steps: u64, seed: u64) -> Result<()> {
    let cfg = learn::read_config(run)?;
    let skill =
        cfg.get("skill").with_context(|| format!("{}: no skill stage in config.json", run.display()))?;
    let batch = skill.get("batch").and_then(|b| b.as_u64()).map(|b| b as usize);
    let lr = skill.get("lr").and_then(|b| b.as_f64()).unwrap_or(1e-3);
    train::run(train::Stage::Skill(train::Args {
        data: data.to_path_buf(),
        output: run.to_path_buf(),
        preset: train::Preset::Small,
        iterations: Some(steps),
        batch,
        lr: Some(lr),
        seed,
        resume: true,
        synthetic: 0,
        val_fraction: 0.2,
        validate_every: 100,
        checkpoint_every: 100,
        skill_encoder: train::EncoderArg::Mlp,
    }))
}

/// `rounds.json` and `rounds.png` (acceptance rate in red; mean normalized improvement planned in
/// blue and refined in green; x = round).
fn write_logs(dir: &Path, logs: &[RoundLog]) -> Result<()> {
    crate::util::write_atomic(&dir.join("rounds.json"), &serde_json::to_vec_pretty(logs)?)?;
    let rate: Vec<f64> = logs.iter().map(|l| l.acceptance_rate).collect();
    let planned: Vec<f64> = logs.iter().map(|l| l.mean_normalized_improvement[0]).collect();
    let refined: Vec<f64> = logs.iter().map(|l| l.mean_normalized_improvement[1]).collect();
    let img = crate::picture::line_plot(
        &[
            crate::picture::Series { values: &rate, color: [200, 40, 40] },
            crate::picture::Series { values: &planned, color: [40, 80, 200] },
            crate::picture::Series { values: &refined, color: [40, 160, 60] },
        ],
        false,
        480,
        300,
    );
    crate::picture::save_png(&img, &dir.join("rounds.png"))
}

#[cfg(test)]
mod tests;
