//! The Shadow Dexterous Hands: kinematic model from the MJCF DexDeform ships, forward kinematics and
//! its adjoint, velocity-mode control, colliders for the simulator, surface points for observations,
//! teleoperation input mapping and keypoint retargeting (docs/reference.md, "Hand").
//!
//! Data flow: actions → [`control`] (joint angles and base pose per environment step) →
//! [`kinematics`] (world pose of every collider) → the simulator's colliders; gradients flow back
//! the same way ([`control::Rig::backward`]).

pub mod control;
pub mod coupling;
pub mod kinematics;
pub mod model;
pub mod observe;
pub mod retarget;
pub mod task;
pub mod teleop;

pub use control::{ControlParams, HandState, Rig, Rollout};
pub use kinematics::{Kinematics, PoseGrad};
pub use model::{CapsuleConvention, HandModel, Side, JOINT_NAMES, NUM_ACTUATORS, NUM_COLLIDERS, NUM_JOINTS};
pub use task::{HandSetup, HandTask};

/// What can go wrong driving or retargeting a hand.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum HandError {
    /// An action vector's length does not match the rig (20 per fixed-base hand, 26 per free hand).
    #[error("action has {found} values, the rig needs {expected}")]
    ActionSize {
        /// Values the rig needs per environment step.
        expected: usize,
        /// Values given.
        found: usize,
    },
    /// A value is NaN or infinite.
    #[error("non-finite value in {what}")]
    NonFinite {
        /// Which value, where.
        what: alloc::string::String,
    },
    /// A state or gradient buffer has the wrong number of entries.
    #[error("{what} has {found} entries, expected {expected}")]
    Length {
        /// Which buffer.
        what: &'static str,
        /// Entries needed.
        expected: usize,
        /// Entries given.
        found: usize,
    },
    /// No task of that name.
    #[error("unknown task {0:?} (expected folding, wrap, flip, bun, rope or dumpling)")]
    UnknownTask(alloc::string::String),
    /// A keypoint frame cannot be retargeted; the message names the frame, hand and keypoint.
    #[error("keypoint frame {frame}, {hand} hand: {what}")]
    Keypoints {
        /// Frame index (0-based).
        frame: usize,
        /// `"right"` or `"left"`.
        hand: &'static str,
        /// What is wrong, naming the field.
        what: alloc::string::String,
    },
    /// A parameter is outside its documented range (checked before any work starts).
    #[error("{name} = {value}: expected {expected}")]
    InvalidParameter {
        /// The parameter.
        name: &'static str,
        /// Its value, as written.
        value: alloc::string::String,
        /// The allowed range.
        expected: &'static str,
    },
}
