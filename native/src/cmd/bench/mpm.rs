//! `dexdeform bench mpm`: MLS-MPM forward and backward (including the recompute from checkpoints)
//! time per substep on the Folding initial state (10k particles, 64³, one hand of 19 colliders) and a
//! Rope-sized scene (20k particles, two hands of 19 colliders each).

use std::time::Instant;

use anyhow::{Context, Result};
use dexdeform_core::mpm::scenes::{self, Scene};
use dexdeform_core::mpm::{Episode, Simulator, State};

/// Arguments of `dexdeform bench mpm`.
#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object per scene.
    #[arg(long)]
    pub json: bool,
    /// Environment steps timed per scene (each `substeps` substeps).
    #[arg(long, default_value_t = 3)]
    pub steps: usize,
    /// Scenes to run (`folding`, `rope`).
    #[arg(long, value_delimiter = ',', default_values_t = ["folding".to_string(), "rope".to_string()])]
    pub scenes: Vec<String>,
    /// Substeps per environment step (default: the scene's, 40).
    #[arg(long)]
    pub substeps: Option<usize>,
}

/// CPU time this process has used, in seconds (Linux `/proc/self/stat`; `None` elsewhere). Reported
/// beside wall time because a shared machine's wall time also counts time spent waiting for a core.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // Fields 14 and 15 of stat(5) (utime, stime) are 11 and 12 after the command name and state.
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Environment steps of the episode whose checkpoint memory is reported (Folding's horizon).
const HORIZON: usize = 250;

fn run_scene(scene: &Scene, a: &Args) -> Result<serde_json::Value> {
    let mut params = scene.params;
    if let Some(s) = a.substeps {
        params.substeps = s;
    }
    let mut sim =
        Simulator::<64>::new(params, scene.materials.clone(), scene.colliders.clone(), scene.objects.clone())
            .with_context(|| format!("scene {}", scene.name))?;
    let n = scene.x.len();
    // Warm-up: one env step (allocates the scratch buffers, settles caches).
    let mut warm = State::at_rest(scene.x.clone());
    sim.step(&mut warm, &scene.poses(0), &scene.poses(1), 0).context("warm-up step")?;

    sim.reset_stage_times();
    let mut ep = Episode::new_with_poses(State::at_rest(scene.x.clone()), scene.poses(0));
    let t = Instant::now();
    let c0 = cpu_seconds();
    for k in 1..=a.steps {
        ep.advance(&mut sim, &scene.poses(k)).with_context(|| format!("forward step {k}"))?;
    }
    let fwd = t.elapsed().as_secs_f64();
    let c1 = cpu_seconds();
    let forward_stages = sim.stage_times();
    let substeps = a.steps * params.substeps;
    let mut seed = State::zeros(n);
    for g in seed.x.iter_mut() {
        g[1] = 1.0 / n as f32;
    }
    let t = Instant::now();
    let grads = ep.backward(&mut sim, &[(a.steps, seed)]).context("backward")?;
    let bwd = t.elapsed().as_secs_f64();
    let c2 = cpu_seconds();
    let per = |a: Option<f64>, b: Option<f64>| a.zip(b).map(|(a, b)| 1e3 * (b - a) / substeps as f64);
    let pose_grad_norm: f64 = grads
        .poses
        .iter()
        .flatten()
        .map(|p| p.position.iter().map(|e| f64::from(*e).powi(2)).sum::<f64>())
        .sum();
    let state_bytes = ep.state(0).bytes();
    Ok(serde_json::json!({
        "scene": scene.name,
        "particles": n,
        "colliders": scene.colliders.len(),
        "grid": 64,
        "substeps": substeps,
        "substeps_per_env_step": params.substeps,
        "threads": rayon::current_num_threads(),
        "forward_ms_per_substep": 1e3 * fwd / substeps as f64,
        "backward_ms_per_substep": 1e3 * bwd / substeps as f64,
        "backward_over_forward": bwd / fwd,
        "forward_cpu_ms_per_substep": per(c0, c1),
        "backward_cpu_ms_per_substep": per(c1, c2),
        "active_nodes": sim.active_nodes(),
        "checkpoint_bytes": ep.checkpoint_bytes(),
        "checkpoint_bytes_per_env_step": state_bytes,
        "checkpoint_bytes_250_steps": (HORIZON + 1) * state_bytes,
        "backward_scratch_bytes": (params.substeps + 1) * state_bytes + sim.tape_bytes(),
        "pose_grad_norm": pose_grad_norm.sqrt(),
        "forward_stage_seconds": forward_stages,
        "stage_seconds": sim.stage_times(),
    }))
}

/// Run the benchmark.
pub fn run(a: Args) -> Result<()> {
    for name in &a.scenes {
        let scene = match name.as_str() {
            "folding" => scenes::folding(2023),
            "rope" => scenes::rope(2023),
            other => anyhow::bail!("unknown scene {other:?} (folding, rope)"),
        };
        let v = run_scene(&scene, &a)?;
        if a.json {
            println!("{v}");
        } else {
            println!(
                "{:8} {:6} particles  {} threads  forward {:.3} ms/substep  backward {:.3} ms/substep  checkpoints (250 steps) {:.1} MB",
                v["scene"].as_str().unwrap_or(""),
                v["particles"],
                v["threads"],
                v["forward_ms_per_substep"].as_f64().unwrap_or(0.0),
                v["backward_ms_per_substep"].as_f64().unwrap_or(0.0),
                v["checkpoint_bytes_250_steps"].as_f64().unwrap_or(0.0) / 1e6
            );
        }
    }
    Ok(())
}
