//! The simulator: configuration, scratch buffers (allocated once, reused every substep) and the
//! substep driver that runs the stages in order — bin, material points, P2G, grid update, G2P — and
//! their adjoints in reverse.

use alloc::vec::Vec;

use super::constitutive::{Lame, LameT, MaterialTape};
use super::contact::{interpolate, interpolate_backward, ContactConsts, PoseGrads, RigidPose, ShapeT};
use super::g2p::Gathered;
use super::grid::{join, node_in_block, on_team, Blocks, BLOCK, BLOCK_NODES};
use super::kernel::base_node;
use super::p2g::ScatterAdj;
use super::real::{Real, M3, V3};
use super::svd::LANES;
use super::{Collider, ColliderPose, Material, MpmError, Params, State};

/// Most colliders one simulator takes (candidate sets are 64-bit masks).
pub const MAX_COLLIDERS: usize = 64;

/// Particles per parallel work item in the particle loops (fixed, so work splits never depend on
/// the thread count).
pub(crate) const PARTICLE_CHUNK: usize = 256;

/// One grid node of the forward pass.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Node<T> {
    /// Mass.
    pub m: T,
    /// Momentum (after P2G).
    pub mv: V3<T>,
    /// Velocity after the grid update.
    pub v: V3<T>,
}

/// Adjoint of one grid node.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct NodeAdj<T> {
    /// dL/d(mass).
    pub g_m: T,
    /// dL/d(momentum).
    pub g_mv: V3<T>,
}

/// Constants of the scene in the scalar type.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Consts<T> {
    pub dt: T,
    pub dx: T,
    pub inv_dx: T,
    pub mass: T,
    /// `−dt · volume · 4 / dx²`: the stress scale in the affine term.
    pub stress_scale: T,
    pub gravity: V3<T>,
    pub ground_friction: T,
    pub mass_eps: T,
    pub lo: T,
    pub hi: T,
    pub contact: ContactConsts<T>,
}

/// A differentiable MLS-MPM simulator on an `N³` grid (`N` a multiple of 4) in scalar type `T`
/// (`f32` for simulation, `f64` for gradient checks), for one fixed set of particles, materials and
/// colliders.
#[derive(Clone, Debug)]
pub struct Simulator<const N: usize, T: Real = f32> {
    pub(crate) params: Params,
    pub(crate) colliders: Vec<Collider>,
    pub(crate) shapes: Vec<ShapeT<T>>,
    pub(crate) friction: Vec<T>,
    /// Bounding radius plus the contact cut-off distance, per collider.
    pub(crate) reach: Vec<T>,
    /// The material constants in f64 (the tests' yield checks read them).
    #[cfg_attr(not(test), allow(dead_code))]
    pub(crate) lame: Vec<Lame>,
    /// `lame` in `T`, as the material kernels take it.
    pub(crate) lame_t: Vec<LameT<T>>,
    /// Object id per particle, in the caller's order.
    pub(crate) objects: Vec<u32>,
    /// Object id per particle in the order the stages run in ([`Simulator::step`] sorts the
    /// particles spatially for the length of a step; equal to `objects` otherwise).
    pub(crate) run_objects: Vec<u32>,
    /// The spatial order of the environment step being run.
    pub(crate) order: Order,
    /// The particle state (or adjoint) of the environment step being run, in that order.
    pub(crate) run_state: State<T>,
    pub(crate) k: Consts<T>,
    // Scratch, reused every substep.
    pub(crate) blocks: Blocks,
    /// Material pass: APIC affine term `−dt·V·4/dx²·stress + m·C`.
    pub(crate) affine: Vec<M3<T>>,
    /// Material pass: what the adjoint needs (filled only when taping).
    pub(crate) mp: Vec<MaterialTape<T, LANES>>,
    pub(crate) local: Vec<[T; 4]>,
    pub(crate) nodes: Vec<Node<T>>,
    pub(crate) cur: Vec<RigidPose<T>>,
    pub(crate) next: Vec<RigidPose<T>>,
    pub(crate) g_local: Vec<[T; 3]>,
    pub(crate) g_nodes: Vec<NodeAdj<T>>,
    pub(crate) g_pose_blocks: Vec<PoseGrads<T>>,
    /// G2P's share of dL/dx per particle, in block order (`[j]` is particle `blocks.order[j]`).
    pub(crate) g_particles: Vec<V3<T>>,
    /// G2P adjoint: the setup rows its `dL/dx` pass leaves for its scatter, in block order (f32,
    /// AVX2).
    #[cfg_attr(not(all(feature = "std", target_arch = "x86_64")), allow(dead_code))]
    pub(crate) setup_rows: Vec<[[f32; 4]; 4]>,
    /// P2G adjoint's grid side per particle, in block order.
    pub(crate) scatter_adj: Vec<ScatterAdj<T>>,
    /// G2P's gathered velocity and `C`, in block order (the two-pass G2P).
    pub(crate) gathered: Vec<Gathered<T>>,
    /// The positions before the substep while the one-pass G2P writes the new ones in place.
    #[cfg_attr(not(all(feature = "std", target_arch = "x86_64")), allow(dead_code))]
    pub(crate) x_old: Vec<[T; 3]>,
    /// Run the portable passes (G2P in two passes, the adjoints' grid sides in cell groups) even
    /// where the AVX-512 ones run (one-pass G2P, cell pairs): tests compare the two.
    #[cfg_attr(not(all(feature = "std", target_arch = "x86_64")), allow(dead_code))]
    pub(crate) portable: bool,
    /// Run the AVX2 passes (one-pass G2P over cell groups) even where the AVX-512 ones run: tests
    /// compare them.
    #[cfg_attr(not(all(feature = "std", target_arch = "x86_64")), allow(dead_code))]
    pub(crate) avx2: bool,
    /// G2P's finiteness and CFL checks (off while [`super::Episode::backward`] replays substeps
    /// the forward checked; the replay is then compared with the forward's checkpoint bit for bit).
    pub(crate) checks: bool,
    pub(crate) times: StageTimes,
    /// Material-pass results of every substep of the environment step being reversed (recorded
    /// while recomputing it, replayed by the adjoint so the SVDs run once per substep, not twice):
    /// the affine terms and the adjoint records (`F_new` is not needed backwards).
    pub(crate) tape_affine: Vec<Vec<M3<T>>>,
    pub(crate) tape_mp: Vec<Vec<MaterialTape<T, LANES>>>,
    /// The grid after the update (P2G, contact, boundaries) of every taped substep, and its binning
    /// (so the adjoint neither re-bins nor redoes P2G and the grid update).
    pub(crate) tape_nodes: Vec<Vec<Node<T>>>,
    pub(crate) tape_blocks: Vec<Blocks>,
    /// [`super::Episode::backward`]'s recompute buffer (the state before every substep of the
    /// environment step being reversed), kept between calls.
    pub(crate) recompute: Vec<State<T>>,
}

/// The order the particles of an environment step run in: by grid block (the binning's order),
/// then by cell inside the block, stably; recomputed from the positions at the start of every
/// environment step. Particles that share cells and blocks then sit together in memory, and a
/// thread's share of the particle loops is its share of the block loops: on two cores the passes
/// read far less of what the other core wrote (Folding, same session A/B, 2 threads: forward
/// 1.001 → 0.896 ms/substep with the scene's particles sorted this way; 1 thread 1.69 → 1.66). The
/// physics does not depend on the order; P2G's sums per node add in it, so bits do.
#[derive(Clone, Debug, Default)]
pub(crate) struct Order {
    /// `perm[i]` is the caller's index of the particle at run position `i`.
    pub perm: Vec<u32>,
    keys: Vec<u32>,
    tmp: Vec<u32>,
    tmp_keys: Vec<u32>,
    counts: Vec<u32>,
}

impl Order {
    /// Stable LSD radix sort (11-bit digits) of the particles by `block id · 64 + cell in block`,
    /// block ids and cells as the binning numbers them.
    fn sort<T: Real>(&mut self, blocks: &Blocks, x: &[[T; 3]], inv_dx: T) {
        let b = BLOCK;
        self.keys.clear();
        self.keys.extend(x.iter().map(|x| {
            let c = base_node(V3(*x), inv_dx).map(|c| c.max(0) as usize);
            let id = blocks.id(c.map(|c| c / b));
            (id * BLOCK_NODES + node_in_block(c.map(|c| c % b))) as u32
        }));
        self.perm.clear();
        self.perm.extend(0..x.len() as u32);
        let max = (blocks.nb * blocks.nb * blocks.nb * BLOCK_NODES) as u64;
        const BITS: u32 = 11;
        let mut shift = 0;
        while shift < 32 && (max >> shift) > 1 {
            self.counts.clear();
            self.counts.resize(1 << BITS, 0);
            let digit = |k: u32| ((k >> shift) & ((1 << BITS) - 1)) as usize;
            for &k in &self.keys {
                self.counts[digit(k)] += 1;
            }
            let mut acc = 0;
            for c in self.counts.iter_mut() {
                let n = *c;
                *c = acc;
                acc += n;
            }
            self.tmp.clear();
            self.tmp.resize(x.len(), 0);
            self.tmp_keys.clear();
            self.tmp_keys.resize(x.len(), 0);
            for (&k, &p) in self.keys.iter().zip(&self.perm) {
                let c = &mut self.counts[digit(k)];
                self.tmp[*c as usize] = p;
                self.tmp_keys[*c as usize] = k;
                *c += 1;
            }
            core::mem::swap(&mut self.perm, &mut self.tmp);
            core::mem::swap(&mut self.keys, &mut self.tmp_keys);
            shift += BITS;
        }
    }

    /// `out` = `src` in run order (positions and deformation gradients beside velocities and `C`).
    pub(crate) fn gather<T: Real>(&self, src: &State<T>, out: &mut State<T>) {
        fn g<E: Copy>(perm: &[u32], src: &[E], out: &mut Vec<E>) {
            out.clear();
            out.extend(perm.iter().map(|&p| src[p as usize]));
        }
        let p = &self.perm[..];
        let (x, v, f, c) = (&mut out.x, &mut out.v, &mut out.f, &mut out.c);
        join(
            || {
                g(p, &src.x, x);
                g(p, &src.f, f);
            },
            || {
                g(p, &src.v, v);
                g(p, &src.c, c);
            },
        );
    }

    /// `out` (same length) = `src` from run order back in the caller's order.
    pub(crate) fn scatter<T: Real>(&self, src: &State<T>, out: &mut State<T>) {
        fn s<E: Copy>(perm: &[u32], src: &[E], out: &mut [E]) {
            for (&p, e) in perm.iter().zip(src) {
                out[p as usize] = *e;
            }
        }
        let p = &self.perm[..];
        let (x, v, f, c) = (&mut out.x, &mut out.v, &mut out.f, &mut out.c);
        join(
            || {
                s(p, &src.x, x);
                s(p, &src.f, f);
            },
            || {
                s(p, &src.v, v);
                s(p, &src.c, c);
            },
        );
    }
}

/// How a substep treats the material tape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Tape {
    /// Plain forward.
    Off,
    /// Forward, keeping the material points of substep `s` (the adjoint of substep `s` swaps
    /// them back in).
    Record(usize),
}

/// Wall time spent in each stage since the simulator was made (or [`Simulator::reset_stage_times`]),
/// in seconds. Measured only with the `std` feature off wasm (zeros otherwise). For profiling.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StageTimes {
    /// Sorting the particles into run order at every environment step, and back.
    pub order: f64,
    /// Binning particles into blocks (its own time: it runs beside the material pass).
    pub bin: f64,
    /// Trial F, SVD, plasticity, stress: wall time of the material pass and the binning beside it.
    pub material: f64,
    /// P2G block scatter.
    pub p2g: f64,
    /// Gather, grid update, contact, boundaries.
    pub grid: f64,
    /// G2P gather and advection.
    pub g2p: f64,
    /// Adjoint of G2P (incl. its scatter).
    pub g2p_backward: f64,
    /// Adjoint of the grid update and contact.
    pub grid_backward: f64,
    /// Adjoint of P2G's grid side (node adjoints to particle and affine-term adjoints).
    pub p2g_backward: f64,
    /// Adjoint of the material point (return mapping, stress, the SVD's).
    pub material_backward: f64,
}

/// A stopwatch that compiles to nothing without `std`.
#[derive(Clone, Copy)]
pub(crate) struct Watch(#[cfg(all(feature = "std", not(target_family = "wasm")))] std::time::Instant);

impl Watch {
    #[inline(always)]
    pub(crate) fn start() -> Self {
        Watch(
            #[cfg(all(feature = "std", not(target_family = "wasm")))]
            std::time::Instant::now(),
        )
    }
    /// Seconds since the last lap (and restart).
    #[inline(always)]
    pub(crate) fn lap(&mut self) -> f64 {
        #[cfg(all(feature = "std", not(target_family = "wasm")))]
        {
            let now = std::time::Instant::now();
            let d = now.duration_since(self.0).as_secs_f64();
            self.0 = now;
            d
        }
        #[cfg(not(all(feature = "std", not(target_family = "wasm"))))]
        {
            0.0
        }
    }
}

/// A problem found in a particle loop; ordered by particle so the reported one is deterministic.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) struct Issue {
    pub particle: usize,
    /// `None`: non-finite; `Some(bits)`: CFL violation of `f32::from_bits(bits)` cells.
    pub cfl_bits: Option<u32>,
}

impl<const N: usize, T: Real> Simulator<N, T> {
    /// Grid nodes per axis.
    pub const GRID: usize = N;

    /// A simulator for particles of the given object ids (`objects[p]` indexes `materials`).
    pub fn new(
        params: Params,
        materials: Vec<Material>,
        colliders: Vec<Collider>,
        objects: Vec<u32>,
    ) -> Result<Self, MpmError> {
        if !N.is_multiple_of(4) || N < 8 {
            return Err(MpmError::InvalidParams("grid resolution N must be a multiple of 4 and at least 8"));
        }
        if params.dt.is_nan() || params.dt <= 0.0 || params.substeps == 0 {
            return Err(MpmError::InvalidParams("dt must be positive and substeps at least 1"));
        }
        if params.clamp_cells.is_nan() || params.clamp_cells < 2.0 || params.clamp_cells * 2.0 >= N as f32 {
            return Err(MpmError::InvalidParams("clamp_cells must be at least 2 and below N/2"));
        }
        if colliders.len() > MAX_COLLIDERS {
            return Err(MpmError::Length {
                what: "colliders (at most)",
                expected: MAX_COLLIDERS,
                got: colliders.len(),
            });
        }
        if materials.is_empty() {
            return Err(MpmError::InvalidParams("at least one material"));
        }
        for (p, &id) in objects.iter().enumerate() {
            if id as usize >= materials.len() {
                return Err(MpmError::UnknownObject { particle: p, id, materials: materials.len() });
            }
        }
        let c = |v: f32| T::from_f64(f64::from(v));
        let dx = 1.0 / N as f64;
        let cutoff = if params.contact_softness > 0.0 && params.contact_threshold > 0.0 {
            (libm::log(1.0 / f64::from(params.contact_threshold)) / f64::from(params.contact_softness))
                .max(0.0)
        } else {
            0.0
        };
        let k = Consts {
            dt: c(params.dt),
            dx: T::from_f64(dx),
            inv_dx: T::from_f64(N as f64),
            mass: c(params.particle_mass),
            stress_scale: T::from_f64(
                -f64::from(params.dt) * f64::from(params.particle_volume) * 4.0 * (N * N) as f64,
            ),
            gravity: V3(params.gravity.map(c)),
            ground_friction: c(params.ground_friction),
            mass_eps: c(params.grid_mass_epsilon),
            lo: T::from_f64(f64::from(params.clamp_cells) * dx),
            hi: T::from_f64((N as f64 - f64::from(params.clamp_cells)) * dx),
            contact: ContactConsts::new(
                c(params.contact_softness),
                c(params.contact_threshold),
                c(params.dt),
            ),
        };
        let n = objects.len();
        let shapes = colliders.iter().map(|c| ShapeT::from_shape(&c.shape)).collect();
        let friction = colliders.iter().map(|col| c(col.friction)).collect();
        // Margin covers rounding between the sphere test and the SDF.
        let reach = colliders
            .iter()
            .map(|col| T::from_f64(f64::from(col.shape.bounding_radius()) + cutoff + 1e-3 * dx))
            .collect();
        let lame: Vec<Lame> = materials
            .iter()
            .map(|m| {
                Lame::from_young(
                    f64::from(m.youngs_modulus),
                    f64::from(m.poisson_ratio),
                    f64::from(m.yield_stress),
                )
            })
            .collect();
        Ok(Self {
            params,
            colliders,
            shapes,
            friction,
            reach,
            lame_t: lame.iter().map(LameT::new).collect(),
            lame,
            run_objects: objects.clone(),
            objects,
            order: Order::default(),
            run_state: State::default(),
            k,
            blocks: Blocks::new(N),
            affine: alloc::vec![M3::zero(); n],
            mp: Vec::new(),
            local: Vec::new(),
            nodes: Vec::new(),
            cur: Vec::new(),
            next: Vec::new(),
            g_local: Vec::new(),
            g_nodes: Vec::new(),
            g_pose_blocks: Vec::new(),
            g_particles: Vec::new(),
            setup_rows: Vec::new(),
            gathered: Vec::new(),
            x_old: Vec::new(),
            portable: false,
            avx2: false,
            checks: true,
            scatter_adj: Vec::new(),
            times: StageTimes::default(),
            tape_affine: Vec::new(),
            tape_mp: Vec::new(),
            tape_nodes: Vec::new(),
            tape_blocks: Vec::new(),
            recompute: Vec::new(),
        })
    }

    /// The parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The colliders, in contact order.
    pub fn colliders(&self) -> &[Collider] {
        &self.colliders
    }

    /// Number of particles.
    pub fn n_particles(&self) -> usize {
        self.objects.len()
    }

    /// Object id of every particle.
    pub fn objects(&self) -> &[u32] {
        &self.objects
    }

    /// Grid nodes that the last substep touched (live node blocks × 64).
    pub fn active_nodes(&self) -> usize {
        self.blocks.n_nodes()
    }

    /// Time spent per stage so far.
    pub fn stage_times(&self) -> StageTimes {
        self.times
    }

    /// Zero the stage times.
    pub fn reset_stage_times(&mut self) {
        self.times = StageTimes::default();
    }

    /// Check that `state` fits this simulator and lies inside the grid.
    pub fn validate(&self, state: &State<T>) -> Result<(), MpmError> {
        let n = self.n_particles();
        for (what, got) in [
            ("state.x", state.x.len()),
            ("state.v", state.v.len()),
            ("state.f", state.f.len()),
            ("state.c", state.c.len()),
        ] {
            if got != n {
                return Err(MpmError::Length { what, expected: n, got });
            }
        }
        for (p, x) in state.x.iter().enumerate() {
            let x = V3(*x);
            if !x.is_finite() {
                return Err(MpmError::OutOfDomain { particle: p });
            }
            let b = base_node(x, self.k.inv_dx);
            if b.iter().any(|&b| b < 0 || b as usize + 3 > N) {
                return Err(MpmError::OutOfDomain { particle: p });
            }
        }
        Ok(())
    }

    fn check_poses(&self, poses: &[ColliderPose<T>]) -> Result<(), MpmError> {
        if poses.len() != self.colliders.len() {
            return Err(MpmError::Length {
                what: "collider poses",
                expected: self.colliders.len(),
                got: poses.len(),
            });
        }
        Ok(())
    }

    /// Advance `state` by one environment step (`params.substeps` substeps) while the colliders move
    /// from `start` to `end` (one pose per collider). `first_substep` only labels errors.
    pub fn step(
        &mut self,
        state: &mut State<T>,
        start: &[ColliderPose<T>],
        end: &[ColliderPose<T>],
        first_substep: usize,
    ) -> Result<(), MpmError> {
        on_team(|| self.step_here(state, start, end, first_substep))
    }

    /// [`Simulator::step`] on the calling thread (the team's leader).
    fn step_here(
        &mut self,
        state: &mut State<T>,
        start: &[ColliderPose<T>],
        end: &[ColliderPose<T>],
        first_substep: usize,
    ) -> Result<(), MpmError> {
        self.validate(state)?;
        self.check_poses(start)?;
        self.check_poses(end)?;
        // The substeps run on the particles sorted by grid block and cell (see `Order`); the
        // caller's state goes back in its own order, also when a substep fails.
        let mut w = Watch::start();
        self.enter_order(&state.x);
        let mut run = core::mem::take(&mut self.run_state);
        self.order.gather(state, &mut run);
        self.times.order += w.lap();
        let mut r = Ok(());
        for s in 0..self.params.substeps {
            r = self.substep(&mut run, start, end, s, first_substep + s);
            if r.is_err() {
                break;
            }
        }
        let mut w = Watch::start();
        self.order.scatter(&run, state);
        self.run_state = run;
        self.times.order += w.lap();
        self.leave_order();
        r
    }

    /// Sort the particles at `x` for the environment step about to run (the order lasts until
    /// [`Simulator::leave_order`]).
    pub(crate) fn enter_order(&mut self, x: &[[T; 3]]) {
        let inv_dx = self.k.inv_dx;
        self.order.sort(&self.blocks, x, inv_dx);
        if self.objects.iter().all(|&o| o == self.objects[0]) {
            return; // one object: nothing to permute
        }
        for (r, &p) in self.run_objects.iter_mut().zip(&self.order.perm) {
            *r = self.objects[p as usize];
        }
    }

    /// Back to the caller's particle order (for direct substep calls).
    pub(crate) fn leave_order(&mut self) {
        self.run_objects.clone_from(&self.objects);
        self.order.perm.clear();
    }

    /// Pose of every collider at substep fraction `alpha`.
    fn set_poses(&mut self, start: &[ColliderPose<T>], end: &[ColliderPose<T>], s: usize) {
        let ns = T::from_f64(self.params.substeps as f64);
        let a0 = T::from_f64(s as f64) / ns;
        let a1 = T::from_f64((s + 1) as f64) / ns;
        self.cur.clear();
        self.next.clear();
        for (a, b) in start.iter().zip(end) {
            self.cur.push(interpolate(a, b, a0));
            self.next.push(interpolate(a, b, a1));
        }
    }

    /// Everything of a substep up to (not including) G2P; the particles' F becomes the new one (after
    /// plasticity) in place, or, with `src`, the substep reads the particles from `src` and `state`
    /// only receives F.
    fn prepare(
        &mut self,
        state: &mut State<T>,
        src: Option<&State<T>>,
        start: &[ColliderPose<T>],
        end: &[ColliderPose<T>],
        s: usize,
        tape: Tape,
    ) {
        let inv_dx = self.k.inv_dx;
        let mut w = Watch::start();
        // Binning (serial) runs beside the material pass (parallel): they read different fields.
        let mut blocks = core::mem::take(&mut self.blocks);
        let State { x, v, f, c } = state;
        let (x, v, c, f_in) = match src {
            Some(s) => (&s.x[..], &s.v[..], &s.c[..], Some(&s.f[..])),
            None => (&x[..], &v[..], &c[..], None),
        };
        let (bin, ()) = join(
            || {
                let mut w = Watch::start();
                blocks.rebuild(x, inv_dx);
                w.lap()
            },
            || self.material_pass(f, f_in, c, tape != Tape::Off),
        );
        self.blocks = blocks;
        self.times.bin += bin;
        self.times.material += w.lap();
        self.p2g(x, v);
        self.times.p2g += w.lap();
        self.set_poses(start, end, s);
        self.grid_update();
        self.times.grid += w.lap();
    }

    /// One substep in place.
    pub(crate) fn substep(
        &mut self,
        state: &mut State<T>,
        start: &[ColliderPose<T>],
        end: &[ColliderPose<T>],
        s: usize,
        global: usize,
    ) -> Result<(), MpmError> {
        self.substep_taped(state, None, start, end, s, global, Tape::Off)
    }

    /// One substep, optionally recording its material points on the tape: in place, or from `src`
    /// into `state` (every field of `state` is written; the recompute keeps each substep's state in
    /// a buffer of its own, and copying it there first cost a full read and write of the state).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn substep_taped(
        &mut self,
        state: &mut State<T>,
        src: Option<&State<T>>,
        start: &[ColliderPose<T>],
        end: &[ColliderPose<T>],
        s: usize,
        global: usize,
        tape: Tape,
    ) -> Result<(), MpmError> {
        if let Some(src) = src {
            state.resize_for(src.len());
        }
        self.prepare(state, src, start, end, s, tape);
        let mut w = Watch::start();
        let r = self.g2p(state, src.map(|s| &s.x[..]), global);
        self.times.g2p += w.lap();
        if let Tape::Record(t) = tape {
            self.swap_tape(t);
        }
        r
    }

    /// Exchange the live binning, material and grid buffers with tape slot `t` (growing the tape
    /// as needed).
    fn swap_tape(&mut self, t: usize) {
        if self.tape_affine.len() <= t {
            self.tape_affine.resize_with(t + 1, Vec::new);
            self.tape_mp.resize_with(t + 1, Vec::new);
            self.tape_nodes.resize_with(t + 1, Vec::new);
            self.tape_blocks.resize_with(t + 1, || Blocks::new(N));
        }
        core::mem::swap(&mut self.affine, &mut self.tape_affine[t]);
        core::mem::swap(&mut self.mp, &mut self.tape_mp[t]);
        core::mem::swap(&mut self.nodes, &mut self.tape_nodes[t]);
        core::mem::swap(&mut self.blocks, &mut self.tape_blocks[t]);
    }

    /// Bytes held by the substep tape (the adjoint's per-substep scratch: affine terms, material
    /// records, grid nodes, binning).
    pub fn tape_bytes(&self) -> usize {
        let cap = |n: usize, size: usize| n * size;
        self.tape_affine.iter().map(|v| cap(v.capacity(), core::mem::size_of::<M3<T>>())).sum::<usize>()
            + self
                .tape_mp
                .iter()
                .map(|v| cap(v.capacity(), core::mem::size_of::<MaterialTape<T, LANES>>()))
                .sum::<usize>()
            + self
                .tape_nodes
                .iter()
                .map(|v| cap(v.capacity(), core::mem::size_of::<Node<T>>()))
                .sum::<usize>()
            + self.tape_blocks.iter().map(Blocks::bytes).sum::<usize>()
    }

    /// Reverse of one substep from `state_in` (which it turned into `state_out`): `g` holds
    /// dL/d(state after the substep) on entry and dL/d(state before) on return; pose gradients are added to `g_start` / `g_end`. The substep's material
    /// points must have been recorded ([`Tape::Record`]) since the last adjoint of substep `s`.
    pub(crate) fn substep_backward(
        &mut self,
        state_in: &State<T>,
        state_out: &State<T>,
        g: &mut State<T>,
        start: &[ColliderPose<T>],
        end: &[ColliderPose<T>],
        s: usize,
        g_start: &mut [ColliderPose<T>],
        g_end: &mut [ColliderPose<T>],
    ) {
        // The recorded binning, material points and grid of this substep: nothing to redo.
        self.swap_tape(s);
        self.set_poses(start, end, s);
        let mut w = Watch::start();
        self.g2p_backward(state_in, &state_out.v, g);
        self.times.g2p_backward += w.lap();
        let per_collider = self.grid_update_backward();
        let ns = T::from_f64(self.params.substeps as f64);
        let a0 = T::from_f64(s as f64) / ns;
        let a1 = T::from_f64((s + 1) as f64) / ns;
        for (c, pg) in per_collider.iter().enumerate() {
            interpolate_backward(&start[c], &end[c], a0, pg.p_cur, pg.q_cur, &mut g_start[c], &mut g_end[c]);
            interpolate_backward(
                &start[c],
                &end[c],
                a1,
                pg.p_next,
                pg.q_next,
                &mut g_start[c],
                &mut g_end[c],
            );
        }
        self.times.grid_backward += w.lap();
        self.p2g_backward(state_in, g);
    }
}

impl Issue {
    pub(crate) fn into_error(self, substep: usize, limit: f32) -> MpmError {
        match self.cfl_bits {
            None => MpmError::NonFinite { substep, particle: self.particle },
            Some(bits) => {
                MpmError::Cfl { substep, particle: self.particle, cells: f32::from_bits(bits), limit }
            }
        }
    }
}
