//! The Shadow Dexterous Hand as DexDeform ships it (`mpm/assets/robots/shadow/{right,left}_hand/robot.xml`,
//! OpenAI/gym-robotics MJCF): 24 hinge joints, 20 actuators, 19 collision primitives, as Rust tables.
//!
//! Lengths in the tables are the MJCF's metres; [`HandModel::new`] multiplies every position and size by the
//! task scale (2.5 or 2, docs/reference.md "Hand"), as the original's `mujoco_parser.prepare(scale=…)` does.
//! Joint positions in the MJCF are all zero, so scaling them is moot.
//!
//! Capsule length convention: by default we follow the original ([`CapsuleConvention::Original`]): the MJCF
//! capsule *half*-length is used as the *full* segment length (the original's SDF clamps the axis
//! coordinate to `[-h/2, h/2]` with `h` = MJCF half-length), so our [`Shape::Capsule`] gets
//! `half_length = mjcf_half_length / 2`. [`CapsuleConvention::Mujoco`] keeps MuJoCo's meaning.

// The MJCF's and the original's rounded angles (1.571, 3.1416, …) are kept verbatim for fidelity.
#![allow(clippy::approx_constant, clippy::excessive_precision)]

use glam::{Quat, Vec3};

use crate::geom::{Pose, Shape};

/// Joints per hand.
pub const NUM_JOINTS: usize = 24;
/// Actuators per hand (the distal J1/J0 pairs of FF, MF, RF and LF share one).
pub const NUM_ACTUATORS: usize = 20;
/// Collision primitives per hand (16 capsules + 3 boxes).
pub const NUM_COLLIDERS: usize = 19;
/// Keypoints per hand in the MediaPipe / Leap layout (wrist + 4 per finger).
pub const NUM_KEYPOINTS: usize = 21;

/// Which hand.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Side {
    /// The right hand (`right_hand/robot.xml`).
    Right,
    /// The left hand (`left_hand/robot.xml`), a mirror image of the right one.
    Left,
}

impl Side {
    /// `"right"` or `"left"`.
    pub fn name(self) -> &'static str {
        match self {
            Side::Right => "right",
            Side::Left => "left",
        }
    }
}

/// How an MJCF capsule's `size="radius half_length"` becomes a [`Shape::Capsule`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum CapsuleConvention {
    /// As DexDeform's simulator does (default, for fidelity): the MJCF half-length is the full segment
    /// length, so capsules are shorter than MuJoCo's.
    #[default]
    Original,
    /// As MuJoCo does: the MJCF half-length is half the segment length.
    Mujoco,
}

/// MJCF joint names in the original's `JOINTS` order (`mpm/robots/interface.py`); every per-joint array
/// in this module uses this order.
pub const JOINT_NAMES: [&str; NUM_JOINTS] = [
    "robot0:WRJ1",
    "robot0:WRJ0",
    "robot0:FFJ3",
    "robot0:FFJ2",
    "robot0:FFJ1",
    "robot0:FFJ0",
    "robot0:MFJ3",
    "robot0:MFJ2",
    "robot0:MFJ1",
    "robot0:MFJ0",
    "robot0:RFJ3",
    "robot0:RFJ2",
    "robot0:RFJ1",
    "robot0:RFJ0",
    "robot0:LFJ4",
    "robot0:LFJ3",
    "robot0:LFJ2",
    "robot0:LFJ1",
    "robot0:LFJ0",
    "robot0:THJ4",
    "robot0:THJ3",
    "robot0:THJ2",
    "robot0:THJ1",
    "robot0:THJ0",
];

/// MJCF actuator names, in action order.
pub const ACTUATOR_NAMES: [&str; NUM_ACTUATORS] = [
    "robot0:A_WRJ1",
    "robot0:A_WRJ0",
    "robot0:A_FFJ3",
    "robot0:A_FFJ2",
    "robot0:A_FFJ1",
    "robot0:A_MFJ3",
    "robot0:A_MFJ2",
    "robot0:A_MFJ1",
    "robot0:A_RFJ3",
    "robot0:A_RFJ2",
    "robot0:A_RFJ1",
    "robot0:A_LFJ4",
    "robot0:A_LFJ3",
    "robot0:A_LFJ2",
    "robot0:A_LFJ1",
    "robot0:A_THJ4",
    "robot0:A_THJ3",
    "robot0:A_THJ2",
    "robot0:A_THJ1",
    "robot0:A_THJ0",
];

/// The actuator that drives each joint (`get_actuator_mapping` in the original): J1 and J0 of FF, MF, RF
/// and LF share one.
pub const JOINT_ACTUATOR: [usize; NUM_JOINTS] =
    [0, 1, 2, 3, 4, 4, 5, 6, 7, 7, 8, 9, 10, 10, 11, 12, 13, 14, 14, 15, 16, 17, 18, 19];

/// Actuator control ranges in radians (`ACTUATOR_CTRLRANGE` in the original's `interface.py`).
pub const ACTUATOR_CTRLRANGE: [[f32; 2]; NUM_ACTUATORS] = [
    [-0.4887, 0.1396],
    [-0.6981, 0.4887],
    [-0.3491, 0.3491],
    [0.0, 1.5708],
    [0.0, 3.1416],
    [-0.3491, 0.3491],
    [0.0, 1.5708],
    [0.0, 3.1416],
    [-0.3491, 0.3491],
    [0.0, 1.5708],
    [0.0, 3.1416],
    [0.0, 0.7854],
    [-0.3491, 0.3491],
    [0.0, 1.5708],
    [0.0, 3.1416],
    [-1.0472, 1.0472],
    [0.0, 1.2217],
    [-0.2094, 0.2094],
    [-0.5236, 0.5236],
    [-1.5708, 0.0],
];

/// The joint limits control clips to: each actuator's range divided by the number of joints it drives
/// (`JOINT_LIMITS` in the original), so a coupled J1 or J0 gets half of `[0, π]`.
pub fn joint_limits() -> [[f32; 2]; NUM_JOINTS] {
    let mut out = [[0.0; 2]; NUM_JOINTS];
    for j in 0..NUM_JOINTS {
        let a = JOINT_ACTUATOR[j];
        let n = JOINT_ACTUATOR.iter().filter(|&&b| b == a).count() as f32;
        out[j] = [ACTUATOR_CTRLRANGE[a][0] / n, ACTUATOR_CTRLRANGE[a][1] / n];
    }
    out
}

/// The original's `DEFAULT_INITIAL_QPOS` (radians, [`JOINT_NAMES`] order), the `init_qpos: default` of the
/// task configs.
pub const DEFAULT_INITIAL_QPOS: [f32; NUM_JOINTS] = [
    -0.16514339750464327,
    -0.31973286565062153,
    0.14340512546557435,
    0.32028208333591573,
    0.7126053607727917,
    0.6705281001412586,
    0.000246444303701037,
    0.3152655251085491,
    0.7659800313729842,
    0.7323156897425923,
    0.00038520700007378114,
    0.36743546201985233,
    0.7119514095008576,
    0.6699446327514138,
    0.0525442258033891,
    -0.13615534724474673,
    0.39872030433433003,
    0.7415570009679252,
    0.704096378652974,
    0.003673823825070126,
    0.5506291436028695,
    -0.014515151997119306,
    -0.0015229223564485414,
    -0.7894883021600622,
];

/// One hinge joint and the body it moves, in the MJCF's local terms (unscaled metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointSpec {
    /// MJCF joint name.
    pub name: &'static str,
    /// MJCF body the joint sits in.
    pub body: &'static str,
    /// Index of the joint whose frame this body hangs from; `None` for the base (the wrist body frame).
    pub parent: Option<usize>,
    /// Body `pos` relative to the parent joint's frame, metres (bodies without joints folded in).
    pub offset: [f32; 3],
    /// Body orientation relative to the parent as MJCF `axisangle` (x, y, z, angle in radians).
    pub offset_axisangle: [f32; 4],
    /// Hinge axis in the body frame (as written in the MJCF).
    pub axis: [f32; 3],
    /// MJCF `range` (radians); control uses [`joint_limits`] instead, as the original does.
    pub mjcf_range: [f32; 2],
}

/// The geometry of a collision primitive, unscaled MJCF `size`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GeomKind {
    /// MJCF `type="capsule" size="radius half_length"`.
    Capsule {
        /// Radius (m).
        radius: f32,
        /// MJCF half-length (m), interpreted per [`CapsuleConvention`].
        mjcf_half_length: f32,
    },
    /// MJCF `type="box" size="hx hy hz"` (half-sizes, m).
    Box {
        /// Half-sizes (m).
        half_size: [f32; 3],
    },
}

/// One collision geom (`class="robot0:DC_Hand"`), in the order the original builds its primitives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ColliderSpec {
    /// MJCF geom name.
    pub name: &'static str,
    /// Joint whose frame carries the geom (the joint of the geom's body).
    pub joint: usize,
    /// Geom `pos` in that frame (m).
    pub pos: [f32; 3],
    /// Geom `quat` (w, x, y, z) as written; normalised when the model is built.
    pub quat_wxyz: [f32; 4],
    /// Type and size.
    pub kind: GeomKind,
}

const NO_ROT: [f32; 4] = [1.0, 0.0, 0.0, 0.0];
const IDENT_AA: [f32; 4] = [0.0, 0.0, 1.0, 0.0];

const fn joint(
    name: &'static str,
    body: &'static str,
    parent: Option<usize>,
    offset: [f32; 3],
    offset_axisangle: [f32; 4],
    axis: [f32; 3],
    mjcf_range: [f32; 2],
) -> JointSpec {
    JointSpec { name, body, parent, offset, offset_axisangle, axis, mjcf_range }
}

const fn capsule(
    name: &'static str,
    joint: usize,
    pos: [f32; 3],
    q: [f32; 4],
    r: f32,
    h: f32,
) -> ColliderSpec {
    ColliderSpec {
        name,
        joint,
        pos,
        quat_wxyz: q,
        kind: GeomKind::Capsule { radius: r, mjcf_half_length: h },
    }
}

const fn cbox(name: &'static str, joint: usize, pos: [f32; 3], half_size: [f32; 3]) -> ColliderSpec {
    ColliderSpec { name, joint, pos, quat_wxyz: NO_ROT, kind: GeomKind::Box { half_size } }
}

/// The right hand's joints (`right_hand/robot.xml`). The base frame is the `robot0:wrist` body.
pub const RIGHT_JOINTS: [JointSpec; NUM_JOINTS] = [
    joint("robot0:WRJ1", "robot0:wrist", None, [0.0, 0.0, 0.0], IDENT_AA, [0.0, 1.0, 0.0], [-0.489, 0.14]),
    joint(
        "robot0:WRJ0",
        "robot0:palm",
        Some(0),
        [0.0, 0.0, 0.034],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [-0.698, 0.489],
    ),
    joint(
        "robot0:FFJ3",
        "robot0:ffknuckle",
        Some(1),
        [0.033, 0.0, 0.095],
        IDENT_AA,
        [0.0, 1.0, 0.0],
        [-0.349, 0.349],
    ),
    joint(
        "robot0:FFJ2",
        "robot0:ffproximal",
        Some(2),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:FFJ1",
        "robot0:ffmiddle",
        Some(3),
        [0.0, 0.0, 0.045],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:FFJ0",
        "robot0:ffdistal",
        Some(4),
        [0.0, 0.0, 0.025],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:MFJ3",
        "robot0:mfknuckle",
        Some(1),
        [0.011, 0.0, 0.099],
        IDENT_AA,
        [0.0, 1.0, 0.0],
        [-0.349, 0.349],
    ),
    joint(
        "robot0:MFJ2",
        "robot0:mfproximal",
        Some(6),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:MFJ1",
        "robot0:mfmiddle",
        Some(7),
        [0.0, 0.0, 0.045],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:MFJ0",
        "robot0:mfdistal",
        Some(8),
        [0.0, 0.0, 0.025],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:RFJ3",
        "robot0:rfknuckle",
        Some(1),
        [-0.011, 0.0, 0.095],
        IDENT_AA,
        [0.0, 1.0, 0.0],
        [-0.349, 0.349],
    ),
    joint(
        "robot0:RFJ2",
        "robot0:rfproximal",
        Some(10),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:RFJ1",
        "robot0:rfmiddle",
        Some(11),
        [0.0, 0.0, 0.045],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:RFJ0",
        "robot0:rfdistal",
        Some(12),
        [0.0, 0.0, 0.025],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:LFJ4",
        "robot0:lfmetacarpal",
        Some(1),
        [-0.017, 0.0, 0.044],
        IDENT_AA,
        [0.571, 0.0, 0.821],
        [0.0, 0.785],
    ),
    joint(
        "robot0:LFJ3",
        "robot0:lfknuckle",
        Some(14),
        [-0.017, 0.0, 0.044],
        IDENT_AA,
        [0.0, 1.0, 0.0],
        [-0.349, 0.349],
    ),
    joint(
        "robot0:LFJ2",
        "robot0:lfproximal",
        Some(15),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:LFJ1",
        "robot0:lfmiddle",
        Some(16),
        [0.0, 0.0, 0.045],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:LFJ0",
        "robot0:lfdistal",
        Some(17),
        [0.0, 0.0, 0.025],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:THJ4",
        "robot0:thbase",
        Some(1),
        [0.034, -0.009, 0.029],
        [0.0, 1.0, 0.0, 0.785],
        [0.0, 0.0, -1.0],
        [-1.047, 1.047],
    ),
    joint(
        "robot0:THJ3",
        "robot0:thproximal",
        Some(19),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.222],
    ),
    joint(
        "robot0:THJ2",
        "robot0:thhub",
        Some(20),
        [0.0, 0.0, 0.038],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [-0.209, 0.209],
    ),
    joint(
        "robot0:THJ1",
        "robot0:thmiddle",
        Some(21),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [0.0, 1.0, 0.0],
        [-0.524, 0.524],
    ),
    joint(
        "robot0:THJ0",
        "robot0:thdistal",
        Some(22),
        [0.0, 0.0, 0.032],
        IDENT_AA,
        [0.0, 1.0, 0.0],
        [-1.571, 0.0],
    ),
];

/// The left hand's joints (`left_hand/robot.xml`): the right hand mirrored in x.
pub const LEFT_JOINTS: [JointSpec; NUM_JOINTS] = [
    joint("robot0:WRJ1", "robot0:wrist", None, [0.0, 0.0, 0.0], IDENT_AA, [0.0, -1.0, 0.0], [-0.489, 0.14]),
    joint(
        "robot0:WRJ0",
        "robot0:palm",
        Some(0),
        [0.0, 0.0, 0.034],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [-0.698, 0.489],
    ),
    joint(
        "robot0:FFJ3",
        "robot0:ffknuckle",
        Some(1),
        [-0.033, 0.0, 0.095],
        IDENT_AA,
        [0.0, -1.0, 0.0],
        [-0.349, 0.349],
    ),
    joint(
        "robot0:FFJ2",
        "robot0:ffproximal",
        Some(2),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:FFJ1",
        "robot0:ffmiddle",
        Some(3),
        [0.0, 0.0, 0.045],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:FFJ0",
        "robot0:ffdistal",
        Some(4),
        [0.0, 0.0, 0.025],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:MFJ3",
        "robot0:mfknuckle",
        Some(1),
        [-0.011, 0.0, 0.099],
        IDENT_AA,
        [0.0, -1.0, 0.0],
        [-0.349, 0.349],
    ),
    joint(
        "robot0:MFJ2",
        "robot0:mfproximal",
        Some(6),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:MFJ1",
        "robot0:mfmiddle",
        Some(7),
        [0.0, 0.0, 0.045],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:MFJ0",
        "robot0:mfdistal",
        Some(8),
        [0.0, 0.0, 0.025],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:RFJ3",
        "robot0:rfknuckle",
        Some(1),
        [0.011, 0.0, 0.095],
        IDENT_AA,
        [0.0, -1.0, 0.0],
        [-0.349, 0.349],
    ),
    joint(
        "robot0:RFJ2",
        "robot0:rfproximal",
        Some(10),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:RFJ1",
        "robot0:rfmiddle",
        Some(11),
        [0.0, 0.0, 0.045],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:RFJ0",
        "robot0:rfdistal",
        Some(12),
        [0.0, 0.0, 0.025],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:LFJ4",
        "robot0:lfmetacarpal",
        Some(1),
        [0.017, 0.0, 0.044],
        IDENT_AA,
        [0.571, 0.0, -0.821],
        [0.0, 0.785],
    ),
    joint(
        "robot0:LFJ3",
        "robot0:lfknuckle",
        Some(14),
        [0.017, 0.0, 0.044],
        IDENT_AA,
        [0.0, -1.0, 0.0],
        [-0.349, 0.349],
    ),
    joint(
        "robot0:LFJ2",
        "robot0:lfproximal",
        Some(15),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:LFJ1",
        "robot0:lfmiddle",
        Some(16),
        [0.0, 0.0, 0.045],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:LFJ0",
        "robot0:lfdistal",
        Some(17),
        [0.0, 0.0, 0.025],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.571],
    ),
    joint(
        "robot0:THJ4",
        "robot0:thbase",
        Some(1),
        [-0.034, -0.009, 0.029],
        [0.0, -1.0, 0.0, 0.785],
        [0.0, 0.0, 1.0],
        [-1.047, 1.047],
    ),
    joint(
        "robot0:THJ3",
        "robot0:thproximal",
        Some(19),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [1.0, 0.0, 0.0],
        [0.0, 1.222],
    ),
    joint(
        "robot0:THJ2",
        "robot0:thhub",
        Some(20),
        [0.0, 0.0, 0.038],
        IDENT_AA,
        [-1.0, 0.0, 0.0],
        [-0.209, 0.209],
    ),
    joint(
        "robot0:THJ1",
        "robot0:thmiddle",
        Some(21),
        [0.0, 0.0, 0.0],
        IDENT_AA,
        [0.0, -1.0, 0.0],
        [-0.524, 0.524],
    ),
    joint(
        "robot0:THJ0",
        "robot0:thdistal",
        Some(22),
        [0.0, 0.0, 0.032],
        IDENT_AA,
        [0.0, -1.0, 0.0],
        [-1.571, 0.0],
    ),
];

const WRIST_Q: [f32; 4] = [0.707, 0.707, 0.0, 0.0];

/// The right hand's collision geoms in the original's primitive order (wrist, palm0, palm1, FF ×3, MF ×3,
/// RF ×3, LF metacarpal + ×3, TH ×3; `FINGER_GEOM_MAPPING` in `interface.py`).
pub const RIGHT_COLLIDERS: [ColliderSpec; NUM_COLLIDERS] = [
    capsule("robot0:C_wrist", 0, [0.0, 0.0, 0.0], WRIST_Q, 0.015, 0.01),
    cbox("robot0:C_palm0", 1, [0.011, 0.0, 0.038], [0.032, 0.0111, 0.049]),
    cbox("robot0:C_palm1", 1, [-0.032, 0.0, 0.014], [0.011, 0.0111, 0.025]),
    capsule("robot0:C_ffproximal", 3, [0.0, 0.0, 0.0225], NO_ROT, 0.01, 0.0225),
    capsule("robot0:C_ffmiddle", 4, [0.0, 0.0, 0.0125], NO_ROT, 0.00805, 0.0125),
    capsule("robot0:C_ffdistal", 5, [0.0, 0.0, 0.012], NO_ROT, 0.00705, 0.012),
    capsule("robot0:C_mfproximal", 7, [0.0, 0.0, 0.0225], NO_ROT, 0.01, 0.0225),
    capsule("robot0:C_mfmiddle", 8, [0.0, 0.0, 0.0125], NO_ROT, 0.00805, 0.0125),
    capsule("robot0:C_mfdistal", 9, [0.0, 0.0, 0.012], NO_ROT, 0.00705, 0.012),
    capsule("robot0:C_rfproximal", 11, [0.0, 0.0, 0.0225], NO_ROT, 0.01, 0.0225),
    capsule("robot0:C_rfmiddle", 12, [0.0, 0.0, 0.0125], NO_ROT, 0.00805, 0.0125),
    capsule("robot0:C_rfdistal", 13, [0.0, 0.0, 0.012], NO_ROT, 0.00705, 0.012),
    cbox("robot0:C_lfmetacarpal", 14, [-0.0165, 0.0, 0.01], [0.0095, 0.0111, 0.025]),
    capsule("robot0:C_lfproximal", 16, [0.0, 0.0, 0.0225], NO_ROT, 0.01, 0.0225),
    capsule("robot0:C_lfmiddle", 17, [0.0, 0.0, 0.0125], NO_ROT, 0.00805, 0.0125),
    capsule("robot0:C_lfdistal", 18, [0.0, 0.0, 0.012], NO_ROT, 0.00705, 0.012),
    capsule("robot0:C_thproximal", 20, [0.0, 0.0, 0.019], NO_ROT, 0.013, 0.019),
    capsule("robot0:C_thmiddle", 22, [0.0, 0.0, 0.016], NO_ROT, 0.011, 0.016),
    capsule("robot0:C_thdistal", 23, [0.0, 0.0, 0.013], NO_ROT, 0.00918, 0.013),
];

/// The left hand's collision geoms (same order; palm and metacarpal boxes mirrored in x).
pub const LEFT_COLLIDERS: [ColliderSpec; NUM_COLLIDERS] = [
    capsule("robot0:C_wrist", 0, [0.0, 0.0, 0.0], WRIST_Q, 0.015, 0.01),
    cbox("robot0:C_palm0", 1, [-0.011, 0.0, 0.038], [0.032, 0.0111, 0.049]),
    cbox("robot0:C_palm1", 1, [0.032, 0.0, 0.014], [0.011, 0.0111, 0.025]),
    capsule("robot0:C_ffproximal", 3, [0.0, 0.0, 0.0225], NO_ROT, 0.01, 0.0225),
    capsule("robot0:C_ffmiddle", 4, [0.0, 0.0, 0.0125], NO_ROT, 0.00805, 0.0125),
    capsule("robot0:C_ffdistal", 5, [0.0, 0.0, 0.012], NO_ROT, 0.00705, 0.012),
    capsule("robot0:C_mfproximal", 7, [0.0, 0.0, 0.0225], NO_ROT, 0.01, 0.0225),
    capsule("robot0:C_mfmiddle", 8, [0.0, 0.0, 0.0125], NO_ROT, 0.00805, 0.0125),
    capsule("robot0:C_mfdistal", 9, [0.0, 0.0, 0.012], NO_ROT, 0.00705, 0.012),
    capsule("robot0:C_rfproximal", 11, [0.0, 0.0, 0.0225], NO_ROT, 0.01, 0.0225),
    capsule("robot0:C_rfmiddle", 12, [0.0, 0.0, 0.0125], NO_ROT, 0.00805, 0.0125),
    capsule("robot0:C_rfdistal", 13, [0.0, 0.0, 0.012], NO_ROT, 0.00705, 0.012),
    cbox("robot0:C_lfmetacarpal", 14, [0.0165, 0.0, 0.01], [0.0095, 0.0111, 0.025]),
    capsule("robot0:C_lfproximal", 16, [0.0, 0.0, 0.0225], NO_ROT, 0.01, 0.0225),
    capsule("robot0:C_lfmiddle", 17, [0.0, 0.0, 0.0125], NO_ROT, 0.00805, 0.0125),
    capsule("robot0:C_lfdistal", 18, [0.0, 0.0, 0.012], NO_ROT, 0.00705, 0.012),
    capsule("robot0:C_thproximal", 20, [0.0, 0.0, 0.019], NO_ROT, 0.013, 0.019),
    capsule("robot0:C_thmiddle", 22, [0.0, 0.0, 0.016], NO_ROT, 0.011, 0.016),
    capsule("robot0:C_thdistal", 23, [0.0, 0.0, 0.013], NO_ROT, 0.00918, 0.013),
];

/// Where each of the 21 keypoints sits on the robot, MediaPipe order: 0 wrist; thumb 1 CMC, 2 MCP, 3 IP,
/// 4 tip; then index, middle, ring, little: MCP, PIP, DIP, tip. Each is (joint frame, local position in
/// unscaled metres). The wrist keypoint is the palm frame's origin (the `robot0:palm` body, joint WRJ0),
/// fixed in the palm; tips are the MJCF `S_*tip` sites.
pub const KEYPOINT_SITES: [(usize, [f32; 3]); NUM_KEYPOINTS] = [
    (1, [0.0, 0.0, 0.0]),
    (19, [0.0, 0.0, 0.0]),
    (21, [0.0, 0.0, 0.0]),
    (23, [0.0, 0.0, 0.0]),
    (23, [0.0, 0.0, 0.0275]),
    (2, [0.0, 0.0, 0.0]),
    (4, [0.0, 0.0, 0.0]),
    (5, [0.0, 0.0, 0.0]),
    (5, [0.0, 0.0, 0.026]),
    (6, [0.0, 0.0, 0.0]),
    (8, [0.0, 0.0, 0.0]),
    (9, [0.0, 0.0, 0.0]),
    (9, [0.0, 0.0, 0.026]),
    (10, [0.0, 0.0, 0.0]),
    (12, [0.0, 0.0, 0.0]),
    (13, [0.0, 0.0, 0.0]),
    (13, [0.0, 0.0, 0.026]),
    (15, [0.0, 0.0, 0.0]),
    (17, [0.0, 0.0, 0.0]),
    (18, [0.0, 0.0, 0.0]),
    (18, [0.0, 0.0, 0.026]),
];

/// One joint of a built model (scaled, glam types).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Joint {
    /// Parent joint index (`None`: the base).
    pub parent: Option<usize>,
    /// Body offset from the parent frame (simulation units = metres × scale).
    pub offset: Vec3,
    /// Body orientation relative to the parent.
    pub offset_rotation: Quat,
    /// Unit hinge axis in the body frame.
    pub axis: Vec3,
    /// Control limits (radians), [`joint_limits`].
    pub limits: [f32; 2],
}

/// One collider of a built model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Collider {
    /// Joint frame that carries it.
    pub joint: usize,
    /// Pose in that frame (scaled).
    pub local: Pose,
    /// Scaled primitive, in the local frame of `crate::geom` (capsules along local z).
    pub shape: Shape,
}

/// A hand ready for kinematics: one side at one scale.
#[derive(Clone, Debug, PartialEq)]
pub struct HandModel {
    /// Which hand.
    pub side: Side,
    /// Task scale applied to lengths (2.5 or 2 in the tasks).
    pub scale: f32,
    /// The joints, [`JOINT_NAMES`] order (parents come before children).
    pub joints: [Joint; NUM_JOINTS],
    /// The colliders, original order.
    pub colliders: [Collider; NUM_COLLIDERS],
    /// Keypoint sites (joint, scaled local position).
    pub keypoints: [(usize, Vec3); NUM_KEYPOINTS],
}

fn quat_wxyz(q: [f32; 4]) -> Quat {
    Quat::from_xyzw(q[1], q[2], q[3], q[0]).normalize()
}

impl HandModel {
    /// Build `side` at `scale` (positions and sizes multiplied), capsules per `capsules`.
    pub fn new(side: Side, scale: f32, capsules: CapsuleConvention) -> Self {
        let (jspec, cspec) = Self::tables(side);
        let limits = joint_limits();
        let joints = core::array::from_fn(|j| {
            let s = &jspec[j];
            let aa = s.offset_axisangle;
            Joint {
                parent: s.parent,
                offset: Vec3::from(s.offset) * scale,
                offset_rotation: Quat::from_axis_angle(Vec3::new(aa[0], aa[1], aa[2]).normalize(), aa[3]),
                axis: Vec3::from(s.axis).normalize(),
                limits: limits[j],
            }
        });
        let colliders = core::array::from_fn(|c| {
            let s = &cspec[c];
            let shape = match s.kind {
                GeomKind::Capsule { radius, mjcf_half_length } => Shape::Capsule {
                    radius: radius * scale,
                    half_length: match capsules {
                        CapsuleConvention::Original => 0.5 * mjcf_half_length * scale,
                        CapsuleConvention::Mujoco => mjcf_half_length * scale,
                    },
                },
                GeomKind::Box { half_size } => Shape::Box { half_extents: Vec3::from(half_size) * scale },
            };
            Collider {
                joint: s.joint,
                local: Pose::new(Vec3::from(s.pos) * scale, quat_wxyz(s.quat_wxyz)),
                shape,
            }
        });
        let keypoints =
            core::array::from_fn(|k| (KEYPOINT_SITES[k].0, Vec3::from(KEYPOINT_SITES[k].1) * scale));
        Self { side, scale, joints, colliders, keypoints }
    }

    /// The raw MJCF tables of `side`.
    pub fn tables(side: Side) -> (&'static [JointSpec; NUM_JOINTS], &'static [ColliderSpec; NUM_COLLIDERS]) {
        match side {
            Side::Right => (&RIGHT_JOINTS, &RIGHT_COLLIDERS),
            Side::Left => (&LEFT_JOINTS, &LEFT_COLLIDERS),
        }
    }

    /// The colliders' shapes, original order.
    pub fn shapes(&self) -> [Shape; NUM_COLLIDERS] {
        core::array::from_fn(|c| self.colliders[c].shape)
    }

    /// Clip joint angles to the control limits.
    pub fn clip(&self, q: &mut [f32; NUM_JOINTS]) {
        for (qj, j) in q.iter_mut().zip(&self.joints) {
            *qj = qj.clamp(j.limits[0], j.limits[1]);
        }
    }
}

/// Index of the joint called `name` (with or without the `robot0:` prefix).
pub fn joint_index(name: &str) -> Option<usize> {
    JOINT_NAMES.iter().position(|n| *n == name || n.strip_prefix("robot0:") == Some(name))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_are_consistent() {
        for side in [Side::Right, Side::Left] {
            let (j, c) = HandModel::tables(side);
            for (i, s) in j.iter().enumerate() {
                assert_eq!(s.name, JOINT_NAMES[i]);
                if let Some(p) = s.parent {
                    assert!(p < i, "parent of {} must come first", s.name);
                }
                let n = Vec3::from(s.axis).length();
                assert!((n - 1.0).abs() < 1e-4, "axis of {} has length {n}", s.name);
            }
            let capsules = c.iter().filter(|g| matches!(g.kind, GeomKind::Capsule { .. })).count();
            assert_eq!(capsules, 16);
            assert_eq!(c.len() - capsules, 3);
        }
    }

    #[test]
    fn coupled_joints_get_half_the_range() {
        let l = joint_limits();
        let ffj1 = joint_index("FFJ1").unwrap();
        let ffj0 = joint_index("robot0:FFJ0").unwrap();
        assert_eq!(l[ffj1], [0.0, 3.1416 / 2.0]);
        assert_eq!(l[ffj0], [0.0, 3.1416 / 2.0]);
        assert_eq!(l[joint_index("THJ0").unwrap()], [-1.5708, 0.0]);
        assert_eq!(JOINT_ACTUATOR.iter().copied().max(), Some(NUM_ACTUATORS - 1));
    }

    #[test]
    fn scale_and_capsule_convention() {
        let m = HandModel::new(Side::Right, 2.5, CapsuleConvention::Original);
        let Shape::Capsule { radius, half_length } = m.colliders[3].shape else { panic!("ffproximal") };
        assert!((radius - 0.025).abs() < 1e-7 && (half_length - 0.028125).abs() < 1e-7);
        let m = HandModel::new(Side::Right, 2.0, CapsuleConvention::Mujoco);
        let Shape::Capsule { half_length, .. } = m.colliders[3].shape else { panic!("ffproximal") };
        assert!((half_length - 0.045).abs() < 1e-7);
        let Shape::Box { half_extents } = m.colliders[1].shape else { panic!("palm0") };
        assert!((half_extents - Vec3::new(0.064, 0.0222, 0.098)).length() < 1e-6);
        assert!((m.joints[2].offset - Vec3::new(0.066, 0.0, 0.19)).length() < 1e-6);
    }
}
