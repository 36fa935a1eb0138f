//! Differentiable 3D MLS-MPM, faithful to the simulator DexDeform runs (docs/reference.md "Simulator"):
//! APIC transfers with the quadratic B-spline on an `N³` grid over the unit cube (`dx = 1/N`),
//! fixed-corotated elasticity with a von Mises return mapping in Hencky strain, the original's wall
//! band, sticky floor and position clamp, and kinematic analytic colliders (capsule, box, sphere) with
//! soft contact and friction on the grid nodes.
//!
//! The stages, one file each, with their hand-written adjoints beside them:
//! [`constitutive`] (trial F, SVD in f64, plasticity, stress), [`p2g`] (scatter), [`grid_update`]
//! (momentum to velocity, gravity, [`contact`], walls), [`g2p`] (gather, advection). [`grid`] holds the
//! sparse block grid that makes the scatter deterministic and atomics-free; [`episode`] the tape that
//! keeps one checkpoint per environment step and recomputes substeps in the backward pass.
//!
//! Results are the same bits on 1 or N threads (feature `rayon`) and natively or in wasm32.
//!
//! Where we differ from the original, and why: the grid is fixed over the unit cube (the original
//! shifts a dynamic grid origin; the physics inside is the same); the SVD uses exact Jacobi
//! rotations in SIMD lanes instead of McAdams' approximate ones (faster convergence on a CPU, same
//! decomposition to f64 precision, see [`svd`]); collider poses come per environment step and are
//! interpolated across substeps (lerp of positions, nlerp of quaternions), where the original is fed
//! one pose per substep. The wall bands follow the original's code exactly: indices `< band` at the
//! low walls, `> N − band` at the high ones. Gradient checks run in `f64` (the kernels are generic
//! over [`Real`]); `f32` is the simulation type.
//!
//! # Example
//!
//! ```
//! use dexdeform_core::geom::{Pose, Shape};
//! use dexdeform_core::mpm::{Collider, ColliderPose, Episode, Material, Params, Simulator, State};
//! use glam::{Quat, Vec3};
//!
//! // A small 32³ scene: a block of dough and a box pressing down on it.
//! let params = Params { substeps: 10, ..Params::default() };
//! let box_ = Collider { shape: Shape::Box { half_extents: Vec3::new(0.05, 0.02, 0.05) }, friction: 0.9 };
//! let n = 500;
//! let x: Vec<[f32; 3]> = (0..n)
//!     .map(|i| [0.45 + 0.1 * ((i % 10) as f32 / 10.0), 0.12 + 0.04 * ((i / 10 % 5) as f32 / 5.0), 0.45 + 0.1 * ((i / 50) as f32 / 10.0)])
//!     .collect();
//! let mut sim = Simulator::<32>::new(params, vec![Material::default()], vec![box_], vec![0; n]).unwrap();
//! let state = State::at_rest(x);
//! let pose = |y: f32| ColliderPose::from(Pose::new(Vec3::new(0.5, y, 0.5), Quat::IDENTITY));
//!
//! let mut episode = Episode::new(state);
//! episode.step(&mut sim, &[pose(0.2)], &[pose(0.19)]).unwrap();
//! episode.step(&mut sim, &[pose(0.19)], &[pose(0.18)]).unwrap();
//!
//! // Loss: mean height of the dough after two environment steps.
//! let last = episode.state(2);
//! let mut seed = State::zeros(n);
//! for g in seed.x.iter_mut() { g[1] = 1.0 / n as f32; }
//! let grads = episode.backward(&mut sim, &[(2, seed)]).unwrap();
//! assert_eq!(grads.poses.len(), 3); // one set per environment-step boundary
//! assert!(last.x.iter().all(|p| p[1] > 0.0));
//! ```

pub mod constitutive;
pub mod contact;
pub mod episode;
pub mod g2p;
pub mod grid;
pub mod grid_update;
pub mod kernel;
mod lanes512;
pub mod p2g;
mod pairs;
pub mod real;
mod rows256;
pub mod scenes;
pub mod sim;
pub mod svd;
#[cfg(feature = "rayon")]
mod team;

#[cfg(test)]
mod tests;

use alloc::vec::Vec;

pub use contact::{Collider, ColliderPose};
pub use episode::{Episode, EpisodeGrad};
pub use real::Real;
pub use sim::{Simulator, StageTimes};

/// Simulation parameters. Every default is the original's (docs/reference.md "Simulator").
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Params {
    /// Substep length in seconds. Default `5e-5` (DexDeform).
    pub dt: f32,
    /// Substeps per environment step. Default 40 (`ceil(2e-3 / dt)`).
    pub substeps: usize,
    /// Gravity in simulation units (the task's value × 30, see [`task_gravity`]). Default
    /// `[0, −300, 0]` (Folding's −10).
    pub gravity: [f32; 3],
    /// Particle volume. Default `(1/128)²` (inherited from a 2D setting; kept for fidelity).
    pub particle_volume: f32,
    /// Particle mass. Default `(1/128)²`, as the original.
    pub particle_mass: f32,
    /// Ground friction: `≥ 99` makes the floor fully sticky, `0` frictionless, in between Coulomb.
    /// Default 500 (every DexDeform task).
    pub ground_friction: f32,
    /// Wall band in nodes: velocities pointing out of the domain are zeroed on nodes with index
    /// `< band` or `> N − band` (the original's `bound = 3`). Default 3.
    pub wall_band: usize,
    /// Particle positions are clamped to `[clamp·dx, (N − clamp)·dx]` after advection. Default 3 (the
    /// original's `[3dx, 61dx]` at `N = 64`).
    pub clamp_cells: f32,
    /// Contact softness `k` in the influence `min(exp(−k·d), 1)`, per unit length. Default 666.
    pub contact_softness: f32,
    /// A node is in contact when the influence exceeds this (or `d ≤ 0`). Default 0.1.
    pub contact_threshold: f32,
    /// Grid nodes with less mass than this are left at rest. Default `1e-12` (the original's).
    pub grid_mass_epsilon: f32,
    /// CFL limit: a particle may move at most this many cells per substep, else the step fails with
    /// [`MpmError::Cfl`]. Default 1 (the stencil's assumption).
    pub cfl: f32,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            dt: 5e-5,
            substeps: 40,
            gravity: [0.0, task_gravity(-10.0), 0.0],
            particle_volume: (1.0 / 128.0) * (1.0 / 128.0),
            particle_mass: (1.0 / 128.0) * (1.0 / 128.0),
            ground_friction: 500.0,
            wall_band: 3,
            clamp_cells: 3.0,
            contact_softness: 666.0,
            contact_threshold: 0.1,
            grid_mass_epsilon: 1e-12,
            cfl: 1.0,
        }
    }
}

/// The original's gravity convention: a task's gravity value multiplied by 30 (Folding −10 → −300).
pub const fn task_gravity(task_value: f32) -> f32 {
    task_value * 30.0
}

/// Material of one object (per object id).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Material {
    /// Young's modulus E. Default 4000 (Folding).
    pub youngs_modulus: f32,
    /// Poisson's ratio ν. Default 0.2 (every task).
    pub poisson_ratio: f32,
    /// von Mises yield stress τ_Y. Default 250 (Folding).
    pub yield_stress: f32,
}

impl Default for Material {
    fn default() -> Self {
        Self { youngs_modulus: 4000.0, poisson_ratio: 0.2, yield_stress: 250.0 }
    }
}

/// Particle state (or its adjoint, `dL/dstate`): positions, velocities, deformation gradients and
/// APIC affine matrices; matrices row-major.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct State<T = f32> {
    /// Positions.
    pub x: Vec<[T; 3]>,
    /// Velocities.
    pub v: Vec<[T; 3]>,
    /// Deformation gradients.
    pub f: Vec<[T; 9]>,
    /// APIC affine velocity fields `C`.
    pub c: Vec<[T; 9]>,
}

impl<T: Real> State<T> {
    /// Particles at rest at `x`: zero velocity, `F = I`, `C = 0`.
    pub fn at_rest(x: Vec<[T; 3]>) -> Self {
        let n = x.len();
        let (o, z) = (T::ONE, T::ZERO);
        Self {
            x,
            v: alloc::vec![[z; 3]; n],
            f: alloc::vec![[o, z, z, z, o, z, z, z, o]; n],
            c: alloc::vec![[z; 9]; n],
        }
    }

    /// All zeros (an adjoint seed).
    pub fn zeros(n: usize) -> Self {
        let z = T::ZERO;
        Self {
            x: alloc::vec![[z; 3]; n],
            v: alloc::vec![[z; 3]; n],
            f: alloc::vec![[z; 9]; n],
            c: alloc::vec![[z; 9]; n],
        }
    }

    /// `n` particles, for a caller that writes every field: lengths change (new entries zero),
    /// nothing else is touched.
    pub(crate) fn resize_for(&mut self, n: usize) {
        let z = T::ZERO;
        self.x.resize(n, [z; 3]);
        self.v.resize(n, [z; 3]);
        self.f.resize(n, [z; 9]);
        self.c.resize(n, [z; 9]);
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// No particles.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Bytes held by the arrays.
    pub fn bytes(&self) -> usize {
        self.len() * 24 * core::mem::size_of::<T>()
    }

    /// Add another state of the same size componentwise (used to accumulate adjoints).
    pub fn add_assign(&mut self, o: &Self) {
        let add = |a: &mut [T], b: &[T]| a.iter_mut().zip(b).for_each(|(a, b)| *a += *b);
        for (a, b) in self.x.iter_mut().zip(&o.x) {
            add(a, b);
        }
        for (a, b) in self.v.iter_mut().zip(&o.v) {
            add(a, b);
        }
        for (a, b) in self.f.iter_mut().zip(&o.f) {
            add(a, b);
        }
        for (a, b) in self.c.iter_mut().zip(&o.c) {
            add(a, b);
        }
    }

    /// Whether the four arrays have the same length.
    pub fn is_consistent(&self) -> bool {
        let n = self.x.len();
        self.v.len() == n && self.f.len() == n && self.c.len() == n
    }
}

/// Why a step failed. Steps never panic on bad physics; they return one of these, naming the substep
/// (counted from the start of the episode) and the lowest-numbered particle concerned.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum MpmError {
    /// A particle's state became NaN or infinite.
    #[error("substep {substep}: particle {particle} has a non-finite state")]
    NonFinite {
        /// Substep index since the start of the episode.
        substep: usize,
        /// Particle index.
        particle: usize,
    },
    /// A particle moved more cells in one substep than the CFL limit allows.
    #[error("substep {substep}: particle {particle} moves {cells} cells in one substep (limit {limit})")]
    Cfl {
        /// Substep index since the start of the episode.
        substep: usize,
        /// Particle index.
        particle: usize,
        /// Largest per-axis displacement in cells.
        cells: f32,
        /// The limit ([`Params::cfl`]).
        limit: f32,
    },
    /// An initial particle lies where its stencil leaves the grid (or is not finite).
    #[error("particle {particle} lies outside the simulation grid")]
    OutOfDomain {
        /// Particle index.
        particle: usize,
    },
    /// A particle's object id has no material.
    #[error("particle {particle} has object id {id} but only {materials} materials are defined")]
    UnknownObject {
        /// Particle index.
        particle: usize,
        /// Its object id.
        id: u32,
        /// Number of materials.
        materials: usize,
    },
    /// An input has the wrong length.
    #[error("{what}: expected length {expected}, got {got}")]
    Length {
        /// Which input.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// A parameter is out of range.
    #[error("invalid parameter: {0}")]
    InvalidParams(&'static str),
    /// The backward pass's recompute of an environment step did not reproduce the state the
    /// forward pass stored after it (bit for bit): the episode was run with another simulator
    /// (parameters, materials, colliders or particles).
    #[error(
        "backward: recomputing environment step {step} does not reproduce the forward's state \
         (particle {particle} differs); was the episode run with another simulator?"
    )]
    Replay {
        /// Environment step (0-based) whose recompute differs.
        step: usize,
        /// Lowest particle index that differs.
        particle: usize,
    },
}
