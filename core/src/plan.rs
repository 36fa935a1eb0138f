//! Planning in skill space (the paper's Algorithm 1, `policy/skill/skill_planning.py`): J candidate
//! sequences of M skills are drawn from N(0, I), chained through the skill dynamics from the current
//! scene latent, decoded by the scene VAE and the occupancy decoder at the goal points, and optimised
//! with Adam on the cross-entropy of "object" at those points; the best candidate's skills are decoded
//! into M·K actions by the action decoder (feature `learn`).
//!
//! [`Planner::plan`] is one open-loop plan: each skill's K actions are decoded at the latent the
//! dynamics predict for the start of that skill. [`closed_loop`] is Algorithm 1: observe the
//! simulated scene, encode it, plan, execute the first M skills' M·K actions in the simulator,
//! re-observe and re-plan until the horizon.

use alloc::vec::Vec;

use candle_core::{Device, Result, Tensor, Var, D};

use crate::perception::checkpoint::Adam;
use crate::perception::data::{occupancy_sample, OccupancyConfig};
use crate::perception::decoder::{Queries, OBJECT};
use crate::perception::{OccupancyDecoder, PointBatch, SceneEncoder, SceneVae};
use crate::rng::Pcg32;
use crate::skill::SkillModel;

/// Parameters of the planner.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PlanConfig {
    /// Candidate skill sequences J. Released: 10; default 10.
    pub candidates: usize,
    /// Skills per sequence M. Released: 5; default 5.
    pub skills: usize,
    /// Most Adam iterations of a plan (fewer when `tolerance` stops it early). Released: 1000;
    /// default 300, for time: the released 1000 on every re-plan makes one closed-loop Folding plan
    /// about 30 minutes on two cores (docs/performance-planning.md; there the cold plan used all 300).
    pub iterations: usize,
    /// Adam learning rate. Released: 0.1; default 0.1.
    pub lr: f64,
    /// Seed of the initial skills.
    pub seed: u64,
    /// Early stop: the optimisation ends once the mean objective over candidates has fallen by less
    /// than `tolerance` (relative to its value `window` iterations before) over the last `window`
    /// iterations. 0 never stops early (the released planner). Default 1e-3.
    pub tolerance: f64,
    /// Iterations over which `tolerance` is judged (see there). Default 20.
    pub window: usize,
}

impl PlanConfig {
    /// The released planner (`policy/skill/skill_planning.py`): J = 10, 5 skills, 1000 Adam
    /// iterations at lr 0.1, no early stop.
    pub fn released() -> Self {
        Self { candidates: 10, skills: 5, iterations: 1000, lr: 0.1, seed: 0, tolerance: 0.0, window: 20 }
    }
}

impl Default for PlanConfig {
    fn default() -> Self {
        Self { iterations: 300, tolerance: 1e-3, ..Self::released() }
    }
}

/// The planner's result.
#[derive(Clone, Debug)]
pub struct Plan {
    /// Skills of the best candidate, `[M][Z]`.
    pub skills: Vec<Vec<f32>>,
    /// Its decoded actions, `[M·K][A]` (open loop, at the latents the dynamics predict).
    pub actions: Vec<Vec<f32>>,
    /// Skills of every candidate after optimisation, `[J][M][Z]` (`skills` is `candidates[best]`).
    pub candidates: Vec<Vec<Vec<f32>>>,
    /// Skills of every candidate before optimisation, `[J][M][Z]` (the start sequences and draws).
    pub start: Vec<Vec<Vec<f32>>>,
    /// Index of the best candidate.
    pub best: usize,
    /// Objective of each candidate before optimisation.
    pub initial: Vec<f32>,
    /// Objective of each candidate after optimisation.
    pub last: Vec<f32>,
    /// Mean objective over candidates after every iteration (its length is the iterations run).
    pub history: Vec<f32>,
}

/// The models the planner needs.
#[derive(Clone, Copy, Debug)]
pub struct Planner<'a> {
    /// Scene VAE (its decoder turns latents into triplanes).
    pub vae: &'a SceneVae,
    /// Occupancy decoder.
    pub occupancy: &'a OccupancyDecoder,
    /// Skill dynamics and action decoder.
    pub skill: &'a SkillModel,
}

/// Copies of a planner's models with their weights detached from the autodiff graph (the storage is
/// shared): the planner's backward pass then computes the gradient of the skills only, not of every
/// weight (same bits for the skills). [`Planner::frozen`] makes one, [`FrozenModels::planner`] plans
/// with it.
#[derive(Clone, Debug)]
pub struct FrozenModels {
    vae: SceneVae,
    occupancy: OccupancyDecoder,
    skill: SkillModel,
}

impl FrozenModels {
    /// A planner over the frozen models.
    pub fn planner(&self) -> Planner<'_> {
        Planner { vae: &self.vae, occupancy: &self.occupancy, skill: &self.skill }
    }
}

/// A goal prepared for the planner: the query tables of its points, one copy per candidate, built
/// once and reused by every plan toward the same goal with the same number of candidates.
#[derive(Clone, Debug)]
pub struct PlanGoal {
    queries: Queries,
    candidates: usize,
}

impl PlanGoal {
    /// Prepare `goal` (object points in the unit cube) for `candidates` candidates of `planner`.
    pub fn new(planner: &Planner<'_>, goal: &[[f32; 3]], candidates: usize, dev: &Device) -> Result<Self> {
        let dcfg = planner.occupancy.config();
        let goals: Vec<Vec<[f32; 3]>> = (0..candidates).map(|_| goal.to_vec()).collect();
        Ok(Self { queries: Queries::new(&goals, dcfg.plane_reso, dcfg.padding, dev)?, candidates })
    }

    /// The prepared queries.
    pub fn queries(&self) -> &Queries {
        &self.queries
    }
}

impl Planner<'_> {
    /// Copies of the models with detached weights (see [`FrozenModels`]).
    pub fn frozen(&self) -> FrozenModels {
        FrozenModels {
            vae: self.vae.detached(),
            occupancy: self.occupancy.detached(),
            skill: self.skill.detached(),
        }
    }

    /// Per-candidate objective `[J]`: −mean log p(object) at the goal points under the latent reached
    /// by chaining T from `s0` `[1, S]` through skills `z` `[J, M, Z]`.
    pub fn objective(&self, s0: &Tensor, z: &Tensor, goal: &Queries) -> Result<Tensor> {
        let (j, m, _) = z.dims3()?;
        let mut h = s0.broadcast_as((j, s0.dim(1)?))?.contiguous()?;
        for i in 0..m {
            h = self.skill.dynamics.forward(&h, &z.narrow(1, i, 1)?.squeeze(1)?)?;
        }
        let planes = self.vae.decode(&h)?;
        let logits = self.occupancy.forward(&planes, goal)?;
        let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        logp.narrow(2, OBJECT as usize, 1)?.squeeze(2)?.mean(1)?.neg()
    }

    /// Plan from scene latent `s0` `[1, S]` towards `goal` (object points in the unit cube).
    pub fn plan(&self, s0: &Tensor, goal: &[[f32; 3]], cfg: &PlanConfig) -> Result<Plan> {
        let prepared = PlanGoal::new(self, goal, cfg.candidates, s0.device())?;
        self.frozen().planner().plan_prepared(s0, &prepared, &[], cfg)
    }

    /// Plan from `s0` toward a prepared goal. The initial skills are drawn from N(0, I) with
    /// `cfg.seed` (as [`Planner::plan`]); `starts[j]`, skills `[≤M][Z]`, replaces the first skills of
    /// candidate j (a warm start from an earlier plan, or a recorded skill sequence). Call it on
    /// [`FrozenModels::planner`] to skip the weight gradients.
    pub fn plan_prepared(
        &self,
        s0: &Tensor,
        goal: &PlanGoal,
        starts: &[Vec<Vec<f32>>],
        cfg: &PlanConfig,
    ) -> Result<Plan> {
        if goal.candidates != cfg.candidates {
            candle_core::bail!(
                "plan: goal prepared for {} candidates, config has {}",
                goal.candidates,
                cfg.candidates
            );
        }
        let q = &goal.queries;
        let dev = s0.device();
        let zdim = self.skill.config().latent_dim;
        let mut rng = Pcg32::new(cfg.seed, 0x504c414e);
        let mut init: Vec<f32> = (0..cfg.candidates * cfg.skills * zdim).map(|_| rng.normal_f32()).collect();
        if starts.len() > cfg.candidates {
            candle_core::bail!("plan: {} start sequences for {} candidates", starts.len(), cfg.candidates);
        }
        place_starts(&mut init, starts, cfg.skills, zdim)?;
        let start: Vec<Vec<Vec<f32>>> = init
            .chunks(cfg.skills.max(1) * zdim.max(1))
            .map(|c| c.chunks(zdim.max(1)).map(<[f32]>::to_vec).collect())
            .collect();
        let z = Var::from_tensor(
            &Tensor::from_vec(init, (cfg.candidates, cfg.skills, zdim), dev)?.to_dtype(s0.dtype())?,
        )?;
        let mut opt = Adam::from_vars(alloc::vec![("z".into(), z.clone())], cfg.lr)?;
        let initial: Vec<f32> =
            self.objective(s0, z.as_tensor(), q)?.to_dtype(candle_core::DType::F32)?.to_vec1()?;
        let mut history = Vec::with_capacity(cfg.iterations);
        for _ in 0..cfg.iterations {
            let per = self.objective(s0, z.as_tensor(), q)?;
            let total = per.sum_all()?;
            let grads = total.backward()?;
            opt.step(&grads)?;
            history
                .push(total.to_dtype(candle_core::DType::F32)?.to_scalar::<f32>()? / cfg.candidates as f32);
            if converged(&history, cfg) {
                break;
            }
        }
        let last: Vec<f32> =
            self.objective(s0, z.as_tensor(), q)?.to_dtype(candle_core::DType::F32)?.to_vec1()?;
        let best = last.iter().enumerate().fold(0, |b, (i, &v)| if v < last[b] { i } else { b });
        let zb = z.as_tensor().narrow(0, best, 1)?.squeeze(0)?;
        let actions = self.decode(s0, &zb)?;
        let skills = zb.to_dtype(candle_core::DType::F32)?.to_vec2()?;
        let candidates = z.as_tensor().to_dtype(candle_core::DType::F32)?.to_vec3()?;
        Ok(Plan { skills, actions, candidates, start, best, initial, last, history })
    }

    /// Decode skills `[M, Z]` from `s0` `[1, S]` into `[M·K][A]` actions (open loop).
    pub fn decode(&self, s0: &Tensor, skills: &Tensor) -> Result<Vec<Vec<f32>>> {
        let k = self.skill.config().horizon;
        let mut s = s0.clone();
        let mut out = Vec::new();
        for i in 0..skills.dim(0)? {
            let z = skills.narrow(0, i, 1)?;
            let st = s.unsqueeze(1)?.broadcast_as((1, k, s.dim(1)?))?.contiguous()?;
            let a = self.skill.decode_actions(&z, &st, None)?.squeeze(0)?;
            out.extend(a.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>()?);
            s = self.skill.dynamics.forward(&s, &z)?;
        }
        Ok(out)
    }
}

/// Write start sequences into `init` (`[J·M·Z]`, candidate-major): sequence j's skills become the
/// first skills of candidate j (at most `skills` of them); a skill whose width is not `zdim` is an
/// error (a library or warm start from another model).
fn place_starts(init: &mut [f32], starts: &[Vec<Vec<f32>>], skills: usize, zdim: usize) -> Result<()> {
    for (j, start) in starts.iter().enumerate() {
        for (i, s) in start.iter().take(skills).enumerate() {
            if s.len() != zdim {
                candle_core::bail!(
                    "plan: skill {i} of start sequence {j} has {} values, latent is {zdim}",
                    s.len()
                );
            }
            let at = (j * skills + i) * zdim;
            init[at..at + zdim].copy_from_slice(s);
        }
    }
    Ok(())
}

/// Whether the mean objectives `history` (one per iteration so far) have stopped improving: the last
/// value is no lower than the value `cfg.window` iterations before by `cfg.tolerance` of its size.
pub fn converged(history: &[f32], cfg: &PlanConfig) -> bool {
    if cfg.tolerance <= 0.0 || cfg.window == 0 || history.len() <= cfg.window {
        return false;
    }
    let now = f64::from(history[history.len() - 1]);
    let before = f64::from(history[history.len() - 1 - cfg.window]);
    before - now < cfg.tolerance * before.abs()
}

/// What can go wrong in closed-loop planning.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// A network failed (shapes, weights).
    #[error("planning model at environment step {step}: {source}")]
    Model {
        /// Environment step.
        step: usize,
        /// The error.
        source: candle_core::Error,
    },
    /// The simulator refused an action or diverged.
    #[error("executing the plan: {0}")]
    Env(#[from] crate::task::EnvError),
    /// Scoring a candidate's simulated outcome failed.
    #[error("scoring a candidate at environment step {step}: {source}")]
    Score {
        /// Environment step.
        step: usize,
        /// The error.
        source: crate::metric::SinkhornError,
    },
    /// A decoded action is NaN or infinite.
    #[error("decoded action for environment step {step} has a non-finite value")]
    NonFinite {
        /// Environment step.
        step: usize,
    },
    /// A configuration field is outside its documented range (checked before any work starts).
    #[error("{name} = {value}: expected {expected}")]
    InvalidConfig {
        /// The field.
        name: &'static str,
        /// Its value, as written.
        value: alloc::string::String,
        /// The allowed range.
        expected: &'static str,
    },
}

/// Most candidates J, skills per sequence M and skills simulated for selection: 1,024 (the
/// released planner: 10 and 5). Each candidate skill is a latent the planner optimises.
pub const MAX_PLAN_COUNT: usize = 1024;

/// Most Adam iterations of one plan: 10^6 (the released planner: 1,000). The history is
/// allocated up front.
pub const MAX_PLAN_ITERATIONS: usize = 1_000_000;

fn invalid(name: &'static str, value: impl core::fmt::Display, expected: &'static str) -> PlanError {
    PlanError::InvalidConfig { name, value: alloc::format!("{value}"), expected }
}

impl PlanConfig {
    /// Check the ranges: `candidates` and `skills` 1 to [`MAX_PLAN_COUNT`], `iterations` at most
    /// [`MAX_PLAN_ITERATIONS`], `lr` finite and > 0, `tolerance` finite and ≥ 0, `window` at most
    /// [`MAX_PLAN_ITERATIONS`]; any seed.
    pub fn validate(&self) -> core::result::Result<(), PlanError> {
        if !(1..=MAX_PLAN_COUNT).contains(&self.candidates) {
            return Err(invalid("plan.candidates", self.candidates, "1 to 1024 candidate sequences"));
        }
        if !(1..=MAX_PLAN_COUNT).contains(&self.skills) {
            return Err(invalid("plan.skills", self.skills, "1 to 1024 skills per sequence"));
        }
        if self.iterations > MAX_PLAN_ITERATIONS {
            return Err(invalid("plan.iterations", self.iterations, "0 to 1000000 iterations"));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(invalid("plan.lr", self.lr, "a finite learning rate > 0"));
        }
        if !(self.tolerance.is_finite() && self.tolerance >= 0.0) {
            return Err(invalid(
                "plan.tolerance",
                self.tolerance,
                "a finite fraction ≥ 0 (0: never stop early)",
            ));
        }
        if self.window > MAX_PLAN_ITERATIONS {
            return Err(invalid("plan.window", self.window, "0 to 1000000 iterations"));
        }
        Ok(())
    }
}

/// Parameters of closed-loop planning (Algorithm 1).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ClosedLoopConfig {
    /// The planner's parameters for every re-plan (the seed is offset by the round).
    pub plan: PlanConfig,
    /// Skills executed before re-planning (the paper's M; at most `plan.skills`). Default 1.
    pub execute: usize,
    /// Hand surface points per hand in each observation (as the training data). Default 512.
    pub hand_points: usize,
    /// Environment steps to run (`None`: to the task's horizon).
    pub steps: Option<usize>,
    /// Warm start: every re-plan after the first starts candidate 0 from the previous plan's best
    /// skills not yet executed (shifted by the executed skills, fresh N(0, I) skills appended); the
    /// other candidates are drawn fresh. Released: false; default true.
    pub warm_start: bool,
    /// Most Adam iterations of a warm-started re-plan (`None`: `plan.iterations`). The warm
    /// candidate starts near its optimum, so tens of iterations replace the cold plan's hundreds.
    /// Default 40 (docs/performance-planning.md).
    pub replan_iterations: Option<usize>,
    /// Skills of every candidate simulated from the current state to choose the executed one: the
    /// candidate whose simulated scene ends nearest the goal (Sinkhorn on [`SELECT_POINTS`] points)
    /// is executed. The released planner (`plan_action_emb`) unrolls every candidate's M skills in
    /// the simulator and keeps the best by the task's criterion; 0 chooses by the latent objective
    /// alone. Default 2: 20 steps per candidate, so that selection costs J·20 steps per round
    /// instead of J·50 (docs/performance-planning.md).
    #[serde(default)]
    pub select_skills: usize,
    /// Re-encode the observed scene every this many steps while a skill runs and decode its actions
    /// at that latent. The released planner re-encodes at every step (`state2hidden` in
    /// `unroll_action_emb`); default 5, the demonstrations' frame stride, at which the action decoder
    /// saw its training latents. 0 decodes open loop at the latents the dynamics predict.
    #[serde(default)]
    pub observe_every: usize,
    /// Start candidates from the skill library's sequences at the current step (see
    /// [`SkillLibrary`]): after the warm candidate, up to J − 2 of them, those with the lowest
    /// objective first; at least one candidate stays a fresh N(0, I) draw. Each library-started
    /// candidate also competes for execution as drawn, unoptimised. Released: false (every
    /// candidate from N(0, I)); default true.
    #[serde(default)]
    pub library: bool,
    /// Plan the whole episode at once: one plan, at the first step, of as many skills as fill the
    /// steps left (⌈steps / K⌉, replacing `plan.skills` and `execute`), all executed; with
    /// `select_skills` > 0 every candidate is simulated over all of them and the one ending nearest
    /// the goal is executed. Cheaper than re-planning after every skill (J episodes simulated per
    /// plan instead of J per skill); the scene is still re-encoded every `observe_every` steps while
    /// the skills run. Default false.
    #[serde(default)]
    pub whole_horizon: bool,
}

/// Points per cloud when scoring candidates' simulated outcomes (a selection, not the reported score).
pub const SELECT_POINTS: usize = 1000;

impl ClosedLoopConfig {
    /// The released closed loop: [`PlanConfig::released`] for every re-plan, one skill executed
    /// per round, no warm start.
    pub fn released() -> Self {
        Self {
            plan: PlanConfig::released(),
            execute: 1,
            hand_points: 512,
            steps: None,
            warm_start: false,
            replan_iterations: None,
            select_skills: PlanConfig::released().skills,
            observe_every: 1,
            library: false,
            whole_horizon: false,
        }
    }
}

impl ClosedLoopConfig {
    /// Check the ranges: the plan's ([`PlanConfig::validate`]), `execute` at least 1 (values above
    /// `plan.skills` run all the skills), `hand_points` 1 to 10^6, `steps` (when given) 1 to 10^6,
    /// `replan_iterations` and `observe_every` at most 10^6, `select_skills` at most
    /// [`MAX_PLAN_COUNT`].
    pub fn validate(&self) -> core::result::Result<(), PlanError> {
        self.plan.validate()?;
        if !(1..=MAX_PLAN_COUNT).contains(&self.execute) {
            return Err(invalid("execute", self.execute, "1 to 1024 skills executed per plan"));
        }
        if !(1..=1_000_000).contains(&self.hand_points) {
            return Err(invalid("hand_points", self.hand_points, "1 to 1000000 points per hand"));
        }
        if let Some(s) = self.steps {
            if !(1..=1_000_000).contains(&s) {
                return Err(invalid("steps", s, "1 to 1000000 environment steps"));
            }
        }
        if let Some(r) = self.replan_iterations {
            if r > MAX_PLAN_ITERATIONS {
                return Err(invalid("replan_iterations", r, "0 to 1000000 iterations"));
            }
        }
        if self.select_skills > MAX_PLAN_COUNT {
            return Err(invalid("select_skills", self.select_skills, "0 (latent objective) to 1024 skills"));
        }
        if self.observe_every > 1_000_000 {
            return Err(invalid("observe_every", self.observe_every, "0 (open loop) to 1000000 steps"));
        }
        Ok(())
    }
}

impl Default for ClosedLoopConfig {
    fn default() -> Self {
        Self {
            plan: PlanConfig::default(),
            warm_start: true,
            replan_iterations: Some(40),
            select_skills: 2,
            observe_every: 5,
            library: true,
            ..Self::released()
        }
    }
}

/// One round of closed-loop planning.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Round {
    /// Environment step at which the round planned.
    pub step: usize,
    /// Objective of the chosen candidate before and after optimisation.
    pub objective: (f32, f32),
    /// Actions executed.
    pub executed: usize,
    /// Adam iterations the plan ran.
    pub iterations: usize,
    /// The executed sequence's index in the pool: the J optimised candidates, then the
    /// library-started candidates as drawn (in `library` order) that optimisation changed; an
    /// unchanged one (0 iterations) is in the pool once.
    #[serde(default)]
    pub chosen: usize,
    /// Simulated Sinkhorn distance to the goal of every pool entry (empty: chosen by the objective).
    #[serde(default)]
    pub selection: Vec<f64>,
    /// The library episode each library-started candidate came from, in candidate order after the
    /// warm candidate (if any).
    #[serde(default)]
    pub library: Vec<usize>,
}

/// Skill sequences of recorded episodes: per episode, the skill encoder's posterior means of its
/// consecutive skills, `[skills][Z]`, skill i covering steps i·K … (i + 1)·K. `dexdeform train
/// skill` stores the library of its training episodes beside the model; the planner starts
/// candidates from the sequences at the step it plans from (a data-driven stand-in for the learned
/// skill prior of the original's optional `SkillNetPrior`: N(0, I) draws rarely decode into the
/// coordinated motions a few demonstrations show).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SkillLibrary {
    /// `[episode][skill][Z]`.
    pub episodes: Vec<Vec<Vec<f32>>>,
}

impl SkillLibrary {
    /// The sequences of at most `m` skills starting at environment step `step` (skills of K steps):
    /// `(episode, skills)` for every episode that has a skill starting there.
    pub fn at(&self, step: usize, k: usize, m: usize) -> Vec<(usize, Vec<Vec<f32>>)> {
        if k == 0 || !step.is_multiple_of(k) {
            return Vec::new();
        }
        let i = step / k;
        self.episodes
            .iter()
            .enumerate()
            .filter(|(_, e)| i < e.len())
            .map(|(n, e)| (n, e[i..(i + m).min(e.len())].to_vec()))
            .collect()
    }
}

/// The scene latent `[1, S]` (VAE posterior mean) of the environment's current scene, encoded as
/// the training data are: `oc.object_points` particles and `oc.hand_points` of `per_hand` hand
/// surface points per hand, drawn with seed `seed`.
pub fn scene_latent<const N: usize>(
    env: &crate::task::Env<N>,
    encoder: &SceneEncoder,
    vae: &SceneVae,
    oc: &OccupancyConfig,
    per_hand: usize,
    seed: u64,
) -> Result<Tensor> {
    let obs = env.observe(per_hand, seed);
    let (mut objects, mut hands) = (Vec::new(), Vec::new());
    for (p, &l) in obs.points.iter().zip(&obs.labels) {
        if l >= crate::task::HAND_LABEL {
            hands.push(*p);
        } else {
            objects.push(*p);
        }
    }
    let oc = OccupancyConfig { queries: 0, ..*oc };
    let s = occupancy_sample(&objects, &hands, &oc, &mut Pcg32::new(seed, 1));
    let dev = candle_core::Device::Cpu;
    let planes = encoder
        .forward(&PointBatch { points: alloc::vec![s.points], labels: alloc::vec![s.labels] }, &dev)?;
    Ok(vae.encode(&planes)?.0)
}

/// Execute the first `steps` actions of skills `zs` `[M][Z]` in `env`, from the scene whose latent
/// is `s0`: every `cfg.observe_every` steps the scene is re-observed and encoded and the actions are
/// decoded at that latent (0: open loop, at the latents the dynamics predict from `s0`). Actions are
/// executed within [−1, 1]. The same state, skills and config give the same steps, bit for bit.
#[allow(clippy::too_many_arguments)]
fn execute_skills<const N: usize>(
    env: &mut crate::task::Env<N>,
    encoder: &SceneEncoder,
    planner: &Planner<'_>,
    s0: &Tensor,
    zs: &[Vec<f32>],
    steps: usize,
    oc: &OccupancyConfig,
    cfg: &ClosedLoopConfig,
    on_step: &mut dyn FnMut(&crate::task::Env<N>, &[f32]),
) -> core::result::Result<(), PlanError> {
    let k = planner.skill.config().horizon;
    let start = env.step_index();
    let model = |source| PlanError::Model { step: start, source };
    let dev = s0.device();
    let mut s = s0.clone();
    let mut open = Vec::new();
    if cfg.observe_every == 0 {
        let flat: Vec<f32> = zs.iter().flatten().copied().collect();
        let z = Tensor::from_vec(flat, (zs.len(), zs.first().map_or(0, Vec::len)), dev).map_err(model)?;
        open = planner.decode(s0, &z).map_err(model)?;
    }
    for i in 0..steps.min(zs.len() * k) {
        let a = if cfg.observe_every == 0 {
            open[i].clone()
        } else {
            if i > 0 && i.is_multiple_of(cfg.observe_every) {
                let seed = cfg.plan.seed ^ (0x4f42_5345_0000 + env.step_index() as u64);
                s = scene_latent(env, encoder, planner.vae, oc, cfg.hand_points, seed).map_err(model)?;
            }
            let z = Tensor::from_slice(&zs[i / k], (1, zs[i / k].len()), dev).map_err(model)?;
            let p = if planner.skill.decoder.takes_proprio() {
                let p = crate::skill::proprioception(env.hands());
                let n = p.len();
                Some(Tensor::from_vec(p, (1, n), dev).map_err(model)?)
            } else {
                None
            };
            let a = planner.skill.decoder.forward(&s, &z, &[i % k], p.as_ref()).map_err(model)?;
            a.squeeze(0).and_then(|a| a.to_vec1::<f32>()).map_err(model)?
        };
        if a.iter().any(|x| !x.is_finite()) {
            return Err(PlanError::NonFinite { step: env.step_index() });
        }
        // Executed within [−1, 1], the range of every recorded action (teleop and the scripts
        // clamp to it): the decoder's output is unbounded, and skills optimised away from the
        // prior decoded to |a| ≈ 2 on average, which drove the free base off the scene (the
        // environment, like the original, does not clamp the base's translation and rotation).
        let a: Vec<f32> = a.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
        env.step(&a)?;
        on_step(env, &a);
    }
    Ok(())
}

/// Execute the whole skill sequence `zs` `[M][Z]` from the environment's current state, decoded
/// as [`closed_loop`] decodes a chosen candidate (`cfg.observe_every`, actions within [−1, 1]),
/// without planning. With a training episode's library sequence this measures how closely the
/// skill model reproduces that demonstration: the ceiling of every plan made of recorded skills.
#[allow(clippy::too_many_arguments)]
pub fn execute_sequence<const N: usize>(
    env: &mut crate::task::Env<N>,
    encoder: &SceneEncoder,
    planner: &Planner<'_>,
    zs: &[Vec<f32>],
    oc: &OccupancyConfig,
    cfg: &ClosedLoopConfig,
    on_step: &mut dyn FnMut(&crate::task::Env<N>, &[f32]),
) -> core::result::Result<(), PlanError> {
    cfg.validate()?;
    let step = env.step_index();
    let s0 = scene_latent(env, encoder, planner.vae, oc, cfg.hand_points, cfg.plan.seed)
        .map_err(|source| PlanError::Model { step, source })?;
    let end = cfg.steps.unwrap_or(env.horizon()).min(env.horizon());
    let n = (zs.len() * planner.skill.config().horizon).min(end.saturating_sub(step));
    execute_skills(env, encoder, planner, &s0, zs, n, oc, cfg, on_step)
}

/// Algorithm 1: until `cfg.steps` (or the horizon), encode the scene, plan toward `goal`, decode the
/// first `cfg.execute` skills into actions and execute them in `env`; `on_step` sees every executed
/// step. With `cfg.library`, candidates start from `library`'s sequences at each round's step.
/// Returns the rounds.
pub fn closed_loop<const N: usize>(
    env: &mut crate::task::Env<N>,
    encoder: &SceneEncoder,
    planner: &Planner<'_>,
    goal: &[[f32; 3]],
    oc: &OccupancyConfig,
    cfg: &ClosedLoopConfig,
    library: &SkillLibrary,
    on_step: &mut dyn FnMut(&crate::task::Env<N>, &[f32]),
) -> core::result::Result<Vec<Round>, PlanError> {
    cfg.validate()?;
    let end = cfg.steps.unwrap_or(env.horizon()).min(env.horizon());
    let k = planner.skill.config().horizon;
    let frozen = planner.frozen();
    let fast = frozen.planner();
    let prepared = PlanGoal::new(planner, goal, cfg.plan.candidates, &Device::Cpu)
        .map_err(|source| PlanError::Model { step: env.step_index(), source })?;
    let mut rounds = Vec::new();
    let mut warm: Vec<Vec<f32>> = Vec::new();
    while env.step_index() < end {
        let step = env.step_index();
        let model = |source| PlanError::Model { step, source };
        let seed = cfg.plan.seed.wrapping_add(rounds.len() as u64);
        let s0 = scene_latent(env, encoder, planner.vae, oc, cfg.hand_points, seed).map_err(model)?;
        let mut pc = PlanConfig { seed, ..cfg.plan };
        let (execute, select) = if cfg.whole_horizon {
            pc.skills = (end - step).div_ceil(k.max(1)).clamp(1, MAX_PLAN_COUNT);
            (pc.skills, if cfg.select_skills > 0 { pc.skills } else { 0 })
        } else {
            (cfg.execute.clamp(1, pc.skills.max(1)), cfg.select_skills.min(pc.skills))
        };
        if !warm.is_empty() {
            pc.iterations = cfg.replan_iterations.unwrap_or(cfg.plan.iterations);
        }
        let mut starts: Vec<Vec<Vec<f32>>> = Vec::new();
        if !warm.is_empty() {
            starts.push(warm.clone());
        }
        let mut from_library = Vec::new();
        let slots = pc.candidates.saturating_sub(starts.len() + 1);
        if cfg.library && slots > 0 {
            let mut seeds = library.at(step, k, pc.skills);
            if seeds.len() > slots {
                // Keep the sequences with the lowest objective (missing skills: the prior mean).
                let zdim = planner.skill.config().latent_dim;
                let mut flat = alloc::vec![0.0f32; seeds.len() * pc.skills * zdim];
                let seqs: Vec<Vec<Vec<f32>>> = seeds.iter().map(|(_, q)| q.clone()).collect();
                place_starts(&mut flat, &seqs, pc.skills, zdim).map_err(model)?;
                let goal_d = PlanGoal::new(planner, goal, seeds.len(), &Device::Cpu).map_err(model)?;
                let z =
                    Tensor::from_vec(flat, (seeds.len(), pc.skills, zdim), &Device::Cpu).map_err(model)?;
                let obj: Vec<f32> = fast
                    .objective(&s0, &z, goal_d.queries())
                    .and_then(|o| o.to_dtype(candle_core::DType::F32))
                    .and_then(|o| o.to_vec1())
                    .map_err(model)?;
                let mut order: Vec<usize> = (0..seeds.len()).collect();
                order.sort_by(|&a, &b| obj[a].total_cmp(&obj[b]).then(a.cmp(&b)));
                let keep: Vec<_> = order[..slots].iter().map(|&j| seeds[j].clone()).collect();
                seeds = keep;
            }
            for (n, seq) in seeds {
                from_library.push(n);
                starts.push(seq);
            }
        }
        let plan = fast.plan_prepared(&s0, &prepared, &starts, &pc).map_err(model)?;
        // The pool the executed sequence is chosen from: the J optimised candidates, then every
        // library-started one as it was drawn (optimising a recorded skill sequence toward the
        // goal's occupancy can leave the region where the decoder reproduces recorded motions).
        let first_library = starts.len() - from_library.len();
        let mut pool: Vec<(&[Vec<f32>], f32, f32)> = plan
            .candidates
            .iter()
            .zip(plan.initial.iter().zip(&plan.last))
            .map(|(c, (&i, &l))| (c.as_slice(), i, l))
            .collect();
        for j in first_library..starts.len() {
            // A start the optimiser left unchanged (0 iterations, or a converged candidate) is
            // already in the pool: simulating it twice would choose the same sequence at twice the cost.
            if pool.iter().any(|p| p.0 == plan.start[j].as_slice()) {
                continue;
            }
            pool.push((plan.start[j].as_slice(), plan.initial[j], plan.initial[j]));
        }
        let mut selection = Vec::new();
        let chosen = if select > 0 && pool.len() > 1 {
            // The env's own goal (if any) is set aside: its per-step reward would cost a Sinkhorn
            // score on every simulated step.
            let own_goal = env.goal().map(<[_]>::to_vec);
            env.set_goal(None)?;
            let saved = env.get_state();
            let n = (select * k).min(end - step);
            for (zs, _, _) in &pool {
                env.set_state(&saved)?;
                execute_skills(env, encoder, &fast, &s0, zs, n, oc, cfg, &mut |_, _| {})?;
                let d = crate::metric::sinkhorn::score_against(
                    env.particles(),
                    goal,
                    SELECT_POINTS,
                    &crate::metric::SinkhornParams::default(),
                )
                .map_err(|source| PlanError::Score { step, source })?;
                selection.push(d);
            }
            env.set_state(&saved)?;
            env.set_goal(own_goal)?;
            selection.iter().enumerate().fold(0, |b, (i, &d)| if d < selection[b] { i } else { b })
        } else {
            pool.iter().enumerate().fold(0, |b, (i, p)| if p.2 < pool[b].2 { i } else { b })
        };
        let (zs, objective0, objective1) = (pool[chosen].0.to_vec(), pool[chosen].1, pool[chosen].2);
        let zs = &zs;
        let n = (execute * k).min(end - step).min(zs.len() * k);
        execute_skills(env, encoder, &fast, &s0, zs, n, oc, cfg, on_step)?;
        rounds.push(Round {
            step,
            objective: (objective0, objective1),
            executed: n,
            iterations: plan.history.len(),
            chosen,
            selection,
            library: from_library,
        });
        if n == 0 {
            break;
        }
        if cfg.warm_start {
            // Skills fully executed are dropped; a partly executed one (a cut budget) ends the loop.
            warm = zs.get(execute..).map(<[_]>::to_vec).unwrap_or_default();
        }
    }
    Ok(rounds)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::{OccupancyDecoderConfig, SceneVaeConfig};
    use crate::skill::{SkillConfig, SkillEncoderKind};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn models(vm: &VarMap) -> (SceneVae, OccupancyDecoder, SkillModel) {
        let vb = crate::perception::checkpoint::seeded_var_builder(vm, 0, DType::F32, &Device::Cpu);
        let vae = SceneVae::new(
            SceneVaeConfig {
                c_dim: 8,
                plane_reso: 8,
                channels: alloc::vec![8, 16],
                z_dim: 16,
                kl_weight: 1e-4,
            },
            vb.pp("vae"),
        )
        .unwrap();
        let occ = OccupancyDecoder::new(
            OccupancyDecoderConfig { c_dim: 8, hidden: 16, blocks: 3, plane_reso: 8, padding: 0.1 },
            vb.pp("occ"),
        )
        .unwrap();
        let mut sc = SkillConfig::small(3);
        sc.state_dim = 16;
        sc.latent_dim = 8;
        sc.encoder = SkillEncoderKind::Mlp;
        sc.dynamics_hidden = alloc::vec![32, 32];
        sc.decoder_hidden = alloc::vec![32, 32];
        let skill = SkillModel::new(sc, vb.pp("skill")).unwrap();
        (vae, occ, skill)
    }

    #[test]
    fn out_of_range_configs_are_refused() {
        assert!(ClosedLoopConfig::default().validate().is_ok());
        assert!(ClosedLoopConfig::released().validate().is_ok());
        let d = ClosedLoopConfig::default();
        for (c, name) in [
            (ClosedLoopConfig { plan: PlanConfig { candidates: 0, ..d.plan }, ..d }, "plan.candidates"),
            (ClosedLoopConfig { plan: PlanConfig { skills: 0, ..d.plan }, ..d }, "plan.skills"),
            (ClosedLoopConfig { plan: PlanConfig { lr: f64::NAN, ..d.plan }, ..d }, "plan.lr"),
            (ClosedLoopConfig { plan: PlanConfig { tolerance: -1.0, ..d.plan }, ..d }, "plan.tolerance"),
            (
                ClosedLoopConfig { plan: PlanConfig { iterations: usize::MAX, ..d.plan }, ..d },
                "plan.iterations",
            ),
            (ClosedLoopConfig { execute: 0, ..d }, "execute"),
            (ClosedLoopConfig { steps: Some(0), ..d }, "steps"),
            (ClosedLoopConfig { hand_points: 0, ..d }, "hand_points"),
        ] {
            match c.validate() {
                Err(PlanError::InvalidConfig { name: n, .. }) => assert_eq!(n, name),
                other => panic!("{name}: {other:?}"),
            }
        }
        let e = ClosedLoopConfig { execute: 0, ..d }.validate().unwrap_err();
        assert_eq!(e.to_string(), "execute = 0: expected 1 to 1024 skills executed per plan");
    }

    #[test]
    fn planning_lowers_its_objective_and_is_deterministic() {
        // Untrained models still define a smooth objective: 60 Adam steps (lr 0.1) on 4 candidates
        // must lower the mean objective by at least 20 % and the chosen candidate must be no worse
        // than the best initial one was.
        let vm = VarMap::new();
        let (vae, occ, skill) = models(&vm);
        let planner = Planner { vae: &vae, occupancy: &occ, skill: &skill };
        let mut rng = Pcg32::new(3, 0);
        let s0 =
            Tensor::from_vec((0..16).map(|_| rng.normal_f32()).collect::<Vec<f32>>(), (1, 16), &Device::Cpu)
                .unwrap();
        let goal: Vec<[f32; 3]> = (0..64)
            .map(|_| [rng.range_f32(0.4, 0.6), rng.range_f32(0.0, 0.1), rng.range_f32(0.4, 0.6)])
            .collect();
        let cfg = PlanConfig {
            candidates: 4,
            skills: 2,
            iterations: 60,
            lr: 0.1,
            seed: 7,
            ..PlanConfig::released()
        };
        let plan = planner.plan(&s0, &goal, &cfg).unwrap();
        let m0 = plan.initial.iter().sum::<f32>() / 4.0;
        let m1 = plan.last.iter().sum::<f32>() / 4.0;
        std::println!("objective {m0} → {m1}");
        assert!(m1 < 0.8 * m0, "mean objective {m0} → {m1}");
        let best0 = plan.initial.iter().copied().fold(f32::INFINITY, f32::min);
        assert!(plan.last[plan.best] <= best0, "{:?} vs {:?}", plan.last, plan.initial);
        assert_eq!(plan.actions.len(), 2 * 10);
        assert_eq!(plan.actions[0].len(), 3);
        assert_eq!(plan.skills.len(), 2);
        let again = planner.plan(&s0, &goal, &cfg).unwrap();
        assert_eq!(again.actions, plan.actions);
    }

    fn tiny_problem() -> (Tensor, Vec<[f32; 3]>) {
        let mut rng = Pcg32::new(3, 0);
        let s0 =
            Tensor::from_vec((0..16).map(|_| rng.normal_f32()).collect::<Vec<f32>>(), (1, 16), &Device::Cpu)
                .unwrap();
        let goal: Vec<[f32; 3]> = (0..64)
            .map(|_| [rng.range_f32(0.4, 0.6), rng.range_f32(0.0, 0.1), rng.range_f32(0.4, 0.6)])
            .collect();
        (s0, goal)
    }

    #[test]
    fn frozen_weights_give_the_skills_the_same_gradient_bits() {
        // Detaching the weights must only skip the weight gradients: the skills' gradient is the
        // same bits as with the weights tracked (the planner's results do not change).
        let vm = VarMap::new();
        let (vae, occ, skill) = models(&vm);
        let planner = Planner { vae: &vae, occupancy: &occ, skill: &skill };
        let frozen = planner.frozen();
        let (s0, goal) = tiny_problem();
        let g = PlanGoal::new(&planner, &goal, 3, &Device::Cpu).unwrap();
        let mut rng = Pcg32::new(5, 0);
        let z = Var::from_tensor(
            &Tensor::from_vec(
                (0..3 * 2 * 8).map(|_| rng.normal_f32()).collect::<Vec<f32>>(),
                (3, 2, 8),
                &Device::Cpu,
            )
            .unwrap(),
        )
        .unwrap();
        let grad = |p: &Planner<'_>| -> (Vec<f32>, usize) {
            let gs =
                p.objective(&s0, z.as_tensor(), g.queries()).unwrap().sum_all().unwrap().backward().unwrap();
            let dz = gs.get(z.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let weights = vm.all_vars().iter().filter(|v| gs.get(v.as_tensor()).is_some()).count();
            (dz, weights)
        };
        let (tracked, tracked_weights) = grad(&planner);
        let (fast, fast_weights) = grad(&frozen.planner());
        assert!(tracked.iter().any(|&x| x != 0.0));
        assert_eq!(fast, tracked);
        assert!(tracked_weights > 0, "the tracked models give their weights gradients");
        assert_eq!(fast_weights, 0, "the frozen models give no weight a gradient");
    }

    #[test]
    fn early_stop_ends_a_plan_once_the_objective_flattens() {
        let cfg = PlanConfig { tolerance: 0.01, window: 3, ..PlanConfig::default() };
        assert!(!converged(&[5.0, 4.0, 3.0], &cfg), "not before a full window");
        assert!(!converged(&[5.0, 4.0, 3.0, 2.0], &cfg), "fell by 60 % over the window");
        assert!(converged(&[5.0, 4.0, 3.0, 2.99, 2.98, 2.975], &cfg), "fell by 0.8 % over the window");
        assert!(!converged(&[5.0, 4.0, 3.0, 2.99, 2.98, 2.975], &PlanConfig { tolerance: 0.0, ..cfg }));
        // On the tiny models: the early-stopped plan follows the full run's path and stops at the
        // first iteration where `converged` holds on that path. (Quality: on this problem, whose
        // objective keeps falling, stopping at 3 % over 20 iterations ends at 0.55 against 0.38 after
        // 400; on trained models see docs/performance-planning.md.)
        let vm = VarMap::new();
        let (vae, occ, skill) = models(&vm);
        let planner = Planner { vae: &vae, occupancy: &occ, skill: &skill };
        let (s0, goal) = tiny_problem();
        let full =
            PlanConfig { candidates: 4, skills: 2, iterations: 400, seed: 7, ..PlanConfig::released() };
        let stopped = PlanConfig { tolerance: 3e-2, window: 20, ..full };
        let a = planner.plan(&s0, &goal, &full).unwrap();
        let b = planner.plan(&s0, &goal, &stopped).unwrap();
        std::println!(
            "full {} its → {}; early stop {} its → {}",
            a.history.len(),
            a.last[a.best],
            b.history.len(),
            b.last[b.best]
        );
        assert_eq!(a.history.len(), 400);
        let n = b.history.len();
        assert!(n < 400, "stopped after {n}");
        assert_eq!(b.history[..], a.history[..n], "the same path until it stops");
        assert!(converged(&a.history[..n], &stopped), "stopped where the criterion holds");
        assert!((1..n).all(|m| !converged(&a.history[..m], &stopped)), "and not before");
    }

    #[test]
    fn a_warm_start_replaces_exactly_the_first_candidate_with_the_remaining_skills() {
        // After executing the first skill of a plan (here: its latent, T(s0, z1)), a warm-started
        // re-plan starts candidate 0 from the plan's remaining skills (the rest from N(0, I)), and the
        // other candidates are the cold re-plan's, draw for draw and iteration for iteration
        // (candidates are optimised independently). Whether starting there pays on trained models
        // is measured, not asserted: on these random tiny models it does not (after 10 iterations
        // 1.70 warm against 1.68 cold; the same from 60 on).
        let vm = VarMap::new();
        let (vae, occ, skill) = models(&vm);
        let planner = Planner { vae: &vae, occupancy: &occ, skill: &skill };
        let (s0, goal) = tiny_problem();
        let cold = PlanConfig { candidates: 4, skills: 3, iterations: 60, seed: 7, ..PlanConfig::released() };
        let first = planner.plan(&s0, &goal, &cold).unwrap();
        let z1 = Tensor::from_vec(first.skills[0].clone(), (1, 8), &Device::Cpu).unwrap();
        let s1 = skill.dynamics.forward(&s0, &z1).unwrap();
        let g = PlanGoal::new(&planner, &goal, 4, &Device::Cpu).unwrap();
        let fast = planner.frozen();
        let replan = PlanConfig { seed: 8, iterations: 10, ..cold };
        let c = fast.planner().plan_prepared(&s1, &g, &[], &replan).unwrap();
        let w = fast.planner().plan_prepared(&s1, &g, &[first.skills[1..].to_vec()], &replan).unwrap();
        assert_eq!(w.history.len(), 10);
        assert_ne!(w.initial[0], c.initial[0], "candidate 0 starts elsewhere");
        assert_eq!(w.initial[1..], c.initial[1..]);
        assert_eq!(w.last[1..], c.last[1..]);
        // A warm-start skill of the wrong width is refused.
        let wide = alloc::vec![alloc::vec![0.0f32; 9]];
        assert!(fast.planner().plan_prepared(&s1, &g, &[wide], &replan).is_err());
    }

    #[cfg(feature = "rayon")]
    #[test]
    fn plans_are_the_same_bits_on_one_and_two_threads() {
        let vm = VarMap::new();
        let (vae, occ, skill) = models(&vm);
        let planner = Planner { vae: &vae, occupancy: &occ, skill: &skill };
        let (s0, goal) = tiny_problem();
        let cfg = PlanConfig { candidates: 4, skills: 2, iterations: 30, seed: 7, ..PlanConfig::default() };
        let on = |t: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
                .install(|| planner.plan(&s0, &goal, &cfg).unwrap())
        };
        let (one, two) = (on(1), on(2));
        assert_eq!(one.history, two.history);
        assert_eq!(one.actions, two.actions);
        assert_eq!(one.skills, two.skills);
    }

    /// A tiny scene encoder and a 26-action skill model for closed loops on the Folding scene.
    fn closed_loop_models(vm: &VarMap) -> (SceneEncoder, SceneVae, OccupancyDecoder, SkillModel) {
        use crate::perception::SceneEncoderConfig;
        let vb = crate::perception::checkpoint::seeded_var_builder(vm, 1, DType::F32, &Device::Cpu);
        let enc = SceneEncoder::new(
            SceneEncoderConfig {
                hidden: 8,
                c_dim: 8,
                blocks: 2,
                plane_reso: 8,
                unet_depth: 2,
                unet_filters: 4,
                padding: 0.1,
            },
            vb.pp("enc"),
        )
        .unwrap();
        let (vae, occ, _) = models(vm);
        let mut sc = SkillConfig::small(26);
        sc.state_dim = 16;
        sc.latent_dim = 8;
        sc.dynamics_hidden = alloc::vec![16];
        sc.decoder_hidden = alloc::vec![16];
        // The decoder without the step input: with these seeded weights its candidates reach the
        // wrapper within the tests' 10 steps (with the one-hot step all four left it untouched and
        // the selection had nothing to choose between). The phase path is tested in skill::tests.
        sc.phase = false;
        let skill = SkillModel::new(sc, vb.pp("skill26")).unwrap();
        (enc, vae, occ, skill)
    }

    /// The Folding scene at 200 particles, a goal line of 32 points and small observations.
    fn closed_loop_scene() -> (crate::task::EnvParams, Vec<[f32; 3]>, OccupancyConfig) {
        let params = crate::task::EnvParams { particles_per_object: Some(200), ..Default::default() };
        let goal: Vec<[f32; 3]> = (0..32).map(|i| [0.4 + 0.005 * i as f32, 0.05, 0.6]).collect();
        (params, goal, OccupancyConfig { object_points: 64, hand_points: 32, ..Default::default() })
    }

    #[test]
    fn closed_loop_replans_from_the_simulated_scene_until_the_step_budget() {
        use crate::task::{Env, TaskKind};
        let vm = VarMap::new();
        let (enc, vae, occ, skill) = closed_loop_models(&vm);
        let planner = Planner { vae: &vae, occupancy: &occ, skill: &skill };
        let (params, goal, oc) = closed_loop_scene();
        let cfg = ClosedLoopConfig {
            plan: PlanConfig {
                candidates: 2,
                skills: 2,
                iterations: 3,
                lr: 0.1,
                seed: 4,
                ..PlanConfig::released()
            },
            execute: 1,
            hand_points: 64,
            steps: Some(12),
            select_skills: 0,
            observe_every: 0,
            ..ClosedLoopConfig::released()
        };
        let run = || {
            let mut env = Env::<64>::new(TaskKind::Folding, params.clone()).unwrap();
            let mut acts = Vec::new();
            let rounds = closed_loop(
                &mut env,
                &enc,
                &planner,
                &goal,
                &oc,
                &cfg,
                &SkillLibrary::default(),
                &mut |_, a| acts.push(a.to_vec()),
            )
            .unwrap();
            (rounds, acts, env.particle_state().clone())
        };
        let (rounds, acts, state) = run();
        // K = 10, one skill per round: plans at steps 0 and 10, the second one cut at the budget.
        assert_eq!(
            rounds.iter().map(|r| (r.step, r.executed, r.iterations)).collect::<Vec<_>>(),
            [(0, 10, 3), (10, 2, 3)]
        );
        assert_eq!(acts.len(), 12);
        assert!(acts.iter().all(|a| a.len() == 26));
        // The second round planned from the re-observed scene: its actions are not the first plan's.
        let mut env = Env::<64>::new(TaskKind::Folding, params.clone()).unwrap();
        let s0 = scene_latent(&env, &enc, &vae, &oc, 64, 4).unwrap();
        let open = planner.plan(&s0, &goal, &PlanConfig { seed: 4, ..cfg.plan }).unwrap();
        // Executed within [−1, 1].
        let clamped = |v: &[Vec<f32>]| -> Vec<Vec<f32>> {
            v.iter().map(|a| a.iter().map(|x| x.clamp(-1.0, 1.0)).collect()).collect()
        };
        assert_eq!(clamped(&open.actions[..10]), acts[..10]);
        assert_ne!(clamped(&open.actions[10..12]), acts[10..12]);
        assert!(acts.iter().flatten().all(|x| (-1.0..=1.0).contains(x)));
        env.step(&acts[0]).unwrap();
        let (again, acts2, state2) = run();
        assert_eq!((again, acts2, state2), (rounds, acts, state));
    }

    #[test]
    fn closed_loop_executes_the_candidate_whose_simulated_outcome_is_nearest_the_goal() {
        // Three candidates, each simulated for one skill with the scene re-encoded every 5 steps;
        // the executed one is the nearest to the goal, and executing it reproduces its simulated
        // outcome bit for bit (the same state, skills and observation seeds).
        use crate::task::{Env, TaskKind};
        let vm = VarMap::new();
        let (enc, vae, occ, skill) = closed_loop_models(&vm);
        let planner = Planner { vae: &vae, occupancy: &occ, skill: &skill };
        let (params, goal, oc) = closed_loop_scene();
        let cfg = ClosedLoopConfig {
            plan: PlanConfig { candidates: 3, skills: 2, iterations: 2, seed: 9, ..PlanConfig::released() },
            execute: 1,
            hand_points: 64,
            steps: Some(10),
            select_skills: 1,
            observe_every: 5,
            library: true,
            ..ClosedLoopConfig::released()
        };
        // One recorded episode of two skills: it starts candidate 0 of the first round.
        let lib = SkillLibrary { episodes: alloc::vec![alloc::vec![alloc::vec![0.3f32; 8]; 2]] };
        let mut env = Env::<64>::new(TaskKind::Folding, params.clone()).unwrap();
        let mut acts = Vec::new();
        let rounds =
            closed_loop(&mut env, &enc, &planner, &goal, &oc, &cfg, &lib, &mut |_, a| acts.push(a.to_vec()))
                .unwrap();
        assert_eq!(rounds.len(), 1);
        let r = &rounds[0];
        assert_eq!(r.library, [0]);
        // Pool: the 3 optimised candidates and the library-started one as drawn.
        assert_eq!(r.selection.len(), 4);
        assert!(r.selection.iter().any(|&d| d != r.selection[0]), "candidates differ: {:?}", r.selection);
        let min = r.selection.iter().copied().fold(f64::INFINITY, f64::min);
        assert_eq!(r.selection[r.chosen], min);
        let now = crate::metric::sinkhorn::score_against(
            env.particles(),
            &goal,
            SELECT_POINTS,
            &crate::metric::SinkhornParams::default(),
        )
        .unwrap();
        assert_eq!(now, min, "executing the chosen candidate reproduces its simulated outcome");
        assert_eq!(acts.len(), 10);
        // Without optimisation the library start is already candidate 0: simulated once, not twice.
        let c0 = ClosedLoopConfig { plan: PlanConfig { iterations: 0, ..cfg.plan }, ..cfg };
        let mut env0 = Env::<64>::new(TaskKind::Folding, params.clone()).unwrap();
        let r0 = closed_loop(&mut env0, &enc, &planner, &goal, &oc, &c0, &lib, &mut |_, _| {}).unwrap();
        assert_eq!(r0[0].selection.len(), 3, "{:?}", r0[0].selection);
        // Re-encoding mid-skill changes the decoded actions (chosen by the objective in both, so the
        // same candidate): the first 5 steps decode at the same latent, the next 5 do not.
        let run = |observe_every: usize| {
            let c = ClosedLoopConfig { select_skills: 0, observe_every, ..cfg };
            let mut env = Env::<64>::new(TaskKind::Folding, params.clone()).unwrap();
            let mut acts = Vec::new();
            closed_loop(&mut env, &enc, &planner, &goal, &oc, &c, &SkillLibrary::default(), &mut |_, a| {
                acts.push(a.to_vec())
            })
            .unwrap();
            acts
        };
        let (observed, open) = (run(5), run(0));
        assert_eq!(observed[..5], open[..5]);
        assert_ne!(observed[5..], open[5..]);
    }

    #[test]
    fn a_whole_horizon_plan_is_one_plan_of_the_skills_that_fill_the_steps_left() {
        // 15 steps of 10-step skills: one round of 2 skills, 15 steps executed, every candidate
        // simulated over both; the same bits as asking for 2 skills, 2 executed, 2 simulated.
        use crate::task::{Env, TaskKind};
        let vm = VarMap::new();
        let (enc, vae, occ, skill) = closed_loop_models(&vm);
        assert_eq!(skill.config().horizon, 10);
        let planner = Planner { vae: &vae, occupancy: &occ, skill: &skill };
        let (params, goal, oc) = closed_loop_scene();
        let lib = SkillLibrary { episodes: alloc::vec![alloc::vec![alloc::vec![0.3f32; 8]; 2]] };
        let whole = ClosedLoopConfig {
            plan: PlanConfig { candidates: 3, skills: 7, iterations: 0, seed: 4, ..PlanConfig::released() },
            execute: 1,
            hand_points: 64,
            steps: Some(15),
            select_skills: 1,
            observe_every: 5,
            library: true,
            whole_horizon: true,
            ..ClosedLoopConfig::released()
        };
        let explicit = ClosedLoopConfig {
            plan: PlanConfig { skills: 2, ..whole.plan },
            execute: 2,
            select_skills: 2,
            whole_horizon: false,
            ..whole
        };
        let run = |c: &ClosedLoopConfig| {
            let mut env = Env::<64>::new(TaskKind::Folding, params.clone()).unwrap();
            let mut acts = Vec::new();
            let r =
                closed_loop(&mut env, &enc, &planner, &goal, &oc, c, &lib, &mut |_, a| acts.push(a.to_vec()))
                    .unwrap();
            (r, acts, env.particles().to_vec())
        };
        let (r, acts, x) = run(&whole);
        assert_eq!(r.len(), 1);
        assert_eq!((r[0].executed, acts.len()), (15, 15));
        assert_eq!(r[0].selection.len(), 3, "3 candidates, the library start among them once");
        let now = crate::metric::sinkhorn::score_against(
            &x,
            &goal,
            SELECT_POINTS,
            &crate::metric::SinkhornParams::default(),
        )
        .unwrap();
        assert_eq!(now, r[0].selection[r[0].chosen]);
        assert_eq!(run(&explicit), (r, acts, x));
    }

    #[test]
    fn the_library_starts_candidates_from_recorded_skills_at_the_planning_step() {
        let ep = |n: usize, base: f32| -> Vec<Vec<f32>> {
            (0..n).map(|i| alloc::vec![base + i as f32; 8]).collect()
        };
        let lib = SkillLibrary { episodes: alloc::vec![ep(3, 0.0), ep(1, 10.0)] };
        assert_eq!(lib.at(0, 10, 2), alloc::vec![(0, ep(2, 0.0)), (1, ep(1, 10.0))]);
        assert_eq!(lib.at(20, 10, 2), alloc::vec![(0, alloc::vec![alloc::vec![2.0f32; 8]])]);
        assert!(lib.at(15, 10, 2).is_empty(), "mid-skill steps have no sequence");
        assert!(lib.at(30, 10, 2).is_empty());
        // A start sequence replaces exactly the skills it holds: candidate 1 starts at the library's
        // two skills, so its initial objective is theirs; candidate 0 and 2 are the unseeded draws.
        let vm = VarMap::new();
        let (vae, occ, skill) = models(&vm);
        let planner = Planner { vae: &vae, occupancy: &occ, skill: &skill };
        let (s0, goal) = tiny_problem();
        let cfg = PlanConfig { candidates: 3, skills: 2, iterations: 0, seed: 7, ..PlanConfig::released() };
        let g = PlanGoal::new(&planner, &goal, 3, &Device::Cpu).unwrap();
        let seeded = planner.plan_prepared(&s0, &g, &[alloc::vec![], ep(2, 0.5)], &cfg).unwrap();
        let plain = planner.plan_prepared(&s0, &g, &[], &cfg).unwrap();
        assert_eq!(seeded.candidates[1], ep(2, 0.5));
        assert_eq!(seeded.candidates[0], plain.candidates[0]);
        assert_eq!(seeded.candidates[2], plain.candidates[2]);
        let z = Tensor::from_vec(ep(2, 0.5).concat(), (1, 2, 8), &Device::Cpu).unwrap();
        let g1 = PlanGoal::new(&planner, &goal, 1, &Device::Cpu).unwrap();
        let direct = planner.objective(&s0, &z, g1.queries()).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!(
            (seeded.initial[1] - direct).abs() <= 1e-5 * direct.abs(),
            "{} vs {direct}",
            seeded.initial[1]
        );
        assert!(planner
            .plan_prepared(&s0, &g, &[alloc::vec![], alloc::vec![], alloc::vec![], alloc::vec![]], &cfg)
            .is_err());
    }
}
