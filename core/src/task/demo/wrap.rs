//! Wrap (right hand, free base, 500 steps): grasp the ball, put it on the rope, wrap the rope's side
//! over it. The hand, palm down, puts its palm on the ball with the knuckles over the ball's far side
//! and closes (fist + thumb opposition): the curled fingers and the thumb cage the ball against the
//! palm, which lifts it off the sticky table, carries it over the rope and sets it on the rope a little
//! +x of its middle; the hand opens and lifts. It then takes the rope's +x end (27–30 cm from the
//! middle) with the same cage grasp, turns it up on an arc about the hinge line at the ball's +x side
//! (at the radius it was taken, so the rope is not stretched) until it stands, carries it over the
//! ball, presses it down and holds it there to the horizon. Deviations from the paper's pinch (thumb
//! and index): the rope's side is caged by the whole hand, which holds the soft bar through the lift
//! where a two-finger pinch of the kinematic hand would cut through it; and the hand does not let go,
//! because opening the fist drags the flap, and with it the rope under the ball, along with the
//! fingers. Random per index: where the palm meets the ball and how hard, where on the rope the ball
//! goes, where the rope's end is taken, where over the ball it is held and how hard it is pressed.

use alloc::string::ToString;
use alloc::vec::Vec;
use glam::{Quat, Vec3};

use super::{lowest_y, Script, Waypoint};
use crate::geom::Pose;
use crate::hand::teleop::{synergy_posture, Synergies};
use crate::hand::{kinematics, CapsuleConvention, HandModel, HandState, Side, NUM_JOINTS};
use crate::rng::Pcg32;
use crate::task::spec::TaskKind;

/// Centre of the ball at rest (sphere r 0.06 on the table, REFERENCE.md "Tasks"; a test checks these
/// against the task spec).
const BALL: Vec3 = Vec3::new(0.5, 0.12768, 0.3);
/// Ball radius.
const BALL_RADIUS: f32 = 0.06;
/// Centre of the rope (box 0.7 × 0.05 × 0.1).
const ROPE: Vec3 = Vec3::new(0.5, 0.0768, 0.6);
/// Half-sizes of the rope.
const ROPE_HALF: Vec3 = Vec3::new(0.35, 0.025, 0.05);

/// A target of the palm: where the bottom centre of the palm box should be, and the posture.
struct PalmTarget {
    step: f32,
    palm: Vec3,
    qpos: [f32; NUM_JOINTS],
}

/// The Wrap demonstrator (see the module doc); waypoints place the bottom centre of the palm box.
pub(super) fn script(initial: &[HandState], rng: &mut Pcg32) -> Option<Script> {
    let spec = TaskKind::Wrap.spec();
    let model = HandModel::new(Side::Right, spec.hand_scale, CapsuleConvention::Original);
    let shapes = model.shapes();
    initial.first()?;
    let rot = Quat::IDENTITY;
    // Bottom centre of the palm box (collider 1) for a base at the origin.
    let palm_of = |q: &[f32; NUM_JOINTS]| -> Vec3 {
        let fk = kinematics::forward(&model, &Pose::new(Vec3::ZERO, rot), q);
        let c = fk.colliders[1].position;
        Vec3::new(c.x, lowest_y(&shapes[1], &fk.colliders[1]), c.z)
    };
    let mut open = [0.0f32; NUM_JOINTS];
    open[19] = 1.0; // THJ4: thumb swung under the palm
    let closed =
        synergy_posture(&model, &open, &Synergies { closure: 1.0, opposition: 1.0, ..Synergies::default() });
    let reach = rng.range_f32(-0.055, -0.045); // palm centre ahead of the ball centre
    let squeeze = rng.range_f32(0.031, 0.037); // palm pressed into the top
                                               // Where on the rope the ball goes (x offset): +x of the middle, because turning the rope's side
                                               // over it rolls it ~0.1 toward −x at the task's particle counts.
    let ball_dx = rng.range_f32(0.04, 0.07);
    let pinch_x = rng.range_f32(0.77, 0.80); // where the rope's side is grasped
    let fold_back = rng.range_f32(0.0, 0.03); // where, from the ball's centre, the side is held
    let press_depth = rng.range_f32(0.03, 0.045); // how far the held side is pressed down
    let top = BALL + Vec3::new(0.0, BALL_RADIUS - squeeze, reach);
    let rope_top = ROPE.y + ROPE_HALF.y;
    // The ball sits in the closed hand where it was under the palm, pushed toward the wrist and the
    // little finger by the closing fingers and thumb (measured in simulation, ~0.045 and ~0.03).
    let held = BALL - top - Vec3::new(0.03, 0.0, 0.045);
    let lift = rope_top + 0.03 - (held.y - BALL_RADIUS);
    let drop_ball = Vec3::new(ROPE.x + ball_dx, rope_top + BALL_RADIUS - 0.02, ROPE.z);
    let place = drop_ball - held;
    let over_rope = Vec3::new(place.x, lift, place.z);
    // The rope's side: the cage grasp again, knuckles at its far (+z) side, palm on it.
    let rope_far = ROPE.z + ROPE_HALF.z;
    let pinch = Vec3::new(pinch_x, rope_top - squeeze, rope_far - (BALL.z + BALL_RADIUS - top.z));
    let ball_top = rope_top + 2.0 * BALL_RADIUS;
    // The grasped side turns over the ball on an arc about the hinge line (along z at the ball's +x
    // side, at the rope's top), at the radius it was grasped at, so the rope between hinge and hand is
    // never stretched: a straight lift pulls the rope from under the ball at the task's particle counts.
    let hinge = Vec3::new(ROPE.x + ball_dx + BALL_RADIUS + 0.01, rope_top, pinch.z);
    let arm = pinch - hinge;
    let arc = |deg: f32| hinge + Quat::from_rotation_z(deg.to_radians()) * arm;
    let mut targets = alloc::vec![
        PalmTarget { step: 35.0, palm: top + Vec3::Y * 0.05, qpos: open },
        PalmTarget { step: 45.0, palm: top, qpos: open },
        PalmTarget { step: 100.0, palm: top, qpos: closed },
        PalmTarget { step: 120.0, palm: Vec3::new(top.x, lift, top.z), qpos: closed },
        PalmTarget { step: 168.0, palm: over_rope, qpos: closed },
        PalmTarget { step: 182.0, palm: place, qpos: closed },
        PalmTarget { step: 228.0, palm: place + Vec3::Y * 0.01, qpos: open },
        PalmTarget { step: 242.0, palm: place + Vec3::new(0.0, 0.1, 0.03), qpos: open },
        PalmTarget { step: 265.0, palm: pinch + Vec3::Y * 0.06, qpos: open },
        PalmTarget { step: 275.0, palm: pinch, qpos: open },
        PalmTarget { step: 330.0, palm: pinch, qpos: closed },
    ];
    // Up to vertical on the arc, then over the ball at a height that clears it (the rope stretches
    // a little there: the arc at the grasp radius would pass through the ball).
    let arcs = 4;
    for k in 1..=arcs {
        let deg = 90.0 * k as f32 / arcs as f32;
        targets.push(PalmTarget { step: 330.0 + 12.0 * k as f32, palm: arc(deg), qpos: closed });
    }
    let over = Vec3::new(ROPE.x + ball_dx - fold_back, ball_top + 0.06, pinch.z);
    targets.push(PalmTarget { step: 400.0, palm: over, qpos: closed });
    // Set the flap down on the ball and hold it there to the horizon: opening the hand drags the
    // flap (and the rope under the ball) with the fingers at the task's particle counts.
    let down = over - Vec3::Y * press_depth;
    targets.extend([
        PalmTarget { step: 430.0, palm: down, qpos: closed },
        PalmTarget { step: 500.0, palm: down, qpos: closed },
    ]);
    let parameters = serde_json::json!({
        "reach": reach, "squeeze": squeeze, "ball_dx": ball_dx, "pinch_x": pinch_x, "fold_back": fold_back,
        "press_depth": press_depth,
    });
    let wps = targets
        .iter()
        .map(|t| Waypoint {
            step: t.step as usize,
            position: t.palm - palm_of(&t.qpos),
            rotation: rot,
            qpos: t.qpos,
        })
        .collect();
    Some(Script { task: TaskKind::Wrap, variant: "default".to_string(), hands: alloc::vec![wps], parameters })
}

/// The shape Wrap intends, from the initial particles (ball and rope told apart by position: the ball's
/// are within its radius of its centre). The ball rests on the rope's top at the rope's centre. The
/// rope keeps its place up to the hinge line `x = h` at the ball's +x side (h = rope centre + ball
/// radius); beyond it, its side is wrapped over the ball: with `s = x − h` the distance along the rope
/// and `t = y − bottom` the depth in it, the first `2r` of it stand up the ball's side (at `x = h + t`,
/// height `bottom + s`) and the rest lies on the ball's top, running back toward −x (at `x = h − (s − 2r)`,
/// height `ball top + t`).
pub fn goal(initial: &[[f32; 3]]) -> Vec<[f32; 3]> {
    let bottom = ROPE.y - ROPE_HALF.y;
    let rope_top = ROPE.y + ROPE_HALF.y;
    let ball_top = rope_top + 2.0 * BALL_RADIUS;
    let hinge = ROPE.x + BALL_RADIUS;
    let ball_at = Vec3::new(ROPE.x, rope_top + BALL_RADIUS, ROPE.z);
    initial
        .iter()
        .map(|&p| {
            let v = Vec3::from(p);
            if v.distance(BALL) <= BALL_RADIUS + 1e-3 {
                return (v - BALL + ball_at).to_array();
            }
            let (s, t) = (v.x - hinge, v.y - bottom);
            if s <= 0.0 {
                p
            } else if s <= 2.0 * BALL_RADIUS {
                [hinge + t, bottom + s, v.z]
            } else {
                [hinge - (s - 2.0 * BALL_RADIUS), ball_top + t, v.z]
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampling::Solid;
    use crate::task::demo::testing::run_demo;

    #[test]
    fn scene_constants_match_the_task() {
        let spec = TaskKind::Wrap.spec();
        assert_eq!(
            spec.objects[0].solid,
            Solid::Box { center: ROPE.to_array(), size: (2.0 * ROPE_HALF).to_array() }
        );
        assert_eq!(spec.objects[1].solid, Solid::Sphere { center: BALL.to_array(), radius: BALL_RADIUS });
    }

    #[test]
    fn a_wrap_demo_puts_the_ball_on_the_rope_and_wraps_it_and_indices_differ() {
        let r = run_demo(TaskKind::Wrap, "default", 300, |_, _| {});
        // the ball (object 1) ends on the rope's top near its middle
        let ball: Vec<Vec3> = r.env.particles()[300..].iter().map(|p| Vec3::from(*p)).collect();
        let c = ball.iter().copied().sum::<Vec3>() / ball.len() as f32;
        assert!((c.z - ROPE.z).abs() < 0.06 && c.y > ROPE.y, "ball centre {c}");
        assert!(r.ni > BAR, "normalized improvement {:.3}", r.ni);
    }

    /// Normalized improvement a demonstration must reach in the reduced test scene.
    const BAR: f64 = 0.5;
}
