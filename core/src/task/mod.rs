//! The DexDeform benchmark: task specifications (and, on top of the simulator and the hands, the
//! environments, demonstrators and goals).

pub mod spec;

pub use spec::{HandMode, ObjectSpec, TaskKind, TaskSpec};
