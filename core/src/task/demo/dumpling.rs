//! Dumpling: the right hand takes the wrapper's right side (the half toward it, z < 0.6), the left hand
//! the left side (z > 0.6); each slides its flat fingers in under its half from the rim and turns it up
//! about a line beside the centre, until both halves lean in and their rims meet above the middle: a
//! dumpling standing on its folded bottom. Also the scoop-and-turn motion Bun reuses, and the intended
//! shape.

use alloc::string::ToString;
use alloc::vec::Vec;
use glam::{Quat, Vec3};

use super::{lowest_y, Script, Waypoint};
use crate::geom::Pose;
use crate::hand::{kinematics, CapsuleConvention, HandModel, HandState, Side, NUM_JOINTS};
use crate::rng::Pcg32;
use crate::task::spec::TaskKind;

/// Centre of the wrapper of Bun and Dumpling in the xz plane.
pub(super) const CENTRE: Vec3 = Vec3::new(0.5, 0.0, 0.6);
/// Radius of the wrapper.
pub(super) const RADIUS: f32 = 0.16;
/// Height of the wrapper's mid-plane.
pub(super) const MID_Y: f32 = 0.061875;

/// One hand's scoop and turn: the flat fingers, pointing along `dir`, slide in under a flap from its rim
/// and the hand turns rigidly with the flap about a hinge line (along `Y × dir`), helped by the wrist.
#[derive(Clone, Copy, Debug)]
pub(super) struct Scoop {
    /// Which hand.
    pub side: Side,
    /// Palm up (the back of the fingers slides under the flap) or down.
    pub palm_up: bool,
    /// Horizontal direction the fingers point in and the flap turns toward.
    pub dir: Vec3,
    /// A point of the flap's rim where the fingers start (y ignored).
    pub rim: Vec3,
    /// A point of the hinge line (world).
    pub hinge: Vec3,
    /// Fingers-down tilt while sliding in (radians).
    pub tilt: f32,
    /// Lowest point of the fingertips while sliding in (world y).
    pub low: f32,
    /// How far past the rim the fingertips slide (sim units).
    pub insertion: f32,
    /// Angle the flap turns by (radians).
    pub turn: f32,
    /// Wrist flexion toward the flap during the turn (radians).
    pub flexion: f32,
    /// Move of the hand toward `dir` after the turn (sim units).
    pub push: f32,
    /// Earliest step at which the hand is above the rim.
    pub earliest: f32,
    /// Lift the hand away after the push (otherwise it holds the flap to the end).
    pub release: bool,
}

impl Scoop {
    /// Waypoints of the motion from `start`, for a hand of `scale`, with the last target held until
    /// `horizon`.
    pub(super) fn waypoints(&self, start: &HandState, scale: f32, horizon: f32) -> Vec<Waypoint> {
        let model = HandModel::new(self.side, scale, CapsuleConvention::Original);
        let shapes = model.shapes();
        let dir = self.dir;
        let yaw = Quat::from_rotation_y(libm::atan2f(dir.x, dir.z));
        // Palm up: the hand rolled π about its fingers.
        let canonical = if self.palm_up { yaw * Quat::from_rotation_z(core::f32::consts::PI) } else { yaw };
        let axis = Vec3::Y.cross(dir).normalize();
        let rot = |pitch: f32| Quat::from_axis_angle(axis, -pitch) * canonical;
        // Wrist flexion bends the fingers toward the palm: down for palm down, up for palm up.
        let wrist = if self.palm_up { -1.0 } else { 1.0 };
        let flat = [0.0f32; NUM_JOINTS];
        // Fingertips' centre and the lowest point of the distal capsules, base at the origin.
        let tip_of = |q: &[f32; NUM_JOINTS], r: Quat| -> (Vec3, f32) {
            let fk = kinematics::forward(&model, &Pose::new(Vec3::ZERO, r), q);
            let k = kinematics::keypoints(&model, &fk);
            let lo = [5usize, 8, 11, 15]
                .iter()
                .map(|&c| lowest_y(&shapes[c], &fk.colliders[c]))
                .fold(f32::INFINITY, f32::min);
            ((k[8] + k[12] + k[16] + k[20]) / 4.0, lo)
        };
        let at_height = |p: Vec3, y: f32, pitch: f32| {
            let (t, lo) = tip_of(&flat, rot(pitch));
            Vec3::new(p.x, y + (t.y - lo), p.z)
        };
        let rim = Vec3::new(self.rim.x, 0.0, self.rim.z);
        let approach = rim - dir * 0.04;
        let tilt = self.tilt;
        let lowered = at_height(approach, self.low, -tilt);
        let above = lowered + Vec3::Y * 0.09;
        let r0 = rot(-tilt);
        let (t0, _) = tip_of(&flat, r0);
        let travel = (above - (start.base.position + t0)).abs().max_element() / 0.01;
        let spin = r0.angle_between(start.base.rotation) / 0.015;
        let s1 = self.earliest.max(travel.max(spin) + 4.0);
        let s2 = s1 + 10.0;
        let s3 = s2 + (self.insertion + 0.04) / 0.01 * 1.4;
        let under = at_height(rim + dir * self.insertion, self.low, -tilt);
        let mut targets: Vec<(f32, Vec3, f32, [f32; NUM_JOINTS])> =
            alloc::vec![(s1, above, -tilt, flat), (s2, lowered, -tilt, flat), (s3, under, -tilt, flat)];
        let rate = 0.95;
        let f = self.flexion;
        let turn_steps = ((self.turn - f) / 0.015 / rate).max(f / 0.0264 / rate);
        let n = 8;
        for k in 1..=n {
            let u = k as f32 / n as f32;
            let a = self.turn * u;
            let mut q = flat;
            q[1] = wrist * f * u;
            let tip = self.hinge + Quat::from_axis_angle(axis, a) * (under - self.hinge);
            targets.push((s3 + turn_steps * u, tip, -tilt - a + f * u, q));
        }
        let &(s4, tip, pitch, q) = targets.last().expect("turn waypoints");
        let pushed = tip + dir * self.push;
        targets.push((s4 + 12.0, pushed, pitch, q));
        if self.release {
            targets.push((s4 + 18.0, pushed + Vec3::Y * 0.06, pitch, q));
            targets.push((s4 + 34.0, pushed + Vec3::Y * 0.2, pitch, q));
        } else {
            targets.push((horizon, pushed, pitch, q));
        }
        targets
            .iter()
            .map(|&(step, tip, pitch, q)| {
                let r = rot(pitch);
                let (offset, _) = tip_of(&q, r);
                Waypoint { step: step.min(horizon) as usize, position: tip - offset, rotation: r, qpos: q }
            })
            .collect()
    }
}

/// Dumpling: each hand scoops its half (the right hand from −z, palm down; the left from +z, palm up,
/// as they start) and turns it about a hinge line `base` beside the centre line by the angle at which
/// the rim reaches the middle, so the rims meet on top. Random per index: lateral offset of each hand,
/// tilt, dip, insertion, the hinge offset and each turn.
pub(super) fn script(initial: &[HandState], rng: &mut Pcg32) -> Option<Script> {
    let spec = TaskKind::Dumpling.spec();
    let horizon = spec.horizon as f32;
    let (left, right) = (initial.first()?, initial.get(1)?);
    let base = rng.range_f32(0.035, 0.045);
    let mut hands = Vec::new();
    let mut params = Vec::new();
    for (state, side, dir) in [(left, Side::Left, -Vec3::Z), (right, Side::Right, Vec3::Z)] {
        let lateral = rng.range_f32(-0.03, 0.03);
        let offset = Vec3::X * lateral;
        let flap = RADIUS - base;
        // The angle at which the rim of the middle chord reaches the centre line (cos = −base/flap).
        let meet = libm::acosf(-base / flap);
        let scoop = Scoop {
            side,
            palm_up: side == Side::Left,
            dir,
            rim: CENTRE - dir * RADIUS + offset,
            hinge: CENTRE - dir * base + offset + Vec3::Y * MID_Y,
            tilt: rng.range_f32(0.08, 0.14),
            low: rng.range_f32(0.028, 0.034),
            insertion: flap - rng.range_f32(0.0, 0.02),
            turn: meet + rng.range_f32(-0.05, 0.1),
            flexion: 0.45,
            push: rng.range_f32(0.0, 0.02),
            earliest: 0.0,
            release: false,
        };
        hands.push(scoop.waypoints(state, spec.hand_scale, horizon));
        params.push(serde_json::json!({
            "side": side.name(), "lateral": lateral, "tilt": scoop.tilt, "dip": scoop.low,
            "insertion": scoop.insertion, "turn": scoop.turn, "push": scoop.push,
        }));
    }
    Some(Script {
        task: TaskKind::Dumpling,
        variant: "default".to_string(),
        hands,
        parameters: serde_json::json!({ "hinge_offset": base, "hands": params }),
    })
}

/// The shape Dumpling intends, from the initial wrapper particles: the wrapper folded along the x axis
/// through its centre into a dumpling standing on a flat bottom of half-width `base`. Each particle of a
/// chord at `x` (half-length `c = √(R² − (x − 0.5)²)`) more than `base` from the centre line turns
/// rigidly about its half's hinge line (z = 0.6 ± `base`, at the mid-plane) toward the centre, by the
/// angle at which the rim of that chord reaches the centre line (cos α = −base/(c − base)), or by π for
/// chords too short to reach it (those fold flat onto the bottom). The rims of the two halves meet on top.
pub fn goal(initial: &[[f32; 3]], base: f32) -> Vec<[f32; 3]> {
    initial
        .iter()
        .map(|&p| {
            let v = Vec3::from(p);
            let s = v.z - CENTRE.z;
            if s.abs() <= base {
                return p;
            }
            let dx = v.x - CENTRE.x;
            let chord = libm::sqrtf((RADIUS * RADIUS - dx * dx).max(0.0));
            let flap = chord - base;
            let alpha = if flap > base { libm::acosf(-base / flap) } else { core::f32::consts::PI };
            // Turn toward the centre: the −z half about +x, the +z half about −x.
            let sign = if s < 0.0 { 1.0 } else { -1.0 };
            let hinge = Vec3::new(v.x, MID_Y, CENTRE.z + s.signum() * base);
            let m = hinge + Quat::from_axis_angle(Vec3::X * sign, alpha) * (v - hinge);
            m.to_array()
        })
        .collect()
}

/// The hinge offset of [`goal`] for Dumpling (sim units), the middle of the demonstrator's range.
pub const GOAL_BASE: f32 = 0.04;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::demo::testing::run_demo;

    #[test]
    fn a_dumpling_demo_closes_the_wrapper_toward_its_goal_and_indices_differ() {
        let r = run_demo(TaskKind::Dumpling, "default", 600, |_, _| {});
        // The goal lifts the rims: its highest point is well above the flat wrapper.
        assert!(r.target.iter().map(|p| p[1]).fold(0.0, f32::max) > 0.15);
        assert!(r.ni > 0.4, "normalized improvement {:.3}", r.ni);
    }
}
