//! Velocity-mode control as the original runs it (`JointVel_Fk` and `rigid_body_motion_hand` in
//! `mpm/hand.py`), for one or two hands, and its adjoint (gradients on collider poses → actions).
//!
//! Per environment step of `substeps` substeps, with action `a` (per hand: 20 actuators, then 3 base
//! translation and 3 base rotation values unless the base is fixed):
//! - joint `j` at substep `t = 1..=substeps`: `q_j(t) = clip(q_j + t · clamp(a_act(j), −1, 1) · joint_step)`
//!   to the joint limits (both joints of a coupled pair get the same increment);
//! - base position `p(t) = p + (t/substeps) · base_translation · a_xyz` and rotation
//!   `R(t) = exp((t/substeps) · base_rotation · a_rot) · R` (axis-angle in the world frame, about the
//!   wrist origin), not clamped.
//!
//! The state at the end of a step feeds the next; [`Rig::rollout`] returns the collider poses at every
//! environment-step boundary (what the simulator interpolates between) and [`Rig::substep_colliders`]
//! the poses at any substep (the original evaluates kinematics at every substep).

use alloc::format;
use alloc::vec::Vec;

use glam::{Vec3, Vec4};

use super::kinematics::{self, normalize4, normalize4_backward, q4, qmul, qmul_backward, quat, PoseGrad};
use super::model::{CapsuleConvention, HandModel, JOINT_ACTUATOR, NUM_ACTUATORS, NUM_COLLIDERS, NUM_JOINTS};
use super::task::HandTask;
use super::HandError;
use crate::geom::{Pose, Shape};

/// Control constants of the velocity mode.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ControlParams {
    /// Joint increment per substep at |action| = 1, radians. Default 0.00066 (= 0.33 · 0.002, the
    /// original's `action_scale`).
    pub joint_step: f32,
    /// Base translation per environment step at action 1, simulation units. Default 0.01.
    pub base_translation: f32,
    /// Base rotation per environment step at action 1, radians. Default 0.015.
    pub base_rotation: f32,
    /// Substeps per environment step. Default 40 (= ceil(2e-3 / 5e-5), docs/reference.md "Simulator").
    pub substeps: usize,
}

impl Default for ControlParams {
    fn default() -> Self {
        Self { joint_step: 0.00066, base_translation: 0.01, base_rotation: 0.015, substeps: 40 }
    }
}

/// One hand's configuration: base pose (the wrist body frame) and joint angles.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HandState {
    /// Wrist body pose in the world.
    pub base: Pose,
    /// Joint angles (radians, [`super::JOINT_NAMES`] order).
    pub qpos: [f32; NUM_JOINTS],
}

/// Gradient with respect to a [`HandState`].
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct HandStateGrad {
    /// ∂L/∂base.
    pub base: PoseGrad,
    /// ∂L/∂qpos.
    pub qpos: [f32; NUM_JOINTS],
}

impl HandStateGrad {
    fn add(&mut self, base: PoseGrad, q: &[f32; NUM_JOINTS]) {
        self.base += base;
        for (a, b) in self.qpos.iter_mut().zip(q) {
            *a += b;
        }
    }
}

/// One hand in a rig.
#[derive(Clone, Debug, PartialEq)]
pub struct RigHand {
    /// Its kinematic model.
    pub model: HandModel,
    /// Whether its base stays put (then its actions are 20-D).
    pub fixed_base: bool,
}

impl RigHand {
    /// Values this hand takes per environment step.
    pub fn action_dim(&self) -> usize {
        if self.fixed_base {
            NUM_ACTUATORS
        } else {
            NUM_ACTUATORS + 6
        }
    }
}

/// The hands of a task, driven together: actions are the hands' actions concatenated (left first).
#[derive(Clone, Debug, PartialEq)]
pub struct Rig {
    /// The hands in action and collider order.
    pub hands: Vec<RigHand>,
    /// Control constants.
    pub params: ControlParams,
}

/// States and collider poses of a rollout of `K` environment steps.
#[derive(Clone, Debug, PartialEq)]
pub struct Rollout {
    /// `K + 1` entries of one state per hand; entry 0 is the initial state.
    pub states: Vec<Vec<HandState>>,
    /// `K + 1` entries of every collider's world pose (hands in order, 19 each).
    pub poses: Vec<Vec<Pose>>,
}

/// Gradients of a rollout's inputs.
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutGrad {
    /// ∂L/∂actions, same layout as the actions (`K × action_dim`).
    pub actions: Vec<f32>,
    /// ∂L/∂initial state, one per hand.
    pub initial: Vec<HandStateGrad>,
}

/// `exp` of an axis-angle vector as a unit quaternion (x, y, z, w); f64 inside, with a series near 0.
/// Same values as the original's `(cos(w/2), r/max(w, 1e-7)·sin(w/2))`, `w = sqrt(|r|² + 1e-16)`; we
/// deviate in the derivative only at exactly `r = 0`, where the original's is 10× too small
/// (`sin(5e-9)/1e-7`) and ours is the true ½.
fn expmap(r: Vec3) -> Vec4 {
    let (x, y, z) = (f64::from(r.x), f64::from(r.y), f64::from(r.z));
    let w = libm::sqrt(x * x + y * y + z * z);
    let (h, c) = sinc_half(w);
    Vec4::new((x * h) as f32, (y * h) as f32, (z * h) as f32, c as f32)
}

/// `h(w) = sin(w/2)/w` and `cos(w/2)`.
fn sinc_half(w: f64) -> (f64, f64) {
    let h = if w < 1e-3 { 0.5 - w * w / 48.0 } else { libm::sin(0.5 * w) / w };
    (h, libm::cos(0.5 * w))
}

/// Adjoint of [`expmap`].
fn expmap_backward(r: Vec3, g: Vec4) -> Vec3 {
    let rv = [f64::from(r.x), f64::from(r.y), f64::from(r.z)];
    let gv = [f64::from(g.x), f64::from(g.y), f64::from(g.z)];
    let gc = f64::from(g.w);
    let w = libm::sqrt(rv[0] * rv[0] + rv[1] * rv[1] + rv[2] * rv[2]);
    let (h, _) = sinc_half(w);
    // h'(w)/w, with its series near 0
    let dh_over_w = if w < 1e-3 {
        -1.0 / 24.0 + w * w / 960.0
    } else {
        (0.5 * w * libm::cos(0.5 * w) - libm::sin(0.5 * w)) / (w * w * w)
    };
    let rg = rv[0] * gv[0] + rv[1] * gv[1] + rv[2] * gv[2];
    let out: [f64; 3] = core::array::from_fn(|i| h * gv[i] + rv[i] * dh_over_w * rg - 0.5 * h * gc * rv[i]);
    Vec3::new(out[0] as f32, out[1] as f32, out[2] as f32)
}

impl Rig {
    /// The rig of `task`: its hands at its scale, its fixed-base flag, default control.
    pub fn for_task(task: &HandTask, capsules: CapsuleConvention) -> Self {
        let hands = task
            .hands
            .iter()
            .map(|h| RigHand {
                model: HandModel::new(h.side, task.scale, capsules),
                fixed_base: task.fixed_base,
            })
            .collect();
        Self { hands, params: ControlParams::default() }
    }

    /// The task's initial hand states (joint angles as configured, not yet clipped, like the original).
    pub fn initial_states(task: &HandTask) -> Vec<HandState> {
        task.hands.iter().map(|h| HandState { base: h.base_pose(), qpos: h.init_qpos }).collect()
    }

    /// Values per environment step (26 per free hand, 20 per fixed-base hand).
    pub fn action_dim(&self) -> usize {
        self.hands.iter().map(RigHand::action_dim).sum()
    }

    /// Colliders of all hands (19 per hand).
    pub fn num_colliders(&self) -> usize {
        self.hands.len() * NUM_COLLIDERS
    }

    /// Every collider's shape, hands in order.
    pub fn shapes(&self) -> Vec<Shape> {
        self.hands.iter().flat_map(|h| h.model.shapes()).collect()
    }

    fn check(&self, states: &[HandState], action: &[f32], step: usize) -> Result<(), HandError> {
        if states.len() != self.hands.len() {
            return Err(HandError::Length {
                what: "hand states",
                expected: self.hands.len(),
                found: states.len(),
            });
        }
        if action.len() != self.action_dim() {
            return Err(HandError::ActionSize { expected: self.action_dim(), found: action.len() });
        }
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            return Err(HandError::NonFinite { what: format!("action {i} of step {step}") });
        }
        Ok(())
    }

    /// The state of one hand `t` substeps into a step with that hand's action `a` (`t = substeps` is the
    /// end of the step).
    fn hand_at(&self, h: &RigHand, s: &HandState, a: &[f32], t: usize) -> HandState {
        let p = &self.params;
        let mut qpos = s.qpos;
        for j in 0..NUM_JOINTS {
            let d = a[JOINT_ACTUATOR[j]].clamp(-1.0, 1.0) * p.joint_step;
            let lim = h.model.joints[j].limits;
            qpos[j] = (s.qpos[j] + d * t as f32).clamp(lim[0], lim[1]);
        }
        let base = if h.fixed_base {
            s.base
        } else {
            let frac = t as f32 / p.substeps as f32;
            let tr = Vec3::new(a[20], a[21], a[22]) * (p.base_translation * frac);
            let r = Vec3::new(a[23], a[24], a[25]) * (p.base_rotation * frac);
            let (u, _) = normalize4(qmul(expmap(r), q4(s.base.rotation)));
            Pose::new(s.base.position + tr, quat(u))
        };
        HandState { base, qpos }
    }

    /// Advance every hand by one environment step.
    pub fn step(&self, states: &[HandState], action: &[f32]) -> Result<Vec<HandState>, HandError> {
        self.check(states, action, 0)?;
        Ok(self.step_unchecked(states, action))
    }

    fn step_unchecked(&self, states: &[HandState], action: &[f32]) -> Vec<HandState> {
        let mut off = 0;
        let mut out = Vec::with_capacity(states.len());
        for (h, s) in self.hands.iter().zip(states) {
            out.push(self.hand_at(h, s, &action[off..off + h.action_dim()], self.params.substeps));
            off += h.action_dim();
        }
        out
    }

    /// World pose of every collider for the given hand states.
    pub fn colliders(&self, states: &[HandState]) -> Vec<Pose> {
        let mut out = Vec::with_capacity(self.num_colliders());
        for (h, s) in self.hands.iter().zip(states) {
            out.extend_from_slice(&kinematics::forward(&h.model, &s.base, &s.qpos).colliders);
        }
        out
    }

    /// Collider poses `t` substeps (1..=substeps) into a step from `states` with `action`, evaluating the
    /// kinematics at that substep as the original does.
    pub fn substep_colliders(
        &self,
        states: &[HandState],
        action: &[f32],
        t: usize,
    ) -> Result<Vec<Pose>, HandError> {
        self.check(states, action, 0)?;
        let mut off = 0;
        let mut mid = Vec::with_capacity(states.len());
        for (h, s) in self.hands.iter().zip(states) {
            mid.push(self.hand_at(h, s, &action[off..off + h.action_dim()], t));
            off += h.action_dim();
        }
        Ok(self.colliders(&mid))
    }

    /// Run `actions` (`K × action_dim`, row-major) from `initial`.
    pub fn rollout(&self, initial: &[HandState], actions: &[f32]) -> Result<Rollout, HandError> {
        let dim = self.action_dim();
        if dim == 0 || !actions.len().is_multiple_of(dim) {
            return Err(HandError::Length {
                what: "actions (a whole number of steps of the rig's action size)",
                expected: dim,
                found: actions.len(),
            });
        }
        let mut states = Vec::with_capacity(actions.len() / dim + 1);
        states.push(initial.to_vec());
        for (k, a) in actions.chunks_exact(dim).enumerate() {
            self.check(&states[k], a, k)?;
            let next = self.step_unchecked(&states[k], a);
            states.push(next);
        }
        let poses = states.iter().map(|s| self.colliders(s)).collect();
        Ok(Rollout { states, poses })
    }

    /// Adjoint of [`Rig::rollout`]: `grad_poses[k][c]` is ∂L/∂(pose of collider `c` at step boundary `k`),
    /// `k = 0..=K`.
    pub fn backward(
        &self,
        rollout: &Rollout,
        actions: &[f32],
        grad_poses: &[Vec<PoseGrad>],
    ) -> Result<RolloutGrad, HandError> {
        let dim = self.action_dim();
        let steps = rollout.states.len() - 1;
        if actions.len() != steps * dim {
            return Err(HandError::Length { what: "actions", expected: steps * dim, found: actions.len() });
        }
        if grad_poses.len() != steps + 1 {
            return Err(HandError::Length {
                what: "pose gradients",
                expected: steps + 1,
                found: grad_poses.len(),
            });
        }
        if let Some(g) = grad_poses.iter().find(|g| g.len() != self.num_colliders()) {
            return Err(HandError::Length {
                what: "pose gradients per step",
                expected: self.num_colliders(),
                found: g.len(),
            });
        }
        let mut ga = alloc::vec![0.0f32; actions.len()];
        let mut g: Vec<HandStateGrad> = alloc::vec![HandStateGrad::default(); self.hands.len()];
        for k in (0..=steps).rev() {
            // gradient arriving at the state of boundary k through its collider poses
            for (i, h) in self.hands.iter().enumerate() {
                let s = &rollout.states[k][i];
                let fk = kinematics::forward(&h.model, &s.base, &s.qpos);
                let gc: [PoseGrad; NUM_COLLIDERS] =
                    core::array::from_fn(|c| grad_poses[k][i * NUM_COLLIDERS + c]);
                let kg = kinematics::backward(&h.model, &s.base, &s.qpos, &fk, &gc);
                g[i].add(kg.base, &kg.q);
            }
            if k == 0 {
                break;
            }
            // through the step k-1 → k
            let a = &actions[(k - 1) * dim..k * dim];
            let mut off = 0;
            for (i, h) in self.hands.iter().enumerate() {
                let ad = h.action_dim();
                let (gs, gact) =
                    self.hand_step_backward(h, &rollout.states[k - 1][i], &a[off..off + ad], &g[i]);
                for (x, y) in ga[(k - 1) * dim + off..(k - 1) * dim + off + ad].iter_mut().zip(&gact) {
                    *x += y;
                }
                g[i] = gs;
                off += ad;
            }
        }
        Ok(RolloutGrad { actions: ga, initial: g })
    }

    /// Adjoint of one hand's full step: (∂L/∂state before, ∂L/∂action) from ∂L/∂state after.
    fn hand_step_backward(
        &self,
        h: &RigHand,
        s: &HandState,
        a: &[f32],
        g: &HandStateGrad,
    ) -> (HandStateGrad, Vec<f32>) {
        let p = &self.params;
        let t = p.substeps as f32;
        let mut ga = alloc::vec![0.0f32; h.action_dim()];
        let mut out = HandStateGrad::default();
        for j in 0..NUM_JOINTS {
            let act = JOINT_ACTUATOR[j];
            let ac = a[act].clamp(-1.0, 1.0);
            let lim = h.model.joints[j].limits;
            let x = s.qpos[j] + ac * p.joint_step * t;
            if x > lim[0] && x < lim[1] {
                out.qpos[j] = g.qpos[j];
                if a[act] > -1.0 && a[act] < 1.0 {
                    ga[act] += g.qpos[j] * p.joint_step * t;
                }
            }
        }
        if h.fixed_base {
            out.base = g.base;
        } else {
            out.base.position = g.base.position;
            for i in 0..3 {
                ga[20 + i] = g.base.position[i] * p.base_translation;
            }
            let r = Vec3::new(a[23], a[24], a[25]) * p.base_rotation;
            let e = expmap(r);
            let rq = q4(s.base.rotation);
            let (u, n) = normalize4(qmul(e, rq));
            let gu = normalize4_backward(u, n, g.base.rotation);
            let (ge, grq) = qmul_backward(e, rq, gu);
            out.base.rotation = grq;
            let gr = expmap_backward(r, ge) * p.base_rotation;
            ga[23] = gr.x;
            ga[24] = gr.y;
            ga[25] = gr.z;
        }
        (out, ga)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hand::task::HandTask;
    use crate::rng::Pcg32;

    #[test]
    fn joint_velocity_and_limits_follow_the_original() {
        let task = HandTask::by_name("folding").unwrap();
        let rig = Rig::for_task(task, CapsuleConvention::Original);
        let s0 = Rig::initial_states(task);
        let mut a = alloc::vec![0.0f32; 26];
        a[3] = 5.0; // FFJ2, clamped to 1 → +0.0264 rad per step
        a[4] = -0.5; // FFJ1/FFJ0 coupled: both −0.0132
        a[20] = 1.0; // +0.01 in x
        a[24] = 1.0; // +0.015 rad about world y
        let s1 = rig.step(&s0, &a).unwrap();
        assert!((s1[0].qpos[3] - s0[0].qpos[3] - 0.0264).abs() < 1e-6);
        assert!((s1[0].qpos[4] - s0[0].qpos[4] + 0.0132).abs() < 1e-6);
        assert!((s1[0].qpos[5] - s0[0].qpos[5] + 0.0132).abs() < 1e-6);
        assert!((s1[0].base.position - s0[0].base.position - Vec3::new(0.01, 0.0, 0.0)).length() < 1e-6);
        let (axis, ang) = (s1[0].base.rotation * s0[0].base.rotation.inverse()).to_axis_angle();
        assert!((ang - 0.015).abs() < 1e-5 && (axis - Vec3::Y).length() < 1e-3, "{axis} {ang}");
        // many steps of full closing stop at the limit
        let mut s = s0.clone();
        let mut close = alloc::vec![0.0f32; 26];
        close[4] = 1.0;
        for _ in 0..100 {
            s = rig.step(&s, &close).unwrap();
        }
        assert_eq!(s[0].qpos[4], crate::hand::model::joint_limits()[4][1]);
        assert_eq!(
            rig.step(&s, &close[..20]).unwrap_err(),
            HandError::ActionSize { expected: 26, found: 20 }
        );
    }

    #[test]
    fn fixed_base_and_dual_sizes() {
        let flip = Rig::for_task(HandTask::by_name("flip").unwrap(), CapsuleConvention::Original);
        assert_eq!(flip.action_dim(), 20);
        let s0 = Rig::initial_states(HandTask::by_name("flip").unwrap());
        let s1 = flip.step(&s0, &[0.7; 20]).unwrap();
        assert_eq!(s1[0].base, s0[0].base);
        let bun = Rig::for_task(HandTask::by_name("bun").unwrap(), CapsuleConvention::Original);
        assert_eq!((bun.action_dim(), bun.num_colliders()), (52, 38));
    }

    #[test]
    fn substep_end_equals_step() {
        let task = HandTask::by_name("rope").unwrap();
        let rig = Rig::for_task(task, CapsuleConvention::Original);
        let s0 = Rig::initial_states(task);
        let mut rng = Pcg32::new(5, 0);
        let a: Vec<f32> = (0..52).map(|_| rng.range_f32(-1.0, 1.0)).collect();
        let end = rig.colliders(&rig.step(&s0, &a).unwrap());
        let sub = rig.substep_colliders(&s0, &a, 40).unwrap();
        assert_eq!(end, sub);
    }

    fn rollout_loss(rig: &Rig, init: &[HandState], actions: &[f32], w: &[Vec<PoseGrad>]) -> f64 {
        let r = rig.rollout(init, actions).unwrap();
        let mut s = 0.0f64;
        for (pk, wk) in r.poses.iter().zip(w) {
            for (p, g) in pk.iter().zip(wk) {
                s += f64::from(g.position.dot(p.position)) + f64::from(g.rotation.dot(q4(p.rotation)));
            }
        }
        s
    }

    #[test]
    fn rollout_adjoint_matches_central_differences() {
        // dual hands, free bases, 3 steps; actions inside (−1, 1) and joints away from limits
        let task = HandTask::by_name("rope").unwrap();
        let rig = Rig::for_task(task, CapsuleConvention::Original);
        let init = Rig::initial_states(task);
        let mut rng = Pcg32::new(11, 2);
        let steps = 3;
        let actions: Vec<f32> = (0..steps * 52).map(|_| rng.range_f32(-0.8, 0.8)).collect();
        let w: Vec<Vec<PoseGrad>> = (0..=steps)
            .map(|_| {
                (0..38)
                    .map(|_| PoseGrad {
                        position: Vec3::new(rng.normal_f32(), rng.normal_f32(), rng.normal_f32()),
                        rotation: Vec4::new(
                            rng.normal_f32(),
                            rng.normal_f32(),
                            rng.normal_f32(),
                            rng.normal_f32(),
                        ),
                    })
                    .collect()
            })
            .collect();
        let r = rig.rollout(&init, &actions).unwrap();
        let g = rig.backward(&r, &actions, &w).unwrap();
        let h = 1e-2f32;
        for i in 0..actions.len() {
            let (mut ap, mut am) = (actions.clone(), actions.clone());
            ap[i] += h;
            am[i] -= h;
            let num = (rollout_loss(&rig, &init, &ap, &w) - rollout_loss(&rig, &init, &am, &w))
                / f64::from(2.0 * h);
            let ana = f64::from(g.actions[i]);
            assert!(
                (ana - num).abs() <= 1e-3 * (1.0 + num.abs()),
                "action {i}: adjoint {ana} vs numeric {num}"
            );
        }
    }
}

#[cfg(test)]
mod interpolation_tests {
    //! How far the simulator's interpolation of boundary poses strays from the original's per-substep
    //! kinematics within one environment step at full action.
    use super::*;
    use crate::hand::task::HandTask;

    #[test]
    fn boundary_interpolation_stays_close_to_substep_kinematics() {
        let task = HandTask::by_name("folding").unwrap();
        let rig = Rig::for_task(task, CapsuleConvention::Original);
        let s0 = Rig::initial_states(task);
        let mut a = alloc::vec![1.0f32; 26];
        a[1] = -1.0; // keep WRJ0 off its limit
        let start = rig.colliders(&s0);
        let end = rig.colliders(&rig.step(&s0, &a).unwrap());
        let mut worst = 0.0f32;
        for t in 1..rig.params.substeps {
            let alpha = t as f32 / rig.params.substeps as f32;
            let exact = rig.substep_colliders(&s0, &a, t).unwrap();
            for c in 0..start.len() {
                let lerp = start[c].position.lerp(end[c].position, alpha);
                worst = worst.max(lerp.distance(exact[c].position));
            }
        }
        // measured 2.7e-4 (simulation units) for this pose; a grid cell is 1/64 ≈ 0.0156
        assert!(worst > 0.0 && worst < 5e-4, "{worst}");
    }
}
