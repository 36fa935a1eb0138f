//! `dexdeform bench env`: environment steps per second of a task scene (hands + simulator), the
//! native counterpart of the browser's live-scene speed (`node www/bench.mjs`).

use std::time::Instant;

use anyhow::Result;
use dexdeform_core::task::{Env, EnvParams, TaskKind};

use crate::cmd::task::Task;

/// Arguments of `dexdeform bench env`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object per case.
    #[arg(long)]
    pub json: bool,
    /// Task.
    #[arg(long, value_enum, default_value_t = Task(TaskKind::Folding))]
    pub task: Task,
    /// Timed environment steps per case (after 2 warm-up steps; 1 to 10^6).
    #[arg(long, default_value_t = 10, value_parser = crate::cmd::args::steps)]
    pub steps: usize,
}

/// Run the benchmark: the task's full scene and a reduced one (2,000 particles per object), the
/// hand moving down toward the dough so that contact is part of the cost.
pub fn run(a: Args) -> Result<()> {
    let kind = a.task.0;
    for (scene, per_object) in [("full", None), ("reduced", Some(2000))] {
        let mut env =
            Env::<64>::new(kind, EnvParams { particles_per_object: per_object, ..Default::default() })?;
        let dim = env.action_dim();
        let mut act = vec![0.0f32; dim];
        if !env.spec().fixed_base {
            act[dim - 5] = -0.5; // last hand's base −y
        }
        for _ in 0..2 {
            env.step(&act)?;
        }
        let t0 = Instant::now();
        for _ in 0..a.steps {
            env.step(&act)?;
        }
        let ms = t0.elapsed().as_secs_f64() * 1e3 / a.steps as f64;
        let substeps = 40.0;
        let o = serde_json::json!({
            "bench": "env", "target": "native", "task": kind.name(), "scene": scene,
            "particles": env.particles().len(), "threads": rayon::current_num_threads(),
            "ms_per_env_step": ms, "ms_per_substep": ms / substeps, "env_steps_per_s": 1e3 / ms,
        });
        if a.json {
            println!("{o}");
        } else {
            println!(
                "{} {scene}: {:.1} ms per env step ({:.2} steps/s, {} threads)",
                kind.name(),
                ms,
                1e3 / ms,
                rayon::current_num_threads()
            );
        }
    }
    Ok(())
}
