//! Teleoperation without the paper's Leap Motion: keyboard, mouse and gamepad state → base motion and
//! grasp synergies → one free hand's 26-D action. Pure functions over small input structs, so the
//! browser front end can call them once per animation frame.
//!
//! Axes (the simulator's world frame, y up): translation x (D/A, left stick x, mouse drag x), y (E/Q,
//! triggers, mouse wheel), z (W/S, left stick y, mouse drag y); rotation about x (↑/↓, right stick y,
//! right-drag y), y (←/→, right stick x, right-drag x), z (Z/C, bumpers).
//!
//! Synergies are postures the fingers move toward: `closure` (open 0 ↔ fist 1; latched by the close /
//! open controls), and `pinch`, `spread`, `opposition`, which rise toward 1 while their control is held
//! and fall back toward 0 when released. The joint part of the action drives the joints toward the
//! synergy posture at the velocity mode's rate limit.

use glam::Vec3;

use super::control::ControlParams;
use super::model::{HandModel, JOINT_ACTUATOR, NUM_ACTUATORS, NUM_JOINTS};

/// Keys held this frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct KeyboardState {
    /// W: +z.
    pub w: bool,
    /// S: −z.
    pub s: bool,
    /// A: −x.
    pub a: bool,
    /// D: +x.
    pub d: bool,
    /// E: +y (up).
    pub e: bool,
    /// Q: −y (down).
    pub q: bool,
    /// ↑: +rotation about x.
    pub up: bool,
    /// ↓: −rotation about x.
    pub down: bool,
    /// ←: +rotation about y.
    pub left: bool,
    /// →: −rotation about y.
    pub right: bool,
    /// Z: +rotation about z.
    pub z: bool,
    /// C: −rotation about z.
    pub c: bool,
    /// F: close the hand.
    pub f: bool,
    /// R: open the hand.
    pub r: bool,
    /// Space: pinch (thumb to index).
    pub space: bool,
    /// G: spread the fingers.
    pub g: bool,
    /// T: thumb opposition.
    pub t: bool,
}

/// Mouse movement since the last frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MouseState {
    /// Horizontal movement (pixels, right positive).
    pub dx: f32,
    /// Vertical movement (pixels, down positive).
    pub dy: f32,
    /// Wheel movement (lines, away from the user positive).
    pub wheel: f32,
    /// Left button held: drag translates.
    pub left_button: bool,
    /// Right button held: drag rotates.
    pub right_button: bool,
}

/// A standard-layout gamepad (the browser Gamepad API's "standard" mapping).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GamepadState {
    /// Left stick (x right, y down), each in [−1, 1].
    pub left_stick: [f32; 2],
    /// Right stick (x right, y down).
    pub right_stick: [f32; 2],
    /// Left trigger in [0, 1]: down.
    pub left_trigger: f32,
    /// Right trigger in [0, 1]: up.
    pub right_trigger: f32,
    /// Left bumper: +rotation about z.
    pub left_bumper: bool,
    /// Right bumper: −rotation about z.
    pub right_bumper: bool,
    /// A (bottom face button): close.
    pub a: bool,
    /// B (right): open.
    pub b: bool,
    /// X (left): pinch.
    pub x: bool,
    /// Y (top): spread.
    pub y: bool,
    /// D-pad up: thumb opposition.
    pub dpad_up: bool,
}

/// Tunables of the input mapping (our choices; the paper gives none for these devices).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TeleopParams {
    /// Pixels of mouse drag for a full-scale (1.0) command. Default 20.
    pub mouse_pixels: f32,
    /// Stick values below this are treated as 0. Default 0.1.
    pub dead_zone: f32,
    /// Synergy change per second while a control is held (0 → 1 in 1/rate s). Default 2.
    pub synergy_rate: f32,
    /// Fraction of the gap to the target posture commanded per environment step, before the rate
    /// limit. Default 1 (full speed until the target is within one step).
    pub gain: f32,
}

impl Default for TeleopParams {
    fn default() -> Self {
        Self { mouse_pixels: 20.0, dead_zone: 0.1, synergy_rate: 2.0, gain: 1.0 }
    }
}

/// Base motion commands and held synergy controls, combined from all devices.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TeleopInput {
    /// Translation command per axis in [−1, 1].
    pub translate: Vec3,
    /// Rotation command per world axis in [−1, 1].
    pub rotate: Vec3,
    /// Close held.
    pub close: bool,
    /// Open held.
    pub open: bool,
    /// Pinch held.
    pub pinch: bool,
    /// Spread held.
    pub spread: bool,
    /// Opposition held.
    pub opposition: bool,
}

fn key(pos: bool, neg: bool) -> f32 {
    f32::from(u8::from(pos)) - f32::from(u8::from(neg))
}

fn dead(v: f32, dz: f32) -> f32 {
    if v.abs() < dz {
        0.0
    } else {
        v.clamp(-1.0, 1.0)
    }
}

impl TeleopInput {
    /// Combine the devices (commands add up, then clamp to [−1, 1]).
    pub fn from_devices(
        kb: &KeyboardState,
        mouse: &MouseState,
        pad: &GamepadState,
        p: &TeleopParams,
    ) -> Self {
        let mut translate = Vec3::new(key(kb.d, kb.a), key(kb.e, kb.q), key(kb.w, kb.s));
        let mut rotate = Vec3::new(key(kb.up, kb.down), key(kb.left, kb.right), key(kb.z, kb.c));
        let (mx, my) = (mouse.dx / p.mouse_pixels, mouse.dy / p.mouse_pixels);
        if mouse.left_button {
            translate += Vec3::new(mx, 0.0, -my);
        }
        if mouse.right_button {
            rotate += Vec3::new(-my, -mx, 0.0);
        }
        translate.y += mouse.wheel;
        translate += Vec3::new(
            dead(pad.left_stick[0], p.dead_zone),
            pad.right_trigger - pad.left_trigger,
            -dead(pad.left_stick[1], p.dead_zone),
        );
        rotate += Vec3::new(
            -dead(pad.right_stick[1], p.dead_zone),
            -dead(pad.right_stick[0], p.dead_zone),
            key(pad.left_bumper, pad.right_bumper),
        );
        Self {
            translate: translate.clamp(Vec3::splat(-1.0), Vec3::ONE),
            rotate: rotate.clamp(Vec3::splat(-1.0), Vec3::ONE),
            close: kb.f || pad.a,
            open: kb.r || pad.b,
            pinch: kb.space || pad.x,
            spread: kb.g || pad.y,
            opposition: kb.t || pad.dpad_up,
        }
    }
}

/// The synergy activations, each in [0, 1].
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Synergies {
    /// Open hand 0 … fist 1.
    pub closure: f32,
    /// Thumb-to-index pinch.
    pub pinch: f32,
    /// Finger abduction.
    pub spread: f32,
    /// Thumb rotated across the palm.
    pub opposition: f32,
}

impl Synergies {
    /// Advance by `dt` seconds of `input`.
    pub fn update(self, input: &TeleopInput, dt: f32, p: &TeleopParams) -> Self {
        let r = p.synergy_rate * dt;
        let toward = |v: f32, held: bool| if held { (v + r).min(1.0) } else { (v - r).max(0.0) };
        let closure = (self.closure + r * key(input.close, input.open)).clamp(0.0, 1.0);
        Self {
            closure,
            pinch: toward(self.pinch, input.pinch),
            spread: toward(self.spread, input.spread),
            opposition: toward(self.opposition, input.opposition),
        }
    }
}

// Synergy postures as joint deltas (radians) from the open hand, [`JOINT_NAMES`] order.
// Closure curls every finger and the thumb; pinch flexes index and thumb toward each other; spread
// abducts index (+) and ring/little (−) (the MJCF mirrors the axes, so one table serves both hands);
// opposition swings the thumb across the palm. Our choice of postures (sized to the joint ranges).
const CLOSE: [f32; NUM_JOINTS] = [
    0.0, 0.0, 0.0, 1.4, 1.2, 1.2, 0.0, 1.4, 1.2, 1.2, 0.0, 1.4, 1.2, 1.2, 0.3, 0.0, 1.4, 1.2, 1.2, 0.4, 1.0,
    0.0, 0.3, -0.8,
];
const PINCH: [f32; NUM_JOINTS] = [
    0.0, 0.0, 0.0, 0.9, 0.5, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.9, 1.1,
    0.1, 0.3, -0.3,
];
const SPREAD: [f32; NUM_JOINTS] = [
    0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.3, 0.0, 0.0, 0.0, 0.0, -0.3, 0.0, 0.0, 0.0, 0.0,
    0.0, 0.0, 0.0, 0.0,
];
const OPPOSE: [f32; NUM_JOINTS] = [
    0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 1.0, 0.6,
    0.0, 0.0, 0.0,
];

/// Target joint angles of `syn` starting from the open hand `open` (e.g. the task's initial qpos with
/// fingers straightened), clipped to the model's limits.
pub fn synergy_posture(model: &HandModel, open: &[f32; NUM_JOINTS], syn: &Synergies) -> [f32; NUM_JOINTS] {
    let mut q = core::array::from_fn(|j| {
        open[j]
            + syn.closure * CLOSE[j]
            + syn.pinch * PINCH[j]
            + syn.spread * SPREAD[j]
            + syn.opposition * OPPOSE[j]
    });
    model.clip(&mut q);
    q
}

/// The 26-D action (20 actuators, 3 translation, 3 rotation) that moves joints `q` toward `target` at
/// the velocity limit of `control` and the base as `input` commands.
pub fn action(
    target: &[f32; NUM_JOINTS],
    q: &[f32; NUM_JOINTS],
    input: &TeleopInput,
    p: &TeleopParams,
    control: &ControlParams,
) -> [f32; NUM_ACTUATORS + 6] {
    let per_step = control.joint_step * control.substeps as f32;
    let mut a = [0.0f32; NUM_ACTUATORS + 6];
    let mut count = [0u8; NUM_ACTUATORS];
    for j in 0..NUM_JOINTS {
        a[JOINT_ACTUATOR[j]] += p.gain * (target[j] - q[j]) / per_step;
        count[JOINT_ACTUATOR[j]] += 1;
    }
    for i in 0..NUM_ACTUATORS {
        a[i] = (a[i] / f32::from(count[i])).clamp(-1.0, 1.0);
    }
    a[20..23].copy_from_slice(&input.translate.to_array());
    a[23..26].copy_from_slice(&input.rotate.to_array());
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Pose;
    use crate::hand::kinematics::{forward, keypoints};
    use crate::hand::model::{CapsuleConvention, Side};
    use crate::hand::{HandState, Rig};

    fn drive(model: &HandModel, syn: Synergies, steps: usize) -> [f32; NUM_JOINTS] {
        let rig = Rig {
            hands: alloc::vec![crate::hand::control::RigHand { model: model.clone(), fixed_base: false }],
            params: ControlParams::default(),
        };
        let open = [0.0f32; NUM_JOINTS];
        let target = synergy_posture(model, &open, &syn);
        let mut s = alloc::vec![HandState { base: Pose::IDENTITY, qpos: open }];
        for _ in 0..steps {
            let a =
                action(&target, &s[0].qpos, &TeleopInput::default(), &TeleopParams::default(), &rig.params);
            s = rig.step(&s, &a).unwrap();
        }
        s[0].qpos
    }

    fn tip_distance(model: &HandModel, q: &[f32; NUM_JOINTS], a: usize, b: usize) -> f32 {
        let k = keypoints(model, &forward(model, &Pose::IDENTITY, q));
        k[a].distance(k[b])
    }

    #[test]
    fn synergies_do_what_they_say() {
        for side in [Side::Right, Side::Left] {
            let m = HandModel::new(side, 1.0, CapsuleConvention::Original);
            let open = drive(&m, Synergies::default(), 1);
            let fist = drive(&m, Synergies { closure: 1.0, ..Default::default() }, 80);
            let pinch = drive(&m, Synergies { pinch: 1.0, ..Default::default() }, 80);
            let spread = drive(&m, Synergies { spread: 1.0, ..Default::default() }, 80);
            let oppose = drive(&m, Synergies { opposition: 1.0, ..Default::default() }, 80);
            // closing brings the middle fingertip (12) toward the wrist (0)
            assert!(tip_distance(&m, &fist, 12, 0) < 0.6 * tip_distance(&m, &open, 12, 0));
            // pinching brings thumb tip (4) and index tip (8) together
            assert!(tip_distance(&m, &pinch, 4, 8) < 0.5 * tip_distance(&m, &open, 4, 8), "{side:?}");
            // opposition swings the thumb tip (4) toward the little finger's tip (20)
            assert!(tip_distance(&m, &oppose, 4, 20) < 0.8 * tip_distance(&m, &open, 4, 20), "{side:?}");
            // spreading separates index (8) and little (20) tips
            assert!(tip_distance(&m, &spread, 8, 20) > 1.2 * tip_distance(&m, &open, 8, 20), "{side:?}");
        }
    }

    #[test]
    fn devices_map_to_base_commands() {
        let p = TeleopParams::default();
        let kb = KeyboardState { w: true, a: true, up: true, f: true, ..Default::default() };
        let mouse = MouseState { dx: 10.0, left_button: true, ..Default::default() };
        let pad = GamepadState { right_trigger: 0.5, left_stick: [0.05, 0.0], ..Default::default() };
        let i = TeleopInput::from_devices(&kb, &mouse, &pad, &p);
        assert_eq!(i.translate, Vec3::new(-0.5, 0.5, 1.0));
        assert_eq!(i.rotate, Vec3::new(1.0, 0.0, 0.0));
        assert!(i.close && !i.open);
        let s = Synergies::default().update(&i, 0.25, &p);
        assert_eq!(s.closure, 0.5);
        let a = action(&[0.0; NUM_JOINTS], &[0.0; NUM_JOINTS], &i, &p, &ControlParams::default());
        assert_eq!(&a[20..26], &[-0.5, 0.5, 1.0, 1.0, 0.0, 0.0]);
    }
}
