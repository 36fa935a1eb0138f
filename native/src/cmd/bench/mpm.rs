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
    /// Environment steps timed per scene (each `substeps` substeps; 1 to 10^6).
    #[arg(long, default_value_t = 3, value_parser = crate::cmd::args::steps)]
    pub steps: usize,
    /// Scenes to run, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [BenchScene::Folding, BenchScene::Rope])]
    pub scenes: Vec<BenchScene>,
    /// Substeps per environment step (default: the scene's, 40; 1 to 10000).
    #[arg(long, value_parser = crate::cmd::args::usize_in::<1, 10_000>)]
    pub substeps: Option<usize>,
    /// Time the forward and the backward this many times each and report the fastest run (and,
    /// per stage, the fastest run of that stage): on a shared machine the minimum is the figure
    /// least disturbed by other processes. 1 to 10000.
    #[arg(long, default_value_t = 1, value_parser = crate::cmd::args::usize_in::<1, { crate::cmd::args::MAX_REPEAT }>)]
    pub repeat: usize,
    /// Run each scene inside the rayon pool, so every parallel pass is a rayon fork-join, instead
    /// of from the main thread, where each environment step runs on one thread team (see
    /// `dexdeform_core::mpm::grid::on_team`). For comparing the two schedules in one binary.
    #[arg(long)]
    pub in_pool: bool,
}

/// `bench mpm --scenes`: the benchmark scenes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchScene {
    /// Folding's initial state: 10k particles, one hand of 19 colliders.
    Folding,
    /// A Rope-sized scene: 20k particles, two hands of 19 colliders each.
    Rope,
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

/// One timed forward + backward run.
struct Timed {
    fwd: f64,
    bwd: f64,
    fwd_cpu: Option<f64>,
    bwd_cpu: Option<f64>,
    forward_stages: serde_json::Map<String, serde_json::Value>,
    backward_stages: serde_json::Map<String, serde_json::Value>,
    ep: Episode,
    grads: dexdeform_core::mpm::EpisodeGrad,
}

impl Timed {
    /// The faster of two runs (by forward and backward separately), with each stage's time the
    /// smaller of the two.
    fn min(self, o: Timed) -> Timed {
        let minmap = |a: serde_json::Map<String, serde_json::Value>,
                      b: &serde_json::Map<String, serde_json::Value>| {
            a.into_iter()
                .map(|(k, v)| {
                    let x = v.as_f64().unwrap_or(f64::INFINITY);
                    let y = b.get(&k).and_then(|v| v.as_f64()).unwrap_or(f64::INFINITY);
                    (k, x.min(y).into())
                })
                .collect()
        };
        let omin = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        Timed {
            fwd: self.fwd.min(o.fwd),
            bwd: self.bwd.min(o.bwd),
            fwd_cpu: omin(self.fwd_cpu, o.fwd_cpu),
            bwd_cpu: omin(self.bwd_cpu, o.bwd_cpu),
            forward_stages: minmap(self.forward_stages, &o.forward_stages),
            backward_stages: minmap(self.backward_stages, &o.backward_stages),
            ep: o.ep,
            grads: o.grads,
        }
    }
}

/// Stage times as a JSON map (field name → seconds).
fn stage_map(t: &dexdeform_core::mpm::StageTimes) -> Result<serde_json::Map<String, serde_json::Value>> {
    match serde_json::to_value(t)? {
        serde_json::Value::Object(m) => Ok(m),
        other => anyhow::bail!("stage times serialised to {other}, not an object"),
    }
}

fn run_scene(scene: &Scene, a: &Args) -> Result<serde_json::Value> {
    let mut params = scene.params;
    if let Some(s) = a.substeps {
        params.substeps = s;
    }
    let mut sim =
        Simulator::<64>::new(params, scene.materials.clone(), scene.colliders.clone(), scene.objects.clone())
            .with_context(|| format!("scene {}", scene.name))?;
    let n = scene.x.len();
    let substeps = a.steps * params.substeps;
    let mut seed = State::zeros(n);
    for g in seed.x.iter_mut() {
        g[1] = 1.0 / n as f32;
    }
    // Warm-up: one env step forward and back. It allocates and faults in the scratch buffers
    // (the backward's: a state per substep and one more, a tape per substep; about 100 MB for
    // Folding at 40 substeps), which the simulator keeps between calls, as a training loop's
    // would be; without the backward's, a `--repeat 1` backward also timed the first touch of
    // those pages.
    let mut warm = Episode::new_with_poses(State::at_rest(scene.x.clone()), scene.poses(0));
    warm.advance(&mut sim, &scene.poses(1)).context("warm-up step")?;
    warm.backward(&mut sim, &[(1, seed.clone())]).context("warm-up backward")?;
    let per = |a: Option<f64>, b: Option<f64>| a.zip(b).map(|(a, b)| 1e3 * (b - a) / substeps as f64);
    let mut best: Option<Timed> = None;
    for _ in 0..a.repeat.max(1) {
        sim.reset_stage_times();
        let mut ep = Episode::new_with_poses(State::at_rest(scene.x.clone()), scene.poses(0));
        let t = Instant::now();
        let c0 = cpu_seconds();
        for k in 1..=a.steps {
            ep.advance(&mut sim, &scene.poses(k)).with_context(|| format!("forward step {k}"))?;
        }
        let fwd = t.elapsed().as_secs_f64();
        let c1 = cpu_seconds();
        let forward_stages = stage_map(&sim.stage_times())?;
        sim.reset_stage_times();
        let t = Instant::now();
        let grads = ep.backward(&mut sim, &[(a.steps, seed.clone())]).context("backward")?;
        let bwd = t.elapsed().as_secs_f64();
        let c2 = cpu_seconds();
        let run = Timed {
            fwd,
            bwd,
            fwd_cpu: per(c0, c1),
            bwd_cpu: per(c1, c2),
            forward_stages,
            backward_stages: stage_map(&sim.stage_times())?,
            ep,
            grads,
        };
        best = Some(match best {
            None => run,
            Some(b) => b.min(run),
        });
    }
    let Timed { fwd, bwd, fwd_cpu, bwd_cpu, forward_stages, backward_stages, ep, grads } =
        best.context("at least one timed run")?;
    let stages: serde_json::Map<String, serde_json::Value> = forward_stages
        .iter()
        .map(|(k, v)| {
            let sum =
                v.as_f64().unwrap_or(0.0) + backward_stages.get(k).and_then(|b| b.as_f64()).unwrap_or(0.0);
            (k.clone(), sum.into())
        })
        .collect();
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
        "schedule": match (a.in_pool, rayon::current_num_threads()) {
            (true, _) => "rayon fork-join per pass",
            (false, 1) => "serial on the calling thread",
            (false, _) => "one thread team per environment step",
        },
        "forward_ms_per_substep": 1e3 * fwd / substeps as f64,
        "backward_ms_per_substep": 1e3 * bwd / substeps as f64,
        "backward_over_forward": bwd / fwd,
        "forward_cpu_ms_per_substep": fwd_cpu,
        "backward_cpu_ms_per_substep": bwd_cpu,
        "repeat": a.repeat.max(1),
        "active_nodes": sim.active_nodes(),
        "checkpoint_bytes": ep.checkpoint_bytes(),
        "checkpoint_bytes_per_env_step": state_bytes,
        "checkpoint_bytes_250_steps": (HORIZON + 1) * state_bytes,
        "backward_scratch_bytes": (params.substeps + 1) * state_bytes + sim.tape_bytes(),
        "pose_grad_norm": pose_grad_norm.sqrt(),
        "forward_stage_seconds": forward_stages,
        "backward_stage_seconds": backward_stages,
        "stage_seconds": stages,
    }))
}

/// Run the benchmark.
pub fn run(a: Args) -> Result<()> {
    for &name in &a.scenes {
        let scene = match name {
            BenchScene::Folding => scenes::folding(2023),
            BenchScene::Rope => scenes::rope(2023),
        };
        // From the main thread, as the CLI's commands run the simulator: each environment step
        // (forward or backward) then runs on a team of the pool's threads (`mpm::grid::on_team`).
        let v = if a.in_pool { rayon::scope(|_| run_scene(&scene, &a))? } else { run_scene(&scene, &a)? };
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
