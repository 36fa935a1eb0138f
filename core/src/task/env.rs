//! A DexDeform task as a Gymnasium-like environment: `reset(seed)` → observation,
//! `step(action)` → observation, reward (negative score change), done; `get_state`/`set_state` for
//! saving and branching. The hands drive the simulator's colliders; one environment step is
//! `params.substeps` MPM substeps.

use alloc::string::String;
use alloc::vec::Vec;
use glam::Vec3;

use super::spec::{TaskKind, TaskSpec};
use crate::geom::{Pose, Shape};
use crate::hand::{CapsuleConvention, HandError, HandState, HandTask, Rig};
use crate::metric::sinkhorn::{self, SinkhornError, SinkhornParams};
use crate::mpm::{task_gravity, Collider, ColliderPose, Material, MpmError, Params, Simulator, State};
use crate::rng::Pcg32;

/// Label of hand surface points in observations: `HAND_LABEL + hand index` (objects use their id).
pub const HAND_LABEL: u8 = 200;

/// What can go wrong in an environment.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum EnvError {
    /// The simulator failed (non-finite state, CFL violation, …) during environment step `step`.
    #[error("environment step {step}: {source}")]
    Simulation {
        /// Environment step index.
        step: usize,
        /// The simulator's error.
        source: MpmError,
    },
    /// The hands rejected an action or state.
    #[error("environment step {step}: {source}")]
    Hand {
        /// Environment step index.
        step: usize,
        /// The hands' error.
        source: HandError,
    },
    /// The score could not be computed.
    #[error("score: {0}")]
    Score(SinkhornError),
    /// An action holds NaN or infinity.
    #[error("environment step {step}: action[{index}] is {value}")]
    NonFiniteAction {
        /// Environment step index.
        step: usize,
        /// Offending component.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// The episode is over (step ≥ horizon).
    #[error("episode over: step {step} of horizon {horizon}")]
    Done {
        /// Steps taken.
        step: usize,
        /// The task's horizon.
        horizon: usize,
    },
    /// A saved state does not fit this environment.
    #[error("state does not fit this environment: {0}")]
    State(String),
    /// A parameter is outside its documented range (checked before any work starts).
    #[error("{name} = {value}: expected {expected}")]
    InvalidParameter {
        /// The parameter (field name).
        name: &'static str,
        /// Its value, as written.
        value: String,
        /// The allowed range.
        expected: &'static str,
    },
}

impl EnvError {
    /// [`EnvError::InvalidParameter`] for `name` = `value`.
    pub fn invalid(name: &'static str, value: impl core::fmt::Display, expected: &'static str) -> Self {
        Self::InvalidParameter { name, value: alloc::format!("{value}"), expected }
    }
}

/// Most particles per object an environment accepts: 10^7, a thousand times the largest task's
/// (10,000), about 1 GB of particle state per scene; refused before anything is allocated.
pub const MAX_PARTICLES_PER_OBJECT: usize = 10_000_000;

/// Most points per cloud of the reward's score subsample (10^7; 0 means all particles).
pub const MAX_SCORE_POINTS: usize = 10_000_000;

/// Knobs of an environment. Defaults reproduce the task.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvParams {
    /// Particles per object; `None` keeps the task's counts (reduced scenes for tests and the browser).
    pub particles_per_object: Option<usize>,
    /// Simulator parameters; gravity and ground friction are overwritten from the task.
    pub sim: Params,
    /// Capsule-length convention of the hand model (DexDeform's by default).
    pub capsules: CapsuleConvention,
    /// Points per cloud when the reward's Sinkhorn score is computed (seeded subsample of particles
    /// and goal). Default 1000: the full clouds cost seconds per step.
    pub score_points: usize,
    /// Score parameters (geomloss's defaults as DexDeform calls it).
    pub sinkhorn: SinkhornParams,
}

impl EnvParams {
    /// Check the ranges: particles per object 1 to [`MAX_PARTICLES_PER_OBJECT`], score points at
    /// most [`MAX_SCORE_POINTS`], the Sinkhorn parameters ([`SinkhornParams::validate`]).
    pub fn validate(&self) -> Result<(), EnvError> {
        if let Some(n) = self.particles_per_object {
            if !(1..=MAX_PARTICLES_PER_OBJECT).contains(&n) {
                return Err(EnvError::invalid(
                    "particles_per_object",
                    n,
                    "1 to 10000000 particles per object",
                ));
            }
        }
        if self.score_points > MAX_SCORE_POINTS {
            return Err(EnvError::invalid("score_points", self.score_points, "0 (all) to 10000000 points"));
        }
        self.sinkhorn.validate().map_err(EnvError::Score)
    }
}

impl Default for EnvParams {
    fn default() -> Self {
        Self {
            particles_per_object: None,
            sim: Params::default(),
            capsules: CapsuleConvention::Original,
            score_points: 1000,
            sinkhorn: SinkhornParams::default(),
        }
    }
}

/// Everything needed to resume an episode exactly.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvState {
    /// Environment steps taken.
    pub step: usize,
    /// Particle state.
    pub particles: State,
    /// Hand states.
    pub hands: Vec<HandState>,
}

/// A point cloud observation: positions with labels (object id, or [`HAND_LABEL`] + hand).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Observation {
    /// Points.
    pub points: Vec<[f32; 3]>,
    /// Label per point.
    pub labels: Vec<u8>,
}

/// Result of one environment step.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// Reward: decrease of the score since the previous step (0 without a goal).
    pub reward: f64,
    /// The episode has reached its horizon.
    pub done: bool,
}

/// A task environment on an `N³` grid (64 for the paper's tasks).
pub struct Env<const N: usize = 64> {
    spec: TaskSpec,
    hand_task: &'static HandTask,
    rig: Rig,
    sim: Simulator<N>,
    params: EnvParams,
    objects: Vec<u8>,
    initial: Vec<[f32; 3]>,
    state: State,
    hands: Vec<HandState>,
    step: usize,
    goal: Option<Vec<[f32; 3]>>,
    last_score: Option<f64>,
}

impl<const N: usize> Env<N> {
    /// The environment of `kind` with `params`, reset with seed 0.
    pub fn new(kind: TaskKind, params: EnvParams) -> Result<Self, EnvError> {
        params.validate()?;
        let spec = kind.spec();
        let hand_task =
            HandTask::by_name(kind.name()).map_err(|source| EnvError::Hand { step: 0, source })?;
        let rig = Rig::for_task(hand_task, params.capsules);
        let mut sim_params = params.sim;
        sim_params.gravity =
            [task_gravity(spec.gravity[0]), task_gravity(spec.gravity[1]), task_gravity(spec.gravity[2])];
        sim_params.ground_friction = spec.ground_friction;
        let material = Material {
            youngs_modulus: spec.youngs_modulus,
            poisson_ratio: spec.poisson_ratio,
            yield_stress: spec.yield_stress,
        };
        let materials = alloc::vec![material; spec.objects.len()];
        let colliders: Vec<Collider> = rig
            .shapes()
            .into_iter()
            .map(|shape| Collider { shape, friction: hand_task.hand_friction })
            .collect();
        let counts: Vec<usize> =
            spec.objects.iter().map(|o| params.particles_per_object.unwrap_or(o.particles)).collect();
        let objects: Vec<u8> =
            counts.iter().enumerate().flat_map(|(i, &n)| core::iter::repeat_n(i as u8, n)).collect();
        let sim = Simulator::<N>::new(
            sim_params,
            materials,
            colliders,
            objects.iter().map(|&o| u32::from(o)).collect(),
        )
        .map_err(|source| EnvError::Simulation { step: 0, source })?;
        let hands = Rig::initial_states(hand_task);
        let mut env = Self {
            spec,
            hand_task,
            rig,
            sim,
            params,
            objects,
            initial: Vec::new(),
            state: State::default(),
            hands,
            step: 0,
            goal: None,
            last_score: None,
        };
        env.reset(0)?;
        Ok(env)
    }

    /// Start a new episode: particles sampled with `seed`, hands at their initial configuration.
    pub fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        let mut x = Vec::with_capacity(self.objects.len());
        for (i, o) in self.spec.objects.iter().enumerate() {
            let n = self.params.particles_per_object.unwrap_or(o.particles);
            let mut rng = Pcg32::new(seed, i as u64);
            x.extend(o.solid.sample(n, &mut rng).into_iter().map(|p| p.to_array()));
        }
        self.initial.clone_from(&x);
        self.state = State::at_rest(x);
        self.hands = Rig::initial_states(self.hand_task);
        self.step = 0;
        self.last_score = None;
        if self.goal.is_some() {
            self.last_score = Some(self.score()?);
        }
        Ok(self.observe(0, seed))
    }

    /// Take one environment step with `action` (`action_dim` values in [−1, 1]; larger are clamped
    /// by the controller).
    pub fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        let step = self.step;
        if step >= self.spec.horizon {
            return Err(EnvError::Done { step, horizon: self.spec.horizon });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(EnvError::NonFiniteAction { step, index, value });
        }
        let next = self.rig.step(&self.hands, action).map_err(|source| EnvError::Hand { step, source })?;
        let start = to_collider_poses(&self.rig.colliders(&self.hands));
        let end = to_collider_poses(&self.rig.colliders(&next));
        let substeps = self.sim.params().substeps;
        let mut s = self.state.clone();
        self.sim
            .step(&mut s, &start, &end, step * substeps)
            .map_err(|source| EnvError::Simulation { step, source })?;
        self.state = s;
        self.hands = next;
        self.step += 1;
        let reward = match (self.goal.is_some(), self.last_score) {
            (true, Some(prev)) => {
                let now = self.score()?;
                self.last_score = Some(now);
                prev - now
            }
            _ => 0.0,
        };
        Ok(Step { reward, done: self.step >= self.spec.horizon })
    }

    /// Set (or clear) the goal shape the reward and [`Env::score`] compare against.
    pub fn set_goal(&mut self, goal: Option<Vec<[f32; 3]>>) -> Result<(), EnvError> {
        self.goal = goal;
        self.last_score = if self.goal.is_some() { Some(self.score()?) } else { None };
        Ok(())
    }

    /// The goal, if any.
    pub fn goal(&self) -> Option<&[[f32; 3]]> {
        self.goal.as_deref()
    }

    /// Sinkhorn divergence between the particles and the goal on seeded subsamples of
    /// `params.score_points` points (the full clouds when that is 0). 0 without a goal.
    pub fn score(&self) -> Result<f64, EnvError> {
        let Some(goal) = &self.goal else { return Ok(0.0) };
        sinkhorn::score_against(&self.state.x, goal, self.params.score_points, &self.params.sinkhorn)
            .map_err(EnvError::Score)
    }

    /// Save the episode's state.
    pub fn get_state(&self) -> EnvState {
        EnvState { step: self.step, particles: self.state.clone(), hands: self.hands.clone() }
    }

    /// Restore a saved state (of this task and particle count).
    pub fn set_state(&mut self, s: &EnvState) -> Result<(), EnvError> {
        if s.particles.len() != self.objects.len() || !s.particles.is_consistent() {
            return Err(EnvError::State(alloc::format!(
                "{} particles, this environment has {}",
                s.particles.len(),
                self.objects.len()
            )));
        }
        if s.hands.len() != self.hands.len() {
            return Err(EnvError::State(alloc::format!(
                "{} hands, this environment has {}",
                s.hands.len(),
                self.hands.len()
            )));
        }
        if s.step > self.spec.horizon {
            return Err(EnvError::State(alloc::format!(
                "step {} beyond horizon {}",
                s.step,
                self.spec.horizon
            )));
        }
        self.state = s.particles.clone();
        self.hands.clone_from(&s.hands);
        self.step = s.step;
        self.last_score = if self.goal.is_some() { Some(self.score()?) } else { None };
        Ok(())
    }

    /// Full point-cloud observation: every object particle (label = object id) plus `hand_points`
    /// points sampled on each hand's collider surfaces (label = [`HAND_LABEL`] + hand), seeded.
    pub fn observe(&self, hand_points: usize, seed: u64) -> Observation {
        let mut obs = Observation { points: self.state.x.clone(), labels: self.objects.clone() };
        if hand_points > 0 {
            let labels: Vec<u8> = (0..self.hands.len()).map(|h| HAND_LABEL + h as u8).collect();
            let (p, l) = crate::hand::observe::hand_points(
                &self.rig.shapes(),
                &self.colliders_world(),
                hand_points,
                &labels,
                seed,
            );
            obs.points.extend(p.iter().map(|v| v.to_array()));
            obs.labels.extend(l);
        }
        obs
    }

    /// Partial observation seen by four virtual depth cameras (front, back, left and right of the
    /// table, looking down at the object, as in the paper's appendix): the union of the visible
    /// particles (label = object id) and visible hand surface points (label = [`HAND_LABEL`] + hand)
    /// at `resolution²` pixels per camera.
    pub fn observe_partial(&self, resolution: usize) -> Observation {
        let shapes = self.rig.shapes();
        let poses = self.colliders_world();
        let colliders: Vec<(Shape, Pose)> = shapes.into_iter().zip(poses).collect();
        let points: Vec<Vec3> = self.state.x.iter().map(|p| Vec3::from(*p)).collect();
        let scene = crate::render::Scene {
            points: &points,
            objects: &self.objects,
            point_radius: 0.5 / N as f32,
            colliders: &colliders,
        };
        let mut seen = alloc::vec![false; points.len()];
        let mut obs = Observation::default();
        for cam in crate::render::table_cameras() {
            for hit in crate::render::visible(&scene, &cam, resolution, resolution) {
                match hit {
                    crate::render::Hit::Particle(i) => {
                        if !core::mem::replace(&mut seen[i], true) {
                            obs.points.push(self.state.x[i]);
                            obs.labels.push(self.objects[i]);
                        }
                    }
                    crate::render::Hit::Collider(c, p) => {
                        obs.points.push(p.to_array());
                        obs.labels.push(HAND_LABEL + (c / crate::hand::NUM_COLLIDERS) as u8);
                    }
                }
            }
        }
        obs
    }

    /// World pose of every hand collider now.
    pub fn colliders_world(&self) -> Vec<Pose> {
        self.rig.colliders(&self.hands)
    }

    /// Collider shapes (hands in order, 19 each).
    pub fn collider_shapes(&self) -> Vec<Shape> {
        self.rig.shapes()
    }

    /// The task's specification.
    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    /// The hands' rig (kinematics and control).
    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    /// The hands' configuration of the task.
    pub fn hand_task(&self) -> &'static HandTask {
        self.hand_task
    }

    /// The simulator (for differentiable rollouts through [`crate::mpm::Episode`]).
    pub fn simulator_mut(&mut self) -> &mut Simulator<N> {
        &mut self.sim
    }

    /// Particle positions now.
    pub fn particles(&self) -> &[[f32; 3]] {
        &self.state.x
    }

    /// The full particle state now.
    pub fn particle_state(&self) -> &State {
        &self.state
    }

    /// Particle positions at the last reset.
    pub fn initial_particles(&self) -> &[[f32; 3]] {
        &self.initial
    }

    /// Object id per particle.
    pub fn objects(&self) -> &[u8] {
        &self.objects
    }

    /// Hand states now.
    pub fn hands(&self) -> &[HandState] {
        &self.hands
    }

    /// Environment steps taken.
    pub fn step_index(&self) -> usize {
        self.step
    }

    /// Episode length.
    pub fn horizon(&self) -> usize {
        self.spec.horizon
    }

    /// Values per action.
    pub fn action_dim(&self) -> usize {
        self.rig.action_dim()
    }
}

/// Simulator poses from world poses.
pub fn to_collider_poses(p: &[Pose]) -> Vec<ColliderPose> {
    p.iter().map(ColliderPose::from_pose).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(kind: TaskKind) -> Env<64> {
        Env::new(kind, EnvParams { particles_per_object: Some(400), ..EnvParams::default() }).unwrap()
    }

    #[test]
    fn out_of_range_params_are_refused_before_allocating() {
        assert_eq!(EnvParams::default().validate(), Ok(()));
        for (p, name) in [
            (
                EnvParams { particles_per_object: Some(100_000_000_000), ..EnvParams::default() },
                "particles_per_object",
            ),
            (EnvParams { particles_per_object: Some(0), ..EnvParams::default() }, "particles_per_object"),
            (EnvParams { score_points: usize::MAX, ..EnvParams::default() }, "score_points"),
        ] {
            // Refused by `Env::new` at once: 1e11 particles used to abort on allocation.
            match Env::<64>::new(TaskKind::Folding, p) {
                Err(EnvError::InvalidParameter { name: n, .. }) => assert_eq!(n, name),
                Err(e) => panic!("{name}: {e}"),
                Ok(_) => panic!("{name}: accepted"),
            }
        }
        let p = EnvParams {
            sinkhorn: SinkhornParams { blur: 1e-39, ..SinkhornParams::default() },
            ..EnvParams::default()
        };
        assert!(matches!(p.validate(), Err(EnvError::Score(SinkhornError::InvalidParams { .. }))));
    }

    #[test]
    fn same_seed_same_bits_and_state_round_trip_branches_exactly() {
        let mut a = small(TaskKind::Folding);
        let mut b = small(TaskKind::Folding);
        a.reset(7).unwrap();
        b.reset(7).unwrap();
        let act: Vec<f32> = (0..a.action_dim()).map(|i| ((i * 37 % 11) as f32 / 5.0) - 1.0).collect();
        for _ in 0..3 {
            a.step(&act).unwrap();
            b.step(&act).unwrap();
        }
        assert_eq!(a.get_state(), b.get_state());
        let saved = a.get_state();
        a.step(&act).unwrap();
        let after = a.get_state();
        b.set_state(&saved).unwrap();
        b.step(&act).unwrap();
        assert_eq!(b.get_state(), after, "branching from a saved state replays exactly");
        let mut c = small(TaskKind::Folding);
        c.reset(8).unwrap();
        assert_ne!(c.particles(), small(TaskKind::Folding).particles());
    }

    #[test]
    fn a_hand_lowered_onto_the_dough_moves_it_and_bad_actions_are_refused() {
        let mut env = small(TaskKind::Folding);
        let x0 = env.particles().to_vec();
        let base0 = env.hands()[0].base.position;
        // Base translation is the last 6 action values of a free hand: move down (−y) at full speed.
        let mut act = alloc::vec![0.0f32; env.action_dim()];
        act[env.action_dim() - 5] = -1.0;
        let mut moved = 0.0f32;
        for _ in 0..14 {
            env.step(&act).unwrap();
            moved = env
                .particles()
                .iter()
                .zip(&x0)
                .map(|(a, b)| (Vec3::from(*a) - Vec3::from(*b)).length())
                .fold(0.0, f32::max);
        }
        let base1 = env.hands()[0].base.position;
        assert!((base0.y - base1.y - 0.14).abs() < 1e-4, "base moved {:?} → {:?}", base0, base1);
        assert!(moved > 0.01, "the dough was pushed: max displacement {moved}");
        act[3] = f32::NAN;
        let e = env.step(&act).unwrap_err();
        assert!(matches!(e, EnvError::NonFiniteAction { index: 3, .. }), "{e}");
        assert!(e.to_string().contains("action[3]"));
        act[3] = 0.0;
        let e = env.step(&act[..5]).unwrap_err();
        assert!(matches!(e, EnvError::Hand { .. }), "{e}");
    }

    #[test]
    fn observations_carry_labels_and_partial_views_see_a_subset() {
        let env = small(TaskKind::Rope);
        let full = env.observe(300, 1);
        assert_eq!(full.points.len(), 800 + 2 * 300);
        assert_eq!(full.labels.iter().filter(|&&l| l == 1).count(), 400);
        assert_eq!(full.labels.iter().filter(|&&l| l == HAND_LABEL + 1).count(), 300);
        let part = env.observe_partial(48);
        let particles = part.labels.iter().filter(|&&l| l < HAND_LABEL).count();
        assert!(particles > 100 && particles <= 800, "{particles} visible particles");
        assert!(part.labels.iter().any(|&l| l >= HAND_LABEL), "the hands are seen");
    }

    #[test]
    fn reward_is_the_score_decrease_toward_a_goal() {
        let mut env = small(TaskKind::Folding);
        env.params.score_points = 0; // full clouds: the goal is exactly the shifted dough
                                     // Goal: the initial dough shifted by 0.05 in x — any step that does not move it scores ~0.
        let goal: Vec<[f32; 3]> = env.particles().iter().map(|p| [p[0] + 0.05, p[1], p[2]]).collect();
        env.set_goal(Some(goal)).unwrap();
        let d0 = env.score().unwrap();
        assert!(d0 > 0.01, "a shifted goal is far: {d0}");
        let r = env.step(&alloc::vec![0.0; env.action_dim()]).unwrap();
        let d1 = env.score().unwrap();
        assert!((r.reward - (d0 - d1)).abs() < 1e-12);
        let here = env.particles().to_vec();
        env.set_goal(Some(here)).unwrap();
        assert!(env.score().unwrap().abs() < 1e-3 * d0, "the current shape as goal scores ~0");
    }
}
