//! One module per subcommand.
pub mod bench;
pub mod emd;
pub mod hand;
pub mod render;
pub mod retarget;
pub mod sample;
pub mod train;
