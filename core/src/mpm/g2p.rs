//! Grid to particle: gather velocity and the APIC affine field, advect and clamp, adopt the plastic
//! F; with the CFL and finiteness checks, and the adjoint (whose grid-side half is a block scatter
//! like P2G's).
//!
//! `v = Σ wᵢ vᵢ`, `C = (4/dx) Σ wᵢ vᵢ (i − fx)ᵀ`, `x ← clamp(x + dt·v, [lo, hi])`, `F ← F_new`.

#[cfg(all(feature = "std", target_arch = "x86_64"))]
use super::grid::{cell_groups_chunk, for_ranges, Blocks, MAX_CELL_CHUNK};
use super::grid::{
    for_cell_groups, for_chunks, for_chunks4, node_in_local, row_lanes, with_avx2, CellGroup, CellKernel,
    LOCAL_NODES,
};
use super::kernel::{LaneStencil, Stencil};
#[cfg(all(feature = "std", target_arch = "x86_64"))]
use super::pairs::{
    gather_rows, lanes3, pair_groups_chunk, PairCell, PairKernel, MAX_PAIR_CHUNK, PAIR_LANES,
};
#[cfg(all(feature = "std", target_arch = "x86_64"))]
use super::real::{same_type, same_type_mut};
use super::real::{Real, M3, V3};
use super::sim::{Consts, Issue, Simulator, PARTICLE_CHUNK};
use super::{MpmError, State};

/// Velocity and affine field a particle gathers from the grid.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Gathered<T> {
    /// `Σ wᵢ vᵢ`.
    pub v: V3<T>,
    /// `(4/dx) Σ wᵢ vᵢ (i − fx)ᵀ`.
    pub c: M3<T>,
}

/// Velocity and `C` of the particle with stencil `st` from a node window (`off`: its base node in
/// the window). Separable sums: along `k` per row (plain and `k`-weighted), along `j` per plane,
/// then along `i`; `C = (4/dx)[Σ wᵢ vᵢ (i, j, k)ᵀ − v fxᵀ]`. The per-particle recipe (it ran
/// the forward gather before the cell groups) that [`gather_stencil_lanes`] must match bit for bit.
#[cfg(test)]
pub(crate) fn gather_stencil<T: Real>(
    st: &Stencil<T>,
    win: &[[T; 3]; LOCAL_NODES],
    off: [usize; 3],
    four_inv_dx: T,
) -> Gathered<T> {
    let two = T::from_f64(2.0);
    let kw = [st.w[2][1], two * st.w[2][2]];
    let jw = [st.w[1][1], two * st.w[1][2]];
    let iw = [st.w[0][1], two * st.w[0][2]];
    let mut v = V3::zero();
    let mut ci = V3::zero();
    let mut cj = V3::zero();
    let mut ck = V3::zero();
    for ii in 0..3 {
        let mut s = V3::zero();
        let mut sj = V3::zero();
        let mut sk = V3::zero();
        for jj in 0..3 {
            let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
            let (a, b, c) = (V3(win[row]), V3(win[row + 1]), V3(win[row + 2]));
            let r = a.scale(st.w[2][0]) + b.scale(st.w[2][1]) + c.scale(st.w[2][2]);
            let rk = b.scale(kw[0]) + c.scale(kw[1]);
            s += r.scale(st.w[1][jj]);
            sk += rk.scale(st.w[1][jj]);
            if jj > 0 {
                sj += r.scale(jw[jj - 1]);
            }
        }
        v += s.scale(st.w[0][ii]);
        cj += sj.scale(st.w[0][ii]);
        ck += sk.scale(st.w[0][ii]);
        if ii > 0 {
            ci += s.scale(iw[ii - 1]);
        }
    }
    let cols = [ci, cj, ck];
    let mut c = M3::zero();
    for r in 0..3 {
        for col in 0..3 {
            c.0[r][col] = (cols[col].0[r] - v.0[r] * st.fx.0[col]) * four_inv_dx;
        }
    }
    Gathered { v, c }
}

/// [`gather_stencil`] for `L` particles that share a base node (`off` in the window), one per
/// lane: each lane runs exactly the scalar recipe (same operations, same order), with every node
/// value read once for all lanes.
#[inline(always)]
pub(crate) fn gather_stencil_lanes<T: Real, const L: usize>(
    st: &LaneStencil<T, L>,
    win: &[[T; 3]; LOCAL_NODES],
    off: [usize; 3],
    four_inv_dx: T,
) -> [Gathered<T>; L] {
    type Ln<T, const L: usize> = [T; L];
    // Plain loops, not `core::array::from_fn` (whose inlining has varied between builds).
    #[inline(always)]
    fn lanes<T: Real, const L: usize>(f: impl Fn(usize) -> T) -> Ln<T, L> {
        let mut o = [T::ZERO; L];
        for (l, e) in o.iter_mut().enumerate() {
            *e = f(l);
        }
        o
    }
    let two = T::from_f64(2.0);
    let w = &st.w;
    let kw: [Ln<T, L>; 2] = [w[2][1], lanes(|l| two * w[2][2][l])];
    let jw: [Ln<T, L>; 2] = [w[1][1], lanes(|l| two * w[1][2][l])];
    let iw: [Ln<T, L>; 2] = [w[0][1], lanes(|l| two * w[0][2][l])];
    let z = [[T::ZERO; L]; 3];
    let (mut v, mut ci, mut cj, mut ck) = (z, z, z, z);
    // One velocity component at a time (fewer live registers); per component exactly the scalar
    // order of operations.
    for e in 0..3 {
        let (mut ve, mut cie, mut cje, mut cke) = ([T::ZERO; L], [T::ZERO; L], [T::ZERO; L], [T::ZERO; L]);
        for ii in 0..3 {
            let (mut s, mut sj, mut sk) = ([T::ZERO; L], [T::ZERO; L], [T::ZERO; L]);
            for jj in 0..3 {
                let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                let (a, b, c) = (win[row][e], win[row + 1][e], win[row + 2][e]);
                for l in 0..L {
                    let r = a * w[2][0][l] + b * w[2][1][l] + c * w[2][2][l];
                    let rk = b * kw[0][l] + c * kw[1][l];
                    s[l] += r * w[1][jj][l];
                    sk[l] += rk * w[1][jj][l];
                    if jj > 0 {
                        sj[l] += r * jw[jj - 1][l];
                    }
                }
            }
            for l in 0..L {
                ve[l] += s[l] * w[0][ii][l];
                cje[l] += sj[l] * w[0][ii][l];
                cke[l] += sk[l] * w[0][ii][l];
                if ii > 0 {
                    cie[l] += s[l] * iw[ii - 1][l];
                }
            }
        }
        (v[e], ci[e], cj[e], ck[e]) = (ve, cie, cje, cke);
    }
    let cols = [ci, cj, ck];
    let mut out = [Gathered::default(); L];
    for (l, o) in out.iter_mut().enumerate() {
        for r in 0..3 {
            o.v.0[r] = v[r][l];
            for col in 0..3 {
                o.c.0[r][col] = (cols[col][r][l] - v[r][l] * st.fx[col][l]) * four_inv_dx;
            }
        }
    }
    out
}

/// [`gather_stencil_lanes`] for lanes whose base nodes are `off` or, where `shift[l]`, `off` plus
/// one along z (two neighbouring cells in one register): a shifted lane reads nodes 1..4 of each
/// window row instead of 0..3, and otherwise runs exactly the scalar recipe (same operations, same
/// order), so every lane gets [`gather_stencil`]'s bits.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[inline(always)]
pub(crate) fn gather_stencil_lanes_shift<T: Real, const L: usize>(
    st: &LaneStencil<T, L>,
    win: &[[T; 3]; LOCAL_NODES],
    off: [usize; 3],
    shift: &[bool; L],
    four_inv_dx: T,
) -> GatheredLanes<T, L> {
    type Ln<T, const L: usize> = [T; L];
    #[inline(always)]
    fn lanes<T: Real, const L: usize>(f: impl Fn(usize) -> T) -> Ln<T, L> {
        let mut o = [T::ZERO; L];
        for (l, e) in o.iter_mut().enumerate() {
            *e = f(l);
        }
        o
    }
    let two = T::from_f64(2.0);
    let w = &st.w;
    let kw: [Ln<T, L>; 2] = [w[2][1], lanes(|l| two * w[2][2][l])];
    let jw: [Ln<T, L>; 2] = [w[1][1], lanes(|l| two * w[1][2][l])];
    let iw: [Ln<T, L>; 2] = [w[0][1], lanes(|l| two * w[0][2][l])];
    let z = [[T::ZERO; L]; 3];
    let (mut v, mut ci, mut cj, mut ck) = (z, z, z, z);
    for e in 0..3 {
        let (mut ve, mut cie, mut cje, mut cke) = ([T::ZERO; L], [T::ZERO; L], [T::ZERO; L], [T::ZERO; L]);
        for ii in 0..3 {
            let (mut s, mut sj, mut sk) = ([T::ZERO; L], [T::ZERO; L], [T::ZERO; L]);
            for jj in 0..3 {
                let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                // The fourth node exists whenever a lane is shifted (off[2] ≤ 2 then); else any.
                let n =
                    [win[row][e], win[row + 1][e], win[row + 2][e], win[(row + 3).min(LOCAL_NODES - 1)][e]];
                let mut a = [T::ZERO; L];
                let mut b = [T::ZERO; L];
                let mut c = [T::ZERO; L];
                for l in 0..L {
                    (a[l], b[l], c[l]) = if shift[l] { (n[1], n[2], n[3]) } else { (n[0], n[1], n[2]) };
                }
                for l in 0..L {
                    let r = a[l] * w[2][0][l] + b[l] * w[2][1][l] + c[l] * w[2][2][l];
                    let rk = b[l] * kw[0][l] + c[l] * kw[1][l];
                    s[l] += r * w[1][jj][l];
                    sk[l] += rk * w[1][jj][l];
                    if jj > 0 {
                        sj[l] += r * jw[jj - 1][l];
                    }
                }
            }
            for l in 0..L {
                ve[l] += s[l] * w[0][ii][l];
                cje[l] += sj[l] * w[0][ii][l];
                cke[l] += sk[l] * w[0][ii][l];
                if ii > 0 {
                    cie[l] += s[l] * iw[ii - 1][l];
                }
            }
        }
        (v[e], ci[e], cj[e], ck[e]) = (ve, cie, cje, cke);
    }
    let cols = [ci, cj, ck];
    let mut c = [[[T::ZERO; L]; 3]; 3];
    for r in 0..3 {
        for col in 0..3 {
            for l in 0..L {
                c[r][col][l] = (cols[col][r][l] - v[r][l] * st.fx[col][l]) * four_inv_dx;
            }
        }
    }
    GatheredLanes { v, c }
}

/// [`Gathered`] of `L` particles, one per lane: `v[row][lane]`, `c[row][col][lane]`.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[derive(Clone, Copy)]
pub(crate) struct GatheredLanes<T, const L: usize> {
    pub v: [[T; L]; 3],
    pub c: [[[T; L]; 3]; 3],
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
impl<T: Real, const L: usize> GatheredLanes<T, L> {
    /// Every lane's [`Gathered`] (all `L` at once; picking one lane at a time from memory compiled
    /// to gathers stalled on the lanes' recent stores). Inside AVX-512 code this compiles to
    /// scatters to the stack, so the one-pass G2P's hot path writes its particles with
    /// [`store_pair_group`] instead and uses this only for the verdict of a group with a bad lane.
    #[inline(always)]
    pub fn lanes(&self) -> [Gathered<T>; L] {
        let mut out = [Gathered::default(); L];
        for (l, o) in out.iter_mut().enumerate() {
            for r in 0..3 {
                o.v.0[r] = self.v[r][l];
                for col in 0..3 {
                    o.c.0[r][col] = self.c[r][col][l];
                }
            }
        }
        out
    }
}

/// One cell group of [`gather_pairs_chunk`]: its first `n` lanes hold the particles `particle[..n]`
/// (the rest repeat lane 0), at positions `x[axis][lane]`, with what they gathered.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
pub(crate) struct PairGroup<'a> {
    pub n: usize,
    pub particle: &'a [usize; PAIR_LANES],
    pub x: &'a [[f32; PAIR_LANES]; 3],
    pub g: &'a GatheredLanes<f32, PAIR_LANES>,
}

/// The forward G2P's [`PairKernel`]: each group's velocity and `C` gathered, handed to `emit`.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
struct GatherPairs<'e, E> {
    four_inv_dx: f32,
    emit: &'e mut E,
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
impl<E: FnMut(PairGroup<'_>)> PairKernel<[f32; 3]> for GatherPairs<'_, E> {
    #[inline(always)]
    fn run(&mut self, c: &PairCell<'_, [f32; 3]>) {
        let g = gather_stencil_lanes_shift(c.st, c.win, c.off, c.shift, self.four_inv_dx);
        (self.emit)(PairGroup { n: c.n, particle: c.particle, x: c.x, g: &g });
    }
}

/// One chunk of the G2P gather (entries `first..first + len` in block order) in AVX-512 registers,
/// in cell-pair groups ([`pair_groups_chunk`], [`gather_stencil_lanes_shift`]), handing each
/// group's results to `emit` (in lanes, [`PairGroup`]). Per-particle results, so the grouping
/// changes no bits.
///
/// # Safety
/// The CPU must support AVX-512F.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn gather_pairs_chunk(
    blocks: &Blocks,
    xs: &[[f32; 3]],
    inv_dx: f32,
    first: usize,
    len: usize,
    get: &impl Fn(usize) -> [f32; 3],
    four_inv_dx: f32,
    emit: &mut impl FnMut(PairGroup<'_>),
) {
    let mut kernel = GatherPairs { four_inv_dx, emit };
    // SAFETY: the caller's promise.
    unsafe { pair_groups_chunk(blocks, xs, inv_dx, first, len, get, [0.0; 3], &mut kernel) }
}

/// Writes the first `n` lanes of a G2P cell group to their particles `ps[l]`: velocity, `C` and
/// the new position `xn`. One 16 × 16 transposition in registers gives each lane its row (v, C
/// row-major, x); three masked stores put it in place. (Per lane, the compiler had made the
/// transposition scatters to the stack, which Zen 4 runs microcoded.) Data movement only.
///
/// # Safety
/// Each `ps[..n]` must be in bounds of `x`, `v` and `c`, and no other thread may write those rows.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn store_pair_group(
    g: &GatheredLanes<f32, PAIR_LANES>,
    xn: &[[f32; PAIR_LANES]; 3],
    ps: &[usize; PAIR_LANES],
    n: usize,
    x: *mut [f32; 3],
    v: *mut [f32; 3],
    c: *mut [f32; 9],
) {
    use core::arch::x86_64::*;
    // SAFETY: each load is of one `[f32; 16]`.
    let ld = |r: &[f32; PAIR_LANES]| unsafe { _mm512_loadu_ps(r.as_ptr()) };
    let c = c.cast::<f32>();
    let rows = [
        ld(&g.v[0]),
        ld(&g.v[1]),
        ld(&g.v[2]),
        ld(&g.c[0][0]),
        ld(&g.c[0][1]),
        ld(&g.c[0][2]),
        ld(&g.c[1][0]),
        ld(&g.c[1][1]),
        ld(&g.c[1][2]),
        ld(&g.c[2][0]),
        ld(&g.c[2][1]),
        ld(&g.c[2][2]),
        ld(&xn[0]),
        ld(&xn[1]),
        ld(&xn[2]),
        _mm512_setzero_ps(),
    ];
    let t = super::lanes512::transpose16(rows);
    for (&p, &r) in ps.iter().zip(&t).take(n) {
        let ri = _mm512_castps_si512(r);
        // SAFETY: the caller's promise; each masked store writes only the row's own floats.
        unsafe {
            _mm512_mask_storeu_ps(v.add(p).cast::<f32>(), 0x7, r);
            _mm512_mask_storeu_ps(c.add(9 * p), 0x1ff, _mm512_castsi512_ps(_mm512_alignr_epi32::<3>(ri, ri)));
            _mm512_mask_storeu_ps(
                x.add(p).cast::<f32>(),
                0x7,
                _mm512_castsi512_ps(_mm512_alignr_epi32::<12>(ri, ri)),
            );
        }
    }
}

/// Whether every entry is finite (all tested, no early exit).
#[inline(always)]
fn all_finite<T: Real>(a: &[T]) -> bool {
    a.iter().fold(true, |acc, e| acc & e.is_finite())
}

/// G2P's particle half for one particle: the new position (advected with the gathered velocity,
/// then clamped) and, when the particle breaks the checks, what the issue reports (`Some(None)`:
/// a non-finite position, velocity, `C` or `F`; `Some(Some(bits))`: a CFL violation of
/// `f32::from_bits(bits)` cells). The one recipe both G2P paths run, so they agree bit for bit.
#[inline(always)]
fn advect<T: Real>(
    k: &Consts<T>,
    limit: T,
    x: [T; 3],
    g: &Gathered<T>,
    f: &[T; 9],
) -> ([T; 3], Option<Option<u32>>) {
    let v = g.v;
    let moved = V3(x) + v.scale(k.dt);
    let xn = V3(moved.0.map(|e| e.min(k.hi).max(k.lo)));
    let cells = v.0.iter().fold(T::ZERO, |a, e| a.max(e.abs())) * k.dt * k.inv_dx;
    // Every entry tested, without branches (so it vectorises): the same verdict as the
    // short-circuit chain.
    let finite = all_finite(&xn.0)
        & all_finite(&v.0)
        & all_finite(g.c.0.as_flattened())
        & all_finite(f)
        & all_finite(&moved.0);
    let flag = if !finite {
        Some(None)
    } else if cells > limit {
        Some(Some((cells.to_f64() as f32).to_bits()))
    } else {
        None
    };
    (xn.0, flag)
}

/// [`advect`]'s new position alone (its operations, so its bits), without the checks: for the
/// adjoint's recompute, which replays substeps the forward checked ([`Simulator::checks`]).
#[inline(always)]
fn advance_position<T: Real>(k: &Consts<T>, x: [T; 3], v: V3<T>) -> [T; 3] {
    let moved = V3(x) + v.scale(k.dt);
    moved.0.map(|e| e.min(k.hi).max(k.lo))
}

/// [`advect`] for the lanes of a cell group: the new positions, and whether a lane may break a
/// check (the caller then runs [`advect`] on each lane for the verdict; `F` is the caller's to
/// check). Per lane the same operations in the same order, so the same bits: the one-pass G2P's
/// particle half in SIMD (one particle at a time, a second copy of it added a third to that G2P).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[inline(always)]
fn advect_lanes<const L: usize>(
    k: &Consts<f32>,
    limit: f32,
    x: &[[f32; L]; 3],
    g: &GatheredLanes<f32, L>,
) -> ([[f32; L]; 3], bool) {
    // Finite iff the largest magnitude's bits are below infinity's: one unsigned max per lane
    // and value (an `&=` of `is_finite` reduced every vector to one flag in turn).
    let mut mag = [0u32; L];
    let mut acc = |e: f32, l: usize| mag[l] = mag[l].max(e.to_bits() & 0x7fff_ffff);
    let mut xn = [[0f32; L]; 3];
    let mut vmax = [0f32; L];
    for a in 0..3 {
        for l in 0..L {
            let v = g.v[a][l];
            let moved = x[a][l] + v * k.dt;
            // `Real`'s min and max (a NaN on the left stays), not `f32`'s inherent ones.
            xn[a][l] = Real::max(Real::min(moved, k.hi), k.lo);
            vmax[l] = Real::max(vmax[l], Real::abs(v));
            acc(moved, l);
            acc(xn[a][l], l);
            acc(v, l);
        }
    }
    for row in &g.c {
        for e in row {
            for l in 0..L {
                acc(e[l], l);
            }
        }
    }
    let mut bad = 0u32;
    for l in 0..L {
        bad |= u32::from(mag[l] >= 0x7f80_0000) | u32::from(vmax[l] * k.dt * k.inv_dx > limit);
    }
    (xn, bad != 0)
}

/// Keep in `first` the lowest issue of a pass: run-order particle `p`'s, when [`advect`] flagged it,
/// named by the caller's index (`perm[p]`; the run order is the caller's when `perm` is empty).
#[inline(always)]
fn keep_lowest(first: &mut Option<Issue>, perm: &[u32], p: usize, flag: Option<Option<u32>>) {
    if let Some(cfl_bits) = flag {
        let is = Issue { particle: perm.get(p).map_or(p, |&q| q as usize), cfl_bits };
        if first.is_none_or(|f| is < f) {
            *first = Some(is);
        }
    }
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
/// Destinations written through raw pointers: chunks of block order write the particles
/// `blocks.order[j]` of their own ranks `j`, which a permutation keeps disjoint.
struct Out<T> {
    x: *mut [T; 3],
    v: *mut [T; 3],
    c: *mut [T; 9],
}
// SAFETY: the pointers are only written at disjoint indices (see above).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
unsafe impl<T> Sync for Out<T> {}
// SAFETY: as above.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
unsafe impl<T> Send for Out<T> {}
#[cfg(all(feature = "std", target_arch = "x86_64"))]
impl<T> Out<T> {
    /// The destinations (a method, so a closure captures all of `Out`, which is `Sync`,
    /// and not its raw-pointer fields).
    fn ptrs(&self) -> (*mut [T; 3], *mut [T; 3], *mut [T; 9]) {
        (self.x, self.v, self.c)
    }
}

/// The one-pass G2P over cell groups (f32 where AVX2 runs and AVX-512 does not): the gather
/// ([`GatherKernel`], 8 lanes in AVX2), then at once each particle's advection and checks with the
/// two-pass G2P's own per-particle function ([`advect`]), written at the particle's index, instead
/// of storing the gathered velocity and `C` in block order for a second pass to read back.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
struct GatherAdvect<'a, T> {
    gather: GatherKernel<T>,
    k: Consts<T>,
    limit: T,
    xs: &'a [[T; 3]],
    fs: &'a [[T; 9]],
    perm: &'a [u32],
    out: &'a Out<T>,
    /// Whether to run the checks ([`Simulator::checks`]).
    check: bool,
    /// The lowest particle with an issue in this chunk (locked only when a particle has one).
    first: std::sync::Mutex<Option<Issue>>,
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
impl<T: Real> CellKernel<T, [T; 3], ()> for GatherAdvect<'_, T> {
    #[inline(always)]
    fn run<const L: usize>(&self, g: &CellGroup<T, L>, win: &[[T; 3]; LOCAL_NODES]) -> [(); L] {
        let r = self.gather.run(g, win);
        let (ox, ov, oc) = self.out.ptrs();
        for (l, r) in r.iter().enumerate().take(g.n) {
            let p = g.particle[l];
            let (xn, flag) = if self.check {
                advect(&self.k, self.limit, self.xs[p], r, &self.fs[p])
            } else {
                (advance_position(&self.k, self.xs[p], r.v), None)
            };
            if flag.is_some() {
                let mut first = self.first.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                keep_lowest(&mut first, self.perm, p, flag);
            }
            // SAFETY: `p` indexes `xs` (read just above), whose length every destination has
            // (asserted by the caller); no other group or chunk writes particle `p` (`Out`).
            unsafe {
                ox.add(p).write(xn);
                ov.add(p).write(r.v.0);
                oc.add(p).write(r.c.to_array());
            }
        }
        [(); L]
    }
}

/// Particles whose adjoint inputs [`Simulator::g2p_backward`] copies at once.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
const GATHER: usize = 32;

/// [`gather_stencil_lanes`] for 8 lanes in AVX2 intrinsics (f32): the same operations in the same
/// order per lane, so the same bits, each node value a broadcast from the window and the weights
/// read from the stencil as memory operands (the lane loops' build kept them in registers and
/// spilled the sums).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
fn gather_avx2(
    st: &LaneStencil<f32, 8>,
    win: &[[f32; 3]; LOCAL_NODES],
    off: [usize; 3],
    four_inv_dx: f32,
) -> [Gathered<f32>; 8] {
    use core::arch::x86_64::*;
    // SAFETY (every `ld`, `sto`): eight floats of an `[f32; 8]`.
    let ld = |a: &[f32; 8]| unsafe { _mm256_loadu_ps(a.as_ptr()) };
    let sto = |a: &mut [f32; 8], v: __m256| unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) };
    let (add, mul, sub, set) = (_mm256_add_ps, _mm256_mul_ps, _mm256_sub_ps, _mm256_set1_ps);
    let w = &st.w;
    let two = set(2.0);
    let mut twice = [[0.0f32; 8]; 3];
    for (a, t) in twice.iter_mut().enumerate() {
        sto(t, mul(two, ld(&w[a][2])));
    }
    // kw = [w₂₁, 2w₂₂], jw = [w₁₁, 2w₁₂], iw = [w₀₁, 2w₀₂].
    let pick = |a: usize, i: usize| if i == 0 { ld(&w[a][1]) } else { ld(&twice[a]) };
    let z = [0.0f32; 8];
    let (mut v, mut ci, mut cj, mut ck) = ([z; 3], [z; 3], [z; 3], [z; 3]);
    for e in 0..3 {
        let zero = _mm256_setzero_ps();
        let (mut ve, mut cie, mut cje, mut cke) = (zero, zero, zero, zero);
        for ii in 0..3 {
            let (mut sm, mut sj, mut sk) = (zero, zero, zero);
            for jj in 0..3 {
                let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                let (a, b, c) = (set(win[row][e]), set(win[row + 1][e]), set(win[row + 2][e]));
                let r = add(add(mul(a, ld(&w[2][0])), mul(b, ld(&w[2][1]))), mul(c, ld(&w[2][2])));
                let rk = add(mul(b, pick(2, 0)), mul(c, pick(2, 1)));
                let w1 = ld(&w[1][jj]);
                sm = add(sm, mul(r, w1));
                sk = add(sk, mul(rk, w1));
                if jj > 0 {
                    sj = add(sj, mul(r, pick(1, jj - 1)));
                }
            }
            let w0 = ld(&w[0][ii]);
            ve = add(ve, mul(sm, w0));
            cje = add(cje, mul(sj, w0));
            cke = add(cke, mul(sk, w0));
            if ii > 0 {
                cie = add(cie, mul(sm, pick(0, ii - 1)));
            }
        }
        sto(&mut v[e], ve);
        sto(&mut ci[e], cie);
        sto(&mut cj[e], cje);
        sto(&mut ck[e], cke);
    }
    let cols = [ci, cj, ck];
    let mut c = [[z; 3]; 3];
    for r in 0..3 {
        for col in 0..3 {
            sto(
                &mut c[r][col],
                mul(sub(ld(&cols[col][r]), mul(ld(&v[r]), ld(&st.fx[col]))), set(four_inv_dx)),
            );
        }
    }
    let mut out = [Gathered::default(); 8];
    for (l, o) in out.iter_mut().enumerate() {
        for r in 0..3 {
            o.v.0[r] = v[r][l];
            for col in 0..3 {
                o.c.0[r][col] = c[r][col][l];
            }
        }
    }
    out
}

/// G2P's gather as a [`for_cell_groups`] kernel.
struct GatherKernel<T> {
    four_inv_dx: T,
}

impl<T: Real> CellKernel<T, [T; 3], Gathered<T>> for GatherKernel<T> {
    #[inline(always)]
    fn run<const L: usize>(&self, g: &CellGroup<T, L>, win: &[[T; 3]; LOCAL_NODES]) -> [Gathered<T>; L] {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if L == 8
            && core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>()
            && std::is_x86_feature_detected!("avx2")
        {
            // SAFETY: T is f32 and L is 8 (checked just above), so each cast only renames the
            // type; the CPU supports AVX2 (checked just above).
            unsafe {
                let o = gather_avx2(
                    &*(&g.st as *const LaneStencil<T, L>).cast::<LaneStencil<f32, 8>>(),
                    &*(win as *const [[T; 3]; LOCAL_NODES]).cast::<[[f32; 3]; LOCAL_NODES]>(),
                    g.off,
                    same_type::<T, f32>(&[self.four_inv_dx])[0],
                );
                return core::mem::transmute_copy(&o);
            }
        }
        gather_stencil_lanes(&g.st, win, g.off, self.four_inv_dx)
    }
}

impl<const N: usize, T: Real> Simulator<N, T> {
    /// Gather and advect every particle in place: velocity and `C` from each particle block's node
    /// window ([`gather_window`]), for the particles of one cell at a time in SIMD lanes; then
    /// advection, clamping and the checks (the material pass left the plastic F in place). With
    /// `x_in` the positions before the substep are read from it and `state.x` only receives the new
    /// ones. With f32 on AVX-512 both halves run in one pass over cell pairs
    /// ([`Simulator::g2p_fused`]), with f32 on AVX2 in one pass over cell groups
    /// ([`Simulator::g2p_fused_cells`]); otherwise in two ([`Simulator::g2p_two_pass`]). Same bits
    /// either way.
    pub(crate) fn g2p(
        &mut self,
        state: &mut State<T>,
        x_in: Option<&[[T; 3]]>,
        substep: usize,
    ) -> Result<(), MpmError> {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>()
            && std::is_x86_feature_detected!("avx512f")
            && !self.portable
            && !self.avx2
        {
            return self.g2p_fused(state, x_in, substep);
        }
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>()
            && std::is_x86_feature_detected!("avx2")
            && !self.portable
        {
            return self.g2p_fused_cells(state, x_in, substep);
        }
        self.g2p_two_pass(state, x_in, substep)
    }

    /// G2P in one pass (f32, AVX-512): the particles of each cell group ([`gather_pairs_chunk`]) are
    /// advected and checked as soon as their velocity and `C` are gathered, while those are in
    /// registers, instead of being stored in block order and read back by a second pass in particle
    /// order. In place, the old positions move to a scratch buffer first (a swap, no copy), so the
    /// pass reads them there and writes every particle's new one into `state.x`.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    fn g2p_fused(
        &mut self,
        state: &mut State<T>,
        x_in: Option<&[[T; 3]]>,
        substep: usize,
    ) -> Result<(), MpmError> {
        let n = state.len();
        if x_in.is_none() {
            core::mem::swap(&mut state.x, &mut self.x_old);
            state.x.resize(n, [T::ZERO; 3]);
        }
        let xs: &[[T; 3]] = match x_in {
            Some(x) => x,
            None => &self.x_old,
        };
        let (blocks, nodes, perm) = (&self.blocks, &self.nodes, &self.order.perm[..]);
        let State { x, v, f, c } = state;
        assert!(
            xs.len() == n
                && x.len() == n
                && v.len() == n
                && f.len() == n
                && c.len() == n
                && blocks.order.len() == n,
            "G2P of {n} particles: state or binning of another size"
        );
        let out = Out { x: x.as_mut_ptr(), v: v.as_mut_ptr(), c: c.as_mut_ptr() };
        let fs = &f[..];
        let k = self.k;
        let four_inv_dx = T::from_f64(4.0) * k.inv_dx;
        let limit = T::from_f64(f64::from(self.params.cfl));
        let check = self.checks;
        let chunk = 4 * PARTICLE_CHUNK;
        let issue = for_ranges(n, chunk, |ci| {
            let mut first: Option<Issue> = None;
            // SAFETY: T is f32 (checked by the caller), so the casts only rename the type.
            let (k32, limit32) = unsafe {
                (*(&k as *const Consts<T>).cast::<Consts<f32>>(), *(&limit as *const T).cast::<f32>())
            };
            let mut emit = |grp: PairGroup<'_>| {
                let (xn, bad) = advect_lanes(&k32, limit32, grp.x, grp.g);
                // Whether some `F` is not finite (tested per particle in the loop that names the
                // particles, where it stays scalar loads; in lanes, these loops compiled to gathers).
                let mut f_bad = false;
                let ps = grp.particle;
                for &p in ps.iter().take(grp.n) {
                    assert!(p < n, "binning names particle {p} of {n}");
                    f_bad |= check && !all_finite(&fs[p]);
                }
                // SAFETY: the CPU supports AVX-512F (checked by the caller); T is f32 (checked by the
                // caller), so the casts only rename the type; every `ps[..n]` < n, the length of each
                // destination (asserted above), and no other chunk writes those particles (`Out`).
                let (ox, ov, oc) = out.ptrs();
                unsafe { store_pair_group(grp.g, &xn, ps, grp.n, ox.cast(), ov.cast(), oc.cast()) };
                if check && (bad || f_bad) {
                    // The verdict, per particle, from the scalar recipe (its position the same).
                    for (l, g) in grp.g.lanes().iter().enumerate().take(grp.n) {
                        let p = ps[l];
                        // SAFETY: T is f32 (checked by the caller), so this only renames the type.
                        let g = unsafe { *(g as *const Gathered<f32>).cast::<Gathered<T>>() };
                        let (_, flag) = advect(&k, limit, xs[p], &g, &fs[p]);
                        keep_lowest(&mut first, perm, p, flag);
                    }
                }
            };
            let j0 = ci * chunk;
            // SAFETY: T is f32 (checked by the caller), so the casts only rename the element type;
            // the CPU supports AVX-512F (checked by the caller).
            unsafe {
                let f = |t: T| *(&t as *const T).cast::<f32>();
                let get32 = |i: usize| *(&nodes[i].v.0 as *const [T; 3]).cast::<[f32; 3]>();
                gather_pairs_chunk(
                    blocks,
                    same_type(xs),
                    f(k.inv_dx),
                    j0,
                    chunk.min(n - j0),
                    &get32,
                    f(four_inv_dx),
                    &mut emit,
                );
            }
            first
        });
        match issue {
            Some(is) => Err(is.into_error(substep, self.params.cfl)),
            None => Ok(()),
        }
    }

    /// G2P in one pass over cell groups ([`GatherAdvect`]; f32 with AVX2): as [`Simulator::g2p_fused`]
    /// does over cell pairs, the old positions move to a scratch buffer (in place) and each
    /// particle's new state is written as soon as it is gathered. Same bits and the same verdicts
    /// as [`Simulator::g2p_two_pass`] (the lowest particle with an issue).
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    fn g2p_fused_cells(
        &mut self,
        state: &mut State<T>,
        x_in: Option<&[[T; 3]]>,
        substep: usize,
    ) -> Result<(), MpmError> {
        let n = state.len();
        if x_in.is_none() {
            core::mem::swap(&mut state.x, &mut self.x_old);
            state.x.resize(n, [T::ZERO; 3]);
        }
        let xs: &[[T; 3]] = match x_in {
            Some(x) => x,
            None => &self.x_old,
        };
        let (blocks, nodes, perm) = (&self.blocks, &self.nodes, &self.order.perm[..]);
        let State { x, v, f, c } = state;
        assert!(
            xs.len() == n
                && x.len() == n
                && v.len() == n
                && f.len() == n
                && c.len() == n
                && blocks.order.len() == n,
            "G2P of {n} particles: state or binning of another size"
        );
        let out = Out { x: x.as_mut_ptr(), v: v.as_mut_ptr(), c: c.as_mut_ptr() };
        let fs = &f[..];
        let k = self.k;
        let four_inv_dx = T::from_f64(4.0) * k.inv_dx;
        let limit = T::from_f64(f64::from(self.params.cfl));
        let get = |i: usize| nodes[i].v.0;
        const CHUNK: usize = 4 * PARTICLE_CHUNK;
        const _: () = assert!(CHUNK <= MAX_CELL_CHUNK);
        let issue = for_ranges(n, CHUNK, |ci| {
            let each = GatherAdvect {
                gather: GatherKernel { four_inv_dx },
                k,
                limit,
                xs,
                fs,
                perm,
                out: &out,
                check: self.checks,
                first: std::sync::Mutex::new(None),
            };
            let first = ci * CHUNK;
            let mut unit = [(); CHUNK];
            let len = CHUNK.min(n - first);
            with_avx2(
                #[inline(always)]
                || {
                    cell_groups_chunk(
                        blocks,
                        xs,
                        k.inv_dx,
                        first,
                        &mut unit[..len],
                        [T::ZERO; 3],
                        &get,
                        &each,
                    )
                },
            );
            each.first.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner)
        });
        match issue {
            Some(is) => Err(is.into_error(substep, self.params.cfl)),
            None => Ok(()),
        }
    }

    /// G2P in two passes: the gather in block order, cell groups in SIMD lanes
    /// ([`for_cell_groups`]), into `gathered`; then, in particle order, the advection and checks.
    pub(crate) fn g2p_two_pass(
        &mut self,
        state: &mut State<T>,
        x_in: Option<&[[T; 3]]>,
        substep: usize,
    ) -> Result<(), MpmError> {
        let (blocks, nodes) = (&self.blocks, &self.nodes);
        let k = self.k;
        let four_inv_dx = T::from_f64(4.0) * k.inv_dx;
        let limit = T::from_f64(f64::from(self.params.cfl));
        let n = state.len();
        self.gathered.resize(n, Gathered::default());
        let xs = x_in.unwrap_or(&state.x[..]);
        let get = |i: usize| nodes[i].v.0;
        for_cell_groups(
            blocks,
            xs,
            k.inv_dx,
            4 * PARTICLE_CHUNK,
            &mut self.gathered,
            [T::ZERO; 3],
            get,
            &GatherKernel { four_inv_dx },
        );
        let (gathered, rank) = (&self.gathered, &blocks.rank);
        // Issues name the caller's particle index (the run order is the caller's when `perm` is
        // empty), the lowest one of the substep.
        let perm = &self.order.perm[..];
        let check = self.checks;
        let State { x: xs, v: vs, f: fs, c: cs } = state;
        let issue = for_chunks4(xs, vs, fs, cs, PARTICLE_CHUNK, |ci, xs, vs, fs, cs| {
            with_avx2(
                #[inline(always)]
                || {
                    let mut first: Option<Issue> = None;
                    for i in 0..xs.len() {
                        let p = ci * PARTICLE_CHUNK + i;
                        let x = match x_in {
                            Some(x_in) => x_in[p],
                            None => xs[i],
                        };
                        let g = &gathered[rank[p] as usize];
                        let xn = if check {
                            let (xn, flag) = advect(&k, limit, x, g, &fs[i]);
                            keep_lowest(&mut first, perm, p, flag);
                            xn
                        } else {
                            advance_position(&k, x, g.v)
                        };
                        xs[i] = xn;
                        vs[i] = g.v.0;
                        cs[i] = g.c.to_array();
                    }
                    first
                },
            )
        });
        match issue {
            Some(is) => Err(is.into_error(substep, self.params.cfl)),
            None => Ok(()),
        }
    }

    /// Adjoint of G2P: from `dL/d(state after)` in `g`, computes G2P's share of `dL/dx` per particle
    /// (in block order) and scatters `dL/dvᵢ` into the particle blocks' local buffers. `v_out` is
    /// the velocity G2P gathered (the particles' velocity after the substep). Two passes, each the
    /// per-particle recipe's operations: the `dL/dx` side for a cell's particles at a time in SIMD
    /// lanes ([`for_cell_groups`], every node value read once for all of them), then the scatter,
    /// one pass per particle block.
    pub(crate) fn g2p_backward(&mut self, state: &State<T>, v_out: &[[T; 3]], g: &State<T>) {
        let n = state.len();
        let k = self.k;
        let four_inv_dx = T::from_f64(4.0) * k.inv_dx;
        let (blocks, nodes) = (&self.blocks, &self.nodes);
        self.g_particles.resize(n, V3::zero());
        let get = |i: usize| nodes[i].v.0;
        let ins = AdjInputs { x: &state.x, v_out, gx: &g.x, gv: &g.v, gc: &g.c };
        let ac = AdjConsts { dt: k.dt, lo: k.lo, hi: k.hi, inv_dx: k.inv_dx, four_inv_dx };
        // The AVX-512 cell pairs where they run, else the portable cell groups.
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        let paired = if core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>()
            && std::is_x86_feature_detected!("avx512f")
            && !self.portable
        {
            for_chunks(&mut self.g_particles, MAX_PAIR_CHUNK, |ci, out| {
                // SAFETY: T is f32 (checked just above), so the casts only rename the element
                // type; the CPU supports AVX-512F (checked just above).
                unsafe {
                    let f = |t: T| *(&t as *const T).cast::<f32>();
                    let first = ci * MAX_PAIR_CHUNK;
                    let len = out.len();
                    let get32 = |i: usize| *(&get(i) as *const [T; 3]).cast::<[f32; 3]>();
                    let mut kernel = GradXPairs {
                        ins: AdjInputs {
                            x: same_type(ins.x),
                            v_out: same_type(ins.v_out),
                            gx: same_type(ins.gx),
                            gv: same_type(ins.gv),
                            gc: same_type(ins.gc),
                        },
                        c: AdjConsts {
                            dt: f(ac.dt),
                            lo: f(ac.lo),
                            hi: f(ac.hi),
                            inv_dx: f(ac.inv_dx),
                            four_inv_dx: f(ac.four_inv_dx),
                        },
                        out: core::slice::from_raw_parts_mut(out.as_mut_ptr().cast(), len),
                        first,
                    };
                    pair_groups_chunk(
                        blocks,
                        same_type(&state.x),
                        f(k.inv_dx),
                        first,
                        len,
                        &get32,
                        [0.0; 3],
                        &mut kernel,
                    );
                }
                None::<()>
            });
            true
        } else {
            false
        };
        #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
        let paired = false;
        // The cell groups hand their setups to the scatter pass as rows where it runs in AVX2.
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        let use_rows = !paired
            && core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>()
            && std::is_x86_feature_detected!("avx2");
        #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
        let use_rows = false;
        if use_rows {
            self.setup_rows.resize(n, [[0.0; 4]; 4]);
        }
        if !paired {
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            let rows = SetupRows(self.setup_rows.as_mut_ptr());
            let kernel = GradXKernel {
                ins,
                c: ac,
                #[cfg(all(feature = "std", target_arch = "x86_64"))]
                rows: use_rows.then_some(&rows),
            };
            for_cell_groups(
                blocks,
                &state.x,
                k.inv_dx,
                4 * PARTICLE_CHUNK,
                &mut self.g_particles,
                [T::ZERO; 3],
                get,
                &kernel,
            );
        }
        let setup_rows = &self.setup_rows;
        self.g_local.resize(blocks.pblocks.len() * LOCAL_NODES, [T::ZERO; 3]);
        for_chunks(&mut self.g_local, LOCAL_NODES, |slot, buf| {
            let bc = blocks.coords(blocks.pblocks[slot]);
            let (s0, s1) = (blocks.start[slot] as usize, blocks.start[slot + 1] as usize);
            let rows = use_rows.then(|| &setup_rows[s0..s1]);
            g2p_scatter_slot(buf, &blocks.order[s0..s1], bc, &ins, &ac, rows);
            None::<()>
        });
    }
}

/// The per-particle inputs of the G2P adjoint: positions before the substep, the velocity G2P
/// gathered, and `dL/dx`, `dL/dv`, `dL/dC` after it.
#[derive(Clone, Copy)]
struct AdjInputs<'a, T> {
    x: &'a [[T; 3]],
    v_out: &'a [[T; 3]],
    gx: &'a [[T; 3]],
    gv: &'a [[T; 3]],
    gc: &'a [[T; 9]],
}

/// The constants the G2P adjoint uses.
#[derive(Clone, Copy)]
struct AdjConsts<T> {
    dt: T,
    lo: T,
    hi: T,
    inv_dx: T,
    four_inv_dx: T,
}

/// The G2P adjoint's setup for particle `p` with stencil offset `fx`: `q0` (with
/// `qᵢ = q0 + (4/dx) dL/dC (i, j, k)` what node `i` receives times `wᵢ`), the columns of
/// `(4/dx) dL/dC`, and the direct part of `dL/dx` (through the advection and `C`'s `−fx`).
/// [`adj_setup_lanes`] with one lane, so the per-particle passes and the lane passes share one recipe.
#[inline(always)]
fn adj_setup<T: Real>(
    ins: &AdjInputs<'_, T>,
    p: usize,
    fx: V3<T>,
    k: &AdjConsts<T>,
) -> (V3<T>, [V3<T>; 3], V3<T>) {
    let (q0, gcols, g_x0) = adj_setup_lanes(ins, &[p], &fx.0.map(|e| [e]), k);
    let lane = |a: [[T; 1]; 3]| V3(a.map(|e| e[0]));
    (lane(q0), gcols.map(lane), lane(g_x0))
}

/// [`adj_setup`] for `L` particles at once, lane `l` for particle `ps[l]` with stencil offset
/// `fx[..][l]` ([`adj_setup_soa`] on the particles' inputs in lanes). Returns `q0[e][l]`, the
/// columns `gcols[col][e][l]` and `g_x0[e][l]`.
#[inline(always)]
#[allow(clippy::type_complexity)]
fn adj_setup_lanes<T: Real, const L: usize>(
    ins: &AdjInputs<'_, T>,
    ps: &[usize; L],
    fx: &[[T; L]; 3],
    k: &AdjConsts<T>,
) -> ([[T; L]; 3], [[[T; L]; 3]; 3], [[T; L]; 3]) {
    let z = [T::ZERO; L];
    let mut a = AdjLanes { x: [z; 3], v: [z; 3], gx: [z; 3], gv: [z; 3], gc: [z; 9] };
    for (l, &p) in ps.iter().enumerate() {
        for e in 0..3 {
            (a.x[e][l], a.v[e][l], a.gx[e][l], a.gv[e][l]) =
                (ins.x[p][e], ins.v_out[p][e], ins.gx[p][e], ins.gv[p][e]);
        }
        for e in 0..9 {
            a.gc[e][l] = ins.gc[p][e];
        }
    }
    adj_setup_soa(&a, fx, k)
}

/// [`AdjInputs`] of `L` particles, one per lane (`[entry][lane]`).
struct AdjLanes<T, const L: usize> {
    x: [[T; L]; 3],
    v: [[T; L]; 3],
    gx: [[T; L]; 3],
    gv: [[T; L]; 3],
    gc: [[T; L]; 9],
}

/// [`adj_setup`] of `L` particles from their inputs in lanes, each lane on its own, in lane loops
/// the compiler vectorises (one lane at a time, the setup was most of the scalar work of the
/// cell-group pass).
#[inline(always)]
#[allow(clippy::type_complexity)]
fn adj_setup_soa<T: Real, const L: usize>(
    a: &AdjLanes<T, L>,
    fx: &[[T; L]; 3],
    k: &AdjConsts<T>,
) -> ([[T; L]; 3], [[[T; L]; 3]; 3], [[T; L]; 3]) {
    let z = [T::ZERO; L];
    let (x, v, gx, gv, gc) = (&a.x, &a.v, &a.gx, &a.gv, &a.gc);
    let (mut gxm, mut g_v, mut gc4) = ([z; 3], [z; 3], [z; 9]);
    for a in 0..3 {
        for l in 0..L {
            let moved = x[a][l] + v[a][l] * k.dt;
            gxm[a][l] = if moved > k.lo && moved < k.hi { gx[a][l] } else { T::ZERO };
            g_v[a][l] = gv[a][l] + gxm[a][l] * k.dt;
        }
    }
    for e in 0..9 {
        for l in 0..L {
            gc4[e][l] = gc[e][l] * k.four_inv_dx;
        }
    }
    let s = k.four_inv_dx * k.inv_dx;
    let (mut q0, mut gcols, mut gx0) = ([z; 3], [[z; 3]; 3], [z; 3]);
    for r in 0..3 {
        for l in 0..L {
            let m = gc4[3 * r][l] * fx[0][l] + gc4[3 * r + 1][l] * fx[1][l] + gc4[3 * r + 2][l] * fx[2][l];
            q0[r][l] = g_v[r][l] - m;
            let t = gc[r][l] * v[0][l] + gc[3 + r][l] * v[1][l] + gc[6 + r][l] * v[2][l];
            gx0[r][l] = gxm[r][l] - t * s;
            for col in 0..3 {
                gcols[col][r][l] = gc4[3 * r + col][l];
            }
        }
    }
    (q0, gcols, gx0)
}

/// The `dL/dx` side of the G2P adjoint for `L` particles, one per lane, with stencils `st` whose
/// base node is `off` in the window of node velocities (or, where `shift[l]`, one above it along z:
/// [`row_lanes`]), from their setup ([`adj_setup_soa`]): `dL/dx` through `∇wᵢ (vᵢ·qᵢ)` summed
/// separably (per row along k, per plane along j, then along i), plus the direct part `gx0`. Each
/// lane runs the per-particle recipe's operations in its order.
#[inline(always)]
#[allow(clippy::type_complexity)]
fn grad_x_lanes<T: Real, const L: usize>(
    st: &LaneStencil<T, L>,
    off: [usize; 3],
    shift: &[bool; L],
    win: &[[T; 3]; LOCAL_NODES],
    (q0, gcols, gx0): ([[T; L]; 3], [[[T; L]; 3]; 3], [[T; L]; 3]),
    inv_dx: T,
) -> [[T; L]; 3] {
    let (w, dw) = (&st.w, &st.dw);
    let z = [T::ZERO; L];
    let mut gs = [z; 3];
    for ii in 0..3 {
        let fi = T::from_i32(ii as i32);
        let mut qi = [z; 3];
        for e in 0..3 {
            for l in 0..L {
                qi[e][l] = q0[e][l] + gcols[0][e][l] * fi;
            }
        }
        let (mut p_ww, mut p_dw, mut p_wd) = (z, z, z);
        for jj in 0..3 {
            let fj = T::from_i32(jj as i32);
            let (mut q0j, mut q1j, mut q2j) = ([z; 3], [z; 3], [z; 3]);
            for e in 0..3 {
                for l in 0..L {
                    q0j[e][l] = qi[e][l] + gcols[1][e][l] * fj;
                    q1j[e][l] = q0j[e][l] + gcols[2][e][l];
                    q2j[e][l] = q1j[e][l] + gcols[2][e][l];
                }
            }
            let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
            // n[component][node][lane].
            let n: [[[T; L]; 3]; 3] = core::array::from_fn(|c| row_lanes(win, row, shift, |v| v[c]));
            for l in 0..L {
                let s0 = n[0][0][l] * q0j[0][l] + n[1][0][l] * q0j[1][l] + n[2][0][l] * q0j[2][l];
                let s1 = n[0][1][l] * q1j[0][l] + n[1][1][l] * q1j[1][l] + n[2][1][l] * q1j[2][l];
                let s2 = n[0][2][l] * q2j[0][l] + n[1][2][l] * q2j[1][l] + n[2][2][l] * q2j[2][l];
                let t_w = s0 * w[2][0][l] + s1 * w[2][1][l] + s2 * w[2][2][l];
                let t_d = s0 * dw[2][0][l] + s1 * dw[2][1][l] + s2 * dw[2][2][l];
                p_ww[l] += t_w * w[1][jj][l];
                p_dw[l] += t_w * dw[1][jj][l];
                p_wd[l] += t_d * w[1][jj][l];
            }
        }
        for l in 0..L {
            gs[0][l] += p_ww[l] * dw[0][ii][l];
            gs[1][l] += p_dw[l] * w[0][ii][l];
            gs[2][l] += p_wd[l] * w[0][ii][l];
        }
    }
    let mut out = [z; 3];
    for l in 0..L {
        let g = V3([gx0[0][l], gx0[1][l], gx0[2][l]]) + V3([gs[0][l], gs[1][l], gs[2][l]]).scale(inv_dx);
        for e in 0..3 {
            out[e][l] = g.0[e];
        }
    }
    out
}

/// The G2P adjoint's setup of 8 f32 lanes: `q0`, the columns, `g_x0` ([`adj_setup_lanes`]).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
type Setup8 = ([[f32; 8]; 3], [[[f32; 8]; 3]; 3], [[f32; 8]; 3]);

/// [`grad_x_lanes`] for 8 unshifted lanes in AVX2 intrinsics (f32): the same operations in the
/// same order per lane, so the same bits, with a row's three nodes one after the other (`q`
/// advancing by the third column) and each node value a broadcast from the window, as
/// [`scatter_adj_avx2`](super::p2g) does for the P2G adjoint: compiled from the lane loops, the
/// row's nine node values and nine `q` terms were live at once and spilled.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
fn grad_x_avx2(
    st: &LaneStencil<f32, 8>,
    off: [usize; 3],
    win: &[[f32; 3]; LOCAL_NODES],
    (q0, gcols, gx0): &Setup8,
    inv_dx: f32,
) -> [[f32; 8]; 3] {
    use core::arch::x86_64::*;
    // SAFETY (every `ld`, `sto`): eight floats of an `[f32; 8]`.
    let ld = |a: &[f32; 8]| unsafe { _mm256_loadu_ps(a.as_ptr()) };
    let sto = |a: &mut [f32; 8], v: __m256| unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) };
    let (add, mul, set) = (_mm256_add_ps, _mm256_mul_ps, _mm256_set1_ps);
    let (w, dw) = (&st.w, &st.dw);
    let mut gs = [_mm256_setzero_ps(); 3];
    for ii in 0..3 {
        let fi = set(ii as f32);
        let qi: [__m256; 3] = core::array::from_fn(|e| add(ld(&q0[e]), mul(ld(&gcols[0][e]), fi)));
        let (mut p_ww, mut p_dw, mut p_wd) = (_mm256_setzero_ps(), _mm256_setzero_ps(), _mm256_setzero_ps());
        for jj in 0..3 {
            let fj = set(jj as f32);
            let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
            let mut q: [__m256; 3] = core::array::from_fn(|e| add(qi[e], mul(ld(&gcols[1][e]), fj)));
            let (mut t_w, mut t_d) = (_mm256_setzero_ps(), _mm256_setzero_ps());
            for k in 0..3 {
                if k > 0 {
                    for (e, q) in q.iter_mut().enumerate() {
                        *q = add(*q, ld(&gcols[2][e]));
                    }
                }
                let n = &win[row + k];
                let s = add(add(mul(set(n[0]), q[0]), mul(set(n[1]), q[1])), mul(set(n[2]), q[2]));
                let (sw, sd) = (mul(s, ld(&w[2][k])), mul(s, ld(&dw[2][k])));
                (t_w, t_d) = if k == 0 { (sw, sd) } else { (add(t_w, sw), add(t_d, sd)) };
            }
            p_ww = add(p_ww, mul(t_w, ld(&w[1][jj])));
            p_dw = add(p_dw, mul(t_w, ld(&dw[1][jj])));
            p_wd = add(p_wd, mul(t_d, ld(&w[1][jj])));
        }
        gs[0] = add(gs[0], mul(p_ww, ld(&dw[0][ii])));
        gs[1] = add(gs[1], mul(p_dw, ld(&w[0][ii])));
        gs[2] = add(gs[2], mul(p_wd, ld(&w[0][ii])));
    }
    let mut out = [[0.0f32; 8]; 3];
    for e in 0..3 {
        sto(&mut out[e], add(ld(&gx0[e]), mul(gs[e], set(inv_dx))));
    }
    out
}

/// [`grad_x_lanes`] of a cell group (no lane shifted): [`grad_x_avx2`] for 8 f32 lanes where the
/// CPU has AVX2, else the lane loops. Same bits either way.
#[inline(always)]
#[allow(clippy::type_complexity)]
fn grad_x_group<T: Real, const L: usize>(
    st: &LaneStencil<T, L>,
    off: [usize; 3],
    win: &[[T; 3]; LOCAL_NODES],
    setup: ([[T; L]; 3], [[[T; L]; 3]; 3], [[T; L]; 3]),
    inv_dx: T,
) -> [[T; L]; 3] {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if L == 8
        && core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>()
        && std::is_x86_feature_detected!("avx2")
    {
        // SAFETY: T is f32 and L is 8 (checked just above), so each cast only renames the type;
        // the CPU supports AVX2 (checked just above).
        unsafe {
            let o = grad_x_avx2(
                &*(st as *const LaneStencil<T, L>).cast::<LaneStencil<f32, 8>>(),
                off,
                &*(win as *const [[T; 3]; LOCAL_NODES]).cast::<[[f32; 3]; LOCAL_NODES]>(),
                &*(&setup as *const ([[T; L]; 3], [[[T; L]; 3]; 3], [[T; L]; 3])).cast::<Setup8>(),
                same_type::<T, f32>(&[inv_dx])[0],
            );
            return core::mem::transmute_copy(&o);
        }
    }
    grad_x_lanes(st, off, &[false; L], win, setup, inv_dx)
}

/// The `dL/dx` side of the G2P adjoint as a [`for_cell_groups`] kernel ([`grad_x_lanes`]).
struct GradXKernel<'a, T> {
    ins: AdjInputs<'a, T>,
    c: AdjConsts<T>,
    /// Where the lanes' setups go as rows for the scatter pass (f32, 8 lanes, AVX2), if anywhere.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    rows: Option<&'a SetupRows>,
}

/// The G2P adjoint's setup of every particle as the scatter's 4-float rows `[q0, gcol₀, gcol₁,
/// gcol₂]` (fourth floats zero), at its block-order rank: the `dL/dx` pass computes the setup in
/// any case, and the scatter pass, which had redone it from five per-particle inputs (0.1 ms of
/// the 0.85 ms G2P adjoint per substep, Zen 3, 1 thread), reads it back in block order.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
struct SetupRows(*mut [[f32; 4]; 4]);
// SAFETY: written only at the ranks of the lanes of a cell group, which no other group holds.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
unsafe impl Sync for SetupRows {}

/// Lanes `..n` of an 8-lane setup as rows into `rows` at `rank[l]` (AVX2 transposes).
///
/// # Safety
/// Every `rank[..n]` indexes the buffer behind `rows`, and no other thread writes those entries.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
unsafe fn store_setup_rows(rows: &SetupRows, rank: &[usize; 8], n: usize, setup: &Setup8) {
    use core::arch::x86_64::*;
    let (q0, gcols, _) = setup;
    let mut t = [[[0f32; 4]; 8]; 4];
    // SAFETY: eight floats from each `[f32; 8]`; eight rows into each `[[f32; 4]; 8]`; the
    // destinations: the caller's promise.
    unsafe {
        let ld = |r: &[f32; 8]| _mm256_loadu_ps(r.as_ptr());
        let z = _mm256_setzero_ps();
        super::rows256::quads8([ld(&q0[0]), ld(&q0[1]), ld(&q0[2]), z], t[0].as_mut_ptr());
        for (c, g) in gcols.iter().enumerate() {
            super::rows256::quads8([ld(&g[0]), ld(&g[1]), ld(&g[2]), z], t[c + 1].as_mut_ptr());
        }
        for l in 0..n {
            rows.0.add(rank[l]).write([t[0][l], t[1][l], t[2][l], t[3][l]]);
        }
    }
}

impl<T: Real> CellKernel<T, [T; 3], V3<T>> for GradXKernel<'_, T> {
    #[inline(always)]
    fn run<const L: usize>(&self, g: &CellGroup<T, L>, win: &[[T; 3]; LOCAL_NODES]) -> [V3<T>; L] {
        let setup = adj_setup_lanes(&self.ins, &g.particle, &g.st.fx, &self.c);
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if let Some(rows) = self.rows {
            assert!(L == 8 && core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>());
            // SAFETY: T is f32 and L is 8 (asserted), so the cast only renames the type; the
            // caller made `rows` only where AVX2 runs, over a buffer of every rank; a cell group's
            // ranks are its own.
            unsafe {
                let s = &*(&setup as *const ([[T; L]; 3], [[[T; L]; 3]; 3], [[T; L]; 3])).cast::<Setup8>();
                store_setup_rows(rows, &*(&g.rank as *const [usize; L]).cast(), g.n, s);
            }
        }
        let o = grad_x_group(&g.st, g.off, win, setup, self.c.inv_dx);
        core::array::from_fn(|l| V3([o[0][l], o[1][l], o[2][l]]))
    }
}

/// The `dL/dx` side of the G2P adjoint as a [`PairKernel`] (f32, AVX-512): `dL/dC`, the gathered
/// velocity and `dL/dx` of the particles into lanes by one 16 × 16 transposition ([`gather_rows`]),
/// `dL/dv` by scalar moves ([`lanes3`]); the results back to rows through [`quads16`].
#[cfg(all(feature = "std", target_arch = "x86_64"))]
struct GradXPairs<'a> {
    ins: AdjInputs<'a, f32>,
    c: AdjConsts<f32>,
    /// Entry `j − first` receives block-order position `j`'s result.
    out: &'a mut [V3<f32>],
    first: usize,
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
impl PairKernel<[f32; 3]> for GradXPairs<'_> {
    #[inline(always)]
    fn run(&mut self, g: &PairCell<'_, [f32; 3]>) {
        use core::arch::x86_64::*;
        let (ps, ins) = (g.particle, &self.ins);
        let n = ins.x.len();
        assert!(
            ins.v_out.len() == n
                && ins.gx.len() == n
                && ins.gv.len() == n
                && ins.gc.len() == n
                && ps.iter().all(|&p| p < n),
            "G2P adjoint: a particle out of range"
        );
        // SAFETY: every particle index is in range of every input (asserted); the CPU supports
        // AVX-512F (this runs inside `pair_groups_chunk`, which requires it).
        let t = unsafe {
            super::lanes512::transpose16(gather_rows([9, 3, 3], |l| {
                [ins.gc[ps[l]].as_ptr(), ins.v_out[ps[l]].as_ptr(), ins.gx[ps[l]].as_ptr()]
            }))
        };
        let z = [0f32; PAIR_LANES];
        let mut a = AdjLanes { x: *g.x, v: [z; 3], gx: [z; 3], gv: [z; 3], gc: [z; 9] };
        // SAFETY: each store writes one `[f32; 16]`.
        let st = |d: &mut [f32; PAIR_LANES], r: __m512| unsafe { _mm512_storeu_ps(d.as_mut_ptr(), r) };
        for e in 0..9 {
            st(&mut a.gc[e], t[e]);
        }
        for e in 0..3 {
            st(&mut a.v[e], t[9 + e]);
            st(&mut a.gx[e], t[12 + e]);
        }
        lanes3(ins.gv, ps, &mut a.gv);
        let setup = adj_setup_soa(&a, &g.st.fx, &self.c);
        let o = grad_x_lanes(g.st, g.off, g.shift, g.win, setup, self.c.inv_dx);
        let mut rows = [[0f32; 4]; PAIR_LANES];
        // SAFETY: each load reads one `[f32; 16]`; `rows` holds 16 rows of four.
        unsafe {
            let ld = |s: &[f32; PAIR_LANES]| _mm512_loadu_ps(s.as_ptr());
            super::lanes512::quads16(
                [ld(&o[0]), ld(&o[1]), ld(&o[2]), _mm512_setzero_ps()],
                rows.as_mut_ptr(),
            );
        }
        for (l, r) in rows.iter().enumerate().take(g.n) {
            let i = g.rank[l] - self.first;
            self.out[i] = V3([r[0], r[1], r[2]]);
        }
    }
}

/// The scatter side of the G2P adjoint for one particle block slot: `dL/dvᵢ += wᵢ qᵢ` for the
/// particles `order` (block order) of block `bc` into the slot's local buffer `buf` (zeroed first).
/// With `rows` (f32 with AVX2: [`SetupRows`] of the slot's particles), the setup is read there.
fn g2p_scatter_slot<T: Real>(
    buf: &mut [[T; 3]],
    order: &[u32],
    bc: [usize; 3],
    ins: &AdjInputs<'_, T>,
    k: &AdjConsts<T>,
    rows: Option<&[[[f32; 4]; 4]]>,
) {
    assert_eq!(buf.len(), LOCAL_NODES, "G2P adjoint buffer of {} nodes", buf.len());
    #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
    let _ = rows;
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if let Some(rows) = rows {
        assert!(
            core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>()
                && std::is_x86_feature_detected!("avx2")
                && rows.len() == order.len(),
            "G2P adjoint: setup rows without f32 and AVX2, or of another length"
        );
        let buf: &mut [[f32; 3]] = same_type_mut(buf);
        // SAFETY: T is f32 and the CPU supports AVX2 (asserted just above); `buf` holds
        // LOCAL_NODES nodes (asserted above).
        unsafe {
            g2p_scatter_avx2_rows(
                &mut *buf.as_mut_ptr().cast::<[[f32; 3]; LOCAL_NODES]>(),
                order,
                bc,
                same_type(ins.x),
                same_type::<T, f32>(&[k.inv_dx])[0],
                rows,
            )
        };
        return;
    }
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>() {
        type Kernel =
            unsafe fn(&mut [[f32; 3]; LOCAL_NODES], &[u32], [usize; 3], &AdjInputs<'_, f32>, &AdjConsts<f32>);
        let kernel: Option<Kernel> = if std::is_x86_feature_detected!("avx512f") {
            Some(g2p_scatter_avx512)
        } else if std::is_x86_feature_detected!("avx2") {
            Some(g2p_scatter_avx2)
        } else {
            None
        };
        if let Some(kernel) = kernel {
            let f = |t: T| same_type::<T, f32>(&[t])[0];
            let ins32 = AdjInputs {
                x: same_type(ins.x),
                v_out: same_type(ins.v_out),
                gx: same_type(ins.gx),
                gv: same_type(ins.gv),
                gc: same_type(ins.gc),
            };
            let k32 = AdjConsts {
                dt: f(k.dt),
                lo: f(k.lo),
                hi: f(k.hi),
                inv_dx: f(k.inv_dx),
                four_inv_dx: f(k.four_inv_dx),
            };
            let buf: &mut [[f32; 3]] = same_type_mut(buf);
            // SAFETY: the CPU supports the kernel's instructions (checked just above); `buf` holds
            // LOCAL_NODES nodes (asserted above).
            unsafe {
                kernel(&mut *buf.as_mut_ptr().cast::<[[f32; 3]; LOCAL_NODES]>(), order, bc, &ins32, &k32)
            };
            return;
        }
    }
    with_avx2(
        #[inline(always)]
        || {
            buf.iter_mut().for_each(|b| *b = [T::ZERO; 3]);
            for &p in order {
                let p = p as usize;
                let st = Stencil::new(V3(ins.x[p]), k.inv_dx);
                let off = [0, 1, 2].map(|a| st.base[a] as usize - 4 * bc[a]);
                let (q0, gcols, _) = adj_setup(ins, p, st.fx, k);
                let w = &st.w;
                for ii in 0..3 {
                    let qi = q0 + gcols[0].scale(T::from_i32(ii as i32));
                    for jj in 0..3 {
                        let q0j = qi + gcols[1].scale(T::from_i32(jj as i32));
                        let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                        let wij = w[0][ii] * w[1][jj];
                        for kk in 0..3 {
                            // (Rounds like the separate scatter pass this replaced: golden bits.)
                            let q = q0j + gcols[2].scale(T::from_i32(kk as i32));
                            let val = q.scale(wij * w[2][kk]);
                            let d = &mut buf[row + kk];
                            d[0] += val.0[0];
                            d[1] += val.0[1];
                            d[2] += val.0[2];
                        }
                    }
                }
            }
        },
    );
}

/// [`g2p_scatter_slot`] in AVX-512 registers (f32), the same operations, so the same bits: per
/// group of [`GATHER`] particles the stencils and the setup in lanes; per particle a stencil row's
/// three nodes (nine floats) in one register, the current cell's nine rows staying in registers
/// while particles stay in the cell (as in P2G).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx512f")]
unsafe fn g2p_scatter_avx512(
    buf: &mut [[f32; 3]; LOCAL_NODES],
    order: &[u32],
    bc: [usize; 3],
    ins: &AdjInputs<'_, f32>,
    k: &AdjConsts<f32>,
) {
    use core::arch::x86_64::*;
    super::grid::realign_frame!();
    *buf = [[0.0; 3]; LOCAL_NODES];
    let nodes = buf.as_mut_ptr().cast::<f32>();
    // A row's nine floats (three nodes); the other lanes are computed on but never stored.
    const ROW: __mmask16 = 0x01ff;
    // First float of stencil row r = 3i + j of the cell at `off` (inside `buf`: every stencil
    // node is in the window).
    let row = |off: [usize; 3], r: usize| 3 * node_in_local([off[0] + r / 3, off[1] + r % 3, off[2]]);
    // Lane e of a row: component e % 3 of node e / 3.
    let spread3 = _mm512_setr_epi32(0, 1, 2, 0, 1, 2, 0, 1, 2, 3, 3, 3, 3, 3, 3, 3);
    let kk = _mm512_setr_ps(0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let wpat = _mm512_setr_epi32(0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3, 3, 3, 3, 3);
    let load3 = |a: &[f32; 4]| {
        // SAFETY: four floats from a `[f32; 4]`.
        _mm512_permutexvar_ps(spread3, _mm512_castps128_ps512(unsafe { _mm_loadu_ps(a.as_ptr()) }))
    };
    let mut acc = [_mm512_setzero_ps(); 9];
    let (mut cur, mut cur_key) = ([0usize; 3], usize::MAX);
    const G: usize = GATHER;
    for group in order.chunks(G) {
        let mut xl = [[0.0f32; G]; 3];
        for l in 0..G {
            let p = group[if l < group.len() { l } else { 0 }] as usize;
            for a in 0..3 {
                xl[a][l] = ins.x[p][a];
            }
        }
        let mut base = [[0i32; G]; 3];
        for a in 0..3 {
            for l in 0..G {
                base[a][l] = (xl[a][l] * k.inv_dx - 0.5).floor_i32(); // `base_node`'s recipe
            }
        }
        let st = LaneStencil::new_with_base(&xl, &base, k.inv_dx);
        for q in 0..group.len() {
            let off = [
                base[0][q] as usize - 4 * bc[0],
                base[1][q] as usize - 4 * bc[1],
                base[2][q] as usize - 4 * bc[2],
            ];
            let key = node_in_local(off);
            if key != cur_key {
                if cur_key != usize::MAX {
                    for (r, a) in acc.iter().enumerate() {
                        // SAFETY: nine floats inside `buf` (see `row`).
                        unsafe { _mm512_mask_storeu_ps(nodes.add(row(cur, r)), ROW, *a) };
                    }
                }
                for (r, a) in acc.iter_mut().enumerate() {
                    // SAFETY: nine floats inside `buf` (see `row`).
                    *a = unsafe { _mm512_maskz_loadu_ps(ROW, nodes.add(row(off, r))) };
                }
                (cur, cur_key) = (off, key);
            }
            let fx = V3([st.fx[0][q], st.fx[1][q], st.fx[2][q]]);
            let (q0, gcols, _) = adj_setup(ins, group[q] as usize, fx, k);
            let quad = |v: V3<f32>| [v.0[0], v.0[1], v.0[2], 0.0];
            let (q0r, c0r, c1r, c2r) =
                (load3(&quad(q0)), load3(&quad(gcols[0])), load3(&quad(gcols[1])), load3(&quad(gcols[2])));
            let ck = _mm512_mul_ps(c2r, kk);
            let w2 = _mm512_permutexvar_ps(
                wpat,
                _mm512_castps128_ps512(_mm_setr_ps(st.w[2][0][q], st.w[2][1][q], st.w[2][2][q], 0.0)),
            );
            let c1j = [0.0, 1.0, 2.0].map(|j| _mm512_mul_ps(c1r, _mm512_set1_ps(j)));
            for ii in 0..3 {
                let qir = _mm512_add_ps(q0r, _mm512_mul_ps(c0r, _mm512_set1_ps(ii as f32)));
                for jj in 0..3 {
                    // (q0 + c0·i + c1·j + c2·k) · (wᵢⱼ w₂ₖ) for the row's three nodes.
                    let val = _mm512_add_ps(_mm512_add_ps(qir, c1j[jj]), ck);
                    let wr = _mm512_mul_ps(_mm512_set1_ps(st.w[0][ii][q] * st.w[1][jj][q]), w2);
                    acc[3 * ii + jj] = _mm512_add_ps(acc[3 * ii + jj], _mm512_mul_ps(val, wr));
                }
            }
        }
    }
    if cur_key != usize::MAX {
        for (r, a) in acc.iter().enumerate() {
            // SAFETY: nine floats inside `buf` (see `row`).
            unsafe { _mm512_mask_storeu_ps(nodes.add(row(cur, r)), ROW, *a) };
        }
    }
}

/// [`g2p_scatter_slot`] for CPUs with AVX2 but not AVX-512: per group of [`GATHER`] particles the
/// stencils and the setup in lanes ([`adj_setup_lanes`], the per-particle recipe's operations), then
/// per particle its 27 nodes through [`scatter27`](super::rows256::scatter27) (a row's first eight
/// floats in a 256-bit register, the ninth alone, added to the buffer in memory). Same bits.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
unsafe fn g2p_scatter_avx2(
    buf: &mut [[f32; 3]; LOCAL_NODES],
    order: &[u32],
    bc: [usize; 3],
    ins: &AdjInputs<'_, f32>,
    k: &AdjConsts<f32>,
) {
    use super::rows256::scatter_group;
    use core::arch::x86_64::*;
    super::grid::realign_frame!();
    *buf = [[0.0; 3]; LOCAL_NODES];
    let nodes = buf.as_mut_ptr().cast::<f32>();
    const G: usize = GATHER;
    const _: () = assert!(G.is_multiple_of(8), "quads8 takes lanes 8 at a time");
    for group in order.chunks(G) {
        let ps: [usize; G] = core::array::from_fn(|l| group[if l < group.len() { l } else { 0 }] as usize);
        let mut xl = [[0.0f32; G]; 3];
        for l in 0..G {
            for a in 0..3 {
                xl[a][l] = ins.x[ps[l]][a];
            }
        }
        let mut base = [[0i32; G]; 3];
        for a in 0..3 {
            for l in 0..G {
                base[a][l] = (xl[a][l] * k.inv_dx - 0.5).floor_i32(); // `base_node`'s recipe
            }
        }
        let st = LaneStencil::new_with_base(&xl, &base, k.inv_dx);
        let (q0, gcols, _) = adj_setup_lanes(ins, &ps, &st.fx, k);
        let zero = _mm256_setzero_ps();
        // SAFETY: 8 floats from lane `h` of `[f32; G]` rows (G is a multiple of 8).
        let ld = |r: &[f32; G], h: usize| unsafe { _mm256_loadu_ps(r.as_ptr().add(h)) };
        // Per particle [q0, 0] and [column c, 0].
        let row = |t: usize, c: usize, h: usize| match (t, c) {
            (_, 3) => zero,
            (0, c) => ld(&q0[c], h),
            (t, c) => ld(&gcols[t - 1][c], h),
        };
        let off = |q: usize| [0, 1, 2].map(|a| base[a][q] as usize - 4 * bc[a]);
        // SAFETY: the stencils' nodes lie in the window (the particles are in block `bc`), which
        // `buf` holds whole; G is a multiple of 8.
        unsafe { scatter_group::<3, G>(nodes, group.len(), off, row, &st.w) };
    }
}

/// [`g2p_scatter_avx2`] with the particles' setups read from `rows` (their [`SetupRows`], in the
/// order of `order`) instead of computed: the same values, so the same bits.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
unsafe fn g2p_scatter_avx2_rows(
    buf: &mut [[f32; 3]; LOCAL_NODES],
    order: &[u32],
    bc: [usize; 3],
    x: &[[f32; 3]],
    inv_dx: f32,
    rows: &[[[f32; 4]; 4]],
) {
    use super::rows256::scatter_group_rows;
    super::grid::realign_frame!();
    *buf = [[0.0; 3]; LOCAL_NODES];
    let nodes = buf.as_mut_ptr().cast::<f32>();
    const G: usize = GATHER;
    for (gi, group) in order.chunks(G).enumerate() {
        let mut xl = [[0.0f32; G]; 3];
        for l in 0..G {
            let p = group[if l < group.len() { l } else { 0 }] as usize;
            for a in 0..3 {
                xl[a][l] = x[p][a];
            }
        }
        let mut base = [[0i32; G]; 3];
        for a in 0..3 {
            for l in 0..G {
                base[a][l] = (xl[a][l] * inv_dx - 0.5).floor_i32(); // `base_node`'s recipe
            }
        }
        let st = LaneStencil::new_with_base(&xl, &base, inv_dx);
        let off = |q: usize| [0, 1, 2].map(|a| base[a][q] as usize - 4 * bc[a]);
        // SAFETY: the stencils' nodes lie in the window (the particles are in block `bc`), which
        // `buf` holds whole; `rows` has a row per particle of `order`; G is a multiple of 8.
        unsafe { scatter_group_rows::<3, G>(nodes, group.len(), off, &rows[gi * G..], &st.w) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpm::grid::CELL_LANES;
    use crate::rng::Pcg32;
    use alloc::vec::Vec;

    /// The lane gather gives every particle the bits of the scalar recipe, spare lanes included.
    #[test]
    fn lane_gather_matches_scalar_bits() {
        let mut rng = Pcg32::new(7, 1);
        let mut win = [[0f32; 3]; LOCAL_NODES];
        for n in win.iter_mut() {
            *n = [0, 1, 2].map(|_| rng.range_f32(-2.0, 2.0));
        }
        let inv_dx = 64.0f32;
        let four_inv_dx = 4.0 * inv_dx;
        for (off, used) in [([0usize, 0, 0], CELL_LANES), ([3, 1, 2], 5), ([2, 3, 3], 1)] {
            // Particles of one cell: base node (4 + off) on every axis.
            let base = off.map(|o| (4 + o) as i32);
            let mut x = [[0f32; CELL_LANES]; 3];
            for l in 0..CELL_LANES {
                let src = if l < used { l } else { 0 };
                for a in 0..3 {
                    let mut r = Pcg32::new(11 + src as u64, a as u64);
                    x[a][l] = (base[a] as f32 + 0.5 + r.uniform_f32() * 0.999) / inv_dx;
                }
            }
            let lanes = gather_stencil_lanes(&LaneStencil::new(&x, base, inv_dx), &win, off, four_inv_dx);
            for (l, got) in lanes.iter().enumerate() {
                let st = Stencil::new(V3([x[0][l], x[1][l], x[2][l]]), inv_dx);
                assert_eq!(st.base, base, "lane {l} left its cell");
                let want = gather_stencil(&st, &win, off, four_inv_dx);
                assert_eq!(got.v.0.map(f32::to_bits), want.v.0.map(f32::to_bits), "v, lane {l}, off {off:?}");
                assert_eq!(
                    got.c.to_array().map(f32::to_bits),
                    want.c.to_array().map(f32::to_bits),
                    "C, lane {l}, off {off:?}"
                );
            }
        }
    }

    /// The AVX2 kernel of the G2P adjoint's `dL/dx` side gives every lane the bits of the lane
    /// loops (which the test below ties to the per-particle recipe).
    #[test]
    fn avx2_grad_x_matches_lane_loop_bits() {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if std::is_x86_feature_detected!("avx2") {
            const L: usize = 8;
            let mut rng = Pcg32::new(12, 5);
            let mut win = [[0f32; 3]; LOCAL_NODES];
            for n in win.iter_mut() {
                *n = [0; 3].map(|_| rng.range_f32(-3.0, 3.0));
            }
            let inv_dx = 64.0f32;
            for (t, off) in [[1usize, 2, 0], [0, 0, 0], [3, 3, 3]].into_iter().enumerate() {
                let base = off.map(|o| (8 + o) as i32);
                let x: [[f32; L]; 3] = core::array::from_fn(|a| {
                    core::array::from_fn(|_| (base[a] as f32 + 0.5 + rng.uniform_f32() * 0.999) / inv_dx)
                });
                let scale = if t == 1 { 1e-6 } else { 20.0 };
                let mut lanes = || -> [f32; L] { core::array::from_fn(|_| rng.range_f32(-scale, scale)) };
                let q0 = [lanes(), lanes(), lanes()];
                let gcols =
                    [[lanes(), lanes(), lanes()], [lanes(), lanes(), lanes()], [lanes(), lanes(), lanes()]];
                let gx0 = [lanes(), lanes(), lanes()];
                let st = LaneStencil::new(&x, base, inv_dx);
                let want = grad_x_lanes(&st, off, &[false; L], &win, (q0, gcols, gx0), inv_dx);
                // SAFETY: the CPU supports AVX2 (checked above).
                let got = unsafe { grad_x_avx2(&st, off, &win, &(q0, gcols, gx0), inv_dx) };
                for e in 0..3 {
                    assert_eq!(
                        got[e].map(f32::to_bits),
                        want[e].map(f32::to_bits),
                        "component {e}, offset {off:?}"
                    );
                }
            }
        }
    }

    /// The AVX2 gather gives every lane the bits of the lane loops (tied to the scalar recipe above).
    #[test]
    fn avx2_gather_matches_lane_loop_bits() {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if std::is_x86_feature_detected!("avx2") {
            const L: usize = 8;
            let mut rng = Pcg32::new(13, 2);
            let mut win = [[0f32; 3]; LOCAL_NODES];
            for n in win.iter_mut() {
                *n = [0; 3].map(|_| rng.range_f32(-2.0, 2.0));
            }
            let inv_dx = 64.0f32;
            for off in [[0usize, 0, 0], [3, 1, 2], [3, 3, 3]] {
                let base = off.map(|o| (4 + o) as i32);
                let x: [[f32; L]; 3] = core::array::from_fn(|a| {
                    core::array::from_fn(|_| (base[a] as f32 + 0.5 + rng.uniform_f32() * 0.999) / inv_dx)
                });
                let st = LaneStencil::new(&x, base, inv_dx);
                let want = gather_stencil_lanes(&st, &win, off, 4.0 * inv_dx);
                // SAFETY: the CPU supports AVX2 (checked above).
                let got = unsafe { gather_avx2(&st, &win, off, 4.0 * inv_dx) };
                for l in 0..L {
                    assert_eq!(got[l].v.0.map(f32::to_bits), want[l].v.0.map(f32::to_bits), "v, lane {l}");
                    assert_eq!(
                        got[l].c.to_array().map(f32::to_bits),
                        want[l].c.to_array().map(f32::to_bits),
                        "C, lane {l}"
                    );
                }
            }
        }
    }

    /// The per-particle G2P adjoint the two passes replaced (one loop: dot products and scatter
    /// together), for particle `p` with its stencil `st` at window offset `off`: its `dL/dx`, and
    /// its scatter added into `buf`.
    fn g2p_backward_particle(
        ins: &AdjInputs<'_, f32>,
        p: usize,
        k: &AdjConsts<f32>,
        win: &[[f32; 3]; LOCAL_NODES],
        buf: &mut [[f32; 3]],
        bc: [usize; 3],
    ) -> V3<f32> {
        let x = V3(ins.x[p]);
        let st = Stencil::new(x, k.inv_dx);
        let off = [0, 1, 2].map(|a| st.base[a] as usize - 4 * bc[a]);
        let (w, dw) = (&st.w, &st.dw);
        let v = V3(ins.v_out[p]);
        let moved = x + v.scale(k.dt);
        let gx_out = V3(ins.gx[p]);
        let mut gxm = V3::zero();
        for a in 0..3 {
            if moved.0[a] > k.lo && moved.0[a] < k.hi {
                gxm.0[a] = gx_out.0[a];
            }
        }
        let g_v = V3(ins.gv[p]) + gxm.scale(k.dt);
        let g_c = M3::from_array(ins.gc[p]);
        let gc4 = g_c.scale(k.four_inv_dx);
        let gcols = [gc4.col(0), gc4.col(1), gc4.col(2)];
        let q0 = g_v - gc4.mulv(st.fx);
        let g_x0 = gxm - g_c.tmulv(v).scale(k.four_inv_dx * k.inv_dx);
        let mut gs = [0.0f32; 3];
        for ii in 0..3 {
            let qi = q0 + gcols[0].scale(ii as f32);
            let (mut p_ww, mut p_dw, mut p_wd) = (0.0f32, 0.0f32, 0.0f32);
            for jj in 0..3 {
                let q0j = qi + gcols[1].scale(jj as f32);
                let q1j = q0j + gcols[2];
                let q2j = q1j + gcols[2];
                let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                let s0 = V3(win[row]).dot(q0j);
                let s1 = V3(win[row + 1]).dot(q1j);
                let s2 = V3(win[row + 2]).dot(q2j);
                let t_w = s0 * w[2][0] + s1 * w[2][1] + s2 * w[2][2];
                let t_d = s0 * dw[2][0] + s1 * dw[2][1] + s2 * dw[2][2];
                p_ww += t_w * w[1][jj];
                p_dw += t_w * dw[1][jj];
                p_wd += t_d * w[1][jj];
                let wij = w[0][ii] * w[1][jj];
                for kk in 0..3 {
                    let q = q0j + gcols[2].scale(kk as f32);
                    let val = q.scale(wij * w[2][kk]);
                    let d = &mut buf[row + kk];
                    d[0] += val.0[0];
                    d[1] += val.0[1];
                    d[2] += val.0[2];
                }
            }
            gs[0] += p_ww * dw[0][ii];
            gs[1] += p_dw * w[0][ii];
            gs[2] += p_wd * w[0][ii];
        }
        g_x0 + V3(gs).scale(k.inv_dx)
    }

    /// The two-pass G2P adjoint (the `dL/dx` side in cell lanes, the scatter per block, plain and
    /// in AVX-512) gives the bits of the one-loop per-particle recipe: particles in runs of cells
    /// with interleaved stragglers, some advected out of the domain (their `dL/dx` is cut).
    #[test]
    fn g2p_backward_passes_match_per_particle_bits() {
        let mut rng = Pcg32::new(21, 8);
        let inv_dx = 64.0f32;
        let bc = [1usize, 2, 1];
        let k = AdjConsts { dt: 2e-3, lo: 0.07, hi: 0.17, inv_dx, four_inv_dx: 4.0 * inv_dx };
        let mut win = [[0f32; 3]; LOCAL_NODES];
        for n in win.iter_mut() {
            *n = [0, 1, 2].map(|_| rng.range_f32(-2.0, 2.0));
        }
        let np = 120;
        let (mut x, mut v, mut gx, mut gv, mut gc) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for n in 0..np {
            let cell = if n % 9 == 4 { rng.below(64) as usize } else { (n / 10 * 7) % 64 };
            let off = [cell / 16, (cell / 4) % 4, cell % 4];
            x.push(
                [0, 1, 2].map(|a| ((4 * bc[a] + off[a]) as f32 + 0.5 + rng.uniform_f32() * 0.999) / inv_dx),
            );
            v.push([0, 1, 2].map(|_| rng.range_f32(-5.0, 5.0)));
            gx.push([0, 1, 2].map(|_| rng.range_f32(-1.0, 1.0)));
            gv.push([0, 1, 2].map(|_| rng.range_f32(-1.0, 1.0)));
            gc.push([0; 9].map(|_| rng.range_f32(-1e-2, 1e-2)));
        }
        let ins = AdjInputs { x: &x, v_out: &v, gx: &gx, gv: &gv, gc: &gc };
        let order: Vec<u32> = (0..np as u32).collect();
        let mut want_buf = alloc::vec![[0f32; 3]; LOCAL_NODES];
        let want: Vec<V3<f32>> =
            (0..np).map(|p| g2p_backward_particle(&ins, p, &k, &win, &mut want_buf, bc)).collect();
        let cut = (0..np)
            .filter(|&p| (0..3).any(|a| x[p][a] + v[p][a] * k.dt >= k.hi || x[p][a] + v[p][a] * k.dt <= k.lo))
            .count();
        assert!(cut > 0 && cut < np, "{cut} of {np} particles leave the domain");
        // dL/dx side: each particle's lane in a group of its cell (the other lanes repeat it); with
        // AVX2 the kernel also leaves each particle's setup row for the scatter (checked below).
        let mut rows_buf = alloc::vec![[[f32::NAN; 4]; 4]; np];
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        let rows_out = SetupRows(rows_buf.as_mut_ptr());
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        let avx2 = std::is_x86_feature_detected!("avx2");
        let kernel = GradXKernel {
            ins,
            c: k,
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            rows: avx2.then_some(&rows_out),
        };
        for p in 0..np {
            let base = crate::mpm::kernel::base_node(V3(x[p]), inv_dx);
            let off = [0, 1, 2].map(|a| base[a] as usize - 4 * bc[a]);
            let mut xl = [[0f32; CELL_LANES]; 3];
            for l in 0..CELL_LANES {
                for a in 0..3 {
                    xl[a][l] = x[p][a];
                }
            }
            let g = CellGroup {
                st: LaneStencil::new(&xl, base, inv_dx),
                n: 1,
                off,
                rank: [p; CELL_LANES],
                particle: [p; CELL_LANES],
            };
            let got = kernel.run(&g, &win);
            assert_eq!(got[0].0.map(f32::to_bits), want[p].0.map(f32::to_bits), "dL/dx of particle {p}");
        }
        // The same with different particles of one cell in the lanes (spare lanes repeat the first).
        let mut groups = 0;
        for cell in 0..64usize {
            let base_of = |p: usize| crate::mpm::kernel::base_node(V3(x[p]), inv_dx);
            let base = [0, 1, 2].map(|a| (4 * bc[a] + [cell / 16, (cell / 4) % 4, cell % 4][a]) as i32);
            let ps: Vec<usize> = (0..np).filter(|&p| base_of(p) == base).take(CELL_LANES).collect();
            if ps.len() < 2 {
                continue;
            }
            groups += 1;
            let particle: [usize; CELL_LANES] =
                core::array::from_fn(|l| ps[if l < ps.len() { l } else { 0 }]);
            let xl: [[f32; CELL_LANES]; 3] = core::array::from_fn(|a| particle.map(|p| x[p][a]));
            let g = CellGroup {
                st: LaneStencil::new(&xl, base, inv_dx),
                n: ps.len(),
                off: [0, 1, 2].map(|a| base[a] as usize - 4 * bc[a]),
                rank: particle,
                particle,
            };
            let got = kernel.run(&g, &win);
            for (l, &p) in ps.iter().enumerate() {
                assert_eq!(
                    got[l].0.map(f32::to_bits),
                    want[p].0.map(f32::to_bits),
                    "dL/dx of {p} in lane {l}"
                );
            }
        }
        assert!(groups >= 5, "{groups} cells with several particles");
        // 16 lanes holding two cells next to each other along z, the upper one's lanes shifted (as
        // the AVX-512 cell pairs run them).
        let mut pairs = 0;
        for cell in (0..64usize).filter(|c| c % 4 != 3) {
            let base_of = |p: usize| crate::mpm::kernel::base_node(V3(x[p]), inv_dx);
            let b0 = [0, 1, 2].map(|a| (4 * bc[a] + [cell / 16, (cell / 4) % 4, cell % 4][a]) as i32);
            let b1 = [b0[0], b0[1], b0[2] + 1];
            let lo: Vec<usize> = (0..np).filter(|&p| base_of(p) == b0).take(8).collect();
            let hi: Vec<usize> = (0..np).filter(|&p| base_of(p) == b1).take(8).collect();
            if lo.is_empty() || hi.is_empty() {
                continue;
            }
            pairs += 1;
            let ps: Vec<usize> = lo.iter().chain(&hi).copied().collect();
            let particle: [usize; 16] = core::array::from_fn(|l| ps[if l < ps.len() { l } else { 0 }]);
            let shift: [bool; 16] = core::array::from_fn(|l| l < ps.len() && l >= lo.len());
            let xl: [[f32; 16]; 3] = core::array::from_fn(|a| particle.map(|p| x[p][a]));
            let base: [[i32; 16]; 3] = core::array::from_fn(|a| shift.map(|s| if s { b1[a] } else { b0[a] }));
            let st = LaneStencil::new_with_base(&xl, &base, inv_dx);
            let off = [0, 1, 2].map(|a| b0[a] as usize - 4 * bc[a]);
            let setup = adj_setup_lanes(&ins, &particle, &st.fx, &k);
            let got = grad_x_lanes(&st, off, &shift, &win, setup, k.inv_dx);
            for (l, &p) in ps.iter().enumerate() {
                let g = [got[0][l], got[1][l], got[2][l]];
                assert_eq!(g.map(f32::to_bits), want[p].0.map(f32::to_bits), "dL/dx of {p} in lane {l}");
            }
        }
        assert!(pairs >= 3, "{pairs} cell pairs");
        // Scatter side, through the dispatch (AVX-512 where the CPU has it) and the plain loop.
        let mut got = alloc::vec![[f32::NAN; 3]; LOCAL_NODES];
        g2p_scatter_slot(&mut got, &order, bc, &ins, &k, None);
        for (i, (g, w)) in got.iter().zip(&want_buf).enumerate() {
            assert_eq!(g.map(f32::to_bits), w.map(f32::to_bits), "node {i}");
        }
        // And from the setup rows the dL/dx pass left.
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if avx2 {
            let mut got = alloc::vec![[f32::NAN; 3]; LOCAL_NODES];
            g2p_scatter_slot(&mut got, &order, bc, &ins, &k, Some(&rows_buf));
            for (i, (g, w)) in got.iter().zip(&want_buf).enumerate() {
                assert_eq!(g.map(f32::to_bits), w.map(f32::to_bits), "node {i} from setup rows");
            }
        }
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if std::is_x86_feature_detected!("avx512f") {
            let mut got = [[f32::NAN; 3]; LOCAL_NODES];
            // SAFETY: the CPU supports AVX-512F (checked just above).
            unsafe { g2p_scatter_avx512(&mut got, &order, bc, &ins, &k) };
            for (i, (g, w)) in got.iter().zip(&want_buf).enumerate() {
                assert_eq!(g.map(f32::to_bits), w.map(f32::to_bits), "AVX-512 node {i}");
            }
        }
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if std::is_x86_feature_detected!("avx2") {
            let mut got = [[f32::NAN; 3]; LOCAL_NODES];
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { g2p_scatter_avx2(&mut got, &order, bc, &ins, &k) };
            for (i, (g, w)) in got.iter().zip(&want_buf).enumerate() {
                assert_eq!(g.map(f32::to_bits), w.map(f32::to_bits), "AVX2 node {i}");
            }
        }
    }

    /// The AVX-512 G2P gather with cell pairs gives every particle the bits of the cell-group
    /// pass: runs shorter and longer than a register, cells with and without a neighbour along z
    /// (one at the block's top, which must not pair with the next cell in the block's numbering),
    /// pairs too big to share a register, and a chunk
    /// boundary inside a block.
    #[test]
    fn paired_gather_matches_cell_groups_bits() {
        let mut rng = Pcg32::new(3, 9);
        let inv_dx = 16.0f32;
        let four_inv_dx = 4.0 * inv_dx;
        let mut xs = Vec::new();
        let cells = [
            ([4, 5, 4], 7),
            ([4, 5, 5], 5),
            // 14 + 3 lanes do not fit one register: (4, 5, 7) starts a group of its own.
            ([4, 5, 6], 14),
            ([4, 5, 7], 3),
            // The next cell in the block's numbering after (4, 5, 7), but not its z neighbour.
            ([4, 6, 4], 4),
            ([5, 6, 7], 9),
            ([6, 4, 4], 20),
            ([6, 4, 5], 2),
            ([9, 5, 6], 1),
            ([9, 5, 7], 15),
            ([8, 4, 4], 4),
            ([8, 4, 5], 13),
        ];
        for (c, count) in cells {
            for _ in 0..count {
                xs.push([0, 1, 2].map(|a| (c[a] as f32 + 0.5 + rng.uniform_f32() * 0.999) / inv_dx));
            }
        }
        for k in 0..15 {
            let (i, j) = ((k * 11) % xs.len(), (k * 29 + 3) % xs.len());
            xs.swap(i, j);
        }
        let mut blocks = Blocks::new(16);
        blocks.rebuild(&xs, inv_dx);
        let nodes: Vec<[f32; 3]> =
            (0..blocks.n_nodes()).map(|_| [0, 1, 2].map(|_| rng.range_f32(-2.0, 2.0))).collect();
        let get = |i: usize| nodes[i];
        let n = xs.len();
        let mut want = alloc::vec![Gathered::default(); n];
        for_cell_groups(
            &blocks,
            &xs,
            inv_dx,
            4 * PARTICLE_CHUNK,
            &mut want,
            [0.0; 3],
            get,
            &GatherKernel { four_inv_dx },
        );
        assert!(want.iter().all(|g| g.v.0[0] != 0.0));
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if std::is_x86_feature_detected!("avx512f") {
            // One chunk, then two split inside a block.
            for h in [n, n / 2 + 3] {
                let mut got = alloc::vec![Gathered::default(); n];
                // SAFETY: the CPU supports AVX-512F (checked just above).
                unsafe {
                    let mut keep = |grp: PairGroup<'_>| {
                        let gs = grp.g.lanes();
                        for l in 0..grp.n {
                            got[blocks.rank[grp.particle[l]] as usize] = gs[l];
                        }
                    };
                    gather_pairs_chunk(&blocks, &xs, inv_dx, 0, h, &get, four_inv_dx, &mut keep);
                    gather_pairs_chunk(&blocks, &xs, inv_dx, h, n - h, &get, four_inv_dx, &mut keep);
                }
                for (j, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert_eq!(g.v.0.map(f32::to_bits), w.v.0.map(f32::to_bits), "v, entry {j}, split {h}");
                    let c = |m: &M3<f32>| m.to_array().map(f32::to_bits);
                    assert_eq!(c(&g.c), c(&w.c), "C, entry {j}, split {h}");
                }
            }
        }
    }
}
