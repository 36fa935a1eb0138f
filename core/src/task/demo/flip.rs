//! Flip (fixed-base right hand, palm up, 20-D actions): the hand catches the falling wrapper on its
//! flat palm and fingers, winds the wrist back (extension), then flicks wrist and fingers up at full
//! joint speed. The fingertips throw the wrapper's far half into the air; it turns over its near edge
//! (the edge toward the wrist) and lands upside down on the palm, bent where it hits the hand.
//! Only joint targets act: the waypoints repeat the fixed base pose, which the controller's 20-D
//! fixed-base action drops.

use alloc::string::ToString;
use alloc::vec::Vec;
use glam::Vec3;

use super::{lowest_along, Script, Waypoint};
use crate::hand::model::joint_index;
use crate::hand::{
    kinematics, CapsuleConvention, ControlParams, HandModel, HandState, HandTask, Side, NUM_JOINTS,
};
use crate::rng::Pcg32;
use crate::task::spec::TaskKind;

/// The four fingers' name prefixes (thumb excluded).
const FINGERS: [&str; 4] = ["FF", "MF", "RF", "LF"];
/// Wrist flexion (WRJ0, radians) of the posture the hand rests in after the flick.
const REST_WRIST: f32 = 0.1;

fn set(q: &mut [f32; NUM_JOINTS], name: &str, v: f32) {
    if let Some(j) = joint_index(name) {
        q[j] = v;
    }
}

/// Flat hand: fingers straight but for `flex` at the knuckles (J2), wrist flexion `wrist`, the thumb
/// tucked toward the palm (THJ0 −0.6) so it does not stand above the palm.
fn posture(flex: f32, wrist: f32) -> [f32; NUM_JOINTS] {
    let mut q = [0.0f32; NUM_JOINTS];
    set(&mut q, "robot0:THJ0", -0.6);
    set(&mut q, "robot0:WRJ0", wrist);
    for f in FINGERS {
        set(&mut q, &alloc::format!("robot0:{f}J2"), flex);
    }
    q
}

/// Steps the slowest joint needs from `a` to `b` at the velocity limit (0.0264 rad a step).
fn full_speed_steps(a: &[f32; NUM_JOINTS], b: &[f32; NUM_JOINTS]) -> f32 {
    let c = ControlParams::default();
    let per_step = c.joint_step * c.substeps as f32;
    a.iter().zip(b).map(|(x, y)| (x - y).abs() / per_step).fold(0.0, f32::max)
}

/// The Flip demonstrator. Random per index: knuckle flexion while catching, wind-up angle, flick
/// targets of wrist and fingers, when the flick starts.
pub(super) fn script(initial: &[HandState], rng: &mut Pcg32) -> Option<Script> {
    let start = initial.first()?;
    let catch_flex = rng.range_f32(0.05, 0.15);
    let wind_up = rng.range_f32(-0.42, -0.35);
    let flick_wrist = rng.range_f32(0.19, 0.25);
    let flick_flex = rng.range_f32(0.9, 1.1);
    let flick_at = rng.range_f32(75.0, 85.0);
    let wp = |step: f32, q: [f32; NUM_JOINTS]| Waypoint {
        step: step as usize,
        position: start.base.position,
        rotation: start.base.rotation,
        qpos: q,
    };
    let catch = posture(catch_flex, 0.0);
    let wind = posture(catch_flex, wind_up);
    let flick = posture(flick_flex, flick_wrist);
    let rest = posture(catch_flex, REST_WRIST);
    // Catch (the wrapper lands after ~21 steps), settle, wind back, flick at full speed, hold while
    // the wrapper is in the air, then lower the fingers under it.
    let s_wind = flick_at - full_speed_steps(&catch, &wind) / 0.8;
    let s_flick = flick_at + full_speed_steps(&wind, &flick);
    let hands = alloc::vec![alloc::vec![
        wp(20.0, catch),
        wp(s_wind, catch),
        wp(flick_at, wind),
        wp(s_flick, flick),
        wp(s_flick + 30.0, flick),
        wp(s_flick + 90.0, rest),
        wp(s_flick + 190.0, rest),
    ]];
    let parameters = serde_json::json!({
        "catch_flexion": catch_flex, "wind_up": wind_up, "flick_wrist": flick_wrist,
        "flick_flexion": flick_flex, "flick_step": flick_at,
    });
    Some(Script { task: TaskKind::Flip, variant: "default".to_string(), hands, parameters })
}

/// The shape Flip intends: the wrapper turned over (π about the x axis) about its near edge, the line
/// `z = z̄ − r` toward the wrist (z̄ its centre, r its radius in z), so that its far half lands where
/// the near half was and the whole lies upside down on the palm, its mid-plane at the top of the palm
/// box (FK of the task's fixed base in the resting posture, nominal knuckle flexion 0.1) plus half its
/// thickness. Rigid: the bend the landing gives it is left out. A flat disc and its turned-over copy
/// are the same point set, so the score sees where the wrapper lands, not that it turned; the test
/// checks the turn (z order of the particles reversed).
pub fn goal(initial: &[[f32; 3]]) -> Vec<[f32; 3]> {
    if initial.is_empty() {
        return Vec::new();
    }
    let n = initial.len() as f32;
    let c = initial.iter().fold(Vec3::ZERO, |s, p| s + Vec3::from(*p)) / n;
    let z_near = initial.iter().map(|p| p[2]).fold(f32::INFINITY, f32::min);
    let (y_lo, y_hi) =
        initial.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), p| (a.min(p[1]), b.max(p[1])));
    let land = palm_top() + 0.5 * (y_hi - y_lo);
    initial.iter().map(|p| [p[0], land - (p[1] - c.y), 2.0 * z_near - p[2]]).collect()
}

/// Height of the top of the palm box (palm0) of Flip's hand in the resting posture.
fn palm_top() -> f32 {
    let spec = TaskKind::Flip.spec();
    let model = HandModel::new(Side::Right, spec.hand_scale, CapsuleConvention::Original);
    let base = HandTask::by_name("flip").map_or(crate::geom::Pose::IDENTITY, |t| t.hands[0].base_pose());
    let fk = kinematics::forward(&model, &base, &posture(0.1, REST_WRIST));
    -lowest_along(&model.shapes()[1], &fk.colliders[1], -Vec3::Y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::demo::testing::run_demo;

    #[test]
    fn a_flip_demo_turns_the_wrapper_over_onto_the_palm_and_indices_differ() {
        let r = run_demo(TaskKind::Flip, "default", 800, |e, act| {
            assert_eq!(act.len(), 20);
            assert_eq!(e.hands()[0].base, start_base(), "the base stays fixed");
        });
        // turned over: z order reversed (the far edge is now nearest the wrist)
        let corr = correlation(r.start.iter().map(|p| p[2]), r.env.particles().iter().map(|p| p[2]));
        assert!(corr < -0.8, "z correlation of initial and final particles {corr:.3}");
        assert!(r.ni > 0.6, "normalized improvement {:.3}", r.ni);
    }

    fn start_base() -> crate::geom::Pose {
        HandTask::by_name("flip").unwrap().hands[0].base_pose()
    }

    fn correlation(a: impl Iterator<Item = f32>, b: impl Iterator<Item = f32>) -> f32 {
        let (a, b): (Vec<f32>, Vec<f32>) = (a.collect(), b.collect());
        let n = a.len() as f32;
        let (ma, mb) = (a.iter().sum::<f32>() / n, b.iter().sum::<f32>() / n);
        let cov: f32 = a.iter().zip(&b).map(|(x, y)| (x - ma) * (y - mb)).sum();
        let va: f32 = a.iter().map(|x| (x - ma) * (x - ma)).sum();
        let vb: f32 = b.iter().map(|y| (y - mb) * (y - mb)).sum();
        cov / libm::sqrtf(va * vb)
    }
}
