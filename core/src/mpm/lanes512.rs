//! Lane transpositions in AVX-512 registers, for the kernels that compute 16 particles at a time in
//! lanes (one value of every particle per register) and must hand each particle its own row.
//!
//! Written per lane (`out[l][r] = row[r][l]`), the compiler turns these copies into scatters
//! (`vscatterqps`), which Zen 4 runs microcoded: they were 23 % of the P2G kernel's samples and
//! about 11 % of the G2P gather's. Here they are shuffles: a 4 × 4 transposition inside each
//! 128-bit block, then one of the blocks. Data movement only: no value changes.

#![cfg(all(feature = "std", target_arch = "x86_64"))]

use core::arch::x86_64::*;

/// Register `k` of the result: block `k` of each of `a` (`[a₀.k, a₁.k, a₂.k, a₃.k]`).
#[inline]
#[target_feature(enable = "avx512f")]
fn blocks4(a: [__m512; 4]) -> [__m512; 4] {
    // v0 = a0.0 a0.1 a1.0 a1.1, v1 = a0.2 a0.3 a1.2 a1.3; v2, v3 the same of a2, a3.
    let (v0, v1) = (_mm512_shuffle_f32x4::<0x44>(a[0], a[1]), _mm512_shuffle_f32x4::<0xEE>(a[0], a[1]));
    let (v2, v3) = (_mm512_shuffle_f32x4::<0x44>(a[2], a[3]), _mm512_shuffle_f32x4::<0xEE>(a[2], a[3]));
    [
        _mm512_shuffle_f32x4::<0x88>(v0, v2),
        _mm512_shuffle_f32x4::<0xDD>(v0, v2),
        _mm512_shuffle_f32x4::<0x88>(v1, v3),
        _mm512_shuffle_f32x4::<0xDD>(v1, v3),
    ]
}

/// Inside each 128-bit block `k`: register `m` of the result holds lane `4k + m` of the four inputs
/// (`[a₀, a₁, a₂, a₃]` at that lane).
#[inline]
#[target_feature(enable = "avx512f")]
fn within4(a: [__m512; 4]) -> [__m512; 4] {
    // Block k of t0: a0[4k], a1[4k], a0[4k+1], a1[4k+1]; of t1: the same at 4k+2, 4k+3.
    let (t0, t1) = (_mm512_unpacklo_ps(a[0], a[1]), _mm512_unpackhi_ps(a[0], a[1]));
    let (t2, t3) = (_mm512_unpacklo_ps(a[2], a[3]), _mm512_unpackhi_ps(a[2], a[3]));
    [
        _mm512_shuffle_ps::<0x44>(t0, t2),
        _mm512_shuffle_ps::<0xEE>(t0, t2),
        _mm512_shuffle_ps::<0x44>(t1, t3),
        _mm512_shuffle_ps::<0xEE>(t1, t3),
    ]
}

/// Four rows of 16 lanes into 16 rows of four: `out[l] = [a[0][l], a[1][l], a[2][l], a[3][l]]`.
///
/// # Safety
/// `out` must be valid for writing 16 `[f32; 4]`.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn quads16(a: [__m512; 4], out: *mut [f32; 4]) {
    let u = within4(a);
    for (k, r) in blocks4(u).into_iter().enumerate() {
        // SAFETY: rows 4k..4k+4 of the 16 the caller gives.
        unsafe { _mm512_storeu_ps(out.add(4 * k).cast::<f32>(), r) };
    }
}

/// The 16 × 16 transposition: `out[l][r] = a[r][l]`.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) fn transpose16(a: [__m512; 16]) -> [__m512; 16] {
    // u[4j + m], block k: rows 4j..4j+4 at lane 4k + m.
    let mut u = [_mm512_setzero_ps(); 16];
    for j in 0..4 {
        let w = within4([a[4 * j], a[4 * j + 1], a[4 * j + 2], a[4 * j + 3]]);
        u[4 * j..4 * j + 4].copy_from_slice(&w);
    }
    // Lane 4k + m of the output: blocks k of u[m], u[4 + m], u[8 + m], u[12 + m].
    let mut out = [_mm512_setzero_ps(); 16];
    for m in 0..4 {
        let o = blocks4([u[m], u[4 + m], u[8 + m], u[12 + m]]);
        for (k, r) in o.into_iter().enumerate() {
            out[4 * k + m] = r;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows<const R: usize>() -> [[f32; 16]; R] {
        core::array::from_fn(|r| core::array::from_fn(|l| (100 * r + l) as f32))
    }

    #[test]
    fn quads16_transposes() {
        if !std::is_x86_feature_detected!("avx512f") {
            return;
        }
        let a = rows::<4>();
        let mut out = [[0f32; 4]; 16];
        // SAFETY: the CPU has AVX-512F (checked above); `out` holds 16 rows of four.
        unsafe { quads16(a.map(|r| _mm512_loadu_ps(r.as_ptr())), out.as_mut_ptr()) };
        for (l, o) in out.iter().enumerate() {
            assert_eq!(*o, [0, 1, 2, 3].map(|r| a[r][l]), "lane {l}");
        }
    }

    #[test]
    fn transpose16_transposes() {
        if !std::is_x86_feature_detected!("avx512f") {
            return;
        }
        let a = rows::<16>();
        let mut out = [[0f32; 16]; 16];
        // SAFETY: the CPU has AVX-512F (checked above); every load and store is of 16 floats.
        unsafe {
            let t = transpose16(a.map(|r| _mm512_loadu_ps(r.as_ptr())));
            for (o, t) in out.iter_mut().zip(t) {
                _mm512_storeu_ps(o.as_mut_ptr(), t);
            }
        }
        for (l, o) in out.iter().enumerate() {
            assert_eq!(*o, core::array::from_fn(|r| a[r][l]), "lane {l}");
        }
    }
}
