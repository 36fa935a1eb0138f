//! Bun: two hands pinch and push the wrapper together. The left hand (palm up, as it starts) scoops the
//! far half (z > 0.6) and turns it up until it leans in over the middle; the right hand, upright as it
//! starts, pushes the near half in against it with its flat palm, pinching the wrapper into a lump.
//! Plus the intended shape: a compact dome.

use alloc::string::ToString;
use alloc::vec::Vec;
use glam::{Mat3, Quat, Vec3};

use super::dumpling::{Scoop, CENTRE, MID_Y, RADIUS};
use super::{lowest_along, Script, Waypoint};
use crate::geom::Pose;
use crate::hand::{kinematics, CapsuleConvention, HandModel, HandState, Side, NUM_JOINTS};
use crate::rng::Pcg32;
use crate::task::spec::TaskKind;

/// One hand's push along a horizontal `axis` (x or z): an upright flat hand, palm toward +`axis`,
/// comes down outside the rim on the −`axis` side and pushes the wrapper in to `stop` short of the
/// centre, then holds.
struct Push {
    side: Side,
    /// Base orientation (held throughout).
    rotation: Quat,
    /// Unit axis of the push (world x or z).
    axis: Vec3,
    /// Offset of the hand's middle along the other horizontal axis, from the centre.
    lateral: f32,
    /// Height of the hand's lowest point while pushing.
    floor: f32,
    /// Where the palm stops, short of the centre.
    stop: f32,
    /// Step before which the push does not start.
    first: f32,
}

impl Push {
    fn waypoints(&self, start: &HandState, scale: f32, horizon: f32) -> Vec<Waypoint> {
        let model = HandModel::new(self.side, scale, CapsuleConvention::Original);
        let shapes = model.shapes();
        let q = [0.0f32; NUM_JOINTS];
        let fk = kinematics::forward(&model, &Pose::new(Vec3::ZERO, self.rotation), &q);
        // Extent of palm and fingers (not wrist or thumb) along a direction, base at the origin.
        let reach = |d: Vec3| {
            (1..16).map(|c| -lowest_along(&shapes[c], &fk.colliders[c], -d)).fold(f32::MIN, f32::max)
        };
        let a = self.axis;
        let other = Vec3::Y.cross(a).normalize();
        let face = reach(a);
        let low = -reach(-Vec3::Y);
        let mid = 0.5 * (reach(other) - reach(-other));
        // Base that puts the palm at coordinate `c` along the axis and the lowest point at `y`.
        let at = |c: f32, y: f32| {
            a * (c - face) + other * (CENTRE.dot(other) + self.lateral - mid) + Vec3::Y * (y - low)
        };
        let c0 = CENTRE.dot(a);
        let ready = at(c0 - RADIUS - 0.03, self.floor);
        let pushed = at(c0 - self.stop, self.floor);
        // A hand that starts under the table passes under the wrapper and rises outside it.
        let below = start.base.position.y < 0.0;
        let under = Vec3::new(ready.x, start.base.position.y.min(ready.y - 0.3), ready.z);
        let first_stop = if below { under } else { ready + Vec3::Y * 0.15 };
        let travel = (first_stop - start.base.position).abs().max_element() / 0.01;
        let spin = self.rotation.angle_between(start.base.rotation) / 0.015;
        let s0 = travel.max(spin) + 4.0;
        let rise = if below { (ready.y - under.y) / 0.01 + 4.0 } else { 15.0 };
        let s1 = s0.max(self.first - rise) + rise;
        let s2 = s1 + (pushed - ready).length() / 0.005;
        [(s0, first_stop), (s1, ready), (s2, pushed), (horizon, pushed)]
            .iter()
            .map(|&(s, p)| Waypoint {
                step: s.min(horizon) as usize,
                position: p,
                rotation: self.rotation,
                qpos: q,
            })
            .collect()
    }
}

/// Bun: the left hand scoops the far half (a [`Scoop`] about a line 0.02–0.035 past the centre) and
/// turns it up until it leans in over the middle (1.85–2.0 rad); once it stands, the right hand, upright
/// with its palm facing +z, pushes the near half in against it, to 0.0–0.02 short of the centre line,
/// pinching the wrapper between palm and flap so it bunches up. Random per index: lateral offsets, the
/// left hand's tilt, dip, insertion, hinge and turn, the right hand's height and stop.
pub(super) fn script(initial: &[HandState], rng: &mut Pcg32) -> Option<Script> {
    let spec = TaskKind::Bun.spec();
    let horizon = spec.horizon as f32;
    let (left, right) = (initial.first()?, initial.get(1)?);
    let hinge = rng.range_f32(0.02, 0.035);
    let lateral = rng.range_f32(-0.02, 0.02);
    let dir = -Vec3::Z;
    let scoop = Scoop {
        side: Side::Left,
        palm_up: true,
        dir,
        rim: CENTRE - dir * RADIUS + Vec3::X * lateral,
        hinge: CENTRE - dir * hinge + Vec3::X * lateral + Vec3::Y * MID_Y,
        tilt: rng.range_f32(0.08, 0.14),
        low: rng.range_f32(0.028, 0.034),
        insertion: RADIUS - hinge - rng.range_f32(0.0, 0.02),
        turn: rng.range_f32(1.85, 2.0),
        flexion: 0.45,
        push: 0.0,
        earliest: 0.0,
        release: false,
    };
    let left_wps = scoop.waypoints(left, spec.hand_scale, horizon);
    let stands = left_wps.get(7).map_or(horizon * 0.6, |w| w.step as f32);
    let (lat_r, floor_r, stop_r) =
        (rng.range_f32(-0.02, 0.02), rng.range_f32(0.035, 0.042), rng.range_f32(0.0, 0.02));
    // Right hand: hand x up, palm normal (−y of the hand) +z, fingers −x (45° from its start).
    let push = Push {
        side: Side::Right,
        rotation: Quat::from_mat3(&Mat3::from_cols(Vec3::Y, -Vec3::Z, -Vec3::X)).normalize(),
        axis: Vec3::Z,
        lateral: lat_r,
        floor: floor_r,
        stop: stop_r,
        first: stands,
    };
    let right_wps = push.waypoints(right, spec.hand_scale, horizon);
    Some(Script {
        task: TaskKind::Bun,
        variant: "default".to_string(),
        hands: alloc::vec![left_wps, right_wps],
        parameters: serde_json::json!({
            "left": { "lateral": lateral, "hinge_offset": hinge, "tilt": scoop.tilt, "dip": scoop.low,
                      "insertion": scoop.insertion, "turn": scoop.turn },
            "right": { "lateral": lat_r, "floor": floor_r, "stop": stop_r },
        }),
    })
}

/// The shape Bun intends, from the initial wrapper particles: a compact dome, a paraboloid cap of
/// radius `radius` on the table centred under the wrapper, holding the wrapper's volume (height
/// `2 R² t / radius²` for a wrapper of radius R and thickness t) at uniform density. A particle at
/// normalized radius u = r/R and height w ∈ [0, 1] through the wrapper keeps its direction about the
/// centre and goes to radius `radius · √(1 − √(1 − u²))` (which maps equal areas of the disc to equal
/// volumes of the cap) and to height w of the cap's local thickness.
pub fn goal(initial: &[[f32; 3]], radius: f32) -> Vec<[f32; 3]> {
    let bottom = initial.iter().map(|p| p[1]).fold(f32::INFINITY, f32::min);
    let top = initial.iter().map(|p| p[1]).fold(f32::NEG_INFINITY, f32::max);
    let thickness = (top - bottom).max(1e-6);
    let height = 2.0 * RADIUS * RADIUS * thickness / (radius * radius);
    initial
        .iter()
        .map(|&p| {
            let (dx, dz) = (p[0] - CENTRE.x, p[2] - CENTRE.z);
            let r = libm::sqrtf(dx * dx + dz * dz);
            let u = (r / RADIUS).min(1.0);
            let u2 = libm::sqrtf((1.0 - libm::sqrtf(1.0 - u * u)).max(0.0));
            let scale = if r > 1e-9 { radius * u2 / r } else { 0.0 };
            let w = (p[1] - bottom) / thickness;
            [CENTRE.x + dx * scale, bottom + w * height * (1.0 - u2 * u2), CENTRE.z + dz * scale]
        })
        .collect()
}

/// The dome radius of [`goal`] for Bun (sim units): the wrapper gathered to about 5/8 of its radius.
pub const GOAL_RADIUS: f32 = 0.1;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metric::sinkhorn::{sinkhorn_divergence, SinkhornParams};
    use crate::task::demo::{goal as task_goal, run};
    use crate::task::{Env, EnvParams};

    #[test]
    fn a_bun_demo_gathers_the_wrapper_toward_its_goal_and_indices_differ() {
        let params = EnvParams { particles_per_object: Some(600), ..EnvParams::default() };
        let mut env: Env<64> = Env::new(TaskKind::Bun, params).unwrap();
        let a = Script::new(TaskKind::Bun, "default", env.hands(), 0).unwrap();
        let b = Script::new(TaskKind::Bun, "default", env.hands(), 1).unwrap();
        assert_ne!(a.hands, b.hands, "two indices give different waypoints");
        assert_ne!(a.parameters, b.parameters);
        assert!(a.steps() <= env.horizon());
        let target = task_goal(TaskKind::Bun, "default", env.particles()).unwrap();
        // The dome is narrower and taller than the wrapper.
        let reach = target.iter().map(|p| (p[0] - 0.5).hypot(p[2] - 0.6)).fold(0.0, f32::max);
        assert!(reach <= GOAL_RADIUS + 1e-4 && target.iter().map(|p| p[1]).fold(0.0, f32::max) > 0.12);
        let sp = SinkhornParams::default();
        let d0 = sinkhorn_divergence(env.particles(), &target, &sp).unwrap();
        run(&mut env, &a, |_, _| {}).unwrap();
        let d1 = sinkhorn_divergence(env.particles(), &target, &sp).unwrap();
        let ni = (d0 - d1) / d0;
        // The pinch gathers the wrapper across z only (it stays long along x), so the bar is low: 0.18 measured.
        assert!(ni > 0.12, "normalized improvement {ni:.3} (d0 {d0:.4}, dT {d1:.4})");
    }
}
