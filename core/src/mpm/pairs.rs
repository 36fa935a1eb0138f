//! Cell-pair groups in AVX-512 registers: the block-ordered passes that read a particle block's
//! node window (the G2P gather, the `dL/dx` side of the G2P adjoint, the grid side of the P2G
//! adjoint) run 16 particles at a time, one per lane, a cell's particles and, when they fit, those
//! of the next cell along z. A cell holds 6.7 particles on average in the Folding scene, so pairs
//! fill a 16-lane register about as well as single cells fill an 8-lane one. Per-particle results,
//! each lane the per-particle recipe's operations, so the grouping changes no bits.
//!
//! The portable passes (and CPUs without AVX-512) run the same kernels one cell at a time
//! ([`super::grid::for_cell_groups`]).

#![cfg(all(feature = "std", target_arch = "x86_64"))]

use core::arch::x86_64::*;

use super::grid::{gather_window, slot_of_rank, sort_segment_by_cell, Blocks, BLOCK, LOCAL_NODES};
use super::kernel::LaneStencil;
use super::sim::PARTICLE_CHUNK;

/// Lanes of a cell-pair group.
pub(crate) const PAIR_LANES: usize = 16;

/// Most entries of one [`pair_groups_chunk`].
pub(crate) const MAX_PAIR_CHUNK: usize = 4 * PARTICLE_CHUNK;

/// One group of [`pair_groups_chunk`]: its first `n` lanes hold the particles `particle[..n]` of
/// block-order positions `rank[..n]` (the rest repeat lane 0), at positions `x[axis][lane]`, with
/// their stencils. A lane with `shift[l]` belongs to the cell one above `off` along z (it reads
/// nodes 1..4 of each window row instead of 0..3).
pub(crate) struct PairCell<'a, V> {
    pub st: &'a LaneStencil<f32, PAIR_LANES>,
    pub win: &'a [V; LOCAL_NODES],
    pub off: [usize; 3],
    pub shift: &'a [bool; PAIR_LANES],
    pub n: usize,
    pub rank: &'a [usize; PAIR_LANES],
    pub particle: &'a [usize; PAIR_LANES],
    pub x: &'a [[f32; PAIR_LANES]; 3],
}

/// The per-group work of a [`pair_groups_chunk`]: compute and store the group's results. A trait
/// whose `run` implementations are `#[inline(always)]`, so they compile inside the AVX-512 pass (a
/// closure the compiler left out of line would run in baseline SSE).
pub(crate) trait PairKernel<V> {
    fn run(&mut self, g: &PairCell<'_, V>);
}

/// A destination written through a raw pointer by several threads at once, each at indices no
/// other writes (chunks of block order write the particles of their own ranks, which a permutation
/// keeps disjoint).
pub(crate) struct Disjoint<'a, T> {
    ptr: *mut T,
    pub len: usize,
    /// The slice stays mutably borrowed while this lives.
    _borrow: core::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: the users write disjoint indices only (see above).
unsafe impl<T: Send> Sync for Disjoint<'_, T> {}
// SAFETY: as above.
unsafe impl<T: Send> Send for Disjoint<'_, T> {}

impl<'a, T> Disjoint<'a, T> {
    /// The whole of `s`.
    pub(crate) fn new(s: &'a mut [T]) -> Self {
        Self { ptr: s.as_mut_ptr(), len: s.len(), _borrow: core::marker::PhantomData }
    }

    /// The destination's first element (a method, so that a closure captures the whole
    /// `Disjoint`, which is `Sync`, rather than its pointer).
    pub(crate) fn ptr(&self) -> *mut T {
        self.ptr
    }

    /// The same destination with elements of type `U`.
    ///
    /// # Safety
    /// `U` must be `T` under another name.
    pub(crate) unsafe fn cast<U>(&self) -> Disjoint<'a, U> {
        Disjoint { ptr: self.ptr.cast(), len: self.len, _borrow: core::marker::PhantomData }
    }
}

/// Positions of the particles of block-order positions `pos` into lanes, and the particles (not
/// inlined: inside the AVX-512 code the compiler made these copies vector gathers, slower than the
/// scalar moves).
#[inline(never)]
fn lane_positions(
    xs: &[[f32; 3]],
    order: &[u32],
    pos: &[usize; PAIR_LANES],
    x: &mut [[f32; PAIR_LANES]; 3],
    particle: &mut [usize; PAIR_LANES],
) {
    for l in 0..PAIR_LANES {
        let p = order[pos[l]] as usize;
        particle[l] = p;
        for a in 0..3 {
            x[a][l] = xs[p][a];
        }
    }
}

/// Three values of each of `idx`'s rows of `src` into lanes (not inlined, as [`lane_positions`]).
#[inline(never)]
pub(crate) fn lanes3(src: &[[f32; 3]], idx: &[usize; PAIR_LANES], out: &mut [[f32; PAIR_LANES]; 3]) {
    for l in 0..PAIR_LANES {
        for a in 0..3 {
            out[a][l] = src[idx[l]][a];
        }
    }
}

/// One row of 16 floats per lane `l`: part `i`, `lens[i]` floats read from `ptrs(l)[i]`, the
/// parts one after the other (at most 16 floats in all). One register per lane, for
/// [`super::lanes512::transpose16`]. (Data movement only.)
///
/// # Safety
/// Each `ptrs(l)[i]` must be valid for reading `lens[i]` floats; the CPU must support AVX-512F.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn gather_rows<const P: usize>(
    lens: [usize; P],
    ptrs: impl Fn(usize) -> [*const f32; P],
) -> [__m512; PAIR_LANES] {
    let mut rows = [_mm512_setzero_ps(); PAIR_LANES];
    for (l, row) in rows.iter_mut().enumerate() {
        let mut at = 0;
        let ps = ptrs(l);
        for (&len, &ptr) in lens.iter().zip(&ps) {
            let mask = ((1u32 << len) - 1) as u16;
            // SAFETY: the caller's promise; only the first `len` floats are read.
            let v = _mm512_castps_si512(unsafe { _mm512_maskz_loadu_ps(mask, ptr) });
            let z = _mm512_setzero_si512();
            // Lanes `at..at + len` from the part's `0..len`.
            let placed = match at {
                0 => v,
                3 => _mm512_alignr_epi32::<13>(v, z),
                9 => _mm512_alignr_epi32::<7>(v, z),
                12 => _mm512_alignr_epi32::<4>(v, z),
                _ => unreachable!("no row part starts at float {at}"),
            };
            *row = _mm512_mask_mov_ps(*row, mask << at, _mm512_castsi512_ps(placed));
            at += len;
        }
        debug_assert!(at <= PAIR_LANES);
    }
    rows
}

/// One chunk of a pair-group pass: the entries `first..first + len` in block order (chunks of
/// block order are what the passes hand to threads), each particle block's node window read once
/// (`get(node)`, [`gather_window`]), and `kernel` run on every group.
///
/// # Safety
/// The CPU must support AVX-512F.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn pair_groups_chunk<V: Copy>(
    blocks: &Blocks,
    xs: &[[f32; 3]],
    inv_dx: f32,
    first: usize,
    len: usize,
    get: &impl Fn(usize) -> V,
    zero: V,
    kernel: &mut impl PairKernel<V>,
) {
    assert!(len <= MAX_PAIR_CHUNK, "pair-group chunk of {len} entries (at most {MAX_PAIR_CHUNK})");
    super::grid::realign_frame!();
    let mut win = [zero; LOCAL_NODES];
    // Per entry of a block segment: its cell in the block (0..64); then the entries sorted by cell.
    let mut cell = [0u8; MAX_PAIR_CHUNK];
    let mut sorted = [0u16; MAX_PAIR_CHUNK];
    let end = first + len;
    let mut j0 = first;
    let mut slot = 0;
    while j0 < end {
        slot = slot_of_rank(blocks, j0, slot);
        let j1 = (blocks.start[slot + 1] as usize).min(end);
        gather_window(blocks, slot, get, zero, &mut win);
        let bc = blocks.coords(blocks.pblocks[slot]);
        let counts = sort_segment_by_cell(blocks, j0, j1, &mut cell, &mut sorted);
        let seg = j1 - j0;
        let mut g0 = 0;
        while g0 < seg {
            let c = cell[sorted[g0] as usize] as usize;
            let run_end = counts[c] as usize;
            let mut g1 = run_end.min(g0 + PAIR_LANES);
            let na = g1 - g0;
            // The next cell along z, when the whole of it fits beside this one.
            if g1 == run_end
                && c % BLOCK != BLOCK - 1
                && g1 < seg
                && cell[sorted[g1] as usize] as usize == c + 1
            {
                let nb_end = counts[c + 1] as usize;
                if nb_end - g0 <= PAIR_LANES {
                    g1 = nb_end;
                }
            }
            let n = g1 - g0;
            let off = [c / (BLOCK * BLOCK), (c / BLOCK) % BLOCK, c % BLOCK];
            let mut rank = [0usize; PAIR_LANES];
            let mut shift = [false; PAIR_LANES];
            let mut base = [[0i32; PAIR_LANES]; 3];
            for l in 0..PAIR_LANES {
                let k = if l < n { l } else { 0 };
                rank[l] = j0 + sorted[g0 + k] as usize;
                shift[l] = k >= na;
                for a in 0..3 {
                    base[a][l] = (BLOCK * bc[a] + off[a]) as i32 + i32::from(a == 2 && shift[l]);
                }
            }
            let mut x = [[0f32; PAIR_LANES]; 3];
            let mut particle = [0usize; PAIR_LANES];
            lane_positions(xs, &blocks.order, &rank, &mut x, &mut particle);
            let st = LaneStencil::new_with_base(&x, &base, inv_dx);
            kernel.run(&PairCell {
                st: &st,
                win: &win,
                off,
                shift: &shift,
                n,
                rank: &rank,
                particle: &particle,
                x: &x,
            });
            g0 = g1;
        }
        j0 = j1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gather_rows_places_the_parts() {
        if !std::is_x86_feature_detected!("avx512f") {
            return;
        }
        let a: alloc::vec::Vec<[f32; 9]> =
            (0..20).map(|p| core::array::from_fn(|e| (100 * p + e) as f32)).collect();
        let b: alloc::vec::Vec<[f32; 3]> =
            (0..20).map(|p| core::array::from_fn(|e| -((100 * p + e) as f32))).collect();
        let idx: [usize; PAIR_LANES] = core::array::from_fn(|l| (l * 7) % 20);
        let (pa, pb, pc) = (
            |l: usize| a[idx[l]].as_ptr(),
            |l: usize| b[idx[l]].as_ptr(),
            |l: usize| b[19 - idx[l]].as_ptr(),
        );
        // SAFETY: the CPU has AVX-512F (checked above); every part is read within its row.
        let rows = unsafe { gather_rows([3, 9, 3], |l| [pb(l), pa(l), pc(l)]) };
        for (l, r) in rows.iter().enumerate() {
            let mut got = [0f32; 16];
            // SAFETY: a store of 16 floats into 16.
            unsafe { _mm512_storeu_ps(got.as_mut_ptr(), *r) };
            let mut want = [0f32; 16];
            want[..3].copy_from_slice(&b[idx[l]]);
            want[3..12].copy_from_slice(&a[idx[l]]);
            want[12..15].copy_from_slice(&b[19 - idx[l]]);
            assert_eq!(got, want, "lane {l}");
        }
        // SAFETY: as above.
        let rows = unsafe { gather_rows([9, 3, 3], |l| [pa(l), pb(l), pc(l)]) };
        for (l, r) in rows.iter().enumerate() {
            let mut got = [0f32; 16];
            // SAFETY: as above.
            unsafe { _mm512_storeu_ps(got.as_mut_ptr(), *r) };
            let mut want = [0f32; 16];
            want[..9].copy_from_slice(&a[idx[l]]);
            want[9..12].copy_from_slice(&b[idx[l]]);
            want[12..15].copy_from_slice(&b[19 - idx[l]]);
            assert_eq!(got, want, "lane {l}");
        }
    }
}
