//! AVX2 building blocks of the two 27-node scatters, P2G and the G2P adjoint's `Σ wᵢ qᵢ`, for CPUs
//! without AVX-512 (Zen 3 and older, most laptops): they had run as baseline SSE2 code, one float
//! at a time (P2G 0.55 ms per substep at 1 thread on Zen 3, the G2P adjoint's scatter 0.6 ms).
//!
//! A stencil row is the three nodes `(i, j, 0..3)` of a local buffer whose nodes are `NW` floats
//! (4 for P2G: mass and momentum; 3 for the G2P adjoint: `dL/dv`), so `3·NW` consecutive floats: a
//! 256-bit register holds the first eight, the rest (a node for `NW = 4`, one float for `NW = 3`)
//! go in a 128-bit one. Every node receives the products of the per-particle loop, in its order:
//! neither the width nor the grouping changes a bit. Moves only, or the loop's own operations.
#![cfg(all(feature = "std", target_arch = "x86_64"))]

use super::grid::node_in_local;
use core::arch::x86_64::*;

/// Four 8-lane rows (`a[c]`, lane `l`) to eight 4-float rows (`out[l][c]`): a 4 × 4 transpose in
/// each 128-bit half, then the halves regrouped.
///
/// # Safety
/// `out` must be valid for writing eight `[f32; 4]`.
#[inline]
#[target_feature(enable = "avx2")]
pub(crate) unsafe fn quads8(a: [__m256; 4], out: *mut [f32; 4]) {
    let t0 = _mm256_unpacklo_ps(a[0], a[1]);
    let t1 = _mm256_unpackhi_ps(a[0], a[1]);
    let t2 = _mm256_unpacklo_ps(a[2], a[3]);
    let t3 = _mm256_unpackhi_ps(a[2], a[3]);
    // r0: lanes 0 | 4, r1: 1 | 5, r2: 2 | 6, r3: 3 | 7.
    let r0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let r1 = _mm256_shuffle_ps::<0xee>(t0, t2);
    let r2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let r3 = _mm256_shuffle_ps::<0xee>(t1, t3);
    let o = out.cast::<f32>();
    // SAFETY: eight `[f32; 4]` from `out` (the caller's promise).
    unsafe {
        _mm256_storeu_ps(o, _mm256_permute2f128_ps::<0x20>(r0, r1));
        _mm256_storeu_ps(o.add(8), _mm256_permute2f128_ps::<0x20>(r2, r3));
        _mm256_storeu_ps(o.add(16), _mm256_permute2f128_ps::<0x31>(r0, r1));
        _mm256_storeu_ps(o.add(24), _mm256_permute2f128_ps::<0x31>(r2, r3));
    }
}

/// Lane patterns of a row for node width `NW`: which float of a per-particle 4-vector each of
/// the first eight floats takes, and the `k` (node along z) of each float.
#[inline]
#[target_feature(enable = "avx2")]
fn patterns<const NW: usize>() -> (__m256i, __m256, __m256i) {
    if NW == 4 {
        (
            _mm256_setr_epi32(0, 1, 2, 3, 0, 1, 2, 3),
            _mm256_setr_ps(0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0),
            _mm256_setr_epi32(0, 0, 0, 0, 1, 1, 1, 1),
        )
    } else {
        (
            _mm256_setr_epi32(0, 1, 2, 0, 1, 2, 0, 1),
            _mm256_setr_ps(0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 2.0),
            _mm256_setr_epi32(0, 0, 0, 1, 1, 1, 2, 2),
        )
    }
}

/// Adds one particle's `((b + c₀·i + c₁·j) + c₂·k) · ((w₀ᵢ w₁ⱼ) w₂ₖ)` to the 27 nodes of its stencil
/// in `nodes` (a local buffer of `NW`-float nodes; `off`: the stencil's base node in it), in the
/// per-particle loop's operations and order: per row the products of its three nodes at once,
/// each added to its node in memory. `b` and `c` hold a node's `NW` values (lane 3 unused when
/// `NW = 3`); `w2` is `[w₂₀, w₂₁, w₂₂, 0]`.
///
/// # Safety
/// The 27 nodes (and, for `NW = 4`, nothing past them; for `NW = 3`, nothing past them either:
/// the last float of a row is written alone) must lie inside `nodes`' buffer.
#[inline]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn scatter27<const NW: usize>(
    nodes: *mut f32,
    off: [usize; 3],
    b: __m128,
    c: [__m128; 3],
    w0: [f32; 3],
    w1: [f32; 3],
    w2: __m128,
) {
    const { assert!(NW == 3 || NW == 4, "nodes of 3 or 4 floats") };
    let (spread, kk, wpat) = patterns::<NW>();
    let lo = |v: __m128| _mm256_permutevar8x32_ps(_mm256_castps128_ps256(v), spread);
    // The floats past the first eight: node 2 whole (NW = 4), or its third float in lane 0.
    let hi = |v: __m128| if NW == 4 { v } else { _mm_permute_ps::<0xaa>(v) };
    let (b_lo, b_hi) = (lo(b), hi(b));
    let (c0_lo, c0_hi) = (lo(c[0]), hi(c[0]));
    let (c1_lo, c1_hi) = (lo(c[1]), hi(c[1]));
    let (c2_lo, c2_hi) = (lo(c[2]), hi(c[2]));
    // c₂·k per float (k = 2 for all of the high part).
    let ck_lo = _mm256_mul_ps(c2_lo, kk);
    let ck_hi = _mm_mul_ps(c2_hi, _mm_set1_ps(2.0));
    let w2_lo = _mm256_permutevar8x32_ps(_mm256_castps128_ps256(w2), wpat);
    let w2_hi = _mm_permute_ps::<0xaa>(w2);
    let c1j_lo = [0.0, 1.0, 2.0].map(|j| _mm256_mul_ps(c1_lo, _mm256_set1_ps(j)));
    let c1j_hi = [0.0, 1.0, 2.0].map(|j| _mm_mul_ps(c1_hi, _mm_set1_ps(j)));
    for i in 0..3 {
        let fi = i as f32;
        let bi_lo = _mm256_add_ps(b_lo, _mm256_mul_ps(c0_lo, _mm256_set1_ps(fi)));
        let bi_hi = _mm_add_ps(b_hi, _mm_mul_ps(c0_hi, _mm_set1_ps(fi)));
        for j in 0..3 {
            let wij = w0[i] * w1[j];
            let val_lo = _mm256_add_ps(_mm256_add_ps(bi_lo, c1j_lo[j]), ck_lo);
            let val_hi = _mm_add_ps(_mm_add_ps(bi_hi, c1j_hi[j]), ck_hi);
            let w_lo = _mm256_mul_ps(_mm256_set1_ps(wij), w2_lo);
            let w_hi = _mm_mul_ps(_mm_set1_ps(wij), w2_hi);
            let p = NW * node_in_local([off[0] + i, off[1] + j, off[2]]);
            // SAFETY: the row's 3·NW floats lie inside the buffer (the caller's promise); for
            // NW = 3 only float 8 is read and written past the first eight.
            unsafe {
                let r = nodes.add(p);
                _mm256_storeu_ps(r, _mm256_add_ps(_mm256_loadu_ps(r), _mm256_mul_ps(val_lo, w_lo)));
                let t = r.add(8);
                if NW == 4 {
                    _mm_storeu_ps(t, _mm_add_ps(_mm_loadu_ps(t), _mm_mul_ps(val_hi, w_hi)));
                } else {
                    _mm_store_ss(t, _mm_add_ss(_mm_load_ss(t), _mm_mul_ss(val_hi, w_hi)));
                }
            }
        }
    }
}

/// The scatter of a group of `G` particles with stencil weights `w` (`[axis][node][lane]`): its
/// per-particle terms, given in lanes by `row(t, c, h)` (term `t`: 0 for `b`, 1 + col for `c[col]`;
/// component `c` of 4; lanes `h..h + 8`), turned into 4-float rows ([`quads8`]), then the first `n`
/// particles through [`scatter27`] at the base nodes `off(q)`.
///
/// # Safety
/// As [`scatter27`] for every particle's stencil; `G` a multiple of 8.
#[inline]
#[target_feature(enable = "avx2")]
pub(crate) unsafe fn scatter_group<const NW: usize, const G: usize>(
    nodes: *mut f32,
    n: usize,
    off: impl Fn(usize) -> [usize; 3],
    row: impl Fn(usize, usize, usize) -> __m256,
    w: &[[[f32; G]; 3]; 3],
) {
    const { assert!(G.is_multiple_of(8), "quads8 takes lanes 8 at a time") };
    let mut q = [[[0.0f32; 4]; G]; 4];
    let mut qw = [[0.0f32; 4]; G];
    for h in (0..G).step_by(8) {
        // SAFETY: 8 floats from lane `h` of `[f32; G]` rows; 8 rows of four floats from row `h` of
        // `[[f32; 4]; G]` (G is a multiple of 8).
        unsafe {
            let ld = |r: &[f32; G]| _mm256_loadu_ps(r.as_ptr().add(h));
            for (t, q) in q.iter_mut().enumerate() {
                quads8([row(t, 0, h), row(t, 1, h), row(t, 2, h), row(t, 3, h)], q[h..].as_mut_ptr());
            }
            quads8([ld(&w[2][0]), ld(&w[2][1]), ld(&w[2][2]), _mm256_setzero_ps()], qw[h..].as_mut_ptr());
        }
    }
    for p in 0..n {
        // SAFETY (the loads): four floats from a `[f32; 4]`; the stencil: the caller's promise.
        unsafe {
            let ld = |v: &[f32; 4]| _mm_loadu_ps(v.as_ptr());
            scatter27::<NW>(
                nodes,
                off(p),
                ld(&q[0][p]),
                [ld(&q[1][p]), ld(&q[2][p]), ld(&q[3][p])],
                [w[0][0][p], w[0][1][p], w[0][2][p]],
                [w[1][0][p], w[1][1][p], w[1][2][p]],
                ld(&qw[p]),
            );
        }
    }
}

/// [`scatter_group`] with the per-particle terms already in 4-float rows: `rows[p]` is particle
/// `p`'s `[b, c₀, c₁, c₂]` (as [`quads8`] would have made them; the G2P adjoint's `dL/dx` pass
/// writes them). Same operations per node, so the same bits.
///
/// # Safety
/// As [`scatter27`] for every particle's stencil; `rows` holds at least `n` rows; `G` a multiple
/// of 8.
#[inline]
#[target_feature(enable = "avx2")]
pub(crate) unsafe fn scatter_group_rows<const NW: usize, const G: usize>(
    nodes: *mut f32,
    n: usize,
    off: impl Fn(usize) -> [usize; 3],
    rows: &[[[f32; 4]; 4]],
    w: &[[[f32; G]; 3]; 3],
) {
    const { assert!(G.is_multiple_of(8), "quads8 takes lanes 8 at a time") };
    assert!(rows.len() >= n, "{} setup rows for {n} particles", rows.len());
    let mut qw = [[0.0f32; 4]; G];
    for h in (0..G).step_by(8) {
        // SAFETY: 8 floats from lane `h` of `[f32; G]` rows; 8 rows of four floats from row `h` of
        // `[[f32; 4]; G]` (G is a multiple of 8).
        unsafe {
            let ld = |r: &[f32; G]| _mm256_loadu_ps(r.as_ptr().add(h));
            quads8([ld(&w[2][0]), ld(&w[2][1]), ld(&w[2][2]), _mm256_setzero_ps()], qw[h..].as_mut_ptr());
        }
    }
    for (p, q) in rows.iter().enumerate().take(n) {
        // SAFETY (the loads): four floats from a `[f32; 4]`; the stencil: the caller's promise.
        unsafe {
            let ld = |v: &[f32; 4]| _mm_loadu_ps(v.as_ptr());
            scatter27::<NW>(
                nodes,
                off(p),
                ld(&q[0]),
                [ld(&q[1]), ld(&q[2]), ld(&q[3])],
                [w[0][0][p], w[0][1][p], w[0][2][p]],
                [w[1][0][p], w[1][1][p], w[1][2][p]],
                ld(&qw[p]),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quads8_transposes() {
        if !std::is_x86_feature_detected!("avx2") {
            return;
        }
        let rows: [[f32; 8]; 4] = core::array::from_fn(|c| core::array::from_fn(|l| (10 * l + c) as f32));
        let mut out = [[f32::NAN; 4]; 8];
        // SAFETY: AVX2 is present; `out` holds eight rows.
        unsafe {
            let a = rows.map(|r| _mm256_loadu_ps(r.as_ptr()));
            quads8(a, out.as_mut_ptr());
        }
        for (l, o) in out.iter().enumerate() {
            assert_eq!(*o, core::array::from_fn(|c| (10 * l + c) as f32), "row {l}");
        }
    }
}
