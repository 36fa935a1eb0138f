//! `dexdeform-core`: the portable heart of dexdeform-rs.
//!
//! Differentiable 3D MLS-MPM with elastoplastic dough, kinematic Shadow-hand colliders, the DexDeform
//! tasks, the Sinkhorn score and the project's data formats. Builds with `no_std` + `alloc`
//! (`--no-default-features`) for microcontrollers and `wasm32-unknown-unknown`; `std` adds host
//! conveniences, `rayon` parallel kernels (bit-identical to serial), `learn` the candle models.
//!
//! Every transcendental goes through `libm` so that results are the same bits natively and in wasm.
#![cfg_attr(not(feature = "std"), no_std)]
#![warn(missing_docs)]
#![warn(clippy::std_instead_of_core, clippy::alloc_instead_of_core)]

extern crate alloc;

#[cfg(all(feature = "rayon", not(feature = "std")))]
compile_error!("feature `rayon` needs feature `std`");
#[cfg(all(feature = "learn", not(feature = "std")))]
compile_error!("feature `learn` needs feature `std`");

#[cfg(feature = "learn")]
pub mod bc;
pub mod digest;
pub mod geom;
pub mod hand;
pub mod io;
pub mod metric;
pub mod mpm;
#[cfg(feature = "learn")]
pub mod perception;
#[cfg(feature = "learn")]
pub mod plan;
pub mod render;
pub mod rng;
pub mod sampling;
#[cfg(feature = "learn")]
pub mod skill;
pub mod task;

/// The crate's version, written into every file the project produces.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
