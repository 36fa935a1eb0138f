//! One module per subcommand.
pub mod bench;
pub mod demos;
pub mod emd;
pub mod eval;
pub mod goals;
pub mod hand;
pub mod pipeline;
pub mod plan;
pub mod render;
pub mod retarget;
pub mod sample;
pub mod train;
pub mod traj;
pub mod trajopt;
