//! Particle to grid: the material pass (trial F, SVD, plasticity, stress → APIC affine term) and the
//! atomics-free block scatter of mass and momentum, with their adjoints.
//!
//! Forward, per particle: `A = −dt·V·(4/dx²)·τ + m·C`; per stencil node `i`:
//! `mᵢ += wᵢ m`, `(mv)ᵢ += wᵢ (m v + A (xᵢ − x))`.

use super::constitutive::{
    material_backward_lanes, material_lanes_simd, LameLanes, MaterialLanes, MaterialTape,
};
#[cfg(all(feature = "std", target_arch = "x86_64"))]
use super::grid::for_ranges;
use super::grid::{
    for_cell_groups, for_chunks, for_chunks2, for_chunks3, for_chunks4, node_in_local, row_lanes, with_avx2,
    CellGroup, CellKernel, LOCAL_NODES,
};
use super::kernel::{LaneStencil, Stencil};
#[cfg(all(feature = "std", target_arch = "x86_64"))]
use super::lanes512::transpose16;
#[cfg(all(feature = "std", target_arch = "x86_64"))]
use super::pairs::{
    gather_rows, pair_groups_chunk, Disjoint, PairCell, PairKernel, MAX_PAIR_CHUNK, PAIR_LANES,
};
#[cfg(all(feature = "std", target_arch = "x86_64"))]
use super::real::{same_type, same_type_mut};
use super::real::{Real, M3, V3};
use super::sim::{Issue, Simulator, Watch, PARTICLE_CHUNK};
use super::svd::{rows_to_soa, soa_to_m3, soa_to_rows, LANES};
use super::State;

/// The grid side of one particle's P2G adjoint (block order, see [`Simulator::p2g_backward`]).
#[derive(Clone, Copy, Debug, Default)]
#[repr(C)]
pub(crate) struct ScatterAdj<T> {
    /// dL/dx, G2P's share plus P2G's grid side.
    pub g_x: V3<T>,
    /// dL/dv.
    pub g_v: V3<T>,
    /// dL/d(affine term).
    pub g_a: M3<T>,
}

// The material tape holds one record per group of LANES particles of a chunk.
const _: () = assert!(PARTICLE_CHUNK.is_multiple_of(LANES));

/// Particles whose P2G inputs are copied at once (see [`Simulator::p2g`]).
const P2G_GATHER: usize = 32;

/// P2G of one particle block slot: the particles `order` (block order) of block `bc` into the
/// slot's local buffer `buf` ([`LOCAL_NODES`] nodes: mass, momentum), zeroed first.
#[allow(clippy::too_many_arguments)]
fn p2g_slot<T: Real>(
    buf: &mut [[T; 4]],
    order: &[u32],
    bc: [usize; 3],
    x: &[[T; 3]],
    v: &[[T; 3]],
    affine: &[M3<T>],
    mass: T,
    dx: T,
    inv_dx: T,
) {
    assert_eq!(buf.len(), LOCAL_NODES, "P2G buffer of {} nodes", buf.len());
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>() {
        type Kernel = unsafe fn(
            &mut [[f32; 4]; LOCAL_NODES],
            &[u32],
            [usize; 3],
            &[[f32; 3]],
            &[[f32; 3]],
            &[M3<f32>],
            f32,
            f32,
            f32,
        );
        let kernel: Option<Kernel> = if std::is_x86_feature_detected!("avx512f") {
            Some(p2g_block_avx512)
        } else if std::is_x86_feature_detected!("avx2") {
            Some(p2g_block_avx2)
        } else {
            None
        };
        if let Some(kernel) = kernel {
            let f = |t: T| same_type::<T, f32>(&[t])[0];
            let buf: &mut [[f32; 4]] = same_type_mut(buf);
            // SAFETY: the CPU supports the kernel's instructions (checked just above); `buf` holds
            // LOCAL_NODES nodes (asserted above).
            unsafe {
                kernel(
                    &mut *buf.as_mut_ptr().cast::<[[f32; 4]; LOCAL_NODES]>(),
                    order,
                    bc,
                    same_type(x),
                    same_type(v),
                    same_type(affine),
                    f(mass),
                    f(dx),
                    f(inv_dx),
                )
            };
            return;
        }
    }
    with_avx2(
        #[inline(always)]
        || p2g_block(buf, order, bc, x, v, affine, mass, dx, inv_dx),
    );
}

/// [`p2g_slot`] in plain code: per particle, per stencil node.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn p2g_block<T: Real>(
    buf: &mut [[T; 4]],
    order: &[u32],
    bc: [usize; 3],
    x: &[[T; 3]],
    v: &[[T; 3]],
    affine: &[M3<T>],
    mass: T,
    dx: T,
    inv_dx: T,
) {
    buf.iter_mut().for_each(|b| *b = [T::ZERO; 4]);
    // The particles' inputs are first copied in groups of P2G_GATHER: those independent loads
    // overlap, while the scatter loop below would stall on each (x and v were last written by
    // G2P, often on the other core). Forward 1.25 → 1.07 ms/substep at 2 threads; same bits.
    let mut xs = [[T::ZERO; 3]; P2G_GATHER];
    let mut vs = [[T::ZERO; 3]; P2G_GATHER];
    let mut afs = [M3::<T>::zero(); P2G_GATHER];
    for group in order.chunks(P2G_GATHER) {
        for (i, &p) in group.iter().enumerate() {
            let p = p as usize;
            (xs[i], vs[i], afs[i]) = (x[p], v[p], affine[p]);
        }
        for q in 0..group.len() {
            let st = Stencil::new(V3(xs[q]), inv_dx);
            let off = [0, 1, 2].map(|a| st.base[a] as usize - 4 * bc[a]);
            let mv = V3(vs[q]).scale(mass);
            // mv + A (i − fx) dx = (mv − A dx fx) + A dx (i, j, k): adds only in the loop.
            // Node values as four lanes (mass, momentum): lane 0 carries `m + 0·i + 0·j +
            // 0·k = m` through the same operations, so `(m)·w` is the `m·w` it was and the
            // bits do not change; the node update is one 4-wide add.
            let adx = afs[q].scale(dx);
            let b0 = mv - adx.mulv(st.fx);
            let lanes = |v: V3<T>, m: T| [m, v.0[0], v.0[1], v.0[2]];
            let b0 = lanes(b0, mass);
            let cols = [0, 1, 2].map(|c| lanes(adx.col(c), T::ZERO));
            #[inline(always)]
            fn axpy<T: Real>(b: [T; 4], c: [T; 4], s: T) -> [T; 4] {
                [b[0] + c[0] * s, b[1] + c[1] * s, b[2] + c[2] * s, b[3] + c[3] * s]
            }
            for i in 0..3 {
                let bi = axpy(b0, cols[0], T::from_i32(i as i32));
                for j in 0..3 {
                    let bij = axpy(bi, cols[1], T::from_i32(j as i32));
                    let wij = st.w[0][i] * st.w[1][j];
                    let row = node_in_local([off[0] + i, off[1] + j, off[2]]);
                    for k in 0..3 {
                        let w = wij * st.w[2][k];
                        let v = axpy(bij, cols[2], T::from_i32(k as i32));
                        let d = &mut buf[row + k];
                        for c in 0..4 {
                            d[c] += v[c] * w;
                        }
                    }
                }
            }
        }
    }
}

/// The lanes of one P2G group of `G` particles (`group`, in block order; particle `l` in lane `l`,
/// the spare lanes repeating particle 0): base nodes, stencils, `A dx` and `b0 = mv − A dx fx`,
/// each the scalar recipe's operations in its order. Shared by the AVX-512 and AVX2 kernels,
/// which compile it for their own registers.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
struct P2gLanes<const G: usize> {
    base: [[i32; G]; 3],
    st: LaneStencil<f32, G>,
    adx: [[[f32; G]; 3]; 3],
    b0: [[f32; G]; 3],
}

/// See [`P2gLanes`].
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[inline(always)]
fn p2g_group_lanes<const G: usize>(
    group: &[u32],
    x: &[[f32; 3]],
    v: &[[f32; 3]],
    affine: &[M3<f32>],
    mass: f32,
    dx: f32,
    inv_dx: f32,
) -> P2gLanes<G> {
    let mut xl = [[0.0f32; G]; 3];
    let mut vl = [[0.0f32; G]; 3];
    let mut al = [[[0.0f32; G]; 3]; 3];
    for l in 0..G {
        let p = group[if l < group.len() { l } else { 0 }] as usize;
        for a in 0..3 {
            (xl[a][l], vl[a][l]) = (x[p][a], v[p][a]);
            for b in 0..3 {
                al[a][b][l] = affine[p].0[a][b];
            }
        }
    }
    let mut base = [[0i32; G]; 3];
    for a in 0..3 {
        for l in 0..G {
            base[a][l] = (xl[a][l] * inv_dx - 0.5).floor_i32(); // `base_node`'s recipe
        }
    }
    let st = LaneStencil::new_with_base(&xl, &base, inv_dx);
    let mut adx = [[[0.0f32; G]; 3]; 3];
    let mut b0 = [[0.0f32; G]; 3];
    for l in 0..G {
        for a in 0..3 {
            for b in 0..3 {
                adx[a][b][l] = al[a][b][l] * dx;
            }
        }
        for a in 0..3 {
            b0[a][l] = vl[a][l] * mass
                - (adx[a][0][l] * st.fx[0][l] + adx[a][1][l] * st.fx[1][l] + adx[a][2][l] * st.fx[2][l]);
        }
    }
    P2gLanes { base, st, adx, b0 }
}

/// P2G of one particle block (the particles `order`, in block order) into its local buffer `buf`
/// (block `bc`'s window, zeroed here), in AVX-512 registers: the operations of
/// [`Simulator::p2g`]'s loop, so the same bits. The 27 nodes a particle touches are nine rows of
/// three consecutive nodes (twelve floats: mass and momentum per node); a row's values are one
/// register, `w·(b0 + (A dx)·(i, j, k))` for its three nodes at once. The current cell's rows stay
/// in registers and go back to `buf` only when the next particle has another base node (the run
/// order keeps a cell's particles together). Every node still receives the same products in the
/// same order as from the loop over particles and nodes.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn p2g_block_avx512(
    buf: &mut [[f32; 4]; LOCAL_NODES],
    order: &[u32],
    bc: [usize; 3],
    x: &[[f32; 3]],
    v: &[[f32; 3]],
    affine: &[M3<f32>],
    mass: f32,
    dx: f32,
    inv_dx: f32,
) {
    use super::lanes512::quads16;
    use core::arch::x86_64::*;
    super::grid::realign_frame!();
    *buf = [[0.0; 4]; LOCAL_NODES];
    let nodes = buf.as_mut_ptr().cast::<f32>();
    // The twelve lanes of a row; the top four are computed on but never loaded or stored.
    const ROW: __mmask16 = 0x0fff;
    // First float of stencil row r = 3i + j (nodes (i, j, 0..3)) of the cell at offset `off`; the
    // row's twelve floats lie inside `buf` since every stencil node is in the window.
    let row = |off: [usize; 3], r: usize| 4 * node_in_local([off[0] + r / 3, off[1] + r % 3, off[2]]);
    // k of each lane's node, as the loop's `T::from_i32(k)`.
    let kk = _mm512_setr_ps(0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0, 0.0);
    // Lane e of a row takes w₂[e / 4] (lanes 12..16, the spare ones, take the 0 in slot 3).
    let wpat = _mm512_setr_epi32(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3);
    let mut acc = [_mm512_setzero_ps(); 9];
    let (mut cur, mut cur_key) = ([0; 3], usize::MAX);
    const G: usize = P2G_GATHER;
    const _: () = assert!(G.is_multiple_of(16), "quads16 takes lanes 16 at a time");
    for group in order.chunks(G) {
        // Per group, in lanes (particle l of the group in lane l; spare lanes repeat particle 0):
        // the stencil (`LaneStencil`'s and `base_node`'s operations) and b0 = mv − A dx fx, A dx,
        // each the scalar recipe's operations in its order.
        let P2gLanes { base, st, adx, b0 } = p2g_group_lanes(group, x, v, affine, mass, dx, inv_dx);
        // Row vectors per particle: [m, b0], [0, (A dx) column c] (broadcast to the row's three
        // nodes), and [w₂₀, w₂₁, w₂₂, 0]: computed in lanes, then turned into one 4-float row per
        // particle by shuffles ([`quads16`]; written per lane, the compiler made these stores
        // scatters, which Zen 4 runs microcoded: 23 % of this kernel's samples).
        let mut qb = [[0.0f32; 4]; G];
        let mut qc = [[[0.0f32; 4]; G]; 3];
        let mut qw = [[0.0f32; 4]; G];
        let (vm, zero) = (_mm512_set1_ps(mass), _mm512_setzero_ps());
        for h in (0..G).step_by(16) {
            // SAFETY: 16 floats from lane `h` of `[f32; G]` rows (G is a multiple of 16).
            let ld = |r: &[f32; G]| unsafe { _mm512_loadu_ps(r.as_ptr().add(h)) };
            // SAFETY: 16 rows of four floats from row `h` of `[[f32; 4]; G]`.
            unsafe {
                quads16([vm, ld(&b0[0]), ld(&b0[1]), ld(&b0[2])], qb[h..].as_mut_ptr());
                for c in 0..3 {
                    quads16([zero, ld(&adx[0][c]), ld(&adx[1][c]), ld(&adx[2][c])], qc[c][h..].as_mut_ptr());
                }
                quads16([ld(&st.w[2][0]), ld(&st.w[2][1]), ld(&st.w[2][2]), zero], qw[h..].as_mut_ptr());
            }
        }
        for q in 0..group.len() {
            let off = [0, 1, 2].map(|a| base[a][q] as usize - 4 * bc[a]);
            // One integer per cell (an array compare went through memory and stalled on it).
            let key = node_in_local(off);
            if key != cur_key {
                if cur_key != usize::MAX {
                    for (r, a) in acc.iter().enumerate() {
                        // SAFETY: twelve floats inside `buf` (see `row`).
                        unsafe { _mm512_mask_storeu_ps(nodes.add(row(cur, r)), ROW, *a) };
                    }
                }
                for (r, a) in acc.iter_mut().enumerate() {
                    // SAFETY: twelve floats inside `buf` (see `row`).
                    *a = unsafe { _mm512_maskz_loadu_ps(ROW, nodes.add(row(off, r))) };
                }
                (cur, cur_key) = (off, key);
            }
            // SAFETY (the loads): four floats from a `[f32; 4]`.
            let [b0, c0, c1, c2] = [&qb[q], &qc[0][q], &qc[1][q], &qc[2][q]]
                .map(|v| _mm512_broadcast_f32x4(unsafe { _mm_loadu_ps(v.as_ptr()) }));
            let ck = _mm512_mul_ps(c2, kk);
            let w2 =
                _mm512_permutexvar_ps(wpat, _mm512_castps128_ps512(unsafe { _mm_loadu_ps(qw[q].as_ptr()) }));
            let c1j = [0.0, 1.0, 2.0].map(|j| _mm512_mul_ps(c1, _mm512_set1_ps(j)));
            for i in 0..3 {
                let bi = _mm512_add_ps(b0, _mm512_mul_ps(c0, _mm512_set1_ps(i as f32)));
                for j in 0..3 {
                    let val = _mm512_add_ps(_mm512_add_ps(bi, c1j[j]), ck);
                    let w = _mm512_mul_ps(_mm512_set1_ps(st.w[0][i][q] * st.w[1][j][q]), w2);
                    acc[3 * i + j] = _mm512_add_ps(acc[3 * i + j], _mm512_mul_ps(val, w));
                }
            }
        }
    }
    if cur_key != usize::MAX {
        for (r, a) in acc.iter().enumerate() {
            // SAFETY: twelve floats inside `buf` (see `row`).
            unsafe { _mm512_mask_storeu_ps(nodes.add(row(cur, r)), ROW, *a) };
        }
    }
}

/// [`p2g_block_avx512`] for CPUs with AVX2 but not AVX-512: the same per-group setup in lanes, then
/// per particle its 27 nodes through [`scatter27`] (a row's first two nodes in a 256-bit register,
/// the third in a 128-bit one, added to the buffer in memory: sixteen registers cannot hold the
/// cell's nine rows). The loop's operations in its order, so the same bits.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn p2g_block_avx2(
    buf: &mut [[f32; 4]; LOCAL_NODES],
    order: &[u32],
    bc: [usize; 3],
    x: &[[f32; 3]],
    v: &[[f32; 3]],
    affine: &[M3<f32>],
    mass: f32,
    dx: f32,
    inv_dx: f32,
) {
    use super::rows256::scatter_group;
    use core::arch::x86_64::*;
    super::grid::realign_frame!();
    *buf = [[0.0; 4]; LOCAL_NODES];
    let nodes = buf.as_mut_ptr().cast::<f32>();
    const G: usize = P2G_GATHER;
    const _: () = assert!(G.is_multiple_of(8), "quads8 takes lanes 8 at a time");
    for group in order.chunks(G) {
        let P2gLanes { base, st, adx, b0 } = p2g_group_lanes(group, x, v, affine, mass, dx, inv_dx);
        let (vm, zero) = (_mm256_set1_ps(mass), _mm256_setzero_ps());
        // SAFETY: 8 floats from lane `h` of `[f32; G]` rows (G is a multiple of 8).
        let ld = |r: &[f32; G], h: usize| unsafe { _mm256_loadu_ps(r.as_ptr().add(h)) };
        // Per particle [m, b0] and [0, (A dx) column c].
        let row = |t: usize, c: usize, h: usize| match (t, c) {
            (0, 0) => vm,
            (0, c) => ld(&b0[c - 1], h),
            (_, 0) => zero,
            (t, c) => ld(&adx[c - 1][t - 1], h),
        };
        let off = |q: usize| [0, 1, 2].map(|a| base[a][q] as usize - 4 * bc[a]);
        // SAFETY: the stencils' nodes lie in the window (the particles are in block `bc`), which
        // `buf` holds whole; G is a multiple of 8.
        unsafe { scatter_group::<4, G>(nodes, group.len(), off, row, &st.w) };
    }
}

/// The particle inputs of the P2G adjoint's grid side for `L` particles, one per lane: velocity,
/// affine term and G2P's share of `dL/dx` (`[row][lane]`, `[row][col][lane]`).
#[derive(Clone, Copy)]
pub(crate) struct ScatterAdjIn<T, const L: usize> {
    pub v: [[T; L]; 3],
    pub a: [[[T; L]; 3]; 3],
    pub gp: [[T; L]; 3],
}

/// [`ScatterAdj`] of `L` particles, one per lane.
#[derive(Clone, Copy)]
pub(crate) struct ScatterAdjLanes<T, const L: usize> {
    pub g_x: [[T; L]; 3],
    pub g_v: [[T; L]; 3],
    pub g_a: [[[T; L]; 3]; 3],
}

/// The grid side of the P2G adjoint for `L` particles, one per lane, with stencils `st` whose base
/// node is `off` in the window of node adjoints `[dL/dmᵢ, dL/d(mv)ᵢ]` (or, where `shift[l]`, one
/// above it along z: [`row_lanes`]). With dposᵢ = (i − fx) dx, mv + A dposᵢ = b0 + A dx (i, j, k)
/// (adds in the loop); Σ wᵢ gᵢ ⊗ dposᵢ = dx [Σ wᵢ gᵢ (i, j, k)ᵀ − (Σ wᵢ gᵢ) fxᵀ]; Σ wᵢ Aᵀgᵢ =
/// Aᵀ Σ wᵢ gᵢ. Separable sums (per row along k, per plane along j, then along i), with
/// sᵢ = m·gmᵢ + gmvᵢ·(mv + A dposᵢ): Σ wᵢ gmvᵢ (plain and (i, j, k)-weighted) and Σ ∇wᵢ sᵢ =
/// (1/dx)(Σ dw₀w₁w₂ s, Σ w₀dw₁w₂ s, Σ w₀w₁dw₂ s). Every lane runs the operations of the
/// per-particle recipe in its order (the `s` sums and each component of the `gmv` sums are separate
/// chains, taken one after the other), so neither the grouping nor the lane count changes a bit.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn scatter_adj_lanes<T: Real, const L: usize>(
    st: &LaneStencil<T, L>,
    off: [usize; 3],
    shift: &[bool; L],
    win: &[[T; 4]; LOCAL_NODES],
    ins: &ScatterAdjIn<T, L>,
    mass: T,
    dx: T,
    inv_dx: T,
) -> ScatterAdjLanes<T, L> {
    let (w, dw) = (&st.w, &st.dw);
    let two = T::from_f64(2.0);
    let z = [T::ZERO; L];
    // Per lane: b0 = mv − A dx fx and the columns of A dx, as in the per-particle recipe. (Written
    // as lane loops throughout: per-lane `V3`/`M3` arithmetic stayed scalar at 16 lanes.)
    let mut cols = [[z; 3]; 3];
    for e in 0..3 {
        for c in 0..3 {
            for l in 0..L {
                cols[c][e][l] = ins.a[e][c][l] * dx;
            }
        }
    }
    let mut b0 = [z; 3];
    for e in 0..3 {
        for l in 0..L {
            let m = cols[0][e][l] * st.fx[0][l] + cols[1][e][l] * st.fx[1][l] + cols[2][e][l] * st.fx[2][l];
            b0[e][l] = ins.v[e][l] * mass - m;
        }
    }
    // The `s` chains: Σᵢ of (dw₀ w₁w₂ s, w₀ dw₁w₂ s, w₀ w₁dw₂ s).
    let mut gs = [z; 3];
    for ii in 0..3 {
        let (mut p_ww, mut p_dw, mut p_wd) = (z, z, z);
        let fi = T::from_i32(ii as i32);
        for jj in 0..3 {
            let fj = T::from_i32(jj as i32);
            let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
            let n: [[[T; L]; 3]; 4] = core::array::from_fn(|c| row_lanes(win, row, shift, |v| v[c]));
            let (mut bij, mut v1, mut v2) = ([z; 3], [z; 3], [z; 3]);
            for e in 0..3 {
                for l in 0..L {
                    bij[e][l] = (b0[e][l] + cols[0][e][l] * fi) + cols[1][e][l] * fj;
                    v1[e][l] = bij[e][l] + cols[2][e][l];
                    v2[e][l] = v1[e][l] + cols[2][e][l];
                }
            }
            for l in 0..L {
                let (bij, v1, v2) =
                    ([0, 1, 2].map(|e| bij[e][l]), [0, 1, 2].map(|e| v1[e][l]), [0, 1, 2].map(|e| v2[e][l]));
                // n[component][node][lane].
                let s0 =
                    mass * n[0][0][l] + (n[1][0][l] * bij[0] + n[2][0][l] * bij[1] + n[3][0][l] * bij[2]);
                let s1 = mass * n[0][1][l] + (n[1][1][l] * v1[0] + n[2][1][l] * v1[1] + n[3][1][l] * v1[2]);
                let s2 = mass * n[0][2][l] + (n[1][2][l] * v2[0] + n[2][2][l] * v2[1] + n[3][2][l] * v2[2]);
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
    // The `gmv` chains, one component at a time.
    let mut sum_wg = [z; 3];
    let mut s_cols = [[z; 3]; 3];
    for e in 0..3 {
        let (mut sw, mut c0, mut c1, mut c2) = (z, z, z, z);
        for ii in 0..3 {
            let (mut p, mut pj, mut pk) = (z, z, z);
            for jj in 0..3 {
                let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                let [g0, g1, g2] = row_lanes(win, row, shift, |v| v[1 + e]);
                let fj = T::from_i32(jj as i32);
                for l in 0..L {
                    let (g0, g1, g2) = (g0[l], g1[l], g2[l]);
                    let r = g0 * w[2][0][l] + g1 * w[2][1][l] + g2 * w[2][2][l];
                    let rk = g1 * w[2][1][l] + g2 * (two * w[2][2][l]);
                    p[l] += r * w[1][jj][l];
                    pj[l] += r * (w[1][jj][l] * fj);
                    pk[l] += rk * w[1][jj][l];
                }
            }
            let fi = T::from_i32(ii as i32);
            for l in 0..L {
                sw[l] += p[l] * w[0][ii][l];
                c0[l] += p[l] * (w[0][ii][l] * fi);
                c1[l] += pj[l] * w[0][ii][l];
                c2[l] += pk[l] * w[0][ii][l];
            }
        }
        sum_wg[e] = sw;
        (s_cols[0][e], s_cols[1][e], s_cols[2][e]) = (c0, c1, c2);
    }
    let mut out = ScatterAdjLanes { g_x: [z; 3], g_v: [z; 3], g_a: [[z; 3]; 3] };
    let (a, swg) = (&ins.a, &sum_wg);
    for r in 0..3 {
        for l in 0..L {
            // gp + (1/dx) gs − Aᵀ Σ wᵢ gᵢ.
            let at = a[0][r][l] * swg[0][l] + a[1][r][l] * swg[1][l] + a[2][r][l] * swg[2][l];
            out.g_x[r][l] = (ins.gp[r][l] + gs[r][l] * inv_dx) - at;
            out.g_v[r][l] = swg[r][l] * mass;
            for col in 0..3 {
                out.g_a[r][col][l] = (s_cols[col][r][l] - swg[r][l] * st.fx[col][l]) * dx;
            }
        }
    }
    out
}

/// [`scatter_adj_lanes`] for 8 unshifted lanes in AVX2 intrinsics (f32): the same operations in
/// the same order per lane, so the same bits, arranged for sixteen registers. Compiled from the
/// lane loops, the kernel kept a row's twelve node values and nine `b` terms live at once and
/// spilled (a quarter of its samples were stack reloads and stores, 1.3 ms per substep at 1
/// thread on Zen 3); here a row's three nodes go one after the other, `b` advancing by `(A dx)₂`,
/// and each node value is a broadcast from the window (`m·gm` is the same in every lane, so one
/// scalar product).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
fn scatter_adj_avx2(
    st: &LaneStencil<f32, 8>,
    off: [usize; 3],
    win: &[[f32; 4]; LOCAL_NODES],
    ins: &ScatterAdjIn<f32, 8>,
    mass: f32,
    dx: f32,
    inv_dx: f32,
) -> ScatterAdjLanes<f32, 8> {
    use core::arch::x86_64::*;
    // SAFETY (every `ld`, `sto`): eight floats of an `[f32; 8]`.
    let ld = |a: &[f32; 8]| unsafe { _mm256_loadu_ps(a.as_ptr()) };
    let sto = |a: &mut [f32; 8], v: __m256| unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) };
    let (add, mul, sub) = (_mm256_add_ps, _mm256_mul_ps, _mm256_sub_ps);
    let set = _mm256_set1_ps;
    let (w, dw) = (&st.w, &st.dw);
    let z = [0.0f32; 8];
    let mut cols = [[z; 3]; 3];
    for e in 0..3 {
        for c in 0..3 {
            sto(&mut cols[c][e], mul(ld(&ins.a[e][c]), set(dx)));
        }
    }
    let mut b0 = [z; 3];
    for e in 0..3 {
        let m = add(
            add(mul(ld(&cols[0][e]), ld(&st.fx[0])), mul(ld(&cols[1][e]), ld(&st.fx[1]))),
            mul(ld(&cols[2][e]), ld(&st.fx[2])),
        );
        sto(&mut b0[e], sub(mul(ld(&ins.v[e]), set(mass)), m));
    }
    // The `s` chains.
    let mut gs = [_mm256_setzero_ps(); 3];
    for ii in 0..3 {
        let fi = set(ii as f32);
        let (mut p_ww, mut p_dw, mut p_wd) = (_mm256_setzero_ps(), _mm256_setzero_ps(), _mm256_setzero_ps());
        for jj in 0..3 {
            let fj = set(jj as f32);
            let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
            let mut b: [__m256; 3] = core::array::from_fn(|e| {
                add(add(ld(&b0[e]), mul(ld(&cols[0][e]), fi)), mul(ld(&cols[1][e]), fj))
            });
            let (mut t_w, mut t_d) = (_mm256_setzero_ps(), _mm256_setzero_ps());
            for k in 0..3 {
                if k > 0 {
                    for (e, b) in b.iter_mut().enumerate() {
                        *b = add(*b, ld(&cols[2][e]));
                    }
                }
                let n = &win[row + k];
                let dot = add(add(mul(set(n[1]), b[0]), mul(set(n[2]), b[1])), mul(set(n[3]), b[2]));
                let s = add(set(mass * n[0]), dot);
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
    // The `gmv` chains, one component at a time.
    let mut sum_wg = [z; 3];
    let mut s_cols = [[z; 3]; 3];
    let w22x2 = mul(set(2.0), ld(&w[2][2]));
    for e in 0..3 {
        let (mut sw, mut c0, mut c1, mut c2) =
            (_mm256_setzero_ps(), _mm256_setzero_ps(), _mm256_setzero_ps(), _mm256_setzero_ps());
        for ii in 0..3 {
            let (mut p, mut pj, mut pk) = (_mm256_setzero_ps(), _mm256_setzero_ps(), _mm256_setzero_ps());
            for jj in 0..3 {
                let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                let (g0, g1, g2) = (set(win[row][1 + e]), set(win[row + 1][1 + e]), set(win[row + 2][1 + e]));
                let r = add(add(mul(g0, ld(&w[2][0])), mul(g1, ld(&w[2][1]))), mul(g2, ld(&w[2][2])));
                let rk = add(mul(g1, ld(&w[2][1])), mul(g2, w22x2));
                let w1 = ld(&w[1][jj]);
                p = add(p, mul(r, w1));
                pj = add(pj, mul(r, mul(w1, set(jj as f32))));
                pk = add(pk, mul(rk, w1));
            }
            let w0 = ld(&w[0][ii]);
            sw = add(sw, mul(p, w0));
            c0 = add(c0, mul(p, mul(w0, set(ii as f32))));
            c1 = add(c1, mul(pj, w0));
            c2 = add(c2, mul(pk, w0));
        }
        sto(&mut sum_wg[e], sw);
        sto(&mut s_cols[0][e], c0);
        sto(&mut s_cols[1][e], c1);
        sto(&mut s_cols[2][e], c2);
    }
    let mut out = ScatterAdjLanes { g_x: [z; 3], g_v: [z; 3], g_a: [[z; 3]; 3] };
    let (a, swg) = (&ins.a, &sum_wg);
    for r in 0..3 {
        let at = add(
            add(mul(ld(&a[0][r]), ld(&swg[0])), mul(ld(&a[1][r]), ld(&swg[1]))),
            mul(ld(&a[2][r]), ld(&swg[2])),
        );
        sto(&mut out.g_x[r], sub(add(ld(&ins.gp[r]), mul(gs[r], set(inv_dx))), at));
        sto(&mut out.g_v[r], mul(ld(&swg[r]), set(mass)));
        for col in 0..3 {
            sto(
                &mut out.g_a[r][col],
                mul(sub(ld(&s_cols[col][r]), mul(ld(&swg[r]), ld(&st.fx[col]))), set(dx)),
            );
        }
    }
    out
}

/// [`scatter_adj_lanes`] of a cell group (no lane shifted): [`scatter_adj_avx2`] for 8 f32 lanes
/// where the CPU has AVX2, else the lane loops. Same bits either way.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn scatter_adj_group<T: Real, const L: usize>(
    st: &LaneStencil<T, L>,
    off: [usize; 3],
    win: &[[T; 4]; LOCAL_NODES],
    ins: &ScatterAdjIn<T, L>,
    mass: T,
    dx: T,
    inv_dx: T,
) -> ScatterAdjLanes<T, L> {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if L == 8
        && core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>()
        && std::is_x86_feature_detected!("avx2")
    {
        let f = |t: T| same_type::<T, f32>(&[t])[0];
        // SAFETY: T is f32 and L is 8 (checked just above), so each cast only renames the type;
        // the CPU supports AVX2 (checked just above).
        unsafe {
            let o = scatter_adj_avx2(
                &*(st as *const LaneStencil<T, L>).cast::<LaneStencil<f32, 8>>(),
                off,
                &*(win as *const [[T; 4]; LOCAL_NODES]).cast::<[[f32; 4]; LOCAL_NODES]>(),
                &*(ins as *const ScatterAdjIn<T, L>).cast::<ScatterAdjIn<f32, 8>>(),
                f(mass),
                f(dx),
                f(inv_dx),
            );
            return core::mem::transmute_copy(&o);
        }
    }
    scatter_adj_lanes(st, off, &[false; L], win, ins, mass, dx, inv_dx)
}

/// The P2G adjoint's grid side as a [`for_cell_groups`] kernel ([`scatter_adj_lanes`]).
struct ScatterAdjKernel<'a, T> {
    v: &'a [[T; 3]],
    affine: &'a [M3<T>],
    gp: &'a [V3<T>],
    mass: T,
    dx: T,
    inv_dx: T,
}

impl<T: Real> CellKernel<T, [T; 4], ScatterAdj<T>> for ScatterAdjKernel<'_, T> {
    #[inline(always)]
    fn run<const L: usize>(&self, g: &CellGroup<T, L>, win: &[[T; 4]; LOCAL_NODES]) -> [ScatterAdj<T>; L] {
        let z = [T::ZERO; L];
        let mut ins = ScatterAdjIn { v: [z; 3], a: [[z; 3]; 3], gp: [z; 3] };
        for l in 0..L {
            let p = g.particle[l];
            for r in 0..3 {
                (ins.v[r][l], ins.gp[r][l]) = (self.v[p][r], self.gp[g.rank[l]].0[r]);
                for c in 0..3 {
                    ins.a[r][c][l] = self.affine[p].0[r][c];
                }
            }
        }
        let o = scatter_adj_group(&g.st, g.off, win, &ins, self.mass, self.dx, self.inv_dx);
        let mut out = [ScatterAdj::default(); L];
        for (l, s) in out.iter_mut().enumerate() {
            let v3 = |a: &[[T; L]; 3]| V3([a[0][l], a[1][l], a[2][l]]);
            // Plain loops, not nested `array::map`: whether its `try_from_fn` got inlined depended on
            // unrelated code (when not, the P2G adjoint's grid side took 0.84 ms, not 0.60).
            let mut g_a = M3::zero();
            for r in 0..3 {
                for c in 0..3 {
                    g_a.0[r][c] = o.g_a[r][c][l];
                }
            }
            *s = ScatterAdj { g_x: v3(&o.g_x), g_v: v3(&o.g_v), g_a };
        }
        out
    }
}

/// The P2G adjoint's grid side as a [`PairKernel`] (f32, AVX-512): the particles' inputs into lanes
/// and the results back to rows by 16 × 16 transpositions ([`gather_rows`], [`transpose16`]), one
/// masked store of the 15 floats of a [`ScatterAdj`] per particle.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
struct ScatterAdjPairs<'a> {
    v: &'a [[f32; 3]],
    affine: &'a [M3<f32>],
    gp: &'a [V3<f32>],
    mass: f32,
    dx: f32,
    inv_dx: f32,
    /// Entry `p` receives particle `p`'s result (particle order, so the material side reads them
    /// in sequence). Chunks of block order write disjoint particles ([`Disjoint`]).
    out: &'a Disjoint<'a, ScatterAdj<f32>>,
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
impl PairKernel<[f32; 4]> for ScatterAdjPairs<'_> {
    #[inline(always)]
    fn run(&mut self, g: &PairCell<'_, [f32; 4]>) {
        use core::arch::x86_64::*;
        let (ps, rank) = (g.particle, g.rank);
        let n = self.v.len();
        assert!(
            self.affine.len() == n
                && self.gp.len() == n
                && ps.iter().zip(rank).all(|(&p, &j)| p < n && j < n),
            "P2G adjoint: a particle or block-order position out of range"
        );
        // SAFETY: every particle index and block-order position is in range (asserted); the CPU
        // supports AVX-512F (this runs inside `pair_groups_chunk`, which requires it).
        let t = unsafe {
            transpose16(gather_rows([3, 9, 3], |l| {
                [
                    self.v.as_ptr().add(ps[l]).cast::<f32>(),
                    self.affine.as_ptr().add(ps[l]).cast::<f32>(),
                    self.gp.as_ptr().add(rank[l]).cast::<f32>(),
                ]
            }))
        };
        let z = [0f32; PAIR_LANES];
        let mut ins = ScatterAdjIn { v: [z; 3], a: [[z; 3]; 3], gp: [z; 3] };
        // SAFETY: each store writes one `[f32; 16]`.
        let st = |d: &mut [f32; PAIR_LANES], r: __m512| unsafe { _mm512_storeu_ps(d.as_mut_ptr(), r) };
        for r in 0..3 {
            st(&mut ins.v[r], t[r]);
            st(&mut ins.gp[r], t[12 + r]);
            for c in 0..3 {
                st(&mut ins.a[r][c], t[3 + 3 * r + c]);
            }
        }
        let o = scatter_adj_lanes(g.st, g.off, g.shift, g.win, &ins, self.mass, self.dx, self.inv_dx);
        // SAFETY: each load reads one `[f32; 16]`.
        let ld = |s: &[f32; PAIR_LANES]| unsafe { _mm512_loadu_ps(s.as_ptr()) };
        let mut rows = [ld(&z); PAIR_LANES];
        for r in 0..3 {
            (rows[r], rows[3 + r]) = (ld(&o.g_x[r]), ld(&o.g_v[r]));
            for c in 0..3 {
                rows[6 + 3 * r + c] = ld(&o.g_a[r][c]);
            }
        }
        // SAFETY: as above, inside `pair_groups_chunk`.
        let t = unsafe { transpose16(rows) };
        assert!(self.out.len == n, "P2G adjoint: {} results for {n} particles", self.out.len);
        for (&p, r) in ps.iter().zip(t).take(g.n) {
            // SAFETY: `p < n` (asserted above), the length of `out`; no other group or chunk
            // writes particle `p` (`Disjoint`); `ScatterAdj<f32>` is `repr(C)`, 15 floats (g_x,
            // g_v, g_a row-major), which the masked store writes and nothing more.
            unsafe { _mm512_mask_storeu_ps(self.out.ptr().add(p).cast::<f32>(), 0x7fff, r) };
        }
    }
}

impl<const N: usize, T: Real> Simulator<N, T> {
    /// Material points of every particle (in particle order; `cache` keeps them for the adjoint),
    /// [`LANES`] particles at a time in SIMD lanes ([`material_lanes`]): `f` holds each particle's
    /// deformation gradient and becomes the new one (after plasticity) in place — or, with `f_in`,
    /// `f_in` holds the old ones and `f` only receives the new; `c` is `C`.
    pub(crate) fn material_pass(
        &mut self,
        f: &mut [[T; 9]],
        f_in: Option<&[[T; 9]]>,
        c: &[[T; 9]],
        cache: bool,
    ) {
        let n = f.len();
        let dt = self.k.dt;
        let (mass, ss) = (self.k.mass, self.k.stress_scale);
        let (lame, objects) = (&self.lame_t, &self.run_objects);
        // Material points of particles `first..first + fo.len()`, in groups of LANES.
        let run = |first: usize,
                   fo: &mut [[T; 9]],
                   ao: &mut [M3<T>],
                   mut keep: Option<&mut [MaterialTape<T, LANES>]>| {
            with_avx2(
                #[inline(always)]
                || {
                    let identity = M3::<T>::identity().to_array();
                    let mut fs = [[[T::ZERO; LANES]; 3]; 3];
                    let mut cs = [[[T::ZERO; LANES]; 3]; 3];
                    let mut out = MaterialLanes::<T, LANES>::zeroed();
                    let mut g = 0;
                    while g < fo.len() {
                        let w = (fo.len() - g).min(LANES);
                        let p0 = first + g;
                        match f_in {
                            Some(fi) => rows_to_soa(&fi[p0..p0 + w], identity, &mut fs),
                            None => rows_to_soa(&fo[g..g + w], identity, &mut fs),
                        }
                        rows_to_soa(&c[p0..p0 + w], [T::ZERO; 9], &mut cs);
                        let m = LameLanes::new(|l| &lame[objects[p0 + l.min(w - 1)] as usize]);
                        let tape = keep.as_deref_mut().map(|k| &mut k[g / LANES]);
                        material_lanes_simd(&fs, &cs, dt, mass, ss, &m, &mut out, tape);
                        soa_to_rows(&out.f_new, &mut fo[g..g + w]);
                        soa_to_m3(&out.affine, &mut ao[g..g + w]);
                        g += w;
                    }
                },
            )
        };
        self.affine.resize(n, M3::zero());
        if cache {
            // One record per group of LANES particles (PARTICLE_CHUNK is a multiple of LANES).
            self.mp.resize(n.div_ceil(LANES), MaterialTape::zeroed());
            for_chunks3(
                f,
                &mut self.affine,
                &mut self.mp,
                PARTICLE_CHUNK,
                PARTICLE_CHUNK / LANES,
                |ci, fo, ao, mps| {
                    run(ci * PARTICLE_CHUNK, fo, ao, Some(mps));
                    None::<Issue>
                },
            );
        } else {
            for_chunks2(f, PARTICLE_CHUNK, &mut self.affine, PARTICLE_CHUNK, |ci, fo, ao| {
                run(ci * PARTICLE_CHUNK, fo, ao, None);
                None::<Issue>
            });
        }
    }

    /// Scatter every particle block into its local buffer.
    pub(crate) fn p2g(&mut self, x: &[[T; 3]], v: &[[T; 3]]) {
        let blocks = &self.blocks;
        let affine = &self.affine;
        let (mass, dx, inv_dx) = (self.k.mass, self.k.dx, self.k.inv_dx);
        self.local.resize(blocks.pblocks.len() * LOCAL_NODES, [T::ZERO; 4]);
        for_chunks(&mut self.local, LOCAL_NODES, |slot, buf| {
            let bc = blocks.coords(blocks.pblocks[slot]);
            let order = &blocks.order[blocks.start[slot] as usize..blocks.start[slot + 1] as usize];
            p2g_slot(buf, order, bc, x, v, affine, mass, dx, inv_dx);
            None::<Issue>
        });
    }

    /// Adjoint of P2G and of the material pass: reads the grid adjoints `dL/dmᵢ`, `dL/d(mv)ᵢ` and the
    /// G2P share of `dL/dx`; `g.f` holds `dL/dF_new` on entry. Leaves `dL/d(state before)` in `g`.
    pub(crate) fn p2g_backward(&mut self, state: &State<T>, g: &mut State<T>) {
        let blocks = &self.blocks;
        let (affine, mps, gn, gp) = (&self.affine, &self.mp, &self.g_nodes, &self.g_particles);
        let (lame, objects) = (&self.lame_t, &self.run_objects);
        let (mass, dx, inv_dx, ss) = (self.k.mass, self.k.dx, self.k.inv_dx, self.k.stress_scale);
        let dt = self.k.dt;
        let mut watch = Watch::start();
        // Grid side, in block order, reading each particle block's window of node adjoints.
        self.scatter_adj.resize(state.len(), ScatterAdj::default());
        let get = |i: usize| {
            let n = &gn[i];
            [n.g_m, n.g_mv.0[0], n.g_mv.0[1], n.g_mv.0[2]]
        };
        let xs = &state.x;
        let kernel = ScatterAdjKernel { v: &state.v, affine, gp, mass, dx, inv_dx };
        // The AVX-512 cell pairs where they run, else the portable cell groups.
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        let paired = if core::any::TypeId::of::<T>() == core::any::TypeId::of::<f32>()
            && std::is_x86_feature_detected!("avx512f")
            && !self.portable
        {
            let n = self.scatter_adj.len();
            let out = Disjoint::new(&mut self.scatter_adj);
            for_ranges(n, MAX_PAIR_CHUNK, |ci| {
                // SAFETY: T is f32 (checked just above), so the casts only rename the element
                // type; the CPU supports AVX-512F (checked just above).
                unsafe {
                    let f = |t: T| *(&t as *const T).cast::<f32>();
                    let first = ci * MAX_PAIR_CHUNK;
                    let get32 = |i: usize| *(&get(i) as *const [T; 4]).cast::<[f32; 4]>();
                    let out32 = out.cast::<ScatterAdj<f32>>();
                    let mut k = ScatterAdjPairs {
                        v: same_type(kernel.v),
                        affine: same_type(kernel.affine),
                        gp: same_type(kernel.gp),
                        mass: f(mass),
                        dx: f(dx),
                        inv_dx: f(inv_dx),
                        out: &out32,
                    };
                    let len = MAX_PAIR_CHUNK.min(n - first);
                    pair_groups_chunk(blocks, same_type(xs), f(inv_dx), first, len, &get32, [0.0; 4], &mut k);
                }
                None::<()>
            });
            true
        } else {
            false
        };
        #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
        let paired = false;
        if !paired {
            for_cell_groups(
                blocks,
                xs,
                inv_dx,
                4 * PARTICLE_CHUNK,
                &mut self.scatter_adj,
                [T::ZERO; 4],
                get,
                &kernel,
            );
        }
        self.times.p2g_backward += watch.lap();
        // Material side, in particle order (the cell pairs left the grid side's results in particle
        // order, the cell groups in block order).
        let (sa, rank) = (&self.scatter_adj, &blocks.rank);
        let at = |p: usize| if paired { p } else { rank[p] as usize };
        let State { x: gx, v: gv, f: gf, c: gc } = g;
        // In the material pass's groups of LANES particles, one per SIMD lane, with its tape (the
        // spare lanes of a short group hold F = I, C = 0 and are ignored).
        for_chunks4(gx, gv, gf, gc, PARTICLE_CHUNK, |ci, gx, gv, gf, gc| {
            with_avx2(
                #[inline(always)]
                || {
                    let identity = M3::<T>::identity().to_array();
                    let z9 = [T::ZERO; 9];
                    let soa = || [[[T::ZERO; LANES]; 3]; 3];
                    let (mut f, mut c, mut g_fnew, mut g_stress) = (soa(), soa(), soa(), soa());
                    let (mut g_f, mut g_c, mut g_a, mut g_cn) = (soa(), soa(), soa(), soa());
                    let mut i = 0;
                    while i < gx.len() {
                        let w = (gx.len() - i).min(LANES);
                        let p0 = ci * PARTICLE_CHUNK + i;
                        #[cfg(all(feature = "std", target_arch = "x86_64"))]
                        let done = if paired {
                            // SAFETY: `paired` implies T is f32 and the CPU supports AVX-512F, so the
                            // casts only rename the element type.
                            unsafe {
                                let sa32 = core::slice::from_raw_parts(sa[p0..p0 + w].as_ptr().cast(), w);
                                let lanes = |a: &mut [[[T; LANES]; 3]; 3]| {
                                    &mut *(a as *mut [[[T; LANES]; 3]; 3]).cast()
                                };
                                scatter_adj_into_lanes(
                                    sa32,
                                    *(&ss as *const T).cast(),
                                    same_type_mut(&mut gx[i..i + w]),
                                    same_type_mut(&mut gv[i..i + w]),
                                    lanes(&mut g_a),
                                    lanes(&mut g_stress),
                                );
                            }
                            true
                        } else {
                            false
                        };
                        #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
                        let done = false;
                        if !done {
                            for l in 0..LANES {
                                let ScatterAdj { g_x, g_v, g_a: ga } = sa[at(p0 + l.min(w - 1))];
                                if l < w {
                                    gx[i + l] = g_x.0;
                                    gv[i + l] = g_v.0;
                                }
                                for r in 0..3 {
                                    for col in 0..3 {
                                        g_a[r][col][l] = ga.0[r][col];
                                        g_stress[r][col][l] = if l < w { ga.0[r][col] * ss } else { T::ZERO };
                                    }
                                }
                            }
                        }
                        rows_to_soa(&state.f[p0..p0 + w], identity, &mut f);
                        rows_to_soa(&state.c[p0..p0 + w], z9, &mut c);
                        rows_to_soa(&gf[i..i + w], z9, &mut g_fnew);
                        let m = LameLanes::new(|l| &lame[objects[p0 + l.min(w - 1)] as usize]);
                        let tape = &mps[p0 / LANES];
                        material_backward_lanes(&f, &c, dt, &m, tape, &g_fnew, &g_stress, &mut g_f, &mut g_c);
                        soa_to_rows(&g_f, &mut gf[i..i + w]);
                        for r in 0..3 {
                            for col in 0..3 {
                                for l in 0..LANES {
                                    g_cn[r][col][l] = g_a[r][col][l] * mass + g_c[r][col][l];
                                }
                            }
                        }
                        soa_to_rows(&g_cn, &mut gc[i..i + w]);
                        i += w;
                    }
                },
            );
            None::<Issue>
        });
        self.times.material_backward += watch.lap();
    }
}

/// The material side's inputs for the `w = sa.len() ≤ LANES` particles of one material group, from
/// the grid side's results in particle order (f32, AVX-512): `dL/dx` and `dL/dv` into the rows
/// `gx`, `gv`; `dL/d(affine)` into lanes `g_a[row][col][lane]` and, times `ss`, `g_stress` (0 in
/// the spare lanes). Two 16 × 16 transpositions instead of per-lane copies (the closure around
/// this ran in baseline SSE, reading the results one float at a time). Data movement and the one
/// product per entry, as the portable loop does them: the same bits.
///
/// # Safety
/// The CPU must support AVX-512F; `gx` and `gv` must hold `sa.len()` rows.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx512f")]
unsafe fn scatter_adj_into_lanes(
    sa: &[ScatterAdj<f32>],
    ss: f32,
    gx: &mut [[f32; 3]],
    gv: &mut [[f32; 3]],
    g_a: &mut [[[f32; LANES]; 3]; 3],
    g_stress: &mut [[[f32; LANES]; 3]; 3],
) {
    use core::arch::x86_64::*;
    let w = sa.len();
    assert!(w <= LANES && gx.len() == w && gv.len() == w, "material group of {w} particles");
    super::grid::realign_frame!();
    for half in 0..LANES / 16 {
        let mut rows = [_mm512_setzero_ps(); 16];
        let real = w.saturating_sub(16 * half).min(16);
        for (l, row) in rows.iter_mut().enumerate().take(real) {
            let k = 16 * half + l;
            // SAFETY: `k < w`: entry `k` of `sa` (15 floats, `repr(C)`) and rows `k` of `gx`, `gv`.
            unsafe {
                let r = _mm512_maskz_loadu_ps(0x7fff, sa.as_ptr().add(k).cast::<f32>());
                *row = r;
                _mm512_mask_storeu_ps(gx.as_mut_ptr().add(k).cast::<f32>(), 0x7, r);
                let ri = _mm512_castps_si512(r);
                let v = _mm512_castsi512_ps(_mm512_alignr_epi32::<3>(ri, ri));
                _mm512_mask_storeu_ps(gv.as_mut_ptr().add(k).cast::<f32>(), 0x7, v);
            }
        }
        let t = transpose16(rows);
        let valid = ((1u32 << real) - 1) as u16;
        for r in 0..3 {
            for c in 0..3 {
                let a = t[6 + 3 * r + c];
                // SAFETY: each store writes 16 of the 32 floats of one lane row.
                unsafe {
                    _mm512_storeu_ps(g_a[r][c][16 * half..].as_mut_ptr(), a);
                    let st = _mm512_maskz_mul_ps(valid, a, _mm512_set1_ps(ss));
                    _mm512_storeu_ps(g_stress[r][c][16 * half..].as_mut_ptr(), st);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpm::grid::CELL_LANES;
    use crate::mpm::kernel::LaneStencil;
    use crate::rng::Pcg32;
    use alloc::vec::Vec;

    /// The per-particle recipe that ran the P2G adjoint's grid side before the cell groups.
    #[allow(clippy::too_many_arguments)]
    fn scatter_adj_particle(
        st: &Stencil<f32>,
        off: [usize; 3],
        win: &[[f32; 4]; LOCAL_NODES],
        v: [f32; 3],
        a: M3<f32>,
        gp: V3<f32>,
        mass: f32,
        dx: f32,
        inv_dx: f32,
    ) -> ScatterAdj<f32> {
        let mv = V3(v).scale(mass);
        let mut g_x = gp;
        let adx = a.scale(dx);
        let cols = [adx.col(0), adx.col(1), adx.col(2)];
        let b0 = mv - adx.mulv(st.fx);
        let (w, dw) = (&st.w, &st.dw);
        let two = 2.0f32;
        let mut sum_wg = V3::zero();
        let mut s_cols = [V3::zero(); 3];
        let mut gs = [0f32; 3];
        for ii in 0..3 {
            let bi = b0 + cols[0].scale(ii as f32);
            let mut p = V3::zero();
            let mut pj = V3::zero();
            let mut pk = V3::zero();
            let (mut p_ww, mut p_dw, mut p_wd) = (0f32, 0f32, 0f32);
            for jj in 0..3 {
                let bij = bi + cols[1].scale(jj as f32);
                let row = node_in_local([off[0] + ii, off[1] + jj, off[2]]);
                let (n0, n1, n2) = (win[row], win[row + 1], win[row + 2]);
                let g0 = V3([n0[1], n0[2], n0[3]]);
                let g1 = V3([n1[1], n1[2], n1[3]]);
                let g2 = V3([n2[1], n2[2], n2[3]]);
                let v1 = bij + cols[2];
                let v2 = v1 + cols[2];
                let s0 = mass * n0[0] + g0.dot(bij);
                let s1 = mass * n1[0] + g1.dot(v1);
                let s2 = mass * n2[0] + g2.dot(v2);
                let r = g0.scale(w[2][0]) + g1.scale(w[2][1]) + g2.scale(w[2][2]);
                let rk = g1.scale(w[2][1]) + g2.scale(two * w[2][2]);
                let t_w = s0 * w[2][0] + s1 * w[2][1] + s2 * w[2][2];
                let t_d = s0 * dw[2][0] + s1 * dw[2][1] + s2 * dw[2][2];
                p += r.scale(w[1][jj]);
                pj += r.scale(w[1][jj] * jj as f32);
                pk += rk.scale(w[1][jj]);
                p_ww += t_w * w[1][jj];
                p_dw += t_w * dw[1][jj];
                p_wd += t_d * w[1][jj];
            }
            sum_wg += p.scale(w[0][ii]);
            s_cols[0] += p.scale(w[0][ii] * ii as f32);
            s_cols[1] += pj.scale(w[0][ii]);
            s_cols[2] += pk.scale(w[0][ii]);
            gs[0] += p_ww * dw[0][ii];
            gs[1] += p_dw * w[0][ii];
            gs[2] += p_wd * w[0][ii];
        }
        g_x += V3(gs).scale(inv_dx);
        g_x -= a.tmulv(sum_wg);
        let g_v = sum_wg.scale(mass);
        let mut g_a = M3::zero();
        for r in 0..3 {
            for col in 0..3 {
                g_a.0[r][col] = (s_cols[col].0[r] - sum_wg.0[r] * st.fx.0[col]) * dx;
            }
        }
        ScatterAdj { g_x, g_v, g_a }
    }

    /// The lane version gives every particle the bits of the per-particle recipe.
    #[test]
    fn lane_scatter_adjoint_matches_per_particle_bits() {
        let mut rng = Pcg32::new(5, 2);
        let mut win = [[0f32; 4]; LOCAL_NODES];
        for n in win.iter_mut() {
            *n = [0; 4].map(|_| rng.range_f32(-3.0, 3.0));
        }
        let (inv_dx, mass) = (64.0f32, 1.3e-5f32);
        let dx = 1.0 / inv_dx;
        let n = CELL_LANES;
        let v: Vec<[f32; 3]> = (0..n).map(|_| [0; 3].map(|_| rng.range_f32(-1.0, 1.0))).collect();
        let affine: Vec<M3<f32>> =
            (0..n).map(|_| M3::from_array([0; 9].map(|_| rng.range_f32(-50.0, 50.0)))).collect();
        let gp: Vec<V3<f32>> = (0..n).map(|_| V3([0; 3].map(|_| rng.range_f32(-1.0, 1.0)))).collect();
        for (off, used) in [([1usize, 2, 0], n), ([3, 3, 3], 3)] {
            let base = off.map(|o| (8 + o) as i32);
            let mut x = [[0f32; CELL_LANES]; 3];
            let (mut rank, mut particle) = ([0; CELL_LANES], [0; CELL_LANES]);
            for l in 0..CELL_LANES {
                let src = if l < used { l } else { 0 };
                // Particle `src` at rank `n − 1 − src`.
                (rank[l], particle[l]) = (n - 1 - src, src);
                for a in 0..3 {
                    let mut r = Pcg32::new(21 + src as u64, a as u64);
                    x[a][l] = (base[a] as f32 + 0.5 + r.uniform_f32() * 0.999) / inv_dx;
                }
            }
            let g = CellGroup { st: LaneStencil::new(&x, base, inv_dx), n: used, off, rank, particle };
            let gpr: Vec<V3<f32>> = (0..n).map(|j| gp[n - 1 - j]).collect();
            let kernel = ScatterAdjKernel { v: &v, affine: &affine, gp: &gpr, mass, dx, inv_dx };
            let got = kernel.run(&g, &win);
            for l in 0..CELL_LANES {
                let p = particle[l];
                let st = Stencil::new(V3([x[0][l], x[1][l], x[2][l]]), inv_dx);
                assert_eq!(st.base, base, "lane {l} left its cell");
                let want = scatter_adj_particle(&st, off, &win, v[p], affine[p], gp[p], mass, dx, inv_dx);
                let bits = |s: &ScatterAdj<f32>| {
                    (s.g_x.0.map(f32::to_bits), s.g_v.0.map(f32::to_bits), s.g_a.to_array().map(f32::to_bits))
                };
                assert_eq!(bits(&got[l]), bits(&want), "lane {l}, off {off:?}");
            }
        }
    }

    /// With 16 lanes, the later ones in the cell one above along z (`shift`, as the AVX-512 cell
    /// pairs run it), every lane still gets the per-particle recipe's bits.
    #[test]
    fn shifted_lane_scatter_adjoint_matches_per_particle_bits() {
        const L: usize = 16;
        let mut rng = Pcg32::new(8, 1);
        let mut win = [[0f32; 4]; LOCAL_NODES];
        for n in win.iter_mut() {
            *n = [0; 4].map(|_| rng.range_f32(-3.0, 3.0));
        }
        let (inv_dx, mass) = (64.0f32, 1.3e-5f32);
        let dx = 1.0 / inv_dx;
        let off = [2usize, 1, 2];
        let z = [0f32; L];
        let mut ins = ScatterAdjIn { v: [z; 3], a: [[z; 3]; 3], gp: [z; 3] };
        let mut x = [[0f32; L]; 3];
        let mut base = [[0i32; L]; 3];
        let shift: [bool; L] = core::array::from_fn(|l| l >= 9);
        for l in 0..L {
            for a in 0..3 {
                base[a][l] = (8 + off[a]) as i32 + i32::from(a == 2 && shift[l]);
                x[a][l] = (base[a][l] as f32 + 0.5 + rng.uniform_f32() * 0.999) / inv_dx;
                ins.v[a][l] = rng.range_f32(-1.0, 1.0);
                ins.gp[a][l] = rng.range_f32(-1.0, 1.0);
                for c in 0..3 {
                    ins.a[a][c][l] = rng.range_f32(-50.0, 50.0);
                }
            }
        }
        let st = LaneStencil::new_with_base(&x, &base, inv_dx);
        let got = scatter_adj_lanes(&st, off, &shift, &win, &ins, mass, dx, inv_dx);
        for l in 0..L {
            let sp = Stencil::new(V3([x[0][l], x[1][l], x[2][l]]), inv_dx);
            assert_eq!(sp.base, [0, 1, 2].map(|a| base[a][l]), "lane {l} left its cell");
            let o = [off[0], off[1], off[2] + usize::from(shift[l])];
            let lane = |a: &[[f32; L]; 3]| V3([a[0][l], a[1][l], a[2][l]]);
            let a = M3([0, 1, 2].map(|r| [0, 1, 2].map(|c| ins.a[r][c][l])));
            let want = scatter_adj_particle(&sp, o, &win, lane(&ins.v).0, a, lane(&ins.gp), mass, dx, inv_dx);
            let got_a = M3([0, 1, 2].map(|r| [0, 1, 2].map(|c| got.g_a[r][c][l])));
            assert_eq!(lane(&got.g_x).0.map(f32::to_bits), want.g_x.0.map(f32::to_bits), "dL/dx, lane {l}");
            assert_eq!(lane(&got.g_v).0.map(f32::to_bits), want.g_v.0.map(f32::to_bits), "dL/dv, lane {l}");
            assert_eq!(got_a.to_array().map(f32::to_bits), want.g_a.to_array().map(f32::to_bits), "lane {l}");
        }
    }

    /// The AVX2 kernel of the P2G adjoint's grid side gives every lane the bits of the lane loops
    /// (which a test above ties to the per-particle recipe), with tiny and large affine terms.
    #[test]
    fn avx2_scatter_adjoint_matches_lane_loop_bits() {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if std::is_x86_feature_detected!("avx2") {
            const L: usize = 8;
            let mut rng = Pcg32::new(9, 4);
            let mut win = [[0f32; 4]; LOCAL_NODES];
            for n in win.iter_mut() {
                *n = [0; 4].map(|_| rng.range_f32(-3.0, 3.0));
            }
            let (inv_dx, mass) = (64.0f32, 1.3e-5f32);
            let dx = 1.0 / inv_dx;
            for (t, off) in [[2usize, 1, 2], [0, 0, 0], [3, 3, 3]].into_iter().enumerate() {
                let z = [0f32; L];
                let mut ins = ScatterAdjIn { v: [z; 3], a: [[z; 3]; 3], gp: [z; 3] };
                let mut x = [[0f32; L]; 3];
                let base = off.map(|o| (8 + o) as i32);
                let scale = if t == 1 { 1e-6 } else { 50.0 };
                for l in 0..L {
                    for a in 0..3 {
                        x[a][l] = (base[a] as f32 + 0.5 + rng.uniform_f32() * 0.999) / inv_dx;
                        ins.v[a][l] = rng.range_f32(-1.0, 1.0);
                        ins.gp[a][l] = rng.range_f32(-1.0, 1.0);
                        for c in 0..3 {
                            ins.a[a][c][l] = rng.range_f32(-scale, scale);
                        }
                    }
                }
                let st = LaneStencil::new(&x, base, inv_dx);
                let want = scatter_adj_lanes(&st, off, &[false; L], &win, &ins, mass, dx, inv_dx);
                // SAFETY: the CPU supports AVX2 (checked above).
                let got = unsafe { scatter_adj_avx2(&st, off, &win, &ins, mass, dx, inv_dx) };
                let bits = |o: &ScatterAdjLanes<f32, L>| {
                    let mut v: Vec<u32> = o.g_x.as_flattened().iter().map(|e| e.to_bits()).collect();
                    v.extend(o.g_v.as_flattened().iter().map(|e| e.to_bits()));
                    v.extend(o.g_a.as_flattened().as_flattened().iter().map(|e| e.to_bits()));
                    v
                };
                assert_eq!(bits(&got), bits(&want), "window offset {off:?}");
            }
        }
    }

    /// The AVX-512 and AVX2 P2G of a block give every node the plain loop's bits: particles of several
    /// cells, mostly grouped by cell but with interleaved stragglers (so the register rows go back
    /// to the buffer and come again), more than one gather group, large and tiny affine terms.
    #[test]
    fn p2g_block_simd_matches_plain_bits() {
        let mut rng = Pcg32::new(5, 3);
        let (inv_dx, dx, mass) = (64.0f32, 1.0 / 64.0f32, 1.3e-5f32);
        let bc = [2usize, 1, 3];
        let (mut x, mut v, mut affine) = (Vec::new(), Vec::new(), Vec::new());
        for n in 0..150 {
            // Cells of the block in runs, every seventh particle in a random cell.
            let cell = if n % 7 == 3 { rng.below(64) as usize } else { (n / 11 * 13) % 64 };
            let off = [cell / 16, (cell / 4) % 4, cell % 4];
            x.push(
                [0, 1, 2].map(|a| ((4 * bc[a] + off[a]) as f32 + 0.5 + rng.uniform_f32() * 0.999) / inv_dx),
            );
            v.push([0, 1, 2].map(|_| rng.range_f32(-3.0, 3.0)));
            let scale = if n % 5 == 0 { 1e-6 } else { 40.0 };
            affine.push(M3([0, 1, 2].map(|_| [0, 1, 2].map(|_| rng.range_f32(-scale, scale)))));
        }
        let mut order: Vec<u32> = (0..150).collect();
        // A few swaps, so that block order is not particle order.
        for k in 0..20 {
            order.swap(k * 7 % 150, (k * 31 + 5) % 150);
        }
        let mut want = alloc::vec![[f32::NAN; 4]; LOCAL_NODES];
        p2g_block(&mut want, &order, bc, &x, &v, &affine, mass, dx, inv_dx);
        assert!(want.iter().flatten().any(|&m| m != 0.0), "the scene scattered nothing");
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if std::is_x86_feature_detected!("avx512f") {
            let mut got = [[f32::NAN; 4]; LOCAL_NODES];
            // SAFETY: the CPU supports AVX-512F (checked just above).
            unsafe { p2g_block_avx512(&mut got, &order, bc, &x, &v, &affine, mass, dx, inv_dx) };
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.map(f32::to_bits), w.map(f32::to_bits), "node {i}");
            }
        }
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if std::is_x86_feature_detected!("avx2") {
            let mut got = [[f32::NAN; 4]; LOCAL_NODES];
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { p2g_block_avx2(&mut got, &order, bc, &x, &v, &affine, mass, dx, inv_dx) };
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.map(f32::to_bits), w.map(f32::to_bits), "AVX2 node {i}");
            }
        }
    }
}
