//! The evaluation protocol shared by `eval` and `explore` (the paper's Table 1): a task's scene at a
//! particle count, an action sequence replayed from the scene's seeded initial state and scored on
//! all particles of its final shape against the goal (normalized improvement of the Sinkhorn
//! distance), and the refinement of an action sequence through the differentiable simulator —
//! DexDeform's refinement step, and from zero actions the TrajOpt baseline.

use std::path::Path;

use anyhow::{Context, Result};
use dexdeform_core::io::trajectory::{Recorder, Source, Trajectory};
use dexdeform_core::metric::sinkhorn::{self, SinkhornParams};
use dexdeform_core::metric::NormalizedImprovement;
use dexdeform_core::task::trajopt::{self, Iteration, Objective, TrajOptParams};
use dexdeform_core::task::{Env, EnvParams, TaskKind};

/// Seed of every evaluation scene's initial particles (the same initial shape for every method).
pub const SCENE_SEED: u64 = 0;

/// A fresh environment of `kind` with `particles` per object (`None`: the task's counts), reset with
/// `seed`; its reward score uses all particles.
pub fn scene(kind: TaskKind, particles: Option<usize>, seed: u64) -> Result<Env<64>> {
    let params = EnvParams { particles_per_object: particles, score_points: 0, ..EnvParams::default() };
    let mut env = Env::<64>::new(kind, params)?;
    env.reset(seed)?;
    Ok(env)
}

/// The Sinkhorn distance of `x` to `goal` on all points of both (the protocol's score).
pub fn distance(x: &[[f32; 3]], goal: &[[f32; 3]]) -> Result<f64> {
    Ok(sinkhorn::score_against(x, goal, 0, &SinkhornParams::default())?)
}

/// An episode scored against its goal.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct Score {
    /// Sinkhorn distance of the initial shape to the goal (all particles).
    pub d0: f64,
    /// Sinkhorn distance of the final shape to the goal (all particles).
    pub d_final: f64,
    /// (d0 − d_final)/d0, clamped at 0.
    pub normalized_improvement: f64,
}

impl Score {
    /// The score of distances `d0` → `d_final`.
    pub fn new(d0: f64, d_final: f64) -> Self {
        Self { d0, d_final, normalized_improvement: NormalizedImprovement::new(d0, d_final).value() }
    }
}

/// Replay `actions` (`steps × action_dim`, flattened) in `env` from its initial state with `seed`,
/// recording the episode (source `source`, `parameters` in its metadata), and score the final shape.
pub fn replay(
    env: &mut Env<64>,
    seed: u64,
    actions: &[f32],
    goal: &[[f32; 3]],
    variant: &str,
    source: Source,
    parameters: serde_json::Value,
) -> Result<(Score, Trajectory)> {
    env.reset(seed)?;
    let dim = env.action_dim();
    anyhow::ensure!(
        actions.len().is_multiple_of(dim),
        "{} action values are not a whole number of {dim}-value actions",
        actions.len()
    );
    let d0 = distance(env.particles(), goal)?;
    let mut rec = Recorder::new(env, variant, seed, source, parameters, 5);
    for a in actions.chunks(dim).take(env.horizon()) {
        env.step(a)?;
        rec.record(env, a);
    }
    let t = rec.finish(env);
    let d = distance(env.particles(), goal)?;
    Ok((Score::new(d0, d), t))
}

/// Settings of a refinement through the differentiable simulator.
#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct RefineParams {
    /// Adam iterations.
    pub iterations: usize,
    /// Adam learning rate (actions live in [−1, 1]).
    pub lr: f32,
    /// Particles per object of the scene the gradients are taken in (`None`: the task's counts).
    /// The optimised actions are then replayed and scored in the evaluation scene.
    pub particles: Option<usize>,
    /// Points per cloud of the Sinkhorn loss (seeded subsamples of the particles and the goal).
    pub loss_points: usize,
    /// Weight of the fingertip contact term (0: the Sinkhorn loss alone, the paper's TrajOpt).
    pub contact: f64,
}

/// Refine `init` (`steps × action_dim`) toward `goal` by Adam on the Sinkhorn loss of the final
/// particles through the differentiable simulator, in a scene of `p.particles` per object reset with
/// `seed`. Returns the actions of lowest loss (the initial ones included) and the loss curve;
/// `progress` sees every iteration.
pub fn refine(
    kind: TaskKind,
    seed: u64,
    goal: &[[f32; 3]],
    init: &[f32],
    p: &RefineParams,
    mut progress: impl FnMut(&Iteration),
) -> Result<(Vec<f32>, Vec<Iteration>)> {
    let mut env = scene(kind, p.particles, seed)?;
    let params = TrajOptParams {
        lr: p.lr,
        iterations: p.iterations,
        contact: p.contact,
        objective: Objective::Sinkhorn { points: p.loss_points },
        ..TrajOptParams::default()
    };
    let r = trajopt::optimise(&mut env, goal, init, &params, &mut progress)?;
    Ok((r.actions, r.history))
}

/// An episode after [`refine_kept`].
pub struct Kept {
    /// The kept episode's score in the scene it was replayed in.
    pub score: Score,
    /// The kept episode.
    pub trajectory: Trajectory,
    /// Whether the refined actions were kept (false: the initial ones were better).
    pub refined: bool,
    /// The refinement's iterations.
    pub history: Vec<Iteration>,
}

/// Refine `init` ([`refine`] in `kind`'s scene), replay the result in `env` (of `kind`) from `seed` and keep it only when its final
/// shape is at least as near `goal` as `before` (the score of `init` replayed in `env`); otherwise
/// replay and keep `init`. The refinement's gradients may come from a lighter scene
/// (`p.particles`), so its result must also pay off in the scene that is scored (NN-TrajOpt on the
/// first Table 1 run: 0.925 before, 0.856 after, without this check). `eval` and `explore` share it.
#[allow(clippy::too_many_arguments)]
pub fn refine_kept(
    kind: TaskKind,
    env: &mut Env<64>,
    seed: u64,
    goal: &[[f32; 3]],
    init: &[f32],
    before: &Score,
    p: &RefineParams,
    variant: &str,
    source: Source,
    parameters: serde_json::Value,
    progress: impl FnMut(&Iteration),
) -> Result<Kept> {
    let (acts, history) = refine(kind, seed, goal, init, p, progress)?;
    let (score, trajectory) = replay(env, seed, &acts, goal, variant, source, parameters.clone())?;
    if score.d_final <= before.d_final {
        return Ok(Kept { score, trajectory, refined: true, history });
    }
    let (score, trajectory) = replay(env, seed, init, goal, variant, source, parameters)?;
    Ok(Kept { score, trajectory, refined: false, history })
}

/// The flat `steps × action_dim` actions of a recorded trajectory, checked against `kind`'s action
/// size (`what` names the file in the error).
pub fn actions_of(t: &Trajectory, kind: TaskKind, what: &Path) -> Result<Vec<f32>> {
    let dim = kind.spec().action_dim();
    anyhow::ensure!(
        t.meta.task == kind.name(),
        "{}: a trajectory of task {}, not {}",
        what.display(),
        t.meta.task,
        kind.name()
    );
    anyhow::ensure!(
        t.action_dim == dim,
        "{}: actions have {} values, task {} needs {dim}",
        what.display(),
        t.action_dim,
        kind.name()
    );
    Ok(t.actions.clone())
}

/// The commit the binary was built from (`-dirty` when tracked files had uncommitted changes then;
/// `unknown` outside a git checkout), embedded by `build.rs`.
pub fn git_commit() -> String {
    env!("DEXDEFORM_BUILD_COMMIT").to_string()
}

/// FNV-1a digest (16 hex digits) of a file's bytes: results are keyed by content, not by name.
pub fn file_digest(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(crate::learn::digest_bytes(&bytes))
}
