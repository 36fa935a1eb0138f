//! Trajectory optimisation through the differentiable simulator: Adam over the action sequence,
//! actions bounded to [−1, 1], loss = the shape loss to the goal on the final particles
//! ([`super::loss::ShapeLoss`]). From zero actions it is the TrajOpt baseline; from a given
//! trajectory it is DexDeform's refinement step.

use alloc::vec;
use alloc::vec::Vec;

use super::env::{Env, EnvError};
use super::loss::{ContactLoss, ShapeLoss, ShapeLossParams};
use crate::hand::coupling::{self, CoupledError, HandEpisode};
use crate::hand::{control::Rig, HandModel};
use crate::metric::sinkhorn::{self, sinkhorn_with_gradient, SinkhornParams};
use crate::mpm::State;

/// Settings of the optimiser. Defaults are PlasticineLab's TrajOpt (Adam, lr 0.1).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrajOptParams {
    /// Adam learning rate. Default 0.1 (PlasticineLab).
    pub lr: f32,
    /// Iterations. Default 50.
    pub iterations: usize,
    /// Adam β₁. Default 0.9.
    pub beta1: f32,
    /// Adam β₂. Default 0.999.
    pub beta2: f32,
    /// What the final particles are scored against the goal with.
    #[serde(default)]
    pub objective: Objective,
    /// Shape loss weights (for [`Objective::Shape`]).
    pub loss: ShapeLossParams,
    /// Weight of the fingertip contact term ([`ContactLoss`], loss per metre of mean gap); 0 turns
    /// it off. Default 1: a hand 10 cm from the dough costs 0.1, small next to the shape loss
    /// (≈ 8 on a Folding goal), so once the fingers touch, the shape decides.
    #[serde(default = "default_contact")]
    pub contact: f64,
}

fn default_contact() -> f64 {
    1.0
}

/// Most Adam iterations of an optimisation: 10^6 (each runs the episode forward and back through
/// the simulator, seconds at the tasks' sizes: weeks). The loss history is allocated up front.
pub const MAX_ITERATIONS: usize = 1_000_000;

/// Most points per cloud of [`Objective::Sinkhorn`]: 10^7.
pub const MAX_LOSS_POINTS: usize = 10_000_000;

impl TrajOptParams {
    /// Check the ranges: `lr` finite and > 0, `iterations` at most [`MAX_ITERATIONS`], `beta1` and
    /// `beta2` in [0, 1), `contact` finite and ≥ 0 (NaN used to switch the term off silently), the
    /// Sinkhorn objective's points 1 to [`MAX_LOSS_POINTS`], the shape loss weights finite and ≥ 0.
    pub fn validate(&self) -> Result<(), EnvError> {
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(EnvError::invalid("lr", self.lr, "a finite learning rate > 0"));
        }
        if self.iterations > MAX_ITERATIONS {
            return Err(EnvError::invalid("iterations", self.iterations, "0 to 1000000 iterations"));
        }
        for (name, b) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return Err(EnvError::invalid(name, b, "a number in [0, 1)"));
            }
        }
        if !(self.contact.is_finite() && self.contact >= 0.0) {
            return Err(EnvError::invalid(
                "contact",
                self.contact,
                "a finite weight ≥ 0 (0 turns the term off)",
            ));
        }
        if let Objective::Sinkhorn { points } = self.objective {
            if !(1..=MAX_LOSS_POINTS).contains(&points) {
                return Err(EnvError::invalid("objective.points", points, "1 to 10000000 points per cloud"));
            }
        }
        let l = &self.loss;
        for (name, w) in [("loss.density", l.density), ("loss.sdf", l.sdf), ("loss.occupancy", l.occupancy)] {
            if !(w.is_finite() && w >= 0.0) {
                return Err(EnvError::invalid(name, w, "a finite number ≥ 0"));
            }
        }
        Ok(())
    }
}

/// The loss on the final particles.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// PlasticineLab's grid density + SDF loss ([`ShapeLoss`]).
    #[default]
    Shape,
    /// The score itself: the Sinkhorn divergence to the goal (geomloss p = 1, blur 1e-4) between
    /// seeded subsamples of `points` particles and goal points (all of them when fewer), with its
    /// envelope gradient ([`sinkhorn_with_gradient`]).
    Sinkhorn {
        /// Points per cloud.
        points: usize,
    },
}

impl Default for TrajOptParams {
    fn default() -> Self {
        Self {
            lr: 0.1,
            iterations: 50,
            beta1: 0.9,
            beta2: 0.999,
            objective: Objective::Shape,
            loss: ShapeLossParams::default(),
            contact: default_contact(),
        }
    }
}

/// One iteration's record.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Iteration {
    /// Iteration index.
    pub iteration: usize,
    /// Loss of the actions before this iteration's update (shape + contact).
    pub loss: f64,
    /// Its shape part.
    pub shape_loss: f64,
    /// Its contact part.
    pub contact_loss: f64,
    /// Norm of the action gradient.
    pub grad_norm: f64,
}

/// Result of an optimisation.
#[derive(Clone, Debug, PartialEq)]
pub struct TrajOptResult {
    /// The best actions found (lowest loss), `steps × action_dim`.
    pub actions: Vec<f32>,
    /// Their objective (the final-particle loss, without the contact term).
    pub loss: f64,
    /// Loss curve.
    pub history: Vec<Iteration>,
}

fn coupled(step: usize) -> impl Fn(CoupledError) -> EnvError {
    move |e| match e {
        CoupledError::Hand(source) => EnvError::Hand { step, source },
        CoupledError::Mpm(source) => EnvError::Simulation { step, source },
    }
}

/// The loss of an episode and its gradient with respect to the actions: what one iteration of
/// [`optimise`] computes before its Adam update.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeGradient {
    /// The loss (objective + contact term).
    pub loss: f64,
    /// Its objective part: the final particles against the goal.
    pub shape_loss: f64,
    /// Its contact part.
    pub contact_loss: f64,
    /// ∂loss/∂actions, `steps × action_dim` (the actions' layout).
    pub actions: Vec<f32>,
}

impl EpisodeGradient {
    /// Euclidean norm of the action gradient (summed in f64 in index order, as [`Iteration`]'s).
    pub fn norm(&self) -> f64 {
        libm::sqrt(self.actions.iter().map(|g| f64::from(*g) * f64::from(*g)).sum::<f64>())
    }
}

/// An episode's loss toward one goal from one start (the environment's state when it was built),
/// evaluated forward and back through the simulator: shared by [`optimise`] and
/// [`loss_and_gradient`] so that both compute the same bits.
struct EpisodeLoss<'p, const N: usize> {
    params: &'p TrajOptParams,
    shape: ShapeLoss<N>,
    sinkhorn: SinkhornParams,
    goal_sub: Vec<[f32; 3]>,
    contact: ContactLoss,
    shapes: Vec<crate::geom::Shape>,
    rig: Rig,
    hands: Vec<crate::hand::HandState>,
    start: State,
}

impl<'p, const N: usize> EpisodeLoss<'p, N> {
    fn new(env: &Env<N>, goal: &[[f32; 3]], params: &'p TrajOptParams) -> Self {
        let goal_sub = match params.objective {
            Objective::Sinkhorn { points } => sinkhorn::subsample(goal, points, 2),
            Objective::Shape => Vec::new(),
        };
        let rig = env.rig().clone();
        Self {
            params,
            shape: ShapeLoss::<N>::new(goal, params.loss),
            sinkhorn: SinkhornParams::default(),
            goal_sub,
            contact: ContactLoss::new(params.contact, fingertips(&rig)),
            shapes: rig.shapes(),
            hands: env.hands().to_vec(),
            start: env.particle_state().clone(),
            rig,
        }
    }

    /// The objective on the final particles and its gradient with respect to them.
    fn final_loss(&self, x: &[[f32; 3]]) -> Result<(f64, Vec<[f64; 3]>), EnvError> {
        match self.params.objective {
            Objective::Shape => Ok(self.shape.eval(x)),
            Objective::Sinkhorn { points } => {
                let idx = sinkhorn::subsample_indices(x.len(), points, 1);
                let sub: Vec<[f32; 3]> = idx.iter().map(|&i| x[i]).collect();
                let (v, g) =
                    sinkhorn_with_gradient(&sub, &self.goal_sub, &self.sinkhorn).map_err(EnvError::Score)?;
                let mut full = vec![[0.0f64; 3]; x.len()];
                for (&i, gi) in idx.iter().zip(g) {
                    full[i] = gi;
                }
                Ok((v, full))
            }
        }
    }

    fn total(&self, ep: &HandEpisode) -> Result<Losses, EnvError> {
        let (ls, g) = self.final_loss(&ep.episode.last().x)?;
        let (lc, gc) = if self.params.contact > 0.0 {
            self.contact.eval(&self.shapes, &ep.rollout.poses, |k| ep.episode.state(k).x.as_slice())
        } else {
            (0.0, Vec::new())
        };
        Ok((ls, lc, g, gc))
    }

    /// Run `x` from the start.
    fn forward(&self, env: &mut Env<N>, x: &[f32]) -> Result<HandEpisode, EnvError> {
        coupling::run(&self.rig, env.simulator_mut(), &self.hands, self.start.clone(), x).map_err(coupled(0))
    }

    /// Run `x` (`steps × action_dim`) forward and back: the loss, its parts and ∂loss/∂x.
    fn gradient(&self, env: &mut Env<N>, x: &[f32]) -> Result<EpisodeGradient, EnvError> {
        let steps = x.len() / env.action_dim().max(1);
        let ep = self.forward(env, x)?;
        let (ls, lc, g, gc) = self.total(&ep)?;
        let last = ep.episode.last();
        let mut seed = State::zeros(last.len());
        for (s, gp) in seed.x.iter_mut().zip(&g) {
            *s = [gp[0] as f32, gp[1] as f32, gp[2] as f32];
        }
        let grad = ep
            .backward_with_poses(&self.rig, env.simulator_mut(), &[(steps, seed)], &gc)
            .map_err(coupled(steps))?;
        Ok(EpisodeGradient { loss: ls + lc, shape_loss: ls, contact_loss: lc, actions: grad.actions })
    }
}

/// The loss of running `actions` (`steps × action_dim`, used as given: the controller clamps each
/// to [−1, 1]) from `env`'s current state toward `goal`, and its gradient with respect to the
/// actions: [`optimise`]'s objective (`params.objective` + `params.contact`; the optimiser's
/// settings are not used), bit for bit its first iteration's when `actions` are within [−1, 1].
/// `env`'s episode (particles, hands, step) is left as it was.
pub fn loss_and_gradient<const N: usize>(
    env: &mut Env<N>,
    goal: &[[f32; 3]],
    actions: &[f32],
    params: &TrajOptParams,
) -> Result<EpisodeGradient, EnvError> {
    params.validate()?;
    let dim = env.action_dim();
    if dim == 0 || actions.is_empty() || !actions.len().is_multiple_of(dim) {
        return Err(EnvError::invalid("actions", actions.len(), "a positive multiple of the action size"));
    }
    if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
        return Err(EnvError::invalid("actions", actions[i], "finite values"));
    }
    EpisodeLoss::new(env, goal, params).gradient(env, actions)
}

/// Optimise `init` (`steps × action_dim`) from `env`'s current state toward `goal`; `progress` is
/// called after every iteration (for progress bars and checkpoints).
pub fn optimise<const N: usize>(
    env: &mut Env<N>,
    goal: &[[f32; 3]],
    init: &[f32],
    params: &TrajOptParams,
    mut progress: impl FnMut(&Iteration),
) -> Result<TrajOptResult, EnvError> {
    params.validate()?;
    let objective = EpisodeLoss::new(env, goal, params);
    let mut x: Vec<f32> = init.iter().map(|a| a.clamp(-1.0, 1.0)).collect();
    let (mut m, mut v) = (vec![0.0f32; x.len()], vec![0.0f32; x.len()]);
    let mut best = (f64::INFINITY, x.clone());
    let mut history = Vec::with_capacity(params.iterations);
    for it in 0..params.iterations {
        let grad = objective.gradient(env, &x)?;
        // The best actions by the objective: the contact term only guides the search.
        if grad.shape_loss < best.0 {
            best = (grad.shape_loss, x.clone());
        }
        let rec = Iteration {
            iteration: it,
            loss: grad.loss,
            shape_loss: grad.shape_loss,
            contact_loss: grad.contact_loss,
            grad_norm: grad.norm(),
        };
        history.push(rec);
        progress(&rec);
        // Adam, then project onto the action box.
        let t = (it + 1) as i32;
        let (c1, c2) = (1.0 - libm::powf(params.beta1, t as f32), 1.0 - libm::powf(params.beta2, t as f32));
        for i in 0..x.len() {
            let gi = grad.actions[i];
            m[i] = params.beta1 * m[i] + (1.0 - params.beta1) * gi;
            v[i] = params.beta2 * v[i] + (1.0 - params.beta2) * gi * gi;
            let step = params.lr * (m[i] / c1) / (libm::sqrtf(v[i] / c2) + 1e-8);
            x[i] = (x[i] - step).clamp(-1.0, 1.0);
        }
    }
    // Evaluate the final update too.
    let ep = objective.forward(env, &x)?;
    let (ls, _, _, _) = objective.total(&ep)?;
    if ls < best.0 {
        best = (ls, x);
    }
    Ok(TrajOptResult { actions: best.1, loss: best.0, history })
}

/// Objective, contact term, ∂objective/∂final particles, ∂contact/∂collider positions per boundary.
type Losses = (f64, f64, Vec<[f64; 3]>, Vec<Vec<glam::Vec3>>);

/// Indices (among all the rig's colliders) of the fingertip colliders: the distal capsules.
pub fn fingertips(rig: &Rig) -> Vec<usize> {
    let mut out = Vec::new();
    for (h, hand) in rig.hands.iter().enumerate() {
        let (_, colliders) = HandModel::tables(hand.model.side);
        for (c, spec) in colliders.iter().enumerate() {
            if spec.name.ends_with("distal") {
                out.push(h * colliders.len() + c);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::{EnvParams, TaskKind};

    const GOLDEN_SHAPE: u64 = 0x0195_6bf6_01cd_b13e;
    const GOLDEN_SINKHORN: u64 = 0x69aa_b7f0_15c5_7b8e;

    #[test]
    fn out_of_range_parameters_are_refused_before_any_work() {
        assert_eq!(TrajOptParams::default().validate(), Ok(()));
        let d = TrajOptParams::default();
        for (p, name) in [
            (TrajOptParams { contact: f64::NAN, ..d }, "contact"),
            (TrajOptParams { contact: -1.0, ..d }, "contact"),
            (TrajOptParams { lr: 0.0, ..d }, "lr"),
            (TrajOptParams { lr: f32::INFINITY, ..d }, "lr"),
            (TrajOptParams { iterations: 100_000_000_000, ..d }, "iterations"),
            (TrajOptParams { beta2: 1.0, ..d }, "beta2"),
            (TrajOptParams { objective: Objective::Sinkhorn { points: 0 }, ..d }, "objective.points"),
        ] {
            match p.validate() {
                Err(EnvError::InvalidParameter { name: n, .. }) => assert_eq!(n, name),
                other => panic!("{name}: {other:?}"),
            }
        }
        // Refused at the entry point, before the goal or the simulator are touched.
        let mut env = Env::<64>::new(
            TaskKind::Folding,
            EnvParams { particles_per_object: Some(50), ..EnvParams::default() },
        )
        .unwrap();
        let bad = TrajOptParams { contact: f64::NAN, ..d };
        let e = optimise(&mut env, &[], &[], &bad, |_| {}).unwrap_err();
        assert!(e.to_string().starts_with("contact = NaN: expected"), "{e}");
    }

    #[test]
    fn optimisation_lowers_the_loss_toward_a_pressed_goal() {
        // Goal: the dough after a downward press of the hand; refinement from a weaker press (one
        // that touches the dough: from zero actions the hand never reaches it and the gradient is
        // zero, the TrajOpt baseline's failure the paper reports) must get closer.
        let params = EnvParams { particles_per_object: Some(300), ..EnvParams::default() };
        let mut env = Env::<64>::new(TaskKind::Folding, params.clone()).unwrap();
        let steps = 14;
        let mut press = vec![0.0f32; steps * env.action_dim()];
        for s in 0..steps {
            press[s * env.action_dim() + 21] = -1.0; // base −y
        }
        let mut g = Env::<64>::new(TaskKind::Folding, params).unwrap();
        for a in press.chunks(g.action_dim()) {
            g.step(a).unwrap();
        }
        let goal = g.particles().to_vec();
        let init: Vec<f32> = press.iter().map(|a| 0.75 * a).collect();
        let p = TrajOptParams { iterations: 8, lr: 0.02, ..TrajOptParams::default() };
        let r = optimise(&mut env, &goal, &init, &p, |_| {}).unwrap();
        let first = r.history[0].shape_loss;
        assert!(r.history[0].grad_norm > 0.0, "a touching press gets a gradient");
        assert!(r.loss < 0.9 * first, "loss {first} → {}", r.loss);
    }

    #[test]
    fn from_zero_actions_the_contact_term_brings_the_fingers_to_the_dough() {
        // The TrajOpt baseline from zero actions: without the contact term the hand never touches
        // the dough and the gradient is exactly zero; with it the fingertips move toward the dough
        // and the contact gap shrinks.
        let params = EnvParams { particles_per_object: Some(300), ..EnvParams::default() };
        let mut env = Env::<64>::new(TaskKind::Folding, params).unwrap();
        let goal = env.particles().iter().map(|p| [p[0], p[1] * 0.5, p[2]]).collect::<Vec<_>>();
        let zeros = vec![0.0f32; 12 * env.action_dim()];
        let off = TrajOptParams { iterations: 1, contact: 0.0, ..TrajOptParams::default() };
        let r = optimise(&mut env, &goal, &zeros, &off, |_| {}).unwrap();
        assert_eq!(r.history[0].grad_norm, 0.0, "no contact, no gradient");
        assert_eq!(fingertips(env.rig()).len(), 5);
        let on = TrajOptParams { iterations: 6, ..TrajOptParams::default() };
        let r = optimise(&mut env, &goal, &zeros, &on, |_| {}).unwrap();
        let (first, last) = (r.history[0], r.history[5]);
        assert!(first.grad_norm > 0.0 && first.contact_loss > 0.0);
        assert!(
            last.contact_loss < 0.8 * first.contact_loss,
            "gap {} → {}",
            first.contact_loss,
            last.contact_loss
        );
    }

    /// Digest of an optimisation's bits: the best actions, its loss and every iteration's record.
    fn optimise_digest(objective: Objective, contact: f64) -> u64 {
        let params = EnvParams { particles_per_object: Some(200), ..EnvParams::default() };
        let mut env = Env::<64>::new(TaskKind::Folding, params.clone()).unwrap();
        let steps = 8;
        let dim = env.action_dim();
        let mut press = vec![0.0f32; steps * dim];
        for s in 0..steps {
            press[s * dim + 21] = -1.0; // base −y
        }
        let mut g = Env::<64>::new(TaskKind::Folding, params).unwrap();
        for a in press.chunks(dim) {
            g.step(a).unwrap();
        }
        let goal = g.particles().to_vec();
        let init: Vec<f32> = press.iter().map(|a| 0.75 * a).collect();
        let p = TrajOptParams { iterations: 3, lr: 0.02, objective, contact, ..TrajOptParams::default() };
        let r = optimise(&mut env, &goal, &init, &p, |_| {}).unwrap();
        let mut h = crate::digest::Fnv64::default();
        h.f32s(&r.actions).bytes(&r.loss.to_bits().to_le_bytes());
        for it in &r.history {
            for v in [it.loss, it.shape_loss, it.contact_loss, it.grad_norm] {
                h.bytes(&v.to_bits().to_le_bytes());
            }
        }
        h.finish()
    }

    #[test]
    fn optimisation_bits_are_pinned() {
        // Golden digests of `optimise` taken before its loss was factored out into
        // `loss_and_gradient` (which must not change a bit of it).
        let shape = optimise_digest(Objective::Shape, 1.0);
        let sinkhorn = optimise_digest(Objective::Sinkhorn { points: 150 }, 0.0);
        assert_eq!(
            (shape, sinkhorn),
            (GOLDEN_SHAPE, GOLDEN_SINKHORN),
            "trajopt digests: shape {shape:#018x}, sinkhorn {sinkhorn:#018x}"
        );
    }

    #[test]
    fn loss_and_gradient_is_the_first_iteration_of_optimise_and_leaves_the_episode_alone() {
        let params = EnvParams { particles_per_object: Some(200), ..EnvParams::default() };
        let mut env = Env::<64>::new(TaskKind::Folding, params).unwrap();
        let dim = env.action_dim();
        env.step(&vec![0.0; dim]).unwrap();
        let before = env.get_state();
        let goal: Vec<[f32; 3]> = env.particles().iter().map(|p| [p[0], p[1] * 0.6, p[2]]).collect();
        let mut actions = vec![0.0f32; 6 * dim];
        for s in 0..6 {
            actions[s * dim + 21] = -0.8;
        }
        for objective in [Objective::Shape, Objective::Sinkhorn { points: 120 }] {
            let p = TrajOptParams { iterations: 1, objective, ..TrajOptParams::default() };
            let g = loss_and_gradient(&mut env, &goal, &actions, &p).unwrap();
            assert_eq!(g.actions.len(), actions.len());
            assert!(g.norm() > 0.0, "{objective:?}: a touching press gets a gradient");
            assert_eq!(env.get_state().particles.x, before.particles.x, "the episode is left as it was");
            assert_eq!(env.step_index(), 1);
            let r = optimise(&mut env, &goal, &actions, &p, |_| {}).unwrap();
            let h = r.history[0];
            assert_eq!(
                (h.loss.to_bits(), h.shape_loss.to_bits(), h.contact_loss.to_bits(), h.grad_norm.to_bits()),
                (g.loss.to_bits(), g.shape_loss.to_bits(), g.contact_loss.to_bits(), g.norm().to_bits()),
                "{objective:?}"
            );
        }
        let p = TrajOptParams::default();
        for bad in [Vec::new(), vec![0.0; dim + 1], vec![f32::NAN; dim]] {
            let e = loss_and_gradient(&mut env, &goal, &bad, &p).unwrap_err();
            assert!(matches!(e, EnvError::InvalidParameter { name: "actions", .. }), "{e}");
        }
    }
}
