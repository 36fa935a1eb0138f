//! Bun: two hands, upright and cupped, gather the wrapper from opposite sides into a compact mound.
//! The right hand stands on the −x side, palm toward +x, fingers along +z; the left hand on the +x side,
//! palm toward −x, fingers along −z (the hands are mirror images, so each one's fingers curl around
//! the end of the wrapper the other's heel leaves open). Both palms push in along x while the fingers
//! curl, then each hand draws back along its fingers' line (toward its own heel), so its curled
//! fingers pull that end in: all four sides rise and meet over the middle, and the hands hold the mound
//! to the end (letting go drags the sticky dough with them: NI 0.77 → 0.66 measured at 2000
//! particles). Plus the intended shape: a dome of the wrapper's volume.

use alloc::string::ToString;
use alloc::vec::Vec;
use glam::{Mat3, Quat, Vec3};

use super::dumpling::{CENTRE, RADIUS};
use super::{lowest_along, Script, Waypoint};
use crate::geom::Pose;
use crate::hand::{kinematics, CapsuleConvention, HandModel, HandState, Side, NUM_JOINTS};
use crate::rng::Pcg32;
use crate::task::spec::TaskKind;

/// Colliders of palm and fingers (not the thumb, 16–18, which on the left hand points down past the
/// palm's lower edge and passes under the table: the hand is kinematic and the floor holds the dough).
const PALM_AND_FINGERS: core::ops::Range<usize> = 0..16;
/// Base speed the waypoints are timed for: 0.01 per step (docs/reference.md "Control"), axis by axis.
const SPEED: f32 = 0.01;
/// Base turn rate the waypoints are timed for (0.015 rad per step), less 3 % for the controller's
/// per-axis clamping.
const TURN: f32 = 0.015 * 0.97;

/// Finger posture of a cupped hand: MCP flexion `mcp` on the four fingers, `pip` on each of their
/// two distal joints (radians); wrist, abduction and thumb at zero.
fn cupped(mcp: f32, pip: f32) -> [f32; NUM_JOINTS] {
    let mut q = [0.0f32; NUM_JOINTS];
    for j in [3usize, 7, 11, 16] {
        q[j] = mcp;
    }
    for j in [4usize, 5, 8, 9, 12, 13, 17, 18] {
        q[j] = pip;
    }
    q
}

/// One hand's gather: upright (palm vertical) with its palm toward +`axis`, it comes down outside the
/// rim on the −`axis` side, pushes in to `stop` short of the centre while its fingers curl from `open`
/// to `closed`, then slides by `sweep` along its fingers' line backwards (toward its heel) with the
/// fingers curled to `curled`, and holds to the end.
struct Gather {
    side: Side,
    /// Base orientation (held from the approach on).
    rotation: Quat,
    /// Unit axis of the push (world ±x).
    axis: Vec3,
    /// Offset of the hand's middle along `Y × axis` from the centre (sim units).
    lateral: f32,
    /// Height of the lowest point of palm and fingers (world y).
    floor: f32,
    /// Where the palm stops, short of the centre (sim units).
    stop: f32,
    /// Slide along the fingers' line after the push, toward the heel (sim units).
    sweep: f32,
    /// Postures: approach, end of the push, end of the slide.
    open: [f32; NUM_JOINTS],
    closed: [f32; NUM_JOINTS],
    curled: [f32; NUM_JOINTS],
}

impl Gather {
    /// Waypoints from `start`, the push starting no earlier than step `go`; also the earliest step at
    /// which the hand is ready outside the rim.
    fn waypoints(&self, start: &HandState, scale: f32, horizon: f32, go: f32) -> (Vec<Waypoint>, f32) {
        let model = HandModel::new(self.side, scale, CapsuleConvention::Original);
        let shapes = model.shapes();
        let fk = kinematics::forward(&model, &Pose::new(Vec3::ZERO, self.rotation), &self.open);
        let a = self.axis;
        let other = Vec3::Y.cross(a).normalize();
        // Extent of the colliders `cs` along `d`, base at the origin.
        let reach = |cs: core::ops::Range<usize>, d: Vec3| {
            cs.map(|c| -lowest_along(&shapes[c], &fk.colliders[c], -d)).fold(f32::MIN, f32::max)
        };
        let face = reach(1..3, a); // the palm's face
        let low = -reach(PALM_AND_FINGERS, -Vec3::Y);
        let mid = 0.5 * (reach(0..19, other) - reach(0..19, -other));
        // Base that puts the palm's face at coordinate `c` along the axis, the hand's middle at `l`
        // beside the centre and the lowest point at `y`.
        let at = |c: f32, y: f32, l: f32| {
            a * (c - face) + other * (CENTRE.dot(other) + l - mid) + Vec3::Y * (y - low)
        };
        let c0 = CENTRE.dot(a);
        let ready = at(c0 - RADIUS - 0.03, self.floor, self.lateral);
        let pushed = at(c0 - self.stop, self.floor, self.lateral);
        let swept = at(c0 - self.stop, self.floor, self.lateral + self.sweep);
        let p0 = start.base.position;
        let mut targets: Vec<(f32, Vec3, Quat, [f32; NUM_JOINTS])> = Vec::new();
        // The right hand starts under the table: it passes under the wrapper and rises outside it.
        // The left starts palm up with its fingertips under the far rim: it backs away, rises and turns
        // high enough that its fingers and thumb clear the dough, then comes down outside the rim.
        let (s0, rise) = if p0.y < 0.0 {
            let under = Vec3::new(ready.x, p0.y.min(ready.y - 0.3), ready.z);
            let travel = (under - p0).abs().max_element() / SPEED;
            let s0 = travel.max(self.rotation.angle_between(start.base.rotation) / TURN) + 4.0;
            targets.push((s0, under, self.rotation, self.open));
            (s0, (ready.y - under.y) / SPEED + 4.0)
        } else {
            let back = p0 + Vec3::Z * 0.1;
            let up = Vec3::new(back.x, 0.45, back.z);
            let s_back = 0.1 / SPEED + 2.0;
            let s_up = s_back + (up.y - back.y) / SPEED + 2.0;
            let above = ready + Vec3::Y * 0.25;
            let travel = s_up + (above - up).abs().max_element() / SPEED;
            let s0 = travel.max(self.rotation.angle_between(start.base.rotation) / TURN) + 4.0;
            targets.push((s_back, back, start.base.rotation, start.qpos));
            targets.push((s_up, up, self.rotation, self.open));
            targets.push((s0, above, self.rotation, self.open));
            (s0, 0.25 / SPEED + 2.0)
        };
        let s1 = s0 + rise;
        targets.push((s1, ready, self.rotation, self.open));
        let s1 = s1.max(go);
        targets.push((s1, ready, self.rotation, self.open));
        // Push in at 0.005 a step, slide at 0.004.
        let s2 = s1 + (pushed - ready).length() / 0.005;
        let s3 = s2 + (swept - pushed).length() / 0.004 + 4.0;
        targets.push((s2, pushed, self.rotation, self.closed));
        targets.push((s3, swept, self.rotation, self.curled));
        targets.push((horizon, swept, self.rotation, self.curled));
        let wps = targets
            .iter()
            .map(|&(s, position, rotation, qpos)| Waypoint {
                step: s.min(horizon) as usize,
                position,
                rotation,
                qpos,
            })
            .collect();
        (wps, s0 + rise)
    }
}

/// Bun: the two hands [`Gather`] the wrapper from the ±x sides, starting the push together once both
/// stand outside the rim. Random per index: each hand's lateral offset (±0.015), the shared stop
/// (0.065–0.08 short of the centre), slide (0.02–0.04), height (0.035–0.042) and finger curls.
pub(super) fn script(initial: &[HandState], rng: &mut Pcg32) -> Option<Script> {
    let spec = TaskKind::Bun.spec();
    let horizon = spec.horizon as f32;
    let (left, right) = (initial.first()?, initial.get(1)?);
    let stop = rng.range_f32(0.065, 0.08);
    let sweep = rng.range_f32(0.02, 0.04);
    let floor = rng.range_f32(0.035, 0.042);
    let (mcp1, mcp2) = (rng.range_f32(0.5, 0.7), rng.range_f32(1.1, 1.3));
    let (lat_r, lat_l) = (rng.range_f32(-0.015, 0.015), rng.range_f32(-0.015, 0.015));
    let (open, closed, curled) = (cupped(0.3, 0.3), cupped(mcp1, 0.5), cupped(mcp2, 0.8));
    // Right: hand x up (thumb up), palm normal (−y of the hand) +x, fingers +z.
    let r = Gather {
        side: Side::Right,
        rotation: Quat::from_mat3(&Mat3::from_cols(Vec3::Y, -Vec3::X, Vec3::Z)).normalize(),
        axis: Vec3::X,
        lateral: lat_r,
        floor,
        stop,
        sweep,
        open,
        closed,
        curled,
    };
    // Left, the mirror image turned half a turn about y: hand x up (thumb down), palm −x, fingers −z;
    // 92° from its start, the least turn of the poses that face it across the wrapper.
    let l = Gather {
        side: Side::Left,
        rotation: Quat::from_mat3(&Mat3::from_cols(Vec3::Y, Vec3::X, -Vec3::Z)).normalize(),
        axis: -Vec3::X,
        lateral: lat_l,
        ..r
    };
    let (_, ready_r) = r.waypoints(right, spec.hand_scale, horizon, 0.0);
    let (_, ready_l) = l.waypoints(left, spec.hand_scale, horizon, 0.0);
    let go = ready_r.max(ready_l);
    let (right_wps, _) = r.waypoints(right, spec.hand_scale, horizon, go);
    let (left_wps, _) = l.waypoints(left, spec.hand_scale, horizon, go);
    Some(Script {
        task: TaskKind::Bun,
        variant: "default".to_string(),
        hands: alloc::vec![left_wps, right_wps],
        parameters: serde_json::json!({
            "stop": stop, "sweep": sweep, "floor": floor, "mcp_push": mcp1, "mcp_slide": mcp2,
            "lateral_left": lat_l, "lateral_right": lat_r,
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
    use crate::task::demo::testing::run_demo;

    #[test]
    fn a_bun_demo_gathers_the_wrapper_into_a_mound_and_indices_differ() {
        let r = run_demo(TaskKind::Bun, "default", 600, |_, _| {});
        // The dome is narrower and taller than the wrapper.
        let reach = r.target.iter().map(|p| (p[0] - 0.5).hypot(p[2] - 0.6)).fold(0.0, f32::max);
        assert!(reach <= GOAL_RADIUS + 1e-4 && r.target.iter().map(|p| p[1]).fold(0.0, f32::max) > 0.12);
        // 0.585 and 0.604 measured for indices 0 and 1 at this count (0.71–0.80 at 2000 particles).
        assert!(r.ni > 0.45, "normalized improvement {:.3}", r.ni);
        // A mound: three quarters of the dough within 0.1 of the centre, its top well above the wrapper.
        let p = r.env.particles();
        let near = p.iter().filter(|q| (q[0] - 0.5).hypot(q[2] - 0.6) < 0.1).count();
        assert!(near * 4 > p.len() * 3, "{near} of {} particles within 0.1 of the centre", p.len());
        let top = p.iter().map(|q| q[1]).fold(0.0, f32::max);
        assert!(top > 0.12, "highest particle at y {top:.3}");
    }
}
