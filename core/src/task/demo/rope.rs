//! Rope: the right hand lifts the right rope (the one toward it, z 0.42) over the left one (z 0.58):
//! its flat fingers slide in under the rope's middle, lift it, carry it over the left rope and hold it
//! there, on top (the hand does not let go: see [`carry`]). The left hand bends the left rope: its
//! fingertips, lowered behind the rope's −x end, push that end toward −z. Plus the intended shape.

use alloc::string::ToString;
use alloc::vec::Vec;
use glam::{Quat, Vec3};

use super::{lowest_y, Script, Waypoint};
use crate::geom::Pose;
use crate::hand::{kinematics, CapsuleConvention, HandModel, HandState, Side, NUM_JOINTS};
use crate::rng::Pcg32;
use crate::task::spec::TaskKind;

/// Middle of the ropes along x.
const MID_X: f32 = 0.5;
/// z of the right rope's axis, of the left rope's, and of the line between them.
const RIGHT_Z: f32 = 0.42;
const LEFT_Z: f32 = 0.58;
const BETWEEN_Z: f32 = 0.5;
/// Half-width of the ropes' square section, and the height of their top face.
const HALF: f32 = 0.025;
const TOP_Y: f32 = 0.101875;
/// −x end of the ropes.
const END_X: f32 = 0.15;

/// Rope: the right hand's [`carry`] of the right rope's middle onto the left rope; the left hand's
/// fingertips come down behind the left rope at x 0.2–0.26 from step 100 (while the right hand lowers
/// the rope; the paper has them one after the other, which the horizon leaves no room for) and push
/// 0.1–0.13 toward −z, and hold there. Random per index: the right hand's lateral offset, tilt, dip, insertion, lift, move and settling
/// height; where, how low and how far the left hand pushes.
pub(super) fn script(initial: &[HandState], rng: &mut Pcg32) -> Option<Script> {
    let spec = TaskKind::Rope.spec();
    let horizon = spec.horizon as f32;
    let (left, right) = (initial.first()?, initial.get(1)?);
    let lateral = rng.range_f32(-0.03, 0.03);
    let tilt = rng.range_f32(0.06, 0.12);
    let dip = rng.range_f32(0.018, 0.022);
    let insertion = rng.range_f32(0.1, 0.11);
    let lift = rng.range_f32(0.08, 0.1);
    let over = rng.range_f32(0.12, 0.14);
    let settle = rng.range_f32(0.0, 0.008);
    let right_wps = carry(right, spec.hand_scale, horizon, lateral, tilt, dip, insertion, lift, over, settle);
    // Left hand: palm down, fingers −z tilted down so the fingertips meet the table behind the rope.
    let model = HandModel::new(Side::Left, spec.hand_scale, CapsuleConvention::Original);
    let shapes = model.shapes();
    let pitch = rng.range_f32(0.35, 0.45);
    let rot = Quat::from_rotation_x(-pitch) * Quat::from_rotation_y(core::f32::consts::PI);
    let q = [0.0f32; NUM_JOINTS];
    let fk = kinematics::forward(&model, &Pose::new(Vec3::ZERO, rot), &q);
    let k = kinematics::keypoints(&model, &fk);
    let tips = (k[8] + k[12] + k[16] + k[20]) / 4.0;
    let low = (1..16).map(|c| lowest_y(&shapes[c], &fk.colliders[c])).fold(f32::MAX, f32::min);
    // Front of the fingertips toward −z.
    let front =
        (1..16).map(|c| super::lowest_along(&shapes[c], &fk.colliders[c], Vec3::Z)).fold(f32::MAX, f32::min);
    let at = rng.range_f32(0.2, 0.26);
    let bend = rng.range_f32(0.1, 0.13);
    let floor = rng.range_f32(0.03, 0.036);
    // Base position with the fingertips' front at z, their middle at x `at` and the lowest point at y.
    let place = |z: f32, y: f32| Vec3::new(at - tips.x, y - low, z - front);
    let behind = place(LEFT_Z + HALF + 0.02, floor);
    let above = behind + Vec3::Y * 0.12;
    let pushed = place(LEFT_Z + HALF - bend, floor);
    let travel = (above - left.base.position).abs().max_element() / 0.01;
    let spin = rot.angle_between(left.base.rotation) / 0.015;
    let s1 = (travel.max(spin) + 4.0).max(100.0);
    let s2 = s1 + 16.0;
    let s3 = s2 + (bend + 0.02) / 0.004;
    let left_wps = [(s1, above), (s2, behind), (s3, pushed), (horizon, pushed)]
        .iter()
        .map(|&(s, p)| Waypoint { step: s.min(horizon) as usize, position: p, rotation: rot, qpos: q })
        .collect();
    Some(Script {
        task: TaskKind::Rope,
        variant: "default".to_string(),
        hands: alloc::vec![left_wps, right_wps],
        parameters: serde_json::json!({
            "right": { "lateral": lateral, "tilt": tilt, "dip": dip, "insertion": insertion,
                       "lift": lift, "over": over, "settle": settle },
            "left": { "at": at, "bend": bend, "pitch": pitch, "floor": floor },
        }),
    })
}

/// The right hand's carry: palm down, fingers +z and flat, the fingertips slide in under the right
/// rope's middle (`insertion` past its near face, lowest point at `dip`, tilted `tilt` fingers down),
/// the hand rises by `lift` with the fingers tipped up to cradle the rope, moves `over` toward +z so
/// the rope is above the left one, comes down level until the fingers' lowest point is `settle` above the
/// left rope's top, and holds the rope there to the end. (It does not let go: the contact model pulls
/// dough along with a hand drawn out from under it, so the rope would come back with the fingers.)
#[allow(clippy::too_many_arguments)]
fn carry(
    start: &HandState,
    scale: f32,
    horizon: f32,
    lateral: f32,
    tilt: f32,
    dip: f32,
    insertion: f32,
    lift: f32,
    over: f32,
    settle: f32,
) -> Vec<Waypoint> {
    let model = HandModel::new(Side::Right, scale, CapsuleConvention::Original);
    let shapes = model.shapes();
    let q = [0.0f32; NUM_JOINTS];
    // Fingers up positive, about −x (palm down, fingers +z).
    let rot = |pitch: f32| Quat::from_rotation_x(-pitch);
    // Fingertips' centre and the lowest point of the fingers (middle and distal capsules).
    let tip_of = |pitch: f32| -> (Vec3, f32) {
        let fk = kinematics::forward(&model, &Pose::new(Vec3::ZERO, rot(pitch)), &q);
        let k = kinematics::keypoints(&model, &fk);
        let lo = [4usize, 5, 7, 8, 10, 11, 14, 15]
            .iter()
            .map(|&c| lowest_y(&shapes[c], &fk.colliders[c]))
            .fold(f32::INFINITY, f32::min);
        ((k[8] + k[12] + k[16] + k[20]) / 4.0, lo)
    };
    let at = |x: f32, z: f32, low: f32, pitch: f32| {
        let (t, lo) = tip_of(pitch);
        Vec3::new(x, low + (t.y - lo), z)
    };
    let x = MID_X + lateral;
    let near = RIGHT_Z - HALF;
    let approach = at(x, near - 0.04, dip, -tilt);
    let above = approach + Vec3::Y * 0.08;
    let under = at(x, near + insertion, dip, -tilt);
    let cradle = 0.1;
    let raised = at(x, near + insertion, dip + lift, cradle);
    let carried = raised + Vec3::Z * over;
    let lowered = at(x, near + insertion + over, TOP_Y + settle, 0.0);
    let (t0, _) = tip_of(-tilt);
    let travel = (above - (start.base.position + t0)).abs().max_element() / 0.01;
    let spin = rot(-tilt).angle_between(start.base.rotation) / 0.015;
    let s1 = travel.max(spin) + 4.0;
    let s2 = s1 + 10.0;
    let s3 = s2 + (insertion + 0.04) / 0.01 * 1.4;
    let s4 = s3 + lift / 0.005;
    let s5 = s4 + over / 0.005;
    let s6 = s5 + (raised.y - lowered.y) / 0.004;
    let targets = [
        (s1, above, -tilt),
        (s2, approach, -tilt),
        (s3, under, -tilt),
        (s4, raised, cradle),
        (s5, carried, cradle),
        (s6, lowered, 0.0),
        (horizon, lowered, 0.0),
    ];
    targets
        .iter()
        .map(|&(s, tip, pitch)| {
            let (offset, _) = tip_of(pitch);
            Waypoint { step: s.min(horizon) as usize, position: tip - offset, rotation: rot(pitch), qpos: q }
        })
        .collect()
}

/// Smooth step from 0 at `a` to 1 at `b` (either order).
fn smooth(a: f32, b: f32, x: f32) -> f32 {
    let t = ((x - a) / (b - a)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// The shape Rope intends, from the initial particles of the two ropes (told apart by z about 0.5).
/// The right rope (z < 0.5): its middle, |x − 0.5| ≤ `span`, lifted onto the left rope (moved by the
/// ropes' spacing, 0.16, toward +z and by their height, 0.05, up); on either side the move falls
/// smoothly to 0 over `taper`, so the rope climbs over and runs back to its ends, which stay. The left
/// rope (z > 0.5): its −x end bent toward −z by `bend`, the shift rising smoothly from 0 at x 0.4 to
/// `bend` at the end (x 0.15).
pub fn goal(initial: &[[f32; 3]], span: f32, taper: f32, bend: f32) -> Vec<[f32; 3]> {
    let lift = Vec3::new(0.0, 2.0 * HALF, LEFT_Z - RIGHT_Z);
    initial
        .iter()
        .map(|&p| {
            let v = Vec3::from(p);
            if v.z < BETWEEN_Z {
                let f = 1.0 - smooth(span, span + taper, (v.x - MID_X).abs());
                (v + lift * f).to_array()
            } else {
                let g = smooth(0.4, END_X, v.x);
                [v.x, v.y, v.z - bend * g]
            }
        })
        .collect()
}

/// The lifted middle's half-length, the taper on either side and the bend of [`goal`] for Rope (sim
/// units): about the hand's width, the rope length the lift drags along, and the left hand's push.
pub const GOAL_SPAN: f32 = 0.07;
/// See [`GOAL_SPAN`].
pub const GOAL_TAPER: f32 = 0.28;
/// See [`GOAL_SPAN`].
pub const GOAL_BEND: f32 = 0.08;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::demo::testing::run_demo;

    #[test]
    fn a_rope_demo_lays_the_right_rope_over_the_left_and_indices_differ() {
        let r = run_demo(TaskKind::Rope, "default", 600, |_, _| {});
        assert!(r.ni > 0.3, "normalized improvement {:.3}", r.ni);
    }
}
