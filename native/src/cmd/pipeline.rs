//! `dexdeform pipeline`: DexDeform end to end on one task, at a scale set by flags — scripted
//! demonstrations → perception, scene VAE and skill model trained on them → exploration (Algorithm 2)
//! → held-out goals → evaluation of the chosen methods → the table beside the paper's numbers.
//!
//! Every step is an ordinary `dexdeform` command line, printed before it runs, so any step can be rerun
//! or changed by hand. Every step resumes: demonstrations and goals already made are kept, training
//! continues from its checkpoint, the exploration from its round and goal, the evaluation from its
//! finished goals. A killed pipeline rerun with the same flags ends with the same files.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use dexdeform_core::task::TaskKind;

use super::eval::Method;
use super::task::Task;

/// Arguments of `dexdeform pipeline`. The defaults are the main job's small scale (about 20 minutes on
/// two cores); `scripts/table1.sh` passes larger ones.
#[derive(clap::Args, Clone)]
pub struct Args {
    /// Output folder (a `pipeline/` folder is made inside unless `--folder` names another).
    #[arg(short, long, alias = "out", default_value = "out")]
    pub output: PathBuf,
    /// Name of the folder inside `--output`.
    #[arg(long, default_value = "pipeline")]
    pub folder: String,
    /// Task.
    #[arg(long, value_enum, default_value_t = Task(TaskKind::Folding))]
    pub task: Task,
    /// Variant of the demonstrations and goals (folding: front, back, left or right; the other tasks:
    /// default). Default: the task's first.
    #[arg(long)]
    pub variant: Option<String>,
    /// Scripted demonstrations to train on (indices 0.., never the held-out 1000..; 2 to 1000).
    #[arg(long, default_value_t = 4, value_parser = super::args::u64_in::<2, { super::goals::FIRST_HELD_OUT }>)]
    pub demos: u64,
    /// Held-out goals (demonstrations 1000..; 1 to 10000).
    #[arg(long, default_value_t = 5, value_parser = super::args::u64_in::<1, 10_000>)]
    pub goals: u64,
    /// Particles per object of every scene: demonstrations, exploration, evaluation (0: the task's;
    /// at most 10^7).
    #[arg(long, default_value_t = 500, value_parser = super::args::usize_in::<0, { super::args::MAX_PARTICLES }>)]
    pub particles: usize,
    /// Environment steps per episode (default: the task's horizon; 1 to 10^6).
    #[arg(long, value_parser = super::args::steps)]
    pub steps: Option<usize>,
    /// Training iterations of perception and VAE (1 to 10^9).
    #[arg(long, alias = "train-iters", default_value_t = 300, value_parser = super::args::train_iters)]
    pub train_iterations: u64,
    /// Training iterations of the skill model (cheap next to perception: about 40 per second here;
    /// 1 to 10^9).
    #[arg(long, alias = "skill-iters", default_value_t = 3000, value_parser = super::args::train_iters)]
    pub skill_iterations: u64,
    /// Model sizes.
    #[arg(long, value_enum, default_value_t = super::train::Preset::Small)]
    pub preset: super::train::Preset,
    /// Rounds of exploration (1 to 100000).
    #[arg(long, default_value_t = 1, value_parser = super::args::positive_usize)]
    pub rounds: usize,
    /// Goals per exploration round (default: one per demonstration; 1 to 100000).
    #[arg(long, value_parser = super::args::positive_usize)]
    pub goals_per_round: Option<usize>,
    /// Skill-model fine-tuning iterations after a round that accepted a trajectory (0 to 10^9).
    #[arg(long, alias = "finetune-iters", default_value_t = 200, value_parser = super::args::u64_in::<0, { super::args::MAX_TRAIN_ITERS }>)]
    pub finetune_iterations: u64,
    /// Methods to evaluate, comma-separated (`eval --method`'s names).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_values_t = [Method::Trajopt, Method::SkillOnly, Method::Dexdeform]
    )]
    pub methods: Vec<Method>,
    /// BC training iterations (when `bc` is among the methods; 1 to 10^9).
    #[arg(long, alias = "bc-iters", default_value_t = 1000, value_parser = super::args::train_iters)]
    pub bc_iterations: u64,
    /// Adam iterations of every refinement through the simulator (exploration, DexDeform, TrajOpt;
    /// 0 to 10^6).
    #[arg(long, default_value_t = 4, value_parser = super::args::iterations)]
    pub refine_iterations: usize,
    /// Adam learning rate of every refinement (default: `eval`'s; finite, > 0).
    #[arg(long, value_parser = super::args::positive_f32)]
    pub refine_lr: Option<f32>,
    /// Particles per object of the refinement's gradients (0: as `--particles`; at most 10^7).
    #[arg(long, default_value_t = 0, value_parser = super::args::usize_in::<0, { super::args::MAX_PARTICLES }>)]
    pub refine_particles: usize,
    /// How Skill-Only, DexDeform and the exploration plan an episode.
    #[arg(long, value_enum, default_value_t = PlannerMode::WholeHorizon)]
    pub planner: PlannerMode,
    /// Most Adam iterations of a cold plan on the latent objective (default: 0 for
    /// `whole-horizon`, where the objective only ranks the library's sequences; 100 for
    /// `receding`; 0 to 10^6).
    #[arg(long, value_parser = super::args::iterations)]
    pub plan_iterations: Option<usize>,
    /// `receding`: skills executed between re-plans (M; the released code: 1; 1 to 1024).
    #[arg(long, default_value_t = 2, value_parser = super::args::plan_count)]
    pub execute: usize,
    /// `receding`: most Adam iterations of a warm-started re-plan (0 to 10^6).
    #[arg(long, default_value_t = 20, value_parser = super::args::iterations)]
    pub replan_iterations: usize,
    /// Seed of everything that draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// How the pipeline's planning methods plan an episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlannerMode {
    /// One plan over the whole horizon; every candidate (the library's recorded skill sequences
    /// and a fresh draw) is simulated to the end and the one ending nearest the goal is executed
    /// (`plan --whole-horizon`). On the Folding goals: Skill-Only 0.905 against 0.101 for
    /// `receding` (docs/results.md).
    WholeHorizon,
    /// Re-plan every `--execute` skills, choosing by simulating the first 2 skills of each candidate.
    Receding,
}

impl Args {
    fn plan_iterations(&self) -> usize {
        self.plan_iterations.unwrap_or(match self.planner {
            PlannerMode::WholeHorizon => 0,
            PlannerMode::Receding => 100,
        })
    }
}

/// One printed, then executed, `dexdeform` command line.
fn step(log: &mut Vec<serde_json::Value>, what: &str, args: Vec<String>) -> Result<()> {
    println!("\n== {what}\n$ dexdeform {}", args.join(" "));
    let t = Instant::now();
    crate::run_command_line(&args).with_context(|| format!("{what}: dexdeform {}", args.join(" ")))?;
    let s = t.elapsed().as_secs_f64();
    println!("   ({s:.0} s)");
    log.push(
        serde_json::json!({ "step": what, "command": format!("dexdeform {}", args.join(" ")), "wall_s": s }),
    );
    Ok(())
}

fn p(path: &Path) -> String {
    path.display().to_string()
}

fn strs(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// Run the pipeline.
pub fn run(a: Args) -> Result<()> {
    let kind = a.task.0;
    let variant = match &a.variant {
        Some(v) => super::task::variant_of(kind, v)?,
        None => kind.variants()[0],
    };
    anyhow::ensure!(
        a.demos >= 2,
        "--demos {}: the exploration's default ε needs at least 2 demonstrations",
        a.demos
    );
    anyhow::ensure!(a.goals >= 1, "--goals 0: nothing to evaluate");
    let dir = a.output.join(&a.folder);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let (data, run, goals, explore, eval) =
        (dir.join("data"), dir.join("run"), dir.join("goals"), dir.join("explore"), dir.join("eval"));
    let parts = a.particles.to_string();
    let refine_particles = if a.refine_particles == 0 { a.particles } else { a.refine_particles }.to_string();
    let preset = format!("{:?}", a.preset).to_lowercase();
    let start = Instant::now();
    let mut log = Vec::new();
    let scene = |v: &mut Vec<String>| {
        if a.particles > 0 {
            v.extend(strs(&["--particles", &parts]));
        }
        if let Some(s) = a.steps {
            v.extend(["--steps".to_string(), s.to_string()]);
        }
    };
    let refine = |v: &mut Vec<String>| {
        v.extend(strs(&[
            "--refine-iterations",
            &a.refine_iterations.to_string(),
            "--refine-particles",
            &refine_particles,
        ]));
        if let Some(lr) = a.refine_lr {
            v.extend(["--refine-lr".to_string(), lr.to_string()]);
        }
        v.extend(["--iterations".to_string(), a.plan_iterations().to_string()]);
    };
    let planned = |v: &mut Vec<String>| {
        if a.planner == PlannerMode::WholeHorizon {
            v.push("--whole-horizon".to_string());
        } else {
            v.extend(["--execute".to_string(), a.execute.to_string()]);
            v.extend(["--replan-iterations".to_string(), a.replan_iterations.to_string()]);
        }
    };

    // 1. Demonstrations (kept when all are there).
    let made = (0..a.demos).all(|i| data.join(format!("{}_{variant}_{i:02}.npz", kind.name())).exists());
    if made {
        println!("\n== demonstrations: {} already in {}", a.demos, data.display());
    } else {
        let mut v = strs(&[
            "demos",
            "--task",
            kind.name(),
            "--variant",
            variant,
            "--count",
            &a.demos.to_string(),
            "-o",
        ]);
        v.push(p(&data));
        if a.particles > 0 {
            v.extend(strs(&["--particles", &parts]));
        }
        step(&mut log, "scripted demonstrations", v)?;
    }
    // 2. The models, trained on the demonstrations alone (Skill-Only plans with these).
    for stage in ["perception", "vae", "skill"] {
        let mut v = strs(&["train", stage, "--data"]);
        v.extend([p(&data), "-o".into(), p(&run)]);
        v.extend(strs(&[
            "--iterations",
            &if stage == "skill" { a.skill_iterations } else { a.train_iterations }.to_string(),
            "--preset",
            &preset,
            "--seed",
            &a.seed.to_string(),
            "--resume",
        ]));
        step(&mut log, &format!("train {stage}"), v)?;
    }
    // 3. Held-out goals.
    if goals.join("goals.json").exists() {
        println!("\n== goals: kept {}", goals.join("goals.json").display());
    } else {
        let mut v = strs(&[
            "goals",
            "--task",
            kind.name(),
            "--variant",
            variant,
            "--count",
            &a.goals.to_string(),
            "-o",
        ]);
        v.push(p(&goals));
        if a.particles > 0 {
            v.extend(strs(&["--particles", &parts]));
        }
        step(&mut log, "held-out goals", v)?;
    }
    // 4. Exploration (Algorithm 2), when DexDeform is evaluated.
    let dexdeform = a.methods.contains(&Method::Dexdeform);
    if dexdeform {
        let mut v = strs(&["explore", "--task", kind.name(), "--model"]);
        v.extend([p(&run), "-o".into(), p(&explore)]);
        v.extend(strs(&[
            "--rounds",
            &a.rounds.to_string(),
            "--finetune-iterations",
            &a.finetune_iterations.to_string(),
        ]));
        v.extend(strs(&["--seed", &a.seed.to_string()]));
        if let Some(g) = a.goals_per_round {
            v.extend(["--goals-per-round".to_string(), g.to_string()]);
        }
        scene(&mut v);
        refine(&mut v);
        planned(&mut v);
        step(&mut log, "exploration (Algorithm 2)", v)?;
    }
    // 5. BC, when asked for.
    if a.methods.contains(&Method::Bc) {
        let mut v = strs(&["train", "bc", "--data"]);
        v.extend([p(&data), "-o".into(), p(&run)]);
        v.extend(strs(&[
            "--iterations",
            &a.bc_iterations.to_string(),
            "--seed",
            &a.seed.to_string(),
            "--resume",
        ]));
        step(&mut log, "train bc", v)?;
    }
    // 6. Evaluation.
    for &m in &a.methods {
        let mut v = strs(&["eval", "--method", m.name(), "--task", kind.name(), "--goals"]);
        v.extend([p(&goals), "-o".into(), p(&eval), "--seed".into(), a.seed.to_string()]);
        match m {
            Method::Dexdeform => v.extend(["--model".into(), p(&explore.join("model"))]),
            Method::SkillOnly | Method::Bc => v.extend(["--model".into(), p(&run)]),
            Method::NnTrajopt => v.extend(["--demos".into(), p(&data)]),
            Method::Trajopt | Method::TrajoptContact => {}
        }
        scene(&mut v);
        refine(&mut v);
        if matches!(m, Method::Dexdeform | Method::SkillOnly) {
            planned(&mut v);
        }
        step(&mut log, &format!("eval {}", m.name()), v)?;
    }
    // 7. The table.
    let results = super::table::collect(std::slice::from_ref(&eval))?;
    let md = super::table::write(&results, &dir)?;
    let summary = serde_json::json!({
        "task": kind.name(), "variant": variant, "demonstrations": a.demos, "goals": a.goals,
        "particles_per_object": a.particles, "steps": a.steps, "train_iters": a.train_iterations,
        "skill_iters": a.skill_iterations, "preset": a.preset, "execute": a.execute, "plan_iterations": a.plan_iterations(),
        "replan_iterations": a.replan_iterations, "planner": a.planner,
        "rounds": a.rounds, "refine_iterations": a.refine_iterations, "refine_particles": refine_particles, "refine_lr": a.refine_lr,
        "steps_run": log, "wall_s_this_run": start.elapsed().as_secs_f64(),
        "outputs": {
            "demonstrations": data, "models": run, "goals": goals, "exploration": explore, "evaluations": eval,
            "table": dir.join("table1.md"),
        },
        "git_commit": super::protocol::git_commit(),
    });
    let path = dir.join("summary.json");
    crate::util::write_atomic(&path, &serde_json::to_vec_pretty(&summary)?)?;
    println!("\n{md}");
    println!("Outputs ({:.0} s this run):", start.elapsed().as_secs_f64());
    println!("  demonstrations      {}", data.display());
    println!("  models (demos only) {}", run.display());
    if dexdeform {
        println!(
            "  exploration         {} (rounds.json, rounds.png; explored models in model/)",
            explore.display()
        );
    }
    println!("  held-out goals      {}", goals.display());
    println!(
        "  evaluations         {} (eval_<method>_{}.json, one .npz per goal)",
        eval.display(),
        kind.name()
    );
    println!(
        "  table               {} (and table1.json, table1_{}.png)",
        dir.join("table1.md").display(),
        kind.name()
    );
    println!("  summary             {}", path.display());
    Ok(())
}
