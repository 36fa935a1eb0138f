//! `dexdeform plan`: plan in skill space with a trained run (the paper's Algorithm 1, open loop):
//! encode the initial frame, optimise J skill sequences toward the goal points, decode the best into
//! actions and write them as `.npz` (`actions` [M·K, A], `skills` [M, Z], `objective_initial` and
//! `objective_final` [J], `best` [1]).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use candle_core::{DType, Device};
use candle_nn::VarMap;
use dexdeform_core::perception::checkpoint;
use dexdeform_core::perception::data::{occupancy_sample, OccupancyConfig, Trajectory};
use dexdeform_core::perception::{PerceptionConfig, PointBatch, ScenePerception, SceneVae};
use dexdeform_core::plan::{PlanConfig, Planner};
use dexdeform_core::rng::Pcg32;
use dexdeform_core::skill::{SkillConfig, SkillModel};

use crate::learn;

/// Arguments of `dexdeform plan`.
#[derive(clap::Args)]
pub struct Args {
    /// Run folder with trained perception, vae and skill stages.
    #[arg(long)]
    pub model: PathBuf,
    /// Trajectory (`.npz` or `.safetensors`) whose frame `--frame` is the initial scene.
    #[arg(long)]
    pub init: PathBuf,
    /// Frame of `--init` to start from.
    #[arg(long, default_value_t = 0)]
    pub frame: usize,
    /// Goal: a `.ply` point cloud, or a trajectory whose last frame's particles are the goal.
    #[arg(long)]
    pub goal: PathBuf,
    /// Candidate skill sequences J.
    #[arg(long, default_value_t = 10)]
    pub candidates: usize,
    /// Skills per sequence M.
    #[arg(long, default_value_t = 5)]
    pub skills: usize,
    /// Adam iterations.
    #[arg(long, default_value_t = 1000)]
    pub iterations: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 0.1)]
    pub lr: f64,
    /// Goal points used (a seeded subsample).
    #[arg(long, default_value_t = 1024)]
    pub goal_points: usize,
    /// Seed of the initial skills and the subsamples.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output `.npz`.
    #[arg(short, long)]
    pub output: PathBuf,
}

fn trajectory(p: &Path) -> Result<Trajectory> {
    learn::read_trajectory(p, None, 0)
}

/// Run the planner.
pub fn run(a: Args) -> Result<()> {
    let dev = Device::Cpu;
    let pcfg: PerceptionConfig = learn::stage_config(&a.model, "perception", "model")?;
    let scfg: SkillConfig = learn::stage_config(&a.model, "skill", "model")?;
    let (pvm, vvm, svm) = (VarMap::new(), VarMap::new(), VarMap::new());
    let perc = ScenePerception::new(&pcfg, checkpoint::seeded_var_builder(&pvm, 0, DType::F32, &dev))?;
    let vae = SceneVae::new(pcfg.vae.clone(), checkpoint::seeded_var_builder(&vvm, 0, DType::F32, &dev))?;
    let skill = SkillModel::new(scfg, checkpoint::seeded_var_builder(&svm, 0, DType::F32, &dev))?;
    checkpoint::load(&a.model.join("perception.safetensors"), &pvm)?;
    checkpoint::load(&a.model.join("vae.safetensors"), &vvm)?;
    checkpoint::load(&a.model.join("skill.safetensors"), &svm)?;

    let init = trajectory(&a.init)?;
    let f = a.frame;
    anyhow::ensure!(f < init.frames(), "{}: frame {f} of {} frames", a.init.display(), init.frames());
    let mut rng = Pcg32::new(a.seed, 1);
    let oc = OccupancyConfig { queries: 0, ..crate::cmd::train::occupancy_config() };
    let s = occupancy_sample(&init.particles[f], &init.hand_points[f], &oc, &mut rng);
    let planes =
        perc.encoder.forward(&PointBatch { points: vec![s.points], labels: vec![s.labels] }, &dev)?;
    let (s0, _) = vae.encode(&planes)?;

    let goal_all: Vec<[f32; 3]> = if a.goal.extension().is_some_and(|e| e == "ply") {
        let bytes = std::fs::read(&a.goal).with_context(|| format!("reading {}", a.goal.display()))?;
        dexdeform_core::io::ply::read(&bytes).with_context(|| format!("parsing {}", a.goal.display()))?.points
    } else {
        trajectory(&a.goal)?.particles.last().cloned().unwrap_or_default()
    };
    anyhow::ensure!(!goal_all.is_empty(), "{}: no goal points", a.goal.display());
    let goal: Vec<[f32; 3]> =
        (0..a.goal_points).map(|_| goal_all[rng.below(goal_all.len() as u32) as usize]).collect();

    let cfg = PlanConfig {
        candidates: a.candidates,
        skills: a.skills,
        iterations: a.iterations,
        lr: a.lr,
        seed: a.seed,
    };
    let planner = Planner { vae: &vae, occupancy: &perc.decoder, skill: &skill };
    let plan = planner.plan(&s0, &goal, &cfg)?;
    let (n, ad) = (plan.actions.len(), plan.actions.first().map_or(0, Vec::len));
    let zd = plan.skills.first().map_or(0, Vec::len);
    let mut w = dexdeform_core::io::npz::NpzWriter::new();
    let acts: Vec<f32> = plan.actions.iter().flatten().copied().collect();
    let sk: Vec<f32> = plan.skills.iter().flatten().copied().collect();
    w.f32("actions", &[n, ad], &acts)
        .f32("skills", &[plan.skills.len(), zd], &sk)
        .f32("objective_initial", &[plan.initial.len()], &plan.initial)
        .f32("objective_final", &[plan.last.len()], &plan.last)
        .f32("best", &[1], &[plan.best as f32]);
    crate::util::write_atomic(&a.output, &w.finish())?;
    println!(
        "plan: best candidate {} objective {:.4} (initial {:.4}); {n} actions written to {}",
        plan.best,
        plan.last[plan.best],
        plan.initial[plan.best],
        a.output.display()
    );
    Ok(())
}
