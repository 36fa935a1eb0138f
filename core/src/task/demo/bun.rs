//! Bun: two hands pinch and push the wrapper together. The left hand (palm up, as it starts) scoops the
//! far half (z > 0.6) and turns it up and over onto the middle; the right hand, upright as it starts,
//! holds its flat palm against the near rim and pushes it in toward the centre, pinching the wrapper
//! between itself and the folded half. Plus the intended shape: a compact dome.

use alloc::string::ToString;
use alloc::vec::Vec;
use glam::{Mat3, Quat, Vec3};

use super::dumpling::{Scoop, CENTRE, MID_Y, RADIUS};
use super::{lowest_along, lowest_y, Script, Waypoint};
use crate::geom::Pose;
use crate::hand::{kinematics, CapsuleConvention, HandModel, HandState, Side, NUM_JOINTS};
use crate::rng::Pcg32;
use crate::task::spec::TaskKind;

/// Bun: the left hand folds the far half over (a [`Scoop`] of 2.5–2.75 rad about a line 0.02–0.04 past
/// the centre), and the right hand's palm, upright with the fingers along −x, waits at the near rim and,
/// once the far half stands, pushes the near half in to 0.03–0.06 short of the centre line. Random per
/// index: lateral offsets, the left hand's tilt, dip, insertion, hinge and turn, the push's end.
pub(super) fn script(initial: &[HandState], rng: &mut Pcg32) -> Option<Script> {
    let spec = TaskKind::Bun.spec();
    let horizon = spec.horizon as f32;
    let (left, right) = (initial.first()?, initial.get(1)?);
    // Left hand: scoop and fold the far half.
    let hinge = rng.range_f32(0.02, 0.04);
    let lateral = rng.range_f32(-0.03, 0.03);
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
        turn: rng.range_f32(2.5, 2.75),
        flexion: 0.45,
        push: 0.02,
        earliest: 0.0,
        release: false,
    };
    let left_wps = scoop.waypoints(left, spec.hand_scale, horizon);
    // Right hand: upright, palm facing +x (hand x up, palm normal −y_hand → +x), fingers along +z,
    // 45° from its start; it pushes the wrapper from the −x side toward the centre.
    let model = HandModel::new(Side::Right, spec.hand_scale, CapsuleConvention::Original);
    let shapes = model.shapes();
    let rot = Quat::from_mat3(&Mat3::from_cols(Vec3::Y, -Vec3::X, Vec3::Z)).normalize();
    let q = [0.0f32; NUM_JOINTS];
    let fk = kinematics::forward(&model, &Pose::new(Vec3::ZERO, rot), &q);
    // The palm's face toward +x, the lowest point and the middle along z of the fingers and palm.
    let ext = |c: usize, d: Vec3| -lowest_along(&shapes[c], &fk.colliders[c], -d);
    let face = (1..16).map(|c| ext(c, Vec3::X)).fold(f32::MIN, f32::max);
    let low = (1..16).map(|c| lowest_y(&shapes[c], &fk.colliders[c])).fold(f32::MAX, f32::min);
    let z_lo = (1..16).map(|c| -ext(c, -Vec3::Z)).fold(f32::MAX, f32::min);
    let z_hi = (1..16).map(|c| ext(c, Vec3::Z)).fold(f32::MIN, f32::max);
    let z_mid = 0.5 * (z_lo + z_hi);
    let lateral_r = rng.range_f32(-0.03, 0.03);
    let floor = rng.range_f32(0.035, 0.042);
    let stop = rng.range_f32(0.06, 0.09);
    // Base position that puts the face at x, the lowest point at y and the middle at z 0.6.
    let place = |x: f32, y: f32| Vec3::new(x - face, y - low, CENTRE.z + lateral_r - z_mid);
    let ready = place(CENTRE.x - RADIUS - 0.02, floor);
    // Pass under the table to the −x side, then rise there, clear of the wrapper.
    let under = Vec3::new(ready.x, right.base.position.y.min(ready.y - 0.3), ready.z);
    let spin = rot.angle_between(right.base.rotation) / 0.015;
    let travel = (under - right.base.position).abs().max_element() / 0.01;
    let s0 = travel.max(spin) + 4.0;
    let s1 = s0 + (ready.y - under.y) / 0.01 + 4.0;
    // Start pushing when the far half has turned about half way.
    let fold_mid = left_wps.get(7).map_or(horizon * 0.6, |w| w.step as f32);
    let s2 = s1.max(fold_mid - 20.0);
    let push_to = place(CENTRE.x - stop, floor);
    let s3 = (s2 + (push_to.x - ready.x) / 0.004).min(horizon - 10.0);
    let right_wps = [(s0, under), (s1, ready), (s2, ready), (s3, push_to), (horizon, push_to)]
        .iter()
        .map(|&(s, p)| Waypoint { step: s.min(horizon) as usize, position: p, rotation: rot, qpos: q })
        .collect();
    Some(Script {
        task: TaskKind::Bun,
        variant: "default".to_string(),
        hands: alloc::vec![left_wps, right_wps],
        parameters: serde_json::json!({
            "left": { "lateral": lateral, "hinge_offset": hinge, "tilt": scoop.tilt, "dip": scoop.low,
                      "insertion": scoop.insertion, "turn": scoop.turn },
            "right": { "lateral": lateral_r, "floor": floor, "stop": stop },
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
        assert!(ni > 0.3, "normalized improvement {ni:.3} (d0 {d0:.4}, dT {d1:.4})");
    }
}
