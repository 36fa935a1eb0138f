//! The DexDeform benchmark: task specifications (and, on top of the simulator and the hands, the
//! environments, demonstrators and goals).

pub mod demo;
pub mod env;
pub mod loss;
pub mod spec;
pub mod trajopt;

pub use env::{
    Env, EnvError, EnvParams, EnvState, Observation, Step, HAND_LABEL, MAX_PARTICLES_PER_OBJECT,
    MAX_SCORE_POINTS,
};
pub use spec::{HandMode, ObjectSpec, TaskKind, TaskSpec};
