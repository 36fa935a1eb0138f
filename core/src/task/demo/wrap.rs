//! Wrap (right hand, free base, 500 steps): grasp the ball, put it on the rope, wrap the rope's side
//! over it. The hand, palm down, puts its palm on the ball with the knuckles over the ball's far side
//! and closes (fist + thumb opposition): the curled fingers and the thumb cage the ball against the
//! palm, which lifts it off the sticky table, carries it over the rope and sets it on the rope's middle;
//! the hand opens and lifts. It then takes the rope's +x side (20–26 cm from the middle) with the same
//! cage grasp, lifts it, carries it over the ball toward −x, lets go above the ball and presses the
//! flap down onto the ball with the flat hand. Deviation from the paper's pinch (thumb and index): the
//! rope's side is caged by the whole hand, which holds the soft bar through the lift where a two-finger
//! pinch of the kinematic hand would cut through it. Random per index: where the palm meets the ball
//! and how hard, where on the rope the ball goes, where the rope's side is taken and let go, how far the
//! flap is pressed.
//! Known limit: it does the task at reduced particle counts (2000 per object: normalized improvement
//! 0.47–0.81, mean 0.68 over 10), not yet at the task's counts (10,000 + 3,333), where the denser rope's lifted
//! side peels the rope from under the ball and carries the ball off toward −x (mean 0.09 over 10).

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
    let squeeze = rng.range_f32(0.025, 0.035); // palm pressed into the top
    let ball_dx = rng.range_f32(-0.02, 0.02); // where on the rope the ball goes (x offset)
    let pinch_x = rng.range_f32(0.72, 0.76); // where the rope's side is grasped
    let fold_x = rng.range_f32(0.44, 0.48); // where the grasped side is let go over the ball
    let press_depth = rng.range_f32(0.015, 0.03); // how far the flat hand presses the flap down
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
    let carry_y = ball_top + 0.12;
    let fold = Vec3::new(fold_x, ball_top + 2.0 * ROPE_HALF.y + 0.005, pinch.z);
    // Flat hand (thumb beside the palm) that presses the flap down onto the ball.
    let flat = [0.0f32; NUM_JOINTS];
    let press = Vec3::new(ROPE.x + ball_dx, ball_top + 2.0 * ROPE_HALF.y - press_depth, pinch.z);
    let targets = [
        PalmTarget { step: 35.0, palm: top + Vec3::Y * 0.05, qpos: open },
        PalmTarget { step: 45.0, palm: top, qpos: open },
        PalmTarget { step: 100.0, palm: top, qpos: closed },
        PalmTarget { step: 120.0, palm: Vec3::new(top.x, lift, top.z), qpos: closed },
        PalmTarget { step: 155.0, palm: over_rope, qpos: closed },
        PalmTarget { step: 170.0, palm: place, qpos: closed },
        PalmTarget { step: 220.0, palm: place + Vec3::Y * 0.01, qpos: open },
        PalmTarget { step: 235.0, palm: place + Vec3::new(0.0, 0.1, 0.03), qpos: open },
        PalmTarget { step: 265.0, palm: pinch + Vec3::Y * 0.06, qpos: open },
        PalmTarget { step: 275.0, palm: pinch, qpos: open },
        PalmTarget { step: 330.0, palm: pinch, qpos: closed },
        PalmTarget { step: 350.0, palm: Vec3::new(pinch.x, carry_y, pinch.z), qpos: closed },
        PalmTarget { step: 380.0, palm: Vec3::new(fold.x, carry_y, fold.z), qpos: closed },
        PalmTarget { step: 395.0, palm: fold, qpos: closed },
        PalmTarget { step: 435.0, palm: fold + Vec3::Y * 0.03, qpos: open },
        PalmTarget { step: 450.0, palm: press + Vec3::Y * 0.08, qpos: flat },
        PalmTarget { step: 475.0, palm: press, qpos: flat },
        PalmTarget { step: 500.0, palm: press + Vec3::Y * 0.04, qpos: flat },
    ];
    let parameters = serde_json::json!({
        "reach": reach, "squeeze": squeeze, "ball_dx": ball_dx, "pinch_x": pinch_x, "fold_x": fold_x,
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
    use crate::metric::sinkhorn::{sinkhorn_divergence, SinkhornParams};
    use crate::sampling::Solid;
    use crate::task::demo::run;
    use crate::task::{Env, EnvParams};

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
        let params = EnvParams { particles_per_object: Some(300), ..EnvParams::default() };
        let mut env: Env<64> = Env::new(TaskKind::Wrap, params).unwrap();
        let a = Script::new(TaskKind::Wrap, "default", env.hands(), 0).unwrap();
        let b = Script::new(TaskKind::Wrap, "default", env.hands(), 1).unwrap();
        assert_ne!(a.hands, b.hands, "two indices give different waypoints");
        assert_ne!(a.parameters, b.parameters);
        assert!(a.steps() <= env.horizon());
        let target = super::super::goal(TaskKind::Wrap, "default", env.particles()).unwrap();
        let sp = SinkhornParams::default();
        let d0 = sinkhorn_divergence(env.particles(), &target, &sp).unwrap();
        run(&mut env, &a, |_, _| {}).unwrap();
        let d1 = sinkhorn_divergence(env.particles(), &target, &sp).unwrap();
        let ni = (d0 - d1) / d0;
        // the ball (object 1) ends on the rope's top near its middle
        let ball: Vec<Vec3> = env.particles()[300..].iter().map(|p| Vec3::from(*p)).collect();
        let c = ball.iter().copied().sum::<Vec3>() / ball.len() as f32;
        assert!((c.z - ROPE.z).abs() < 0.06 && c.y > ROPE.y, "ball centre {c}");
        assert!(ni > BAR, "normalized improvement {ni:.3} (d0 {d0:.4}, dT {d1:.4})");
        std::println!("wrap demo 0: normalized improvement {ni:.3}, ball centre {c}");
    }

    /// Normalized improvement a demonstration must reach in the reduced test scene.
    const BAR: f64 = 0.5;
}
