//! Retargeting human hand keypoints to the Shadow hand: 21 3-D points per hand per frame (MediaPipe /
//! Leap layout, metres) → palm pose + 24 joint angles → an action trajectory for the task's rig.
//!
//! Keypoint layout (index: point): 0 wrist; thumb 1 CMC, 2 MCP, 3 IP, 4 tip; index 5 MCP, 6 PIP, 7 DIP,
//! 8 tip; middle 9–12; ring 13–16; little 17–20 (same order). Coordinates are metres in a right-handed
//! frame with the simulator's axes (y up).
//!
//! Method:
//! - Palm: an orthonormal frame from the wrist and the index, middle and ring MCPs (z toward the middle
//!   MCP, x along ring → index MCP, orthogonalised), matched against the same construction on the robot's
//!   palm; the robot palm origin (body `robot0:palm`) goes to the wrist keypoint. The wrist joints WRJ1 /
//!   WRJ0 are held at given values and the base absorbs the rest of the palm pose (21 keypoints carry no
//!   forearm direction).
//! - Fingers: per finger, projected Levenberg–Marquardt on that finger's joints (within the control
//!   limits) matching the robot's segment directions (MCP→PIP→DIP→tip; thumb CMC→MCP→IP→tip; little
//!   finger also wrist→MCP, for LFJ4) to the human ones. Directions make it independent of the size of the
//!   human hand.
//! - Trajectory: one action per frame; joints are driven toward the frame's angles at the velocity
//!   limit, the base moves to the frame's palm pose (optionally capped per step).

use alloc::format;
use alloc::string::String;
use alloc::vec::Vec;

use glam::{Mat3, Quat, Vec3};

use super::control::{HandState, Rig};
use super::kinematics::{forward, keypoints};
use super::model::{
    CapsuleConvention, HandModel, Side, JOINT_ACTUATOR, NUM_ACTUATORS, NUM_JOINTS, NUM_KEYPOINTS,
};
use super::task::HandTask;
use super::HandError;
use crate::geom::Pose;

/// Names of the 21 keypoints, for error messages and docs.
pub const KEYPOINT_NAMES: [&str; NUM_KEYPOINTS] = [
    "wrist",
    "thumb CMC",
    "thumb MCP",
    "thumb IP",
    "thumb tip",
    "index MCP",
    "index PIP",
    "index DIP",
    "index tip",
    "middle MCP",
    "middle PIP",
    "middle DIP",
    "middle tip",
    "ring MCP",
    "ring PIP",
    "ring DIP",
    "ring tip",
    "little MCP",
    "little PIP",
    "little DIP",
    "little tip",
];

/// How frames anchor to the simulator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Anchor {
    /// Frame 0's palm pose is the task's initial palm pose; later frames move relative to it (translation
    /// × task scale, rotation in the world frame). For live teleoperation.
    #[default]
    Relative,
    /// Keypoints are world positions divided by the task scale (metres of the unscaled hand): the palm
    /// goes exactly where they say.
    Absolute,
}

/// Tunables of retargeting.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RetargetParams {
    /// Plausible wrist-to-middle-MCP distance (m) of a human hand; outside it the frame is rejected as
    /// being in the wrong units. Default [0.03, 0.3] (an adult hand is about 0.09 m).
    pub palm_length_range: [f32; 2],
    /// Levenberg–Marquardt iterations per finger. Default 40.
    pub iterations: usize,
    /// Initial LM damping. Default 1e-3.
    pub damping: f64,
    /// Cap on |base action| per component per step; `None` leaves it unclamped like the original's
    /// control. Default `None`.
    pub max_base_action: Option<f32>,
    /// How frames anchor to the world. Default [`Anchor::Relative`].
    pub anchor: Anchor,
}

impl Default for RetargetParams {
    fn default() -> Self {
        Self {
            palm_length_range: [0.03, 0.3],
            iterations: 40,
            damping: 1e-3,
            max_base_action: None,
            anchor: Anchor::Relative,
        }
    }
}

/// One hand's retargeted configuration in keypoint space.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HandTarget {
    /// Base (wrist body) pose that puts the robot palm on the human palm, keypoint-space metres.
    pub base: Pose,
    /// Joint angles within the control limits (WRJ1/WRJ0 as held).
    pub qpos: [f32; NUM_JOINTS],
}

/// Check one hand's keypoints: 21 of them, finite, in metres.
pub fn validate(
    frame: usize,
    side: Side,
    points: &[[f32; 3]],
    params: &RetargetParams,
) -> Result<[Vec3; NUM_KEYPOINTS], HandError> {
    let err = |what: String| HandError::Keypoints { frame, hand: side.name(), what };
    if points.len() != NUM_KEYPOINTS {
        return Err(err(format!("expected {NUM_KEYPOINTS} keypoints, found {}", points.len())));
    }
    for (i, p) in points.iter().enumerate() {
        for (axis, v) in ["x", "y", "z"].iter().zip(p) {
            if !v.is_finite() {
                return Err(err(format!("keypoint {i} ({}) coordinate {axis} is {v}", KEYPOINT_NAMES[i])));
            }
        }
    }
    let k: [Vec3; NUM_KEYPOINTS] = core::array::from_fn(|i| Vec3::from(points[i]));
    let palm = k[9].distance(k[0]);
    let [lo, hi] = params.palm_length_range;
    if !(lo..=hi).contains(&palm) {
        let hint = if palm > hi {
            if palm > 1000.0 * lo {
                " (millimetres? divide by 1000)"
            } else {
                " (centimetres? divide by 100)"
            }
        } else {
            ""
        };
        return Err(err(format!(
            "wrist-to-middle-MCP distance is {palm}, expected {lo}–{hi} m for a human hand in metres{hint}"
        )));
    }
    let m = palm_frame(&k)
        .ok_or_else(|| err(String::from("palm keypoints (wrist, index/middle/ring MCP) are degenerate")))?;
    let _ = m;
    Ok(k)
}

/// Orthonormal palm frame (columns x, y, z) from wrist and index/middle/ring MCPs; `None` if degenerate.
fn palm_frame(k: &[Vec3; NUM_KEYPOINTS]) -> Option<Mat3> {
    let z = (k[9] - k[0]).normalize_or_zero();
    let across = k[5] - k[13];
    let x = (across - z * across.dot(z)).normalize_or_zero();
    if z == Vec3::ZERO || x.length_squared() < 0.5 {
        return None;
    }
    Some(Mat3::from_cols(x, z.cross(x), z))
}

/// A finger for IK: the segments (from, to keypoint) whose directions it matches, and its joints.
type Finger = (&'static [(usize, usize)], core::ops::Range<usize>);

/// The five fingers.
const FINGERS: [Finger; 5] = [
    (&[(1, 2), (2, 3), (3, 4)], 19..24),
    (&[(5, 6), (6, 7), (7, 8)], 2..6),
    (&[(9, 10), (10, 11), (11, 12)], 6..10),
    (&[(13, 14), (14, 15), (15, 16)], 10..14),
    (&[(0, 17), (17, 18), (18, 19), (19, 20)], 14..19),
];

/// A retargeter for one hand (the model at scale 1, where keypoints are metres).
#[derive(Clone, Debug, PartialEq)]
pub struct Retargeter {
    model: HandModel,
    /// Palm pose relative to the base for the held wrist joints.
    palm_in_base: Pose,
    /// Robot palm frame construction, in palm coordinates.
    palm_ref: Mat3,
    wrist: [f32; 2],
    params: RetargetParams,
}

impl Retargeter {
    /// Retarget onto `side`, holding WRJ1/WRJ0 at `wrist` (clipped to the limits).
    pub fn new(side: Side, wrist: [f32; 2], params: RetargetParams) -> Self {
        let model = HandModel::new(side, 1.0, CapsuleConvention::Original);
        let mut q = [0.0; NUM_JOINTS];
        q[0] = wrist[0];
        q[1] = wrist[1];
        model.clip(&mut q);
        let fk = forward(&model, &Pose::IDENTITY, &q);
        let palm_in_base = fk.joints[1];
        let k = keypoints(&model, &fk);
        let local: [Vec3; NUM_KEYPOINTS] =
            core::array::from_fn(|i| palm_in_base.inverse_transform_point(k[i]));
        let palm_ref = palm_frame(&local).unwrap_or(Mat3::IDENTITY);
        Self { model, palm_in_base, palm_ref, wrist: [q[0], q[1]], params }
    }

    /// Retarget one hand's validated keypoints; `warm` is the starting guess for the finger joints.
    pub fn solve(&self, k: &[Vec3; NUM_KEYPOINTS], warm: &[f32; NUM_JOINTS]) -> HandTarget {
        let frame = palm_frame(k).unwrap_or(Mat3::IDENTITY);
        let rot = Quat::from_mat3(&(frame * self.palm_ref.transpose())).normalize();
        let palm = Pose::new(k[0], rot);
        let base = palm.mul_pose(&inverse(&self.palm_in_base));
        // human points in palm coordinates, scaled to the robot palm (directions do not need it)
        let local: [Vec3; NUM_KEYPOINTS] = core::array::from_fn(|i| palm.inverse_transform_point(k[i]));
        let mut q = *warm;
        q[0] = self.wrist[0];
        q[1] = self.wrist[1];
        self.model.clip(&mut q);
        let palm_base = inverse(&self.palm_in_base);
        for (segs, joints) in FINGERS.iter() {
            self.solve_finger(&palm_base, &local, segs, joints.clone(), &mut q);
        }
        HandTarget { base, qpos: q }
    }

    fn residual(
        &self,
        base: &Pose,
        q: &[f32; NUM_JOINTS],
        human: &[Vec3; NUM_KEYPOINTS],
        segs: &[(usize, usize)],
        out: &mut Vec<f64>,
    ) {
        out.clear();
        let k = keypoints(&self.model, &forward(&self.model, base, q));
        for &(a, b) in segs {
            let r = (k[b] - k[a]).normalize_or_zero() - (human[b] - human[a]).normalize_or_zero();
            out.extend([f64::from(r.x), f64::from(r.y), f64::from(r.z)]);
        }
    }

    fn solve_finger(
        &self,
        base: &Pose,
        human: &[Vec3; NUM_KEYPOINTS],
        segs: &[(usize, usize)],
        joints: core::ops::Range<usize>,
        q: &mut [f32; NUM_JOINTS],
    ) {
        let n = joints.len();
        let lim: Vec<[f32; 2]> = joints.clone().map(|j| self.model.joints[j].limits).collect();
        let mut r = Vec::new();
        let mut rp = Vec::new();
        let mut rm = Vec::new();
        self.residual(base, q, human, segs, &mut r);
        let mut cost: f64 = r.iter().map(|v| v * v).sum();
        let mut lambda = self.params.damping;
        let h = 1e-3f32;
        let m = r.len();
        let mut jac = alloc::vec![0.0f64; m * n];
        for _ in 0..self.params.iterations {
            if cost < 1e-14 {
                break;
            }
            for (c, j) in joints.clone().enumerate() {
                let (mut qp, mut qm) = (*q, *q);
                qp[j] += h;
                qm[j] -= h;
                self.residual(base, &qp, human, segs, &mut rp);
                self.residual(base, &qm, human, segs, &mut rm);
                for i in 0..m {
                    jac[i * n + c] = (rp[i] - rm[i]) / f64::from(2.0 * h);
                }
            }
            let mut a = [[0.0f64; 6]; 5];
            for c in 0..n {
                for d in 0..n {
                    a[c][d] = (0..m).map(|i| jac[i * n + c] * jac[i * n + d]).sum();
                }
                a[c][n] = -(0..m).map(|i| jac[i * n + c] * r[i]).sum::<f64>();
            }
            let mut improved = false;
            for _ in 0..8 {
                let mut sys = a;
                for c in 0..n {
                    sys[c][c] += lambda * (1.0 + a[c][c]);
                }
                let Some(dx) = solve_small(&mut sys, n) else { break };
                let mut trial = *q;
                for (c, j) in joints.clone().enumerate() {
                    trial[j] = (q[j] + dx[c] as f32).clamp(lim[c][0], lim[c][1]);
                }
                self.residual(base, &trial, human, segs, &mut rp);
                let tc: f64 = rp.iter().map(|v| v * v).sum();
                if tc < cost {
                    *q = trial;
                    core::mem::swap(&mut r, &mut rp);
                    cost = tc;
                    lambda = (lambda / 3.0).max(1e-9);
                    improved = true;
                    break;
                }
                lambda *= 4.0;
            }
            if !improved {
                break;
            }
        }
    }

    /// The held wrist joint angles.
    pub fn wrist(&self) -> [f32; 2] {
        self.wrist
    }
}

fn inverse(p: &Pose) -> Pose {
    let r = p.rotation.conjugate();
    Pose::new(-(r * p.position), r)
}

/// Gaussian elimination with partial pivoting on an `n × (n+1)` augmented system (n ≤ 5).
fn solve_small(a: &mut [[f64; 6]; 5], n: usize) -> Option<[f64; 5]> {
    for c in 0..n {
        let p = (c..n).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-300 {
            return None;
        }
        a.swap(c, p);
        for i in c + 1..n {
            let f = a[i][c] / a[c][c];
            for k in c..=n {
                a[i][k] -= f * a[c][k];
            }
        }
    }
    let mut x = [0.0f64; 5];
    for c in (0..n).rev() {
        let s: f64 = (c + 1..n).map(|k| a[c][k] * x[k]).sum();
        x[c] = (a[c][n] - s) / a[c][c];
    }
    Some(x)
}

/// Keypoints of the hands in one frame (either may be absent from the input).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameKeypoints {
    /// Right hand's points, as read.
    pub right: Option<Vec<[f32; 3]>>,
    /// Left hand's points, as read.
    pub left: Option<Vec<[f32; 3]>>,
}

/// The result of retargeting a sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct Retargeted {
    /// `frames × action_dim` actions, row-major.
    pub actions: Vec<f32>,
    /// Per frame, per hand: the target joint angles the actions drive toward.
    pub targets: Vec<Vec<[f32; NUM_JOINTS]>>,
    /// Per frame, per hand: the target base pose in the world (simulation units).
    pub base_targets: Vec<Vec<Pose>>,
}

/// Logarithm of a unit quaternion as an axis-angle vector (shortest rotation).
fn log_quat(q: Quat) -> Vec3 {
    let q = if q.w < 0.0 { -q } else { q };
    let v = Vec3::new(q.x, q.y, q.z);
    let s = v.length();
    if s < 1e-7 {
        return 2.0 * v;
    }
    v * (2.0 * libm::atan2f(s, q.w) / s)
}

/// Retarget `frames` onto `task`'s hands from the task's initial state: one action per frame.
pub fn retarget_frames(
    task: &HandTask,
    frames: &[FrameKeypoints],
    params: &RetargetParams,
) -> Result<Retargeted, HandError> {
    if let Some(cap) = params.max_base_action {
        // f32::clamp(-cap, cap) panics on a negative or NaN cap.
        if cap.is_nan() || cap < 0.0 {
            return Err(HandError::InvalidParameter {
                name: "max_base_action",
                value: format!("{cap}"),
                expected: "a cap ≥ 0 per component per step (infinity: none)",
            });
        }
    }
    let rig = Rig::for_task(task, CapsuleConvention::Original);
    let mut state = Rig::initial_states(task);
    let rts: Vec<Retargeter> = task
        .hands
        .iter()
        .zip(&state)
        .map(|(h, s)| Retargeter::new(h.side, [s.qpos[0], s.qpos[1]], *params))
        .collect();
    let mut warm: Vec<[f32; NUM_JOINTS]> = state.iter().map(|s| s.qpos).collect();
    let scale = task.scale;
    // palm pose of the initial state, at task scale, for the relative anchor
    let init_palm: Vec<Pose> = rig
        .hands
        .iter()
        .zip(&state)
        .map(|(h, s)| {
            let mut q = s.qpos;
            h.model.clip(&mut q);
            forward(&h.model, &s.base, &q).joints[1]
        })
        .collect();
    let mut first_palm: Vec<Option<Pose>> = alloc::vec![None; task.hands.len()];
    let dim = rig.action_dim();
    let mut out = Retargeted {
        actions: Vec::with_capacity(frames.len() * dim),
        targets: Vec::new(),
        base_targets: Vec::new(),
    };
    for (f, frame) in frames.iter().enumerate() {
        let mut action = alloc::vec![0.0f32; dim];
        let mut off = 0;
        let mut tq = Vec::new();
        let mut tb = Vec::new();
        for (i, h) in task.hands.iter().enumerate() {
            let pts = match h.side {
                Side::Right => frame.right.as_deref(),
                Side::Left => frame.left.as_deref(),
            }
            .ok_or_else(|| HandError::Keypoints {
                frame: f,
                hand: h.side.name(),
                what: format!("missing: task {} uses this hand", task.name),
            })?;
            let k = validate(f, h.side, pts, params)?;
            let t = rts[i].solve(&k, &warm[i]);
            warm[i] = t.qpos;
            // palm pose in keypoint space → base pose in the world
            let palm = t.base.mul_pose(&rts[i].palm_in_base);
            let world_palm = match params.anchor {
                Anchor::Absolute => Pose::new(palm.position * scale, palm.rotation),
                Anchor::Relative => {
                    let p0 = *first_palm[i].get_or_insert(palm);
                    Pose::new(
                        init_palm[i].position + (palm.position - p0.position) * scale,
                        (palm.rotation * p0.rotation.conjugate() * init_palm[i].rotation).normalize(),
                    )
                }
            };
            // base = world palm ∘ (palm in base at task scale)⁻¹, with this rig's held wrist angles
            let mut qh = state[i].qpos;
            qh[0] = rts[i].wrist()[0];
            qh[1] = rts[i].wrist()[1];
            let palm_in_base = forward(&rig.hands[i].model, &Pose::IDENTITY, &qh).joints[1];
            let base_target = world_palm.mul_pose(&inverse(&palm_in_base));
            let a = &mut action[off..off + rig.hands[i].action_dim()];
            joint_action(&state[i], &t.qpos, &rig, a);
            if !rig.hands[i].fixed_base {
                let cap = params.max_base_action.unwrap_or(f32::INFINITY);
                let s = &state[i].base;
                let tr = (base_target.position - s.position) / rig.params.base_translation;
                let rot = log_quat(base_target.rotation * s.rotation.conjugate()) / rig.params.base_rotation;
                for c in 0..3 {
                    a[20 + c] = tr[c].clamp(-cap, cap);
                    a[23 + c] = rot[c].clamp(-cap, cap);
                }
            }
            tq.push(t.qpos);
            tb.push(base_target);
            off += rig.hands[i].action_dim();
        }
        state = rig.step(&state, &action)?;
        out.actions.extend_from_slice(&action);
        out.targets.push(tq);
        out.base_targets.push(tb);
    }
    Ok(out)
}

/// Joint part of an action: each actuator's mean needed increment over its joints, at the rate limit.
fn joint_action(s: &HandState, target: &[f32; NUM_JOINTS], rig: &Rig, a: &mut [f32]) {
    let per_step = rig.params.joint_step * rig.params.substeps as f32;
    let mut count = [0u8; NUM_ACTUATORS];
    for j in 0..NUM_JOINTS {
        a[JOINT_ACTUATOR[j]] += (target[j] - s.qpos[j]) / per_step;
        count[JOINT_ACTUATOR[j]] += 1;
    }
    for i in 0..NUM_ACTUATORS {
        a[i] = (a[i] / f32::from(count[i])).clamp(-1.0, 1.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Pcg32;

    fn random_q(model: &HandModel, rng: &mut Pcg32, wrist: [f32; 2]) -> [f32; NUM_JOINTS] {
        // inside the limits, away from them by 10 % of the range (at a limit the IK clamps, which is
        // right but makes the round trip trivially exact there)
        let mut q: [f32; NUM_JOINTS] = core::array::from_fn(|j| {
            let [lo, hi] = model.joints[j].limits;
            let m = 0.1 * (hi - lo);
            rng.range_f32(lo + m, hi - m)
        });
        q[0] = wrist[0];
        q[1] = wrist[1];
        q
    }

    #[test]
    fn a_negative_or_nan_base_cap_is_an_error_not_a_panic() {
        // f32::clamp(-cap, cap) panicked on these.
        let task = HandTask::by_name("folding").unwrap();
        for cap in [-1.0, f32::NAN] {
            let p = RetargetParams { max_base_action: Some(cap), ..RetargetParams::default() };
            let e = retarget_frames(task, &[], &p).unwrap_err();
            assert!(matches!(e, HandError::InvalidParameter { name: "max_base_action", .. }), "{cap}: {e}");
        }
    }

    #[test]
    fn round_trip_recovers_joint_angles_and_base() {
        let mut rng = Pcg32::new(21, 0);
        let params = RetargetParams::default();
        for side in [Side::Right, Side::Left] {
            let model = HandModel::new(side, 1.0, CapsuleConvention::Original);
            let wrist = [-0.1, 0.2];
            let rt = Retargeter::new(side, wrist, params);
            for trial in 0..20 {
                let q = random_q(&model, &mut rng, wrist);
                let base = Pose::new(
                    Vec3::new(rng.range_f32(-0.3, 0.3), rng.range_f32(0.0, 0.4), rng.range_f32(-0.3, 0.3)),
                    Quat::from_euler(
                        glam::EulerRot::ZYX,
                        rng.range_f32(-3.0, 3.0),
                        rng.range_f32(-1.2, 1.2),
                        rng.range_f32(-3.0, 3.0),
                    ),
                );
                let k = keypoints(&model, &forward(&model, &base, &q));
                let pts: Vec<[f32; 3]> = k.iter().map(|p| p.to_array()).collect();
                let k = validate(0, side, &pts, &params).unwrap();
                let t = rt.solve(&k, &crate::hand::model::DEFAULT_INITIAL_QPOS);
                let worst = (0..NUM_JOINTS).map(|j| (t.qpos[j] - q[j]).abs()).fold(0.0, f32::max);
                // measured: worst 2.5e-6 rad over these 40 trials
                assert!(
                    worst < 1e-4,
                    "{side:?} trial {trial}: worst joint error {worst} rad\n{q:?}\n{:?}",
                    t.qpos
                );
                assert!(
                    t.base.position.distance(base.position) < 1e-5,
                    "{side:?} trial {trial}: base position"
                );
                // rotation error as 2·|vec(q_true⁻¹ q)| (acos near 1 is too coarse in f32)
                let rel = base.rotation.conjugate() * t.base.rotation;
                let err = 2.0 * Vec3::new(rel.x, rel.y, rel.z).length();
                assert!(err < 1e-5, "{side:?} trial {trial}: base rotation off by {err} rad");
            }
        }
    }

    #[test]
    fn other_finger_lengths_and_tracker_noise_give_close_angles() {
        // A "human" made from the robot: every finger segment 25 % longer (directions kept, as the IK
        // matches directions) and 1 mm of tracker noise on every keypoint.
        let mut rng = Pcg32::new(77, 0);
        let params = RetargetParams::default();
        let model = HandModel::new(Side::Right, 1.0, CapsuleConvention::Original);
        let wrist = [-0.1, 0.2];
        let rt = Retargeter::new(Side::Right, wrist, params);
        let mut worst = 0.0f32;
        for _ in 0..10 {
            let q = random_q(&model, &mut rng, wrist);
            let k = keypoints(&model, &forward(&model, &Pose::IDENTITY, &q));
            let mut human = k;
            for (segs, _) in FINGERS.iter() {
                for &(a, b) in segs.iter().filter(|(a, _)| *a != 0) {
                    let grow = (k[b] - k[a]) * 0.25;
                    // keypoints b.. up to the end of this finger (fingers are 4 consecutive indices)
                    for (i, h) in human.iter_mut().enumerate() {
                        // move the segment's end and everything distal to it
                        if i >= b && i < (b - 1) / 4 * 4 + 5 {
                            *h += grow;
                        }
                    }
                }
            }
            for h in human.iter_mut() {
                *h += Vec3::new(rng.normal_f32(), rng.normal_f32(), rng.normal_f32()) * 1e-3;
            }
            let pts: Vec<[f32; 3]> = human.iter().map(|p| p.to_array()).collect();
            let t = rt.solve(&validate(0, Side::Right, &pts, &params).unwrap(), &q);
            worst = worst.max((2..NUM_JOINTS).map(|j| (t.qpos[j] - q[j]).abs()).fold(0.0, f32::max));
        }
        // measured 0.16 rad (mostly 1 mm of noise on the 26 mm distal segments)
        assert!(worst < 0.25, "worst joint error {worst} rad");
    }

    #[test]
    fn dual_hand_frames_drive_both_hands() {
        // Rope: left then right hand; keypoints by FK of both hands moving apart, absolute anchor
        let task = HandTask::by_name("rope").unwrap();
        let init = Rig::initial_states(task);
        let models: Vec<HandModel> =
            task.hands.iter().map(|h| HandModel::new(h.side, 1.0, CapsuleConvention::Original)).collect();
        let mut frames = Vec::new();
        let mut goal = Vec::new();
        for k in 0..5 {
            let mut f = FrameKeypoints::default();
            let mut g = Vec::new();
            for (i, m) in models.iter().enumerate() {
                let shift = Vec3::new(if i == 0 { -0.004 } else { 0.004 } * k as f32, 0.0, 0.0);
                let base = Pose::new((init[i].base.position + shift) / task.scale, init[i].base.rotation);
                let mut q = init[i].qpos;
                m.clip(&mut q);
                let kp: Vec<[f32; 3]> =
                    keypoints(m, &forward(m, &base, &q)).iter().map(|p| p.to_array()).collect();
                match m.side {
                    Side::Left => f.left = Some(kp),
                    Side::Right => f.right = Some(kp),
                }
                g.push(base.position * task.scale);
            }
            frames.push(f);
            goal.push(g);
        }
        let params = RetargetParams { anchor: Anchor::Absolute, ..Default::default() };
        let r = retarget_frames(task, &frames, &params).unwrap();
        assert_eq!(r.actions.len(), 5 * 52);
        let rig = Rig::for_task(task, CapsuleConvention::Original);
        let roll = rig.rollout(&init, &r.actions).unwrap();
        for k in 0..5 {
            for i in 0..2 {
                let d = roll.states[k + 1][i].base.position.distance(goal[k][i]);
                assert!(d < 1e-4, "step {k} hand {i}: base {d} from its keypoints");
            }
        }
    }

    #[test]
    fn malformed_frames_are_named() {
        let p = RetargetParams::default();
        let model = HandModel::new(Side::Right, 1.0, CapsuleConvention::Original);
        let k =
            keypoints(&model, &forward(&model, &Pose::IDENTITY, &crate::hand::model::DEFAULT_INITIAL_QPOS));
        let good: Vec<[f32; 3]> = k.iter().map(|p| p.to_array()).collect();
        let e = validate(4, Side::Right, &good[..20], &p).unwrap_err().to_string();
        assert_eq!(e, "keypoint frame 4, right hand: expected 21 keypoints, found 20");
        let mut nan = good.clone();
        nan[7][1] = f32::NAN;
        let e = validate(2, Side::Left, &nan, &p).unwrap_err().to_string();
        assert_eq!(e, "keypoint frame 2, left hand: keypoint 7 (index DIP) coordinate y is NaN");
        let mm: Vec<[f32; 3]> = good.iter().map(|p| p.map(|v| v * 1000.0)).collect();
        let e = validate(9, Side::Right, &mm, &p).unwrap_err().to_string();
        assert!(e.starts_with("keypoint frame 9, right hand: wrist-to-middle-MCP distance is 9"), "{e}");
        assert!(e.ends_with("(millimetres? divide by 1000)"), "{e}");
        let frames = [FrameKeypoints { right: Some(good.clone()), left: None }];
        let e = retarget_frames(HandTask::by_name("rope").unwrap(), &frames, &p).unwrap_err().to_string();
        assert_eq!(e, "keypoint frame 0, left hand: missing: task rope uses this hand");
    }

    #[test]
    fn trajectory_replays_to_the_keypoints() {
        // keypoints made by FK from a slowly moving hand; absolute anchor; the retargeted actions, replayed
        // through the rig, put the hand where the keypoints were
        let task = HandTask::by_name("folding").unwrap();
        let model = HandModel::new(Side::Right, 1.0, CapsuleConvention::Original);
        let init = Rig::initial_states(task)[0];
        let mut q0 = init.qpos;
        model.clip(&mut q0);
        let steps = 30;
        let mut frames = Vec::new();
        let mut truth = Vec::new();
        for k in 0..steps {
            let t = k as f32 / steps as f32;
            let mut q = q0;
            for j in 2..NUM_JOINTS {
                let [lo, hi] = model.joints[j].limits;
                q[j] = (q0[j] + 0.3 * t * (hi - lo) * 0.5).clamp(lo + 0.01, hi - 0.01);
            }
            let base = Pose::new(
                (init.base.position + Vec3::new(0.05 * t, 0.02 * t, 0.0)) / task.scale,
                Quat::from_rotation_y(0.3 * t) * init.base.rotation,
            );
            let kp = keypoints(&model, &forward(&model, &base, &q));
            frames
                .push(FrameKeypoints { right: Some(kp.iter().map(|p| p.to_array()).collect()), left: None });
            truth.push((Pose::new(base.position * task.scale, base.rotation), q));
        }
        let params = RetargetParams { anchor: Anchor::Absolute, ..Default::default() };
        let r = retarget_frames(task, &frames, &params).unwrap();
        assert_eq!(r.actions.len(), steps * 26);
        let rig = Rig::for_task(task, CapsuleConvention::Original);
        let roll = rig.rollout(&Rig::initial_states(task), &r.actions).unwrap();
        for k in 0..steps {
            let s = &roll.states[k + 1][0];
            assert!(s.base.position.distance(truth[k].0.position) < 1e-4, "step {k}: base position");
            assert!(s.base.rotation.angle_between(truth[k].0.rotation) < 2e-3, "step {k}: base rotation");
        }
        // joints move at most 0.0264 rad per step, so after the ramp they have caught up
        let last = &roll.states[steps][0].qpos;
        let worst = (2..NUM_JOINTS).map(|j| (last[j] - truth[steps - 1].1[j]).abs()).fold(0.0, f32::max);
        assert!(worst < 5e-3, "final joint error {worst}");
    }
}
