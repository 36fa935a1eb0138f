//! The hands as the simulator's colliders: actions → hand rollout → collider poses at every
//! environment-step boundary → [`crate::mpm::Episode`]; and back: the episode's gradients on those
//! poses → [`Rig::backward`] → gradients on every action.
//!
//! The simulator interpolates each collider between consecutive boundary poses (lerp, nlerp) across
//! the substeps; the original instead evaluates the hand's kinematics at every substep. The two agree
//! at the boundaries; inside a step at full action the collider positions differ by up to 2.7e-4
//! simulation units (a 64³ grid cell is 0.0156; `boundary_interpolation_stays_close_to_substep_kinematics`
//! in `control.rs`).

use alloc::vec::Vec;

use super::control::{HandState, HandStateGrad, Rig, Rollout};
use super::kinematics::PoseGrad;
use super::HandError;
use crate::geom::Pose;
use crate::mpm::{Collider, ColliderPose, Episode, MpmError, Real, Simulator, State};
use glam::{Vec3, Vec4};

/// A failure of the hand or of the simulator.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum CoupledError {
    /// The hand rollout failed (action size, non-finite actions).
    #[error(transparent)]
    Hand(#[from] HandError),
    /// The simulator failed (NaN, CFL, domain).
    #[error(transparent)]
    Mpm(#[from] MpmError),
}

/// The rig's colliders for [`Simulator::new`], all with Coulomb coefficient `friction` (the task's
/// `hand_friction`).
pub fn mpm_colliders(rig: &Rig, friction: f32) -> Vec<Collider> {
    rig.shapes().into_iter().map(|shape| Collider { shape, friction }).collect()
}

/// Poses in the simulator's form.
pub fn collider_poses<T: Real>(poses: &[Pose]) -> Vec<ColliderPose<T>> {
    poses.iter().map(ColliderPose::from_pose).collect()
}

/// Simulator pose gradients as the hand's [`PoseGrad`]s.
pub fn pose_grads<T: Real>(g: &[ColliderPose<T>]) -> Vec<PoseGrad> {
    g.iter()
        .map(|p| {
            let f = |v: T| v.to_f64() as f32;
            PoseGrad {
                position: Vec3::new(f(p.position[0]), f(p.position[1]), f(p.position[2])),
                rotation: Vec4::new(f(p.rotation[0]), f(p.rotation[1]), f(p.rotation[2]), f(p.rotation[3])),
            }
        })
        .collect()
}

/// One episode of hands and material.
#[derive(Clone, Debug)]
pub struct HandEpisode<T: Real = f32> {
    /// The hands' states and collider poses at every step boundary.
    pub rollout: Rollout,
    /// The material's checkpoints.
    pub episode: Episode<T>,
    /// The actions that drove it (`steps × action_dim`).
    pub actions: Vec<f32>,
}

/// Gradients of an episode's loss.
#[derive(Clone, Debug)]
pub struct HandEpisodeGrad<T: Real = f32> {
    /// ∂L/∂actions (`steps × action_dim`).
    pub actions: Vec<f32>,
    /// ∂L/∂initial hand states.
    pub hands: Vec<HandStateGrad>,
    /// ∂L/∂initial particle state.
    pub particles: State<T>,
}

/// Run `actions` from hand states `hands` and particles `particles` through `sim`, whose colliders
/// must be [`mpm_colliders`] of `rig`.
pub fn run<const N: usize, T: Real>(
    rig: &Rig,
    sim: &mut Simulator<N, T>,
    hands: &[HandState],
    particles: State<T>,
    actions: &[f32],
) -> Result<HandEpisode<T>, CoupledError> {
    let rollout = rig.rollout(hands, actions)?;
    let mut episode = Episode::new_with_poses(particles, collider_poses(&rollout.poses[0]));
    for poses in &rollout.poses[1..] {
        episode.advance(sim, &collider_poses(poses))?;
    }
    Ok(HandEpisode { rollout, episode, actions: actions.to_vec() })
}

impl<T: Real> HandEpisode<T> {
    /// Reverse pass: `seeds` as in [`Episode::backward`] (`(k, ∂L/∂particles after k steps)`).
    pub fn backward<const N: usize>(
        &self,
        rig: &Rig,
        sim: &mut Simulator<N, T>,
        seeds: &[(usize, State<T>)],
    ) -> Result<HandEpisodeGrad<T>, CoupledError> {
        self.backward_with_poses(rig, sim, seeds, &[])
    }

    /// [`Self::backward`] plus a loss term on the colliders' positions themselves:
    /// `position_grads[k][c]` = ∂L/∂(position of collider `c` at boundary `k`), added to what the
    /// material sends back (missing entries count as zero).
    pub fn backward_with_poses<const N: usize>(
        &self,
        rig: &Rig,
        sim: &mut Simulator<N, T>,
        seeds: &[(usize, State<T>)],
        position_grads: &[Vec<Vec3>],
    ) -> Result<HandEpisodeGrad<T>, CoupledError> {
        let g = self.episode.backward(sim, seeds)?;
        let mut gp: Vec<Vec<PoseGrad>> = g.poses.iter().map(|p| pose_grads(p)).collect();
        for (k, extra) in position_grads.iter().enumerate() {
            if let Some(row) = gp.get_mut(k) {
                for (p, e) in row.iter_mut().zip(extra) {
                    p.position += *e;
                }
            }
        }
        let hg = rig.backward(&self.rollout, &self.actions, &gp)?;
        Ok(HandEpisodeGrad { actions: hg.actions, hands: hg.initial, particles: g.initial })
    }
}

#[cfg(test)]
mod tests {
    //! The fingers press a dough block; a particle loss has a gradient with respect to every action
    //! dimension that matches central differences.
    use super::*;
    use crate::hand::model::{CapsuleConvention, HandModel, Side, DEFAULT_INITIAL_QPOS};
    use crate::hand::{control::RigHand, ControlParams};
    use crate::mpm::{Material, Params};
    use crate::rng::Pcg32;
    use glam::Quat;

    struct Scene {
        rig: Rig,
        sim: Simulator<32, f64>,
        hands: Vec<HandState>,
        s0: State<f64>,
        w: Vec<[f64; 3]>,
    }

    fn scene() -> Scene {
        // The right hand at the Folding scale, palm down (identity base), in its default posture: the
        // five fingertips reach down to y ≈ 0.12–0.17 (see `dexdeform hand pose --task folding`).
        let model = HandModel::new(Side::Right, 2.5, CapsuleConvention::Original);
        let rig = Rig {
            hands: alloc::vec![RigHand { model, fixed_base: false }],
            params: ControlParams::default(),
        };
        let hands = alloc::vec![HandState {
            base: Pose::new(Vec3::new(0.5, 0.2, 0.3), Quat::IDENTITY),
            qpos: DEFAULT_INITIAL_QPOS
        }];
        // A slab of dough under the fingertips and thumb, sparsely sampled.
        let mut rng = Pcg32::new(4, 0);
        let n = 300;
        let x: Vec<[f64; 3]> = (0..n)
            .map(|_| {
                [
                    f64::from(rng.range_f32(0.30, 0.66)),
                    f64::from(rng.range_f32(0.10, 0.17)),
                    f64::from(rng.range_f32(0.58, 0.80)),
                ]
            })
            .collect();
        let params = Params { substeps: 4, dt: 1e-4, ..Params::default() };
        let mat = Material { youngs_modulus: 4000.0, poisson_ratio: 0.2, yield_stress: 250.0 };
        let sim =
            Simulator::<32, f64>::new(params, alloc::vec![mat], mpm_colliders(&rig, 0.9), alloc::vec![0; n])
                .unwrap();
        let w = (0..n).map(|_| core::array::from_fn(|_| rng.uniform_f64() - 0.5)).collect();
        Scene { rig, sim, hands, s0: State::at_rest(x), w }
    }

    fn loss(sc: &mut Scene, actions: &[f32]) -> f64 {
        let ep = run(&sc.rig, &mut sc.sim, &sc.hands, sc.s0.clone(), actions).unwrap();
        let last = ep.episode.last();
        last.x.iter().zip(&sc.w).map(|(x, w)| (0..3).map(|i| x[i] * w[i]).sum::<f64>()).sum()
    }

    #[test]
    fn fingers_press_dough_and_every_action_gets_a_checked_gradient() {
        let mut sc = scene();
        let steps = 2;
        let mut rng = Pcg32::new(8, 3);
        let mut actions: Vec<f32> = (0..steps * 26).map(|_| rng.range_f32(-0.5, 0.5)).collect();
        for k in 0..steps {
            actions[k * 26 + 21] = -0.8; // press down
        }
        let ep = run(&sc.rig, &mut sc.sim, &sc.hands, sc.s0.clone(), &actions).unwrap();
        // the dough was touched: particles moved
        let moved =
            ep.episode.last().x.iter().zip(&sc.s0.x).filter(|(a, b)| (a[1] - b[1]).abs() > 1e-6).count();
        assert!(moved > 10, "only {moved} particles moved");
        let mut seed = State::zeros(sc.s0.len());
        seed.x = sc.w.clone();
        let g = ep.backward(&sc.rig, &mut sc.sim, &[(steps, seed)]).unwrap();
        let scale = g.actions.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        // The original's contact switches on when the influence passes 0.1, a jump in the node
        // velocity, so the loss is piecewise smooth with small jumps; and the hand runs in f32, so
        // the step cannot be tiny. Two step sizes: where their quotients agree, the adjoint must match
        // them; where they disagree one interval straddles a jump, and the component counts as checked
        // only if the other quotient matches. At most a fifth may go unchecked, and every action
        // dimension must be checked in at least one of the steps.
        let mut unchecked = 0;
        let mut checked = [false; 26];
        for i in 0..actions.len() {
            let mut quot = [0.0f64; 2];
            for (j, h) in [2e-3f32, 1e-3].into_iter().enumerate() {
                let (mut ap, mut am) = (actions.clone(), actions.clone());
                ap[i] += h;
                am[i] -= h;
                quot[j] = (loss(&mut sc, &ap) - loss(&mut sc, &am)) / f64::from(2.0 * h);
            }
            let an = f64::from(g.actions[i]);
            assert!(an.abs() > 1e-4 * f64::from(scale), "action {i} has no gradient ({an})");
            let tol = 2e-2 * (an.abs() + 1e-2 * f64::from(scale));
            if (quot[0] - quot[1]).abs() <= tol {
                assert!(
                    (quot[0] - an).abs() <= tol,
                    "action {i}: central difference {} vs adjoint {an}",
                    quot[0]
                );
                checked[i % 26] = true;
            } else if quot.iter().any(|q| (q - an).abs() <= tol) {
                checked[i % 26] = true;
            } else {
                unchecked += 1;
            }
        }
        assert!(unchecked * 5 <= actions.len(), "{unchecked} of {} actions straddle jumps", actions.len());
        assert!(checked.iter().all(|&c| c), "dimensions checked: {checked:?}");
    }
}
