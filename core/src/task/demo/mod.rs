//! Scripted demonstrators: the motions the paper describes, as waypoints of the hand's base pose and
//! finger postures, followed by a rate-limited controller, with seeded random parameters so that
//! demonstrations of a variant differ. Plus the shape each one intends (the goal it is scored against).

use alloc::string::{String, ToString};
use alloc::vec::Vec;
use glam::{Quat, Vec3};

use super::env::{Env, EnvError};
use super::spec::TaskKind;
use super::EnvParams;
use crate::geom::{Pose, Shape};
use crate::hand::teleop::{self, TeleopInput, TeleopParams};
use crate::hand::{
    kinematics, CapsuleConvention, HandError, HandModel, HandState, HandTask, Rig, Side, NUM_JOINTS,
};
use crate::rng::Pcg32;

pub mod bun;
pub mod dumpling;
pub mod flip;
pub mod rope;
pub mod wrap;

/// A target for one hand at a point in time of the script.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Waypoint {
    /// Environment step by which the target should be reached.
    pub step: usize,
    /// Base (wrist) position target.
    pub position: Vec3,
    /// Base orientation target.
    pub rotation: Quat,
    /// Finger joint targets (radians, `JOINT_NAMES` order).
    pub qpos: [f32; NUM_JOINTS],
}

/// A scripted demonstration: per hand, waypoints in time order.
#[derive(Clone, Debug, PartialEq)]
pub struct Script {
    /// Task.
    pub task: TaskKind,
    /// Variant name.
    pub variant: String,
    /// Waypoints of each hand (hands in action order).
    pub hands: Vec<Vec<Waypoint>>,
    /// The random parameters that made this script, for the trajectory's metadata.
    pub parameters: serde_json::Value,
}

/// Direction a Folding variant moves the flap: front +z, back −z, left −x, right +x (world frame,
/// looking from the hand's start at z = 0.3 toward the dough). The flap is the half of the wrapper on
/// the opposite side of the centre line; it ends on top of the other half.
pub fn folding_direction(variant: &str) -> Option<Vec3> {
    Some(match variant {
        "front" => Vec3::Z,
        "back" => -Vec3::Z,
        "left" => -Vec3::X,
        "right" => Vec3::X,
        _ => return None,
    })
}

impl Script {
    /// The scripted demonstration `index` (seeds its random parameters) of `task`/`variant`.
    pub fn new(task: TaskKind, variant: &str, initial: &[HandState], index: u64) -> Option<Script> {
        let mut rng = Pcg32::new(index, 0x5eed);
        match task {
            TaskKind::Folding => Some(folding(variant, initial, &mut rng)?),
            TaskKind::Bun if variant == "default" => bun::script(initial, &mut rng),
            TaskKind::Rope if variant == "default" => rope::script(initial, &mut rng),
            TaskKind::Dumpling if variant == "default" => dumpling::script(initial, &mut rng),
            TaskKind::Wrap if variant == "default" => wrap::script(initial, &mut rng),
            TaskKind::Flip if variant == "default" => flip::script(initial, &mut rng),
            _ => None,
        }
    }

    /// The action that moves the hands from `hands` toward the script's targets at `step`. A fixed-base
    /// hand (Flip) gets only the 20 joint values; its waypoints' base pose is not used.
    pub fn action<const N: usize>(&self, env: &Env<N>) -> Vec<f32> {
        self.action_at(env.step_index(), env.rig(), env.hands())
    }

    /// The action at environment step `step` for hands in `states` of `rig`: the script reads the
    /// hands' states and the step, never the dough, so its hands' motion can be replayed without the
    /// simulator ([`hand_rollout`]).
    pub fn action_at(&self, step: usize, rig: &Rig, states: &[HandState]) -> Vec<f32> {
        let mut out = Vec::with_capacity(rig.action_dim());
        for (h, wps) in self.hands.iter().enumerate() {
            let state = &states[h];
            let wp = wps.iter().find(|w| w.step > step).or(wps.last()).copied();
            let hand = &rig.hands[h];
            let Some(wp) = wp else {
                out.extend(core::iter::repeat_n(0.0, hand.action_dim()));
                continue;
            };
            let left = (wp.step.saturating_sub(step)).max(1) as f32;
            let p = &rig.params;
            // Base: cover the remaining distance evenly over the remaining steps, rate-limited.
            let dp = (wp.position - state.base.position) / (left * p.base_translation);
            let dq = wp.rotation * state.base.rotation.conjugate();
            let (axis, angle) = dq.to_axis_angle();
            let angle = if angle > core::f32::consts::PI { angle - core::f32::consts::TAU } else { angle };
            let dr = axis * angle / (left * p.base_rotation);
            let input = TeleopInput {
                translate: dp.clamp(Vec3::splat(-1.0), Vec3::ONE),
                rotate: dr.clamp(Vec3::splat(-1.0), Vec3::ONE),
                ..TeleopInput::default()
            };
            let tp = TeleopParams::default();
            let mut target = wp.qpos;
            hand.model.clip(&mut target);
            let a = teleop::action(&target, &state.qpos, &input, &tp, p);
            out.extend_from_slice(&a[..hand.action_dim()]);
        }
        out
    }

    /// Environment steps the script runs for (its last waypoint).
    pub fn steps(&self) -> usize {
        self.hands.iter().flat_map(|w| w.last().map(|w| w.step)).max().unwrap_or(0)
    }
}

/// The hands' states at every environment step of `script` in `task` (index 0 the task's initial
/// states, then one entry per step up to the script's end or the horizon), from the hands' kinematics
/// alone: the same states [`run`] gives at any particle count, since actions depend on the hands only.
pub fn hand_rollout(task: TaskKind, script: &Script) -> Result<Vec<Vec<HandState>>, HandError> {
    let hand_task = HandTask::by_name(task.name())?;
    let rig = Rig::for_task(hand_task, EnvParams::default().capsules);
    let mut states = Rig::initial_states(hand_task);
    let end = script.steps().min(task.spec().horizon);
    let mut out = Vec::with_capacity(end + 1);
    out.push(states.clone());
    for step in 0..end {
        let a = script.action_at(step, &rig, &states);
        states = rig.step(&states, &a)?;
        out.push(states.clone());
    }
    Ok(out)
}

/// Height of the table plane (world y): the top of the floor's 3-cell boundary band, 3/64, where the
/// dough rests; a hand below it is inside the table.
pub const TABLE_Y: f32 = 3.0 / 64.0;

/// Lowest point (world y) of every collider of every hand in `states` of `task`'s rig.
pub fn hands_lowest_y(rig: &Rig, states: &[HandState]) -> f32 {
    let shapes = rig.shapes();
    rig.colliders(states).iter().zip(&shapes).map(|(p, s)| lowest_y(s, p)).fold(f32::INFINITY, f32::min)
}

/// Lowest point of a collider shape at a pose along the unit direction `up` (its coordinate `·up`).
pub(super) fn lowest_along(shape: &Shape, pose: &Pose, up: Vec3) -> f32 {
    let c = pose.position.dot(up);
    let reach = match *shape {
        Shape::Sphere { radius } => radius,
        Shape::Capsule { radius, half_length } => {
            (pose.rotation * Vec3::Z * half_length).dot(up).abs() + radius
        }
        Shape::Box { half_extents } => {
            (0..3).map(|i| (pose.rotation * Vec3::AXES[i]).dot(up).abs() * half_extents[i]).sum::<f32>()
        }
    };
    c - reach
}

/// Lowest point (world y) of a collider shape at a pose.
pub(super) fn lowest_y(shape: &Shape, pose: &Pose) -> f32 {
    lowest_along(shape, pose, Vec3::Y)
}

/// Straight fingers held together pointing along the horizontal `fingers`, turning a flap over toward
/// the horizontal `dir`: the base yaw (the wrist deviation joint WRJ1 takes what it can of it) and the
/// axis the hand pitches about (horizontal, normal to `dir`). Shared by Folding and Wrap.
pub(super) struct FingerFrame {
    /// Yaw from +z to `fingers` about y.
    pub yaw: f32,
    /// The part of the yaw the wrist's deviation joint takes.
    pub deviation: f32,
    /// The rest, as the base's yaw.
    pub yaw_q: Quat,
    /// Pitch axis, `y × dir`.
    pub axis: Vec3,
}

impl FingerFrame {
    pub(super) fn new(fingers: Vec3, dir: Vec3) -> Self {
        let yaw = libm::atan2f(fingers.x, fingers.z);
        let deviation = yaw.clamp(-0.45, 0.12);
        Self {
            yaw,
            deviation,
            yaw_q: Quat::from_rotation_y(yaw - deviation),
            axis: Vec3::Y.cross(dir).normalize(),
        }
    }

    /// Base orientation at `pitch` (fingers up positive).
    pub(super) fn rotation(&self, pitch: f32) -> Quat {
        Quat::from_axis_angle(self.axis, -pitch) * self.yaw_q
    }

    /// Straight fingers, the wrist deviated by [`Self::deviation`].
    pub(super) fn flat(&self) -> [f32; NUM_JOINTS] {
        let mut q = [0.0f32; NUM_JOINTS];
        q[0] = self.deviation;
        q
    }
}

/// Lowest point (world y) of the four fingertips' distal capsules.
pub(super) fn fingertips_lowest(shapes: &[Shape], fk: &kinematics::Kinematics) -> f32 {
    [5usize, 8, 11, 15].iter().map(|&c| lowest_y(&shapes[c], &fk.colliders[c])).fold(f32::INFINITY, f32::min)
}

/// A target of the fingertips: where the centre of the four fingertips should be, the base pitch
/// (fingers up positive) and the finger posture.
pub(super) struct TipTarget {
    pub step: f32,
    pub tip: Vec3,
    pub pitch: f32,
    pub qpos: [f32; NUM_JOINTS],
}

/// The rigid turn of straight fingers (tips at `under`, base pitch `pitch`, posture `flat`) by `alpha`
/// about the line through `hinge` along `axis`, as fast as base (0.015 rad a step) and wrist flexion
/// WRJ0 (taking `flexion` of it, 0.0264 rad a step) allow at 95 % of their rates, from step `start`:
/// eight targets. Shared by Folding and Wrap.
#[allow(clippy::too_many_arguments)]
pub(super) fn turn_about(
    hinge: Vec3,
    axis: Vec3,
    under: Vec3,
    alpha: f32,
    flexion: f32,
    pitch: f32,
    flat: &[f32; NUM_JOINTS],
    start: f32,
) -> impl Iterator<Item = TipTarget> + '_ {
    let rate = 0.95;
    let turn_steps = ((alpha - flexion) / 0.015 / rate).max(flexion / 0.0264 / rate);
    let n = 8;
    (1..=n).map(move |k| {
        let u = k as f32 / n as f32;
        let a = alpha * u;
        let mut q = *flat;
        q[1] = flexion * u;
        TipTarget {
            step: start + turn_steps * u,
            tip: hinge + Quat::from_axis_angle(axis, a) * (under - hinge),
            pitch: pitch - a + flexion * u,
            qpos: q,
        }
    })
}

/// Folding (front, left, right): the fingers, straight and held together, point along the fold
/// direction (the base yaws, helped by the wrist's deviation joint), slide in flat under the flap from
/// its edge until the fingertips are near the centre line, turn rigidly about the centre line (base
/// pitch plus wrist flexion) until the flap stands about vertical (86–97°), move on toward the direction
/// so the flap falls over onto the other half, and lift away. Back: π of yaw does not fit the horizon
/// (0.015 rad a step), so the fingers point −x, along the centre line, the little-finger side of the
/// tilted hand slides in from the far edge, the hand rolls 80–86° about the centre line and moves on a
/// little less. Deviation from the real task: the part sliding in dips below the table plane (y = 3/64)
/// — its lowest point at y 0.028–0.034 (fingertips) or −0.012…−0.004 (side of the hand; at the task's
/// count a side nearer the table plane bulldozes the flap's edge instead of passing under it) — because
/// the hand is thicker than the wrapper and a rounded edge at table height only pushes it (the hand is
/// kinematic: nothing stops it at the floor). Random per index: lateral offset, tilt while sliding in,
/// dip, insertion depth, turn angle, final move.
fn folding(variant: &str, initial: &[HandState], rng: &mut Pcg32) -> Option<Script> {
    let dir = folding_direction(variant)?;
    let spec = TaskKind::Folding.spec();
    let model = HandModel::new(Side::Right, spec.hand_scale, CapsuleConvention::Original);
    let shapes = model.shapes();
    // Yaw the fingers from +z to `dir`: the wrist deviation joint WRJ1 takes what it can.
    // Back: the fingers cannot turn to −z in time (π of yaw at 0.015 rad a step), so they point −x,
    // along the centre line, and the hand's little-finger side leads under the flap.
    let sideways = variant == "back";
    let frame = FingerFrame::new(if sideways { -Vec3::X } else { dir }, dir);
    let (yaw, deviation) = (frame.yaw, frame.deviation);
    let axis = frame.axis;
    let rot = |pitch: f32| frame.rotation(pitch);
    let centre = FOLDING_CENTRE;
    let half = 0.16;
    // Random parameters of this demonstration.
    let lateral = rng.range_f32(-0.03, 0.03);
    // Tilt while sliding in (fingers down, or the leading side down), and the lowest point of the part
    // sliding in.
    let phi = rng.range_f32(0.08, 0.16);
    let low = if sideways { rng.range_f32(-0.012, -0.004) } else { rng.range_f32(0.028, 0.034) };
    // Insertion past the flap's edge, and the turn.
    let rho = rng.range_f32(0.13, 0.15);
    let alpha = if sideways { rng.range_f32(1.4, 1.5) } else { rng.range_f32(1.5, 1.7) };
    // Push of the standing flap toward `dir`. Front/left/right: 4–5 cm; at the task's count a push of
    // 7–9 cm (tuned at 2,000) carried the flap 5–9 cm past its place in 4 of 21 demos (NI 0–0.26).
    let push = if sideways { 0.4 * rng.range_f32(0.07, 0.09) } else { rng.range_f32(0.04, 0.05) };
    let flexion = if sideways { 0.0 } else { 0.45 }; // wrist flexion WRJ0 during the turn
    let side = dir.cross(Vec3::Y).normalize() * lateral;
    let flat = frame.flat();
    // Reference point of the hand in a base frame at the origin, and the lowest point of the part that
    // slides in: the fingertips' centre and the distal capsules, or (sideways) the middle of the hand
    // moved to its leading side along `dir`, and every collider but the thumb's.
    let tip_of = |q: &[f32; NUM_JOINTS], r: Quat| -> (Vec3, f32) {
        let fk = kinematics::forward(&model, &Pose::new(Vec3::ZERO, r), q);
        let k = kinematics::keypoints(&model, &fk);
        let tips = (k[8] + k[12] + k[16] + k[20]) / 4.0;
        if sideways {
            let lead = (1..16)
                .map(|c| -lowest_along(&shapes[c], &fk.colliders[c], -dir))
                .fold(f32::NEG_INFINITY, f32::max);
            let lo = (1..16).map(|c| lowest_y(&shapes[c], &fk.colliders[c])).fold(f32::INFINITY, f32::min);
            let mid = (k[0] + tips) / 2.0;
            (mid + dir * (lead - mid.dot(dir)), lo)
        } else {
            (tips, fingertips_lowest(&shapes, &fk))
        }
    };
    // Tip target whose fingertips' lowest point is at height `y`.
    let at_height = |p: Vec3, y: f32, q: &[f32; NUM_JOINTS], pitch: f32| {
        let (t, lo) = tip_of(q, rot(pitch));
        Vec3::new(p.x, y + (t.y - lo), p.z)
    };
    let edge = centre - dir * half + side;
    let start = initial.first()?.base.position;
    let approach = edge - dir * 0.04;
    let above = approach + Vec3::Y * 0.09;
    let (t0, _) = tip_of(&flat, rot(-phi));
    let travel = (above - (start + t0)).abs().max_element() / 0.01;
    let turn = (yaw - deviation).abs() / 0.015;
    let s1 = travel.max(turn) + 4.0;
    let s2 = s1 + 10.0;
    let s3 = s2 + (rho + 0.04) / 0.01 * if sideways { 1.2 } else { 1.4 };
    let under = at_height(edge + dir * rho, low, &flat, -phi);
    let mut targets = alloc::vec![
        TipTarget { step: s1, tip: above, pitch: -phi, qpos: flat },
        TipTarget { step: s2, tip: at_height(approach, low, &flat, -phi), pitch: -phi, qpos: flat },
        TipTarget { step: s3, tip: under, pitch: -phi, qpos: flat },
    ];
    // Turn rigidly about the centre line (the flap's mid-plane), as fast as base and wrist allow.
    let hinge = centre + side + Vec3::Y * 0.062;
    targets.extend(turn_about(hinge, axis, under, alpha, flexion, -phi, &flat, s3));
    // Push the standing flap over toward `dir`, then lift straight away.
    let last = targets.last()?;
    let (tip, pitch, q, s4) = (last.tip, last.pitch, last.qpos, last.step);
    let pushed = tip + dir * push;
    let k = if sideways { 0.8 } else { 1.0 };
    targets.push(TipTarget { step: s4 + 12.0 * k, tip: pushed, pitch, qpos: q });
    targets.push(TipTarget { step: s4 + 18.0 * k, tip: pushed + Vec3::Y * 0.06, pitch, qpos: q });
    targets.push(TipTarget { step: s4 + 34.0 * k, tip: pushed + Vec3::Y * 0.2, pitch, qpos: q });
    let horizon = spec.horizon as f32;
    let wps = targets
        .iter()
        .map(|t| {
            let r = rot(t.pitch);
            let (offset, _) = tip_of(&t.qpos, r);
            Waypoint {
                step: t.step.min(horizon) as usize,
                position: t.tip - offset,
                rotation: r,
                qpos: t.qpos,
            }
        })
        .collect();
    let parameters = serde_json::json!({
        "lateral": lateral, "pitch": phi, "dip": low, "insertion": rho, "turn": alpha,
        "push": push, "direction": [dir.x, dir.y, dir.z],
    });
    Some(Script {
        task: TaskKind::Folding,
        variant: variant.to_string(),
        hands: alloc::vec![wps],
        parameters,
    })
}

/// The shape a Folding variant intends: the flap (the half of the wrapper on the −`dir` side of the
/// centre line) mirrored across that line onto the other half, stacked on top of it.
pub fn folding_goal(initial: &[[f32; 3]], dir: Vec3, centre: Vec3) -> Vec<[f32; 3]> {
    let top = initial.iter().map(|p| p[1]).fold(f32::NEG_INFINITY, f32::max);
    initial
        .iter()
        .map(|&p| {
            let v = Vec3::from(p);
            let s = (v - centre).dot(dir);
            if s < 0.0 {
                // Reflect across the line, flip it over onto the top.
                let m = v - dir * (2.0 * s);
                [m.x, top + (top - v.y), m.z]
            } else {
                p
            }
        })
        .collect()
}

/// Centre of the Folding wrapper in the xz plane (its centre line passes through it).
pub const FOLDING_CENTRE: Vec3 = Vec3::new(0.5, 0.0, 0.6);

/// The intended final shape of `task`/`variant` from the initial particles, for the tasks whose
/// scripted demonstrator achieves it (all six); `None` for unknown variants.
pub fn goal(task: TaskKind, variant: &str, initial: &[[f32; 3]]) -> Option<Vec<[f32; 3]>> {
    match task {
        TaskKind::Folding => Some(folding_goal(initial, folding_direction(variant)?, FOLDING_CENTRE)),
        TaskKind::Bun if variant == "default" => Some(bun::goal(initial, bun::GOAL_RADIUS)),
        TaskKind::Rope if variant == "default" => {
            Some(rope::goal(initial, rope::GOAL_SPAN, rope::GOAL_TAPER, rope::GOAL_BEND))
        }
        TaskKind::Dumpling if variant == "default" => Some(dumpling::goal(initial, dumpling::GOAL_BASE)),
        TaskKind::Wrap if variant == "default" => Some(wrap::goal(initial)),
        TaskKind::Flip if variant == "default" => Some(flip::goal(initial)),
        _ => None,
    }
}

/// Run `script` in `env` from its current state to the script's end (or the horizon), calling
/// `each` after every step.
pub fn run<const N: usize>(
    env: &mut Env<N>,
    script: &Script,
    mut each: impl FnMut(&Env<N>, &[f32]),
) -> Result<(), EnvError> {
    let end = script.steps().min(env.horizon());
    while env.step_index() < end {
        let a = script.action(env);
        env.step(&a)?;
        each(env, &a);
    }
    Ok(())
}

/// Support shared by the demonstrators' tests.
#[cfg(test)]
pub(crate) mod testing {
    use super::*;
    use crate::metric::sinkhorn::{sinkhorn_divergence, SinkhornParams};
    use crate::task::EnvParams;

    /// What [`run_demo`] leaves: the environment after the demonstration, the initial particles, the
    /// intended shape and the normalized improvement toward it.
    pub(crate) struct DemoRun {
        pub env: Env<64>,
        pub start: Vec<[f32; 3]>,
        pub target: Vec<[f32; 3]>,
        pub ni: f64,
    }

    /// Checks that demonstrations 0 and 1 of `task`/`variant` differ (waypoints and parameters) and fit
    /// the horizon, then runs demonstration 0 at `particles` per object, calling `each` after every
    /// step, and scores it against the intended shape (full clouds, default Sinkhorn).
    pub(crate) fn run_demo(
        task: TaskKind,
        variant: &str,
        particles: usize,
        each: impl FnMut(&Env<64>, &[f32]),
    ) -> DemoRun {
        let params = EnvParams { particles_per_object: Some(particles), ..EnvParams::default() };
        let mut env: Env<64> = Env::new(task, params).unwrap();
        let a = Script::new(task, variant, env.hands(), 0).unwrap();
        let b = Script::new(task, variant, env.hands(), 1).unwrap();
        assert_ne!(a.hands, b.hands, "two indices give different waypoints");
        assert_ne!(a.parameters, b.parameters);
        assert!(a.steps() <= env.horizon());
        let start = env.particles().to_vec();
        let target = goal(task, variant, &start).unwrap();
        assert_eq!(target.len(), start.len(), "the intended shape keeps every particle");
        let sp = SinkhornParams::default();
        let d0 = sinkhorn_divergence(&start, &target, &sp).unwrap();
        run(&mut env, &a, each).unwrap();
        let d1 = sinkhorn_divergence(env.particles(), &target, &sp).unwrap();
        let ni = (d0 - d1) / d0;
        std::println!(
            "{} {variant} demo 0: normalized improvement {ni:.3} (d0 {d0:.4}, dT {d1:.4})",
            task.name()
        );
        DemoRun { env, start, target, ni }
    }
}

#[cfg(test)]
mod tests {
    use super::testing::run_demo;
    use super::*;

    /// Lowest point of any collider over demonstrations 0..`count` of `task`/`variant` (whole
    /// episodes, the hands' kinematics alone), with the demonstration, step, hand and collider where
    /// it is.
    fn lowest_over_episodes(task: TaskKind, variant: &str, count: u64) -> (f32, u64, usize, usize, usize) {
        let hand_task = HandTask::by_name(task.name()).unwrap();
        let rig = Rig::for_task(hand_task, EnvParams::default().capsules);
        let shapes = rig.shapes();
        let mut worst = (f32::INFINITY, 0, 0, 0, 0);
        for index in 0..count {
            let script = Script::new(task, variant, &Rig::initial_states(hand_task), index).unwrap();
            for (step, states) in hand_rollout(task, &script).unwrap().iter().enumerate() {
                for (c, (pose, shape)) in rig.colliders(states).iter().zip(&shapes).enumerate() {
                    let y = lowest_y(shape, pose);
                    // Wholly below the floor is outside the simulation box, where the original's
                    // task set-ups park an idle hand; it touches nothing.
                    if -lowest_along(shape, pose, -Vec3::Y) < 0.0 {
                        continue;
                    }
                    if y < worst.0 {
                        worst =
                            (y, index, step, c / crate::hand::NUM_COLLIDERS, c % crate::hand::NUM_COLLIDERS);
                    }
                }
            }
        }
        worst
    }

    /// How far below the table plane each demonstrator's colliders go, over whole episodes of ten
    /// demonstrations per variant (colliders inside the simulation box). Flip stays above. The others
    /// are measured exceptions (docs/notes/physical-demonstrations.md): held above the table (a guard
    /// that raised the hand by whatever the next step lacked, tried on 2026-12-24), Folding's
    /// demonstrations fell from NI 0.70 to 0.11 (4 per variant, 2,000 particles) and Rope's from 0.56
    /// to 0.24: at 64 cells per unit a finger cannot get under a one-cell-thick sheet without entering
    /// the table's boundary band. Bun and Dumpling start a hand partly below the floor (the original's
    /// set-up). The bounds are today's depths plus 2 mm (Folding back, sideways, goes deepest: 10 cm), so a demonstrator that dips deeper fails here.
    #[test]
    fn every_demonstrator_keeps_every_collider_above_the_table_or_is_a_measured_exception() {
        // (task, deepest allowed lowest point below the table plane, metres of simulation units).
        // Folding back leads with the hand's side, which goes deepest (10 cm).
        let allowed = |task: TaskKind, variant: &str| match (task, variant) {
            (TaskKind::Folding, "back") => 0.101,
            (TaskKind::Folding, _) => 0.0466,
            (TaskKind::Rope, _) => 0.0426,
            (TaskKind::Bun, _) => 0.205,
            (TaskKind::Dumpling, _) => 0.1165,
            (TaskKind::Wrap, _) => 0.0664,
            (TaskKind::Flip, _) => 0.0,
        };
        for task in TaskKind::ALL {
            for &variant in task.variants() {
                let depth = allowed(task, variant);
                let (y, index, step, hand, collider) = lowest_over_episodes(task, variant, 10);
                std::println!(
                    "{} {variant}: lowest collider point y {y:.4} (table {TABLE_Y:.4}) in demo {index}, \
                     step {step}, hand {hand}, collider {collider}",
                    task.name()
                );
                assert!(
                    y >= TABLE_Y - depth,
                    "{} {variant}: a collider {:.4} below the table plane (allowed {depth})",
                    task.name(),
                    TABLE_Y - y
                );
            }
        }
    }

    #[test]
    fn a_folding_demo_folds_toward_its_goal_and_indices_differ() {
        let r = run_demo(TaskKind::Folding, "front", 600, |_, _| {});
        assert!(r.ni > 0.4, "normalized improvement {:.3}", r.ni);
        assert!(goal(TaskKind::Folding, "sideways", r.env.particles()).is_none());
        assert!(goal(TaskKind::Bun, "front", r.env.particles()).is_none());
    }
}
