//! f32 matrix product with AVX-512 (x86_64, detected at run time): packed panels and an 8 × 32
//! register tile, blocked over k. The `gemm` crate's stable build has AVX2 kernels only (8 lanes),
//! and its products took about 40 % of the VAE training step.
//!
//! Each output element is the sum over k in increasing order within a block of at most
//! [`KC_MAX`] (fused multiply-adds from zero), the blocks then added to the output in order: the same
//! bits for the same shapes on every AVX-512 machine, whatever else runs. Other machines, wasm and
//! f64 keep the `gemm` crate (their bits differ in the last places, as the crate's kernels already
//! do between machines).

use core::cell::RefCell;

use core::arch::x86_64::*;

/// Rows of the register tile.
const MR: usize = 8;
/// Columns of the register tile (two vectors of 16).
const NR: usize = 32;
/// Largest k block: a packed B micro-panel (`KC_MAX × NR` f32, 32 KiB) stays in L1.
const KC_MAX: usize = 256;
/// Columns of B packed at once (a block of `KC_MAX × NC` f32, 512 KiB, stays in L2).
const NC: usize = 512;

/// Most A panels for which B with contiguous rows is read in place rather than packed.
const UNPACKED_MAX_PANELS: usize = 8;

/// Shortest k for which a product of rows of A with rows of Bᵀ (both contiguous along k) runs as
/// dot products instead of packing.
const DOT_MIN_K: usize = 128;

std::thread_local! {
    /// Packing buffers (A panels, B panels), reused between calls; every entry read is written first.
    static PACK: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// Whether [`sgemm`] may be called on this CPU.
pub(crate) fn available() -> bool {
    std::is_x86_feature_detected!("avx512f")
}

/// `dst[m×n] (+)= lhs[m×k]·rhs[k×n]` (row-major `dst`); `lhs` and `rhs` given by (row stride,
/// column stride). The caller has checked that every index the strides reach is inside the slices.
///
/// # Safety
/// [`available`] returned true.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    (lrs, lcs): (usize, usize),
    rhs: &[f32],
    (rrs, rcs): (usize, usize),
) {
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    if n < NR && m > n {
        // Narrow products (the 2 × 2 and 4 × 4 maps) run transposed, dstᵀ = rhsᵀ·lhsᵀ, so that the
        // long side fills the tile's 32 columns; then added to dst.
        let mut t = alloc::vec![0.0f32; n * m];
        // SAFETY: as this function's; rhsᵀ and lhsᵀ reach the same elements as rhs and lhs.
        unsafe { sgemm(n, m, k, &mut t, false, rhs, (rcs, rrs), lhs, (lcs, lrs)) };
        for (i, row) in dst[..m * n].chunks_exact_mut(n).enumerate() {
            for (j, d) in row.iter_mut().enumerate() {
                let v = t[j * m + i];
                *d = if accumulate { *d + v } else { v };
            }
        }
        return;
    }
    if lcs == 1 && rrs == 1 && k >= DOT_MIN_K {
        // SAFETY: as this function's (AVX-512F available; strides checked by the caller).
        unsafe { sgemm_dot(m, n, k, dst, accumulate, lhs, lrs, rhs, rcs) };
        return;
    }
    let blocks = k.div_ceil(KC_MAX);
    let kc_max = k.div_ceil(blocks);
    let mp = m.div_ceil(MR);
    PACK.with(|pack| {
        let mut pack = pack.borrow_mut();
        let (ap, bp) = &mut *pack;
        if ap.len() < mp * MR * kc_max {
            ap.resize(mp * MR * kc_max, 0.0);
        }
        let nc_max = NC.min(n.div_ceil(NR) * NR);
        if bp.len() < nc_max * kc_max {
            bp.resize(nc_max * kc_max, 0.0);
        }
        for blk in 0..blocks {
            let p0 = blk * kc_max;
            let kc = kc_max.min(k - p0);
            let add = accumulate || blk > 0;
            pack_a(m, kc, &lhs[p0 * lcs..], (lrs, lcs), ap);
            for j0 in (0..n).step_by(NC) {
                let nc = NC.min(n - j0);
                // B with contiguous rows is read in place (row stride rrs) when few A panels reuse
                // it, where packing would cost more than it saves; otherwise packed.
                let (b0, ldb, panel) = if rcs == 1 && mp <= UNPACKED_MAX_PANELS {
                    (rhs[p0 * rrs + j0..].as_ptr(), rrs, NR)
                } else {
                    pack_b(nc, kc, &rhs[p0 * rrs + j0 * rcs..], (rrs, rcs), bp);
                    (bp.as_ptr(), NR, NR * kc)
                };
                for jp in 0..nc.div_ceil(NR) {
                    let cols = NR.min(nc - jp * NR);
                    for ip in 0..mp {
                        let rows = MR.min(m - ip * MR);
                        // SAFETY: panel ip of A holds kc·MR packed values; B's kc rows from b
                        // (stride ldb) hold `cols` values each, in place (the caller checked the
                        // strides) or packed (kc·NR); the tile's rows < m and columns < n lie inside
                        // dst (m × n, checked by the caller), and the kernel touches only those
                        // (masked); AVX-512F is available (the caller's contract).
                        unsafe {
                            let b = b0.add(jp * panel);
                            let a = ap.as_ptr().add(ip * MR * kc);
                            let c = dst.as_mut_ptr().add(ip * MR * n + j0 + jp * NR);
                            kernel(kc, a, b, ldb, c, n, rows, cols, add);
                        }
                    }
                }
            }
        }
    });
}

/// `dst[i, j] (+)= Σ_p lhs[i·lrs + p] · rhs[j·rcs + p]`: 8 × 3 tiles of dot products over 16 lanes
/// (no packing: both operands are read along their contiguous k), each lane summing p ≡ lane mod 16
/// in order, the lanes then reduced by a fixed tree.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn sgemm_dot(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    lrs: usize,
    rhs: &[f32],
    rcs: usize,
) {
    // R rows of A share each load of a row of Bᵀ (B streams from L2, A's rows stay in L1).
    const R: usize = 8;
    const C: usize = 3;
    let tail = k % 16;
    let tail_mask: __mmask16 = ((1u32 << tail) - 1) as u16;
    for i0 in (0..m).step_by(R) {
        let rows = R.min(m - i0);
        let mut ar = [lhs.as_ptr(); R];
        for (r, a) in ar.iter_mut().enumerate() {
            // Rows past m repeat the last row (computed, not stored).
            *a = lhs[(i0 + r.min(rows - 1)) * lrs..].as_ptr();
        }
        for j0 in (0..n).step_by(C) {
            let cols = C.min(n - j0);
            let mut br = [rhs.as_ptr(); C];
            for (c, b) in br.iter_mut().enumerate() {
                *b = rhs[(j0 + c.min(cols - 1)) * rcs..].as_ptr();
            }
            // SAFETY: rows i0 + r of lhs and j0 + c of rhs hold k values from these pointers (the
            // caller checked the strides); the tail loads are masked to the k − p values left.
            unsafe {
                let mut acc = [[_mm512_setzero_ps(); C]; R];
                let mut p = 0;
                while p + 16 <= k {
                    let mut bv = [_mm512_setzero_ps(); C];
                    for (v, b) in bv.iter_mut().zip(&br) {
                        *v = _mm512_loadu_ps(b.add(p));
                    }
                    for (row, a) in acc.iter_mut().zip(&ar) {
                        let av = _mm512_loadu_ps(a.add(p));
                        for (x, v) in row.iter_mut().zip(&bv) {
                            *x = _mm512_fmadd_ps(av, *v, *x);
                        }
                    }
                    p += 16;
                }
                if tail > 0 {
                    let mut bv = [_mm512_setzero_ps(); C];
                    for (v, b) in bv.iter_mut().zip(&br) {
                        *v = _mm512_maskz_loadu_ps(tail_mask, b.add(p));
                    }
                    for (row, a) in acc.iter_mut().zip(&ar) {
                        let av = _mm512_maskz_loadu_ps(tail_mask, a.add(p));
                        for (x, v) in row.iter_mut().zip(&bv) {
                            *x = _mm512_fmadd_ps(av, *v, *x);
                        }
                    }
                }
                for (r, row) in acc.iter().enumerate().take(rows) {
                    for (c, x) in row.iter().enumerate().take(cols) {
                        let d = &mut dst[(i0 + r) * n + j0 + c];
                        let s = _mm512_reduce_add_ps(*x);
                        *d = if accumulate { *d + s } else { s };
                    }
                }
            }
        }
    }
}

/// Pack `lhs[m × kc]` into `⌈m/MR⌉` panels, each `kc × MR` with the rows contiguous; rows past
/// `m` are zero.
fn pack_a(m: usize, kc: usize, lhs: &[f32], (rs, cs): (usize, usize), ap: &mut [f32]) {
    for (ip, panel) in ap.chunks_exact_mut(MR * kc).take(m.div_ceil(MR)).enumerate() {
        let rows = MR.min(m - ip * MR);
        if cs == 1 {
            // Rows contiguous along k: transpose MR rows into the panel, eight k at a time.
            let src: [&[f32]; MR] =
                core::array::from_fn(|r| if r < rows { &lhs[(ip * MR + r) * rs..][..kc] } else { &[] });
            for (p, out) in panel.chunks_exact_mut(MR).enumerate() {
                for (r, o) in out.iter_mut().enumerate() {
                    *o = if r < rows { src[r][p] } else { 0.0 };
                }
            }
        } else {
            for (p, out) in panel.chunks_exact_mut(MR).enumerate() {
                let col = &lhs[p * cs..];
                for (r, o) in out.iter_mut().enumerate() {
                    *o = if r < rows { col[(ip * MR + r) * rs] } else { 0.0 };
                }
            }
        }
    }
}

/// Pack `rhs[kc × nc]` into `⌈nc/NR⌉` panels, each `kc × NR` with the columns contiguous; columns
/// past `nc` are zero.
fn pack_b(nc: usize, kc: usize, rhs: &[f32], (rs, cs): (usize, usize), bp: &mut [f32]) {
    for (jp, panel) in bp.chunks_exact_mut(NR * kc).take(nc.div_ceil(NR)).enumerate() {
        let cols = NR.min(nc - jp * NR);
        if cs == 1 {
            for (p, out) in panel.chunks_exact_mut(NR).enumerate() {
                let src = &rhs[p * rs + jp * NR..][..cols];
                out[..cols].copy_from_slice(src);
                out[cols..].fill(0.0);
            }
        } else {
            for c in 0..NR {
                if c < cols {
                    let src = &rhs[(jp * NR + c) * cs..];
                    for p in 0..kc {
                        panel[p * NR + c] = src[p * rs];
                    }
                } else {
                    for p in 0..kc {
                        panel[p * NR + c] = 0.0;
                    }
                }
            }
        }
    }
}

/// One `rows × cols` tile of `c` (row stride `ldc`): `c (+)= Σ_p a[p]ᵀ b[p]`, with `a` a packed
/// panel and row p of `b` at `b + p·ldb` (its first `cols` values are read).
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel(
    kc: usize,
    a: *const f32,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    add: bool,
) {
    // SAFETY: the caller gives kc·MR values at a, kc·NR at b, and a rows × cols tile at c.
    unsafe {
        let m0: __mmask16 = if cols >= 16 { 0xffff } else { ((1u32 << cols) - 1) as u16 };
        let m1: __mmask16 = if cols >= 32 {
            0xffff
        } else if cols > 16 {
            ((1u32 << (cols - 16)) - 1) as u16
        } else {
            0
        };
        let mut acc = [[_mm512_setzero_ps(); 2]; MR];
        for p in 0..kc {
            let b0 = _mm512_maskz_loadu_ps(m0, b.add(p * ldb));
            let b1 = _mm512_maskz_loadu_ps(m1, b.add(p * ldb + 16));
            for (r, row) in acc.iter_mut().enumerate() {
                let ar = _mm512_set1_ps(*a.add(p * MR + r));
                row[0] = _mm512_fmadd_ps(ar, b0, row[0]);
                row[1] = _mm512_fmadd_ps(ar, b1, row[1]);
            }
        }
        for (r, row) in acc.iter().enumerate().take(rows) {
            let out = c.add(r * ldc);
            let (mut v0, mut v1) = (row[0], row[1]);
            if add {
                v0 = _mm512_add_ps(_mm512_maskz_loadu_ps(m0, out), v0);
                v1 = _mm512_add_ps(_mm512_maskz_loadu_ps(m1, out.add(16)), v1);
            }
            _mm512_mask_storeu_ps(out, m0, v0);
            _mm512_mask_storeu_ps(out.add(16), m1, v1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Pcg32;

    /// Every tile edge (m, n not multiples of the tile, k over several blocks), both stride forms of
    /// each operand and accumulation, against an f64 reference: errors within f32 rounding of a
    /// k-term dot product.
    #[test]
    fn matches_reference_on_every_edge_and_layout() {
        if !available() {
            return;
        }
        let mut rng = Pcg32::new(5, 1);
        for &(m, n, k) in &[(1, 1, 1), (8, 32, 7), (13, 45, 300), (48, 1024, 288), (17, 3, 600), (9, 530, 33)]
        {
            for &(ta, tb, acc) in
                &[(false, false, false), (true, false, true), (false, true, false), (true, true, true)]
            {
                let a: Vec<f32> = (0..m * k).map(|_| rng.normal_f32()).collect();
                let b: Vec<f32> = (0..k * n).map(|_| rng.normal_f32()).collect();
                let c0: Vec<f32> = (0..m * n).map(|_| rng.normal_f32()).collect();
                let sa = if ta { (1, m) } else { (k, 1) };
                let sb = if tb { (1, k) } else { (n, 1) };
                let mut c = c0.clone();
                // SAFETY: AVX-512F checked above; the strides stay inside a (m·k) and b (k·n).
                unsafe { sgemm(m, n, k, &mut c, acc, &a, sa, &b, sb) };
                for i in 0..m {
                    for j in 0..n {
                        let mut want = if acc { c0[i * n + j] as f64 } else { 0.0 };
                        let mut mag = want.abs();
                        for p in 0..k {
                            let t = a[i * sa.0 + p * sa.1] as f64 * b[p * sb.0 + j * sb.1] as f64;
                            want += t;
                            mag += t.abs();
                        }
                        let err = (c[i * n + j] as f64 - want).abs();
                        assert!(
                            err <= 2.0 * (k as f64 + 1.0) * f32::EPSILON as f64 * mag,
                            "m {m} n {n} k {k} ta {ta} tb {tb} acc {acc} at ({i}, {j}): {} vs {want}",
                            c[i * n + j]
                        );
                    }
                }
            }
        }
    }
}
