//! One module per subcommand.
pub mod bench;
pub mod hand;
pub mod render;
pub mod retarget;
pub mod sample;
