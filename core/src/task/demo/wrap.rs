//! Wrap (right hand, free base, 500 steps): grasp the ball, put it on the rope, wrap the rope's side
//! over it. The hand, palm down, puts its palm on the ball with the knuckles over the ball's far side
//! and closes (fist + thumb opposition): the curled fingers and the thumb cage the ball against the
//! palm, which lifts it off the sticky table, carries it over the rope and sets it on the rope a little
//! +x of its middle; the hand opens and lifts. It then folds the rope's +x side over the ball the way
//! Folding folds its flap (`super::folding`, variant left): fingers straight and together, pointing −x
//! and tipped down, push in at the rope's +x end below its top, so the end rides up onto them; the hand
//! turns rigidly (base pitch + wrist flexion) about the hinge line at the ball's +x side until the side
//! stands upright against the ball, with the fingers on its outer face. Still upright, the hand rises
//! until its fingertips are just above the ball, sweeps toward −x so the part of the side above the
//! ball bends over onto its top, presses it down and holds it to the horizon. Deviation from the
//! paper's pinch (thumb and index) of the rope's side: the flat fingers lift and fold it instead,
//! because a two-finger pinch of the kinematic hand cuts through the soft bar, and a whole-hand grasp
//! (tried) keeps the grasped end pointing +x through the fold — the base cannot turn 180° in the
//! horizon — and its lift rolled the ball 0.1–0.15 toward −x. Random per index: where the palm meets
//! the ball and how hard, where on the rope the ball goes, the fingers' lateral offset, tilt and depth
//! going in, the turn, and the sweep over the ball.

use alloc::string::ToString;
use alloc::vec::Vec;
use glam::{Quat, Vec3};

use super::{fingertips_lowest, lowest_y, turn_about, FingerFrame, Script, TipTarget, Waypoint};
use crate::geom::Pose;
use crate::hand::teleop::{synergy_posture, Synergies};
use crate::hand::{kinematics, CapsuleConvention, HandModel, HandState, Side, NUM_JOINTS};
use crate::rng::Pcg32;
use crate::task::spec::TaskKind;

/// Centre of the ball at rest (sphere r 0.06 on the table, docs/reference.md "Tasks"; a test checks these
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
                                               // Where on the rope the ball goes (x offset): +x of the middle, because the sweep over it rolls it
                                               // ~0.05 toward −x at the task's particle counts.
    let ball_dx = rng.range_f32(0.04, 0.07);
    let top = BALL + Vec3::new(0.0, BALL_RADIUS - squeeze, reach);
    let rope_top = ROPE.y + ROPE_HALF.y;
    // The ball sits in the closed hand where it was under the palm, pushed toward the wrist and the
    // little finger by the closing fingers and thumb (measured in simulation, ~0.045 and ~0.03).
    let held = BALL - top - Vec3::new(0.03, 0.0, 0.045);
    // Carried 6 cm clear of the rope: a ball that sags in the hand (2 in 10 at 3 cm) catches its near edge.
    let lift = rope_top + 0.06 - (held.y - BALL_RADIUS);
    let drop_ball = Vec3::new(ROPE.x + ball_dx, rope_top + BALL_RADIUS - 0.02, ROPE.z);
    let place = drop_ball - held;
    let over_rope = Vec3::new(place.x, lift, place.z);
    let targets = [
        PalmTarget { step: 35.0, palm: top + Vec3::Y * 0.05, qpos: open },
        PalmTarget { step: 45.0, palm: top, qpos: open },
        PalmTarget { step: 100.0, palm: top, qpos: closed },
        PalmTarget { step: 120.0, palm: Vec3::new(top.x, lift, top.z), qpos: closed },
        PalmTarget { step: 168.0, palm: over_rope, qpos: closed },
        PalmTarget { step: 182.0, palm: place, qpos: closed },
        PalmTarget { step: 228.0, palm: place + Vec3::Y * 0.01, qpos: open },
        PalmTarget { step: 242.0, palm: place + Vec3::new(0.0, 0.1, 0.03), qpos: open },
    ];
    let mut wps: Vec<Waypoint> = targets
        .iter()
        .map(|t| Waypoint {
            step: t.step as usize,
            position: t.palm - palm_of(&t.qpos),
            rotation: rot,
            qpos: t.qpos,
        })
        .collect();
    // Second part: the rope's +x side is folded over the ball the way Folding folds its flap toward
    // −x (see `folding`): the fingers, straight and together, point −x, slide in under the rope from
    // its +x end aiming for the hinge line at the ball's +x side (the end rides up onto them), turn
    // rigidly about that line until the side stands, then bend its top over the ball (below).
    let lateral = rng.range_f32(-0.01, 0.01);
    let phi = rng.range_f32(0.08, 0.16); // fingers down while sliding in
    let low = rng.range_f32(0.028, 0.034); // lowest point of the fingertips sliding in
    let alpha = rng.range_f32(1.5, 1.7); // turn about the hinge
    let over = rng.range_f32(0.13, 0.16); // sweep of the upright hand toward −x, from the hinge
    let dir = -Vec3::X;
    let frame = FingerFrame::new(dir, dir);
    let (yaw, deviation, axis) = (frame.yaw, frame.deviation, frame.axis);
    let turned = |pitch: f32| frame.rotation(pitch);
    let flat = frame.flat();
    // Fingertips' centre and the fingertips' lowest point for a base at the origin.
    let tip_of = |q: &[f32; NUM_JOINTS], r: Quat| -> (Vec3, f32) {
        let fk = kinematics::forward(&model, &Pose::new(Vec3::ZERO, r), q);
        let k = kinematics::keypoints(&model, &fk);
        ((k[8] + k[12] + k[16] + k[20]) / 4.0, fingertips_lowest(&shapes, &fk))
    };
    let at_height = |p: Vec3, y: f32, q: &[f32; NUM_JOINTS], pitch: f32| {
        let (t, lo) = tip_of(q, turned(pitch));
        Vec3::new(p.x, y + (t.y - lo), p.z)
    };
    let hinge_x = ROPE.x + ball_dx + BALL_RADIUS + 0.005;
    let edge = Vec3::new(ROPE.x + ROPE_HALF.x, 0.0, ROPE.z + lateral);
    let rho = edge.x - hinge_x - 0.02; // insertion past the rope's end
    let approach = edge - dir * 0.04;
    let (t0, _) = tip_of(&flat, turned(-phi));
    let above = at_height(approach, low + 0.09, &flat, -phi);
    let from = wps.last()?;
    let travel = (above - (from.position + t0)).abs().max_element() / 0.01;
    let s1 = from.step as f32 + travel.max((yaw - deviation).abs() / 0.015) + 4.0;
    let s2 = s1 + 10.0;
    let s3 = s2 + (rho + 0.04) / 0.01 * 1.4;
    let under = at_height(edge + dir * rho, low, &flat, -phi);
    let tt = |step: f32, tip: Vec3, pitch: f32, qpos: [f32; NUM_JOINTS]| TipTarget { step, tip, pitch, qpos };
    let mut tips = alloc::vec![
        tt(s1, above, -phi, flat),
        tt(s2, at_height(approach, low, &flat, -phi), -phi, flat),
        tt(s3, under, -phi, flat),
    ];
    let horizon_f = spec.horizon as f32;
    let hinge = Vec3::new(hinge_x, ROPE.y, ROPE.z + lateral);
    tips.extend(turn_about(hinge, axis, under, alpha, 0.45, -phi, &flat, s3));
    // Then the hand, still upright on the side's outer face, rises until its fingertips are just above
    // the ball's top, sweeps toward −x so the part of the side above the ball bends over onto it, and
    // presses it down; held there to the horizon.
    let &TipTarget { step: s4, tip, pitch, qpos: q } = tips.last()?;
    let ball_top = rope_top + 2.0 * BALL_RADIUS;
    let raised = Vec3::new(tip.x, ball_top + 0.02, tip.z);
    let swept = Vec3::new(hinge_x - over, raised.y, tip.z);
    let pressed = swept - Vec3::Y * 0.05;
    let t_up = (raised.y - tip.y).abs() / 0.01 + 2.0;
    let t_over = (raised.x - swept.x).abs() / 0.01 + 3.0;
    tips.push(tt(s4 + t_up, raised, pitch, q));
    tips.push(tt(s4 + t_up + t_over, swept, pitch, q));
    tips.push(tt(s4 + t_up + t_over + 8.0, pressed, pitch, q));
    tips.push(tt(horizon_f, pressed, pitch, q));
    wps.extend(tips.iter().map(|t| {
        let r = turned(t.pitch);
        Waypoint {
            step: t.step.min(horizon_f) as usize,
            position: t.tip - tip_of(&t.qpos, r).0,
            rotation: r,
            qpos: t.qpos,
        }
    }));
    let parameters = serde_json::json!({
        "reach": reach, "squeeze": squeeze, "ball_dx": ball_dx, "lateral": lateral, "pitch": phi,
        "dip": low, "turn": alpha, "over": over,
    });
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
    fn a_wrap_demo_puts_the_ball_on_the_rope_and_folds_the_ropes_end_over_it() {
        // 1,500 per object: at a few hundred the rope is too sparse to hold together as it stands up.
        let n = 1500;
        let r = run_demo(TaskKind::Wrap, "default", n, |_, _| {});
        let centre = |ps: &mut dyn Iterator<Item = Vec3>| {
            let (sum, k) = ps.fold((Vec3::ZERO, 0), |(s, k), p| (s + p, k + 1));
            sum / k as f32
        };
        let end = r.env.particles();
        // the ball (object 1) ends on the rope's top near its middle
        let ball = centre(&mut end[n..].iter().map(|p| Vec3::from(*p)));
        assert!((ball.z - ROPE.z).abs() < 0.06 && ball.y > ROPE.y + ROPE_HALF.y, "ball centre {ball}");
        assert!((ball.x - ROPE.x).abs() < 0.1, "ball centre {ball}");
        // the rope's last 7 cm at +x ends on top of the ball, not beside it: a lift that keeps the
        // end pointing +x leaves it 0.19 +x of the ball's centre
        let tip = centre(
            &mut r.start[..n].iter().zip(&end[..n]).filter(|(s, _)| s[0] > 0.78).map(|(_, p)| Vec3::from(*p)),
        );
        assert!(tip.x < ball.x + 0.5 * BALL_RADIUS && tip.y > ball.y + 0.05, "rope end {tip}, ball {ball}");
        assert!(r.ni > BAR, "normalized improvement {:.3}", r.ni);
    }

    /// Normalized improvement a demonstration must reach in the reduced test scene.
    const BAR: f64 = 0.65;
}
