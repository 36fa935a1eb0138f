//! Which hands each DexDeform task uses, at what scale and where they start (the `SIMULATOR` and
//! `MANIPULATORS` sections of `mpm/assets/env_cfgs/*.yml` in the original).

// Joint angles are copied verbatim from the yml files (more digits than f32 holds).
#![allow(clippy::excessive_precision)]

use glam::{Quat, Vec3};

use super::model::{Side, DEFAULT_INITIAL_QPOS, NUM_JOINTS};
use super::HandError;
use crate::geom::Pose;

use core::f32::consts::PI;

/// One hand's initial configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HandSetup {
    /// Which hand (in dual-hand tasks `hand_idx` 0 is the left hand, 1 the right).
    pub side: Side,
    /// `init_pos`: the wrist body's position (simulation units).
    pub init_pos: [f32; 3],
    /// `init_rot`: static-frame x-y-z Euler angles (radians; transforms3d's default `sxyz`).
    pub init_rot: [f32; 3],
    /// `init_qpos`: joint angles (radians, [`super::JOINT_NAMES`] order).
    pub init_qpos: [f32; NUM_JOINTS],
}

impl HandSetup {
    /// The initial base pose: `R = Rz(γ) Ry(β) Rx(α)` for `init_rot = (α, β, γ)`.
    pub fn base_pose(&self) -> Pose {
        let [a, b, c] = self.init_rot;
        let r = Quat::from_rotation_z(c) * Quat::from_rotation_y(b) * Quat::from_rotation_x(a);
        Pose::new(Vec3::from(self.init_pos), r.normalize())
    }
}

/// A task's hand configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HandTask {
    /// Task name as the CLI spells it.
    pub name: &'static str,
    /// `scale`: lengths of the hand model multiplied by it.
    pub scale: f32,
    /// `fixed_base`: the base does not move and actions are 20-D per hand (Flip).
    pub fixed_base: bool,
    /// `hand_friction`: Coulomb coefficient of the hand colliders.
    pub hand_friction: f32,
    /// The hands in action order (left before right).
    pub hands: &'static [HandSetup],
}

const ZERO_QPOS: [f32; NUM_JOINTS] = [0.0; NUM_JOINTS];

const BUN_RIGHT_QPOS: [f32; NUM_JOINTS] = [
    0.2,
    -0.2,
    0.2617542841421349,
    0.83880515005365824,
    0.3,
    0.1948,
    0.21258463053436208,
    0.10604584785514,
    0.3657113285761675,
    0.33434711186408567,
    -0.0614268037875808,
    -0.010418013110735702,
    0.1854599876476405,
    0.005664391730251587,
    -0.0001299600476583228,
    0.1516427879119035,
    0.29273692791801315,
    0.34361568585922564,
    0.19359263235167584,
    0.80472,
    0.949,
    0.10948207068069227,
    -0.0105,
    -0.0,
];

const DUMPLING_RIGHT_QPOS: [f32; NUM_JOINTS] = [
    -0.0635513381697532,
    -0.65,
    0.07595238814420188,
    0.27362140359510223,
    0.5433320680944523,
    0.42101695224639024,
    0.1458968624744204,
    0.34438691673783023,
    0.5988889059436081,
    0.4224534142578617,
    -0.14923823415216547,
    0.4039323766428185,
    0.5560819024704429,
    0.3989993457460061,
    -2.8252638757156296e-07,
    -0.13838177692230297,
    0.3780771152420202,
    0.6223429446778104,
    0.39481753526750685,
    0.9782132767883355,
    0.656993690861115,
    0.2089999258987363,
    -0.07157630743113352,
    0.24202605518437664,
];

const fn setup(
    side: Side,
    init_pos: [f32; 3],
    init_rot: [f32; 3],
    init_qpos: [f32; NUM_JOINTS],
) -> HandSetup {
    HandSetup { side, init_pos, init_rot, init_qpos }
}

/// The six tasks (values from the original's yml files).
pub const TASKS: [HandTask; 6] = [
    HandTask {
        name: "folding",
        scale: 2.5,
        fixed_base: false,
        hand_friction: 0.9,
        hands: &[setup(Side::Right, [0.5, 0.2, 0.3], [0.0, 0.0, 0.0], DEFAULT_INITIAL_QPOS)],
    },
    HandTask {
        name: "wrap",
        scale: 2.0,
        fixed_base: false,
        hand_friction: 0.9,
        hands: &[setup(Side::Right, [0.5, 0.30, 0.0], [0.0, 0.0, 0.0], DEFAULT_INITIAL_QPOS)],
    },
    HandTask {
        name: "flip",
        scale: 2.5,
        fixed_base: true,
        hand_friction: 0.5,
        hands: &[setup(Side::Right, [0.5, 0.30, 0.3], [0.0, 0.0, PI], DEFAULT_INITIAL_QPOS)],
    },
    HandTask {
        name: "bun",
        scale: 2.5,
        fixed_base: false,
        hand_friction: 0.9,
        hands: &[
            setup(Side::Left, [0.57, 0.1, 1.20], [-PI / 9.0, PI, PI], ZERO_QPOS),
            setup(Side::Right, [0.67, -0.20, 0.17], [-PI / 4.0, 0.0, PI / 2.0], BUN_RIGHT_QPOS),
        ],
    },
    HandTask {
        name: "rope",
        scale: 2.0,
        fixed_base: false,
        hand_friction: 0.9,
        hands: &[
            setup(Side::Left, [0.35, 0.35, 0.9], [PI / 9.0, PI, 0.0], DEFAULT_INITIAL_QPOS),
            setup(Side::Right, [0.7, 0.35, 0.1], [PI / 9.0, 0.0, 0.0], DEFAULT_INITIAL_QPOS),
        ],
    },
    HandTask {
        name: "dumpling",
        scale: 2.5,
        fixed_base: false,
        hand_friction: 0.9,
        hands: &[
            setup(Side::Left, [0.5, 0.1, 1.2], [-PI / 9.0, PI, PI], ZERO_QPOS),
            setup(Side::Right, [0.5, 0.05, 0.0], [0.0, 0.0, 0.0], DUMPLING_RIGHT_QPOS),
        ],
    },
];

impl HandTask {
    /// The task called `name` (case-insensitive; `folding-front` etc. map to `folding`).
    pub fn by_name(name: &str) -> Result<&'static HandTask, HandError> {
        let lower = name.to_ascii_lowercase();
        let base = lower.split(['-', '_']).next().unwrap_or("");
        TASKS.iter().find(|t| t.name == base).ok_or_else(|| HandError::UnknownTask(name.into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_table() {
        assert_eq!(HandTask::by_name("Folding-front").unwrap().scale, 2.5);
        assert!(HandTask::by_name("flip").unwrap().fixed_base);
        assert!(HandTask::by_name("pizza").is_err());
        for t in &TASKS {
            assert!(!t.hands.is_empty() && t.hands.len() <= 2);
            if t.hands.len() == 2 {
                assert_eq!((t.hands[0].side, t.hands[1].side), (Side::Left, Side::Right));
            }
        }
        // flip's hand is turned by π about z
        let r = HandTask::by_name("flip").unwrap().hands[0].base_pose().rotation * Vec3::X;
        assert!((r + Vec3::X).length() < 1e-6);
    }

    #[test]
    fn agrees_with_the_task_specs() {
        for t in &TASKS {
            let spec = crate::task::TaskKind::from_name(t.name).unwrap().spec();
            assert_eq!(spec.hand_scale, t.scale, "{}", t.name);
            assert_eq!(spec.fixed_base, t.fixed_base, "{}", t.name);
            assert_eq!(spec.hand_friction, t.hand_friction, "{}", t.name);
            assert_eq!(spec.hand_count(), t.hands.len(), "{}", t.name);
            let rig = crate::hand::Rig::for_task(t, crate::hand::CapsuleConvention::Original);
            assert_eq!(spec.action_dim(), rig.action_dim(), "{}", t.name);
        }
    }
}
