//! 3×3 singular value decomposition in `f64`, as the original runs it: McAdams et al. (2011),
//! "Computing the singular value decomposition of 3×3 matrices with minimal branching and elementary
//! floating point operations" — Jacobi eigenanalysis of `FᵀF` with approximate Givens quaternions,
//! sorting, then a Givens QR of `F V`. `U` and `V` are rotations (det +1); an inverted `F` shows up as a
//! negative last singular value ("signed SVD", what MPM wants).
//!
//! The original runs 8 fixed sweeps; we stop early once the off-diagonal part of the rotated `FᵀF`
//! is below `1e-30` of its diagonal (f64 round-off; the remaining sweeps would change nothing a
//! 32-bit state can see), which keeps results deterministic (the test depends only on the input).
//!
//! The adjoint is the standard one (Townsend 2016, as in the original's `compute_svd_grad`), with the
//! `1/(σⱼ² − σᵢ²)` factors clamped away from zero at `1e-6` so that repeated singular values stay
//! finite.

use super::real::{M3, V3};

/// `4γ² = (√8 + 3)`: the threshold of the approximate Givens angle.
const GAMMA: f64 = 5.828_427_124_746_19;
/// cos(π/8).
const CSTAR: f64 = 0.923_879_532_511_286_7;
/// sin(π/8).
const SSTAR: f64 = 0.382_683_432_365_089_8;
/// Pivot threshold of the QR Givens rotations (McAdams' ε).
const QR_EPS: f64 = 1e-6;
/// Clamp of the `σⱼ² − σᵢ²` differences in the adjoint (the original's value).
const GRAD_CLAMP: f64 = 1e-6;

/// The decomposition `F = U diag(σ) Vᵀ`.
#[derive(Clone, Copy, Debug)]
pub struct Svd {
    /// Left rotation.
    pub u: M3<f64>,
    /// Singular values, sorted by decreasing magnitude; the last may be negative.
    pub sigma: V3<f64>,
    /// Right rotation.
    pub v: M3<f64>,
}

#[inline(always)]
fn approx_givens(a11: f64, a12: f64, a22: f64) -> (f64, f64) {
    let ch = 2.0 * (a11 - a22);
    let sh = a12;
    if GAMMA * sh * sh < ch * ch {
        let w = 1.0 / libm::sqrt(ch * ch + sh * sh);
        (w * ch, w * sh)
    } else {
        (CSTAR, SSTAR)
    }
}

/// One Jacobi conjugation on the (p, q) pair currently stored as (s11, s21, s22); then the matrix is
/// cyclically re-arranged for the next pair, exactly as in McAdams' listing.
#[inline(always)]
fn jacobi_conjugation(x: usize, y: usize, z: usize, s: &mut [f64; 6], qv: &mut [f64; 4]) {
    let [s11, s21, s22, s31, s32, s33] = *s;
    let (ch, sh) = approx_givens(s11, s21, s22);
    let scale = ch * ch + sh * sh;
    let a = (ch * ch - sh * sh) / scale;
    let b = (2.0 * sh * ch) / scale;
    let n11 = a * (a * s11 + b * s21) + b * (a * s21 + b * s22);
    let n21 = a * (-b * s11 + a * s21) + b * (-b * s21 + a * s22);
    let n22 = -b * (-b * s11 + a * s21) + a * (-b * s21 + a * s22);
    let n31 = a * s31 + b * s32;
    let n32 = -b * s31 + a * s32;
    let n33 = s33;
    let tmp = [qv[0] * sh, qv[1] * sh, qv[2] * sh];
    let shw = sh * qv[3];
    for e in qv.iter_mut() {
        *e *= ch;
    }
    qv[z] += shw;
    qv[3] -= tmp[z];
    qv[x] += tmp[y];
    qv[y] -= tmp[x];
    // Re-arrange for the next pair.
    *s = [n22, n32, n33, n21, n31, n11];
}

#[inline(always)]
fn quat_to_mat(q: [f64; 4]) -> M3<f64> {
    let (x, y, z, w) = (q[0], q[1], q[2], q[3]);
    let (qxx, qyy, qzz) = (x * x, y * y, z * z);
    let (qxz, qxy, qyz) = (x * z, x * y, y * z);
    let (qwx, qwy, qwz) = (w * x, w * y, w * z);
    M3([
        [1.0 - 2.0 * (qyy + qzz), 2.0 * (qxy - qwz), 2.0 * (qxz + qwy)],
        [2.0 * (qxy + qwz), 1.0 - 2.0 * (qxx + qzz), 2.0 * (qyz - qwx)],
        [2.0 * (qxz - qwy), 2.0 * (qyz + qwx), 1.0 - 2.0 * (qxx + qyy)],
    ])
}

#[inline(always)]
fn qr_givens(a1: f64, a2: f64) -> (f64, f64) {
    let rho2 = a1 * a1 + a2 * a2;
    let rho = if rho2 > 0.0 { rho2 / libm::sqrt(rho2) } else { 0.0 };
    let mut sh = if rho > QR_EPS { a2 } else { 0.0 };
    let mut ch = libm::fabs(a1) + if rho > QR_EPS { rho } else { QR_EPS };
    if a1 < 0.0 {
        core::mem::swap(&mut sh, &mut ch);
    }
    let w = 1.0 / libm::sqrt(ch * ch + sh * sh);
    (ch * w, sh * w)
}

/// Swap columns `i` and `j` of `m`, negating the one moved into `j` (keeps det).
#[inline(always)]
fn cond_neg_swap_cols(c: bool, m: &mut M3<f64>, i: usize, j: usize) {
    if c {
        for r in 0..3 {
            let z = -m.0[r][i];
            m.0[r][i] = m.0[r][j];
            m.0[r][j] = z;
        }
    }
}

/// Maximum number of Jacobi sweeps (the original's fixed count).
pub const MAX_SWEEPS: usize = 8;

/// Decompose `a` (in `f64`).
pub fn svd3(a: M3<f64>) -> Svd {
    let ata = a.t().mul(a);
    let m = ata.0;
    let mut s = [m[0][0], m[1][0], m[1][1], m[2][0], m[2][1], m[2][2]];
    let mut qv = [0.0, 0.0, 0.0, 1.0];
    for _ in 0..MAX_SWEEPS {
        jacobi_conjugation(0, 1, 2, &mut s, &mut qv);
        jacobi_conjugation(1, 2, 0, &mut s, &mut qv);
        jacobi_conjugation(2, 0, 1, &mut s, &mut qv);
        let off = s[1] * s[1] + s[3] * s[3] + s[4] * s[4];
        let diag = s[0] * s[0] + s[2] * s[2] + s[5] * s[5];
        if off <= 1e-30 * diag {
            break;
        }
    }
    let mut v = quat_to_mat(qv);
    let mut b = a.mul(v);
    // Sort by decreasing column norm.
    let mut rho = [b.col(0).norm2(), b.col(1).norm2(), b.col(2).norm2()];
    let c = rho[0] < rho[1];
    cond_neg_swap_cols(c, &mut b, 0, 1);
    cond_neg_swap_cols(c, &mut v, 0, 1);
    if c {
        rho.swap(0, 1);
    }
    let c = rho[0] < rho[2];
    cond_neg_swap_cols(c, &mut b, 0, 2);
    cond_neg_swap_cols(c, &mut v, 0, 2);
    if c {
        rho.swap(0, 2);
    }
    let c = rho[1] < rho[2];
    cond_neg_swap_cols(c, &mut b, 1, 2);
    cond_neg_swap_cols(c, &mut v, 1, 2);

    // QR by three Givens rotations.
    let bm = b.0;
    let (ch1, sh1) = qr_givens(bm[0][0], bm[1][0]);
    let (a1, b1) = (1.0 - 2.0 * sh1 * sh1, 2.0 * ch1 * sh1);
    let mut r = [[0.0f64; 3]; 3];
    for j in 0..3 {
        r[0][j] = a1 * bm[0][j] + b1 * bm[1][j];
        r[1][j] = -b1 * bm[0][j] + a1 * bm[1][j];
        r[2][j] = bm[2][j];
    }
    let (ch2, sh2) = qr_givens(r[0][0], r[2][0]);
    let (a2, b2) = (1.0 - 2.0 * sh2 * sh2, 2.0 * ch2 * sh2);
    let mut r2 = [[0.0f64; 3]; 3];
    for j in 0..3 {
        r2[0][j] = a2 * r[0][j] + b2 * r[2][j];
        r2[1][j] = r[1][j];
        r2[2][j] = -b2 * r[0][j] + a2 * r[2][j];
    }
    let (ch3, sh3) = qr_givens(r2[1][1], r2[2][1]);
    let (a3, b3) = (1.0 - 2.0 * sh3 * sh3, 2.0 * ch3 * sh3);
    let s11 = r2[0][0];
    let s22 = a3 * r2[1][1] + b3 * r2[2][1];
    let s33 = -b3 * r2[1][2] + a3 * r2[2][2];
    let (sh12, sh22, sh32) = (sh1 * sh1, sh2 * sh2, sh3 * sh3);
    let u = M3([
        [
            (-1.0 + 2.0 * sh12) * (-1.0 + 2.0 * sh22),
            4.0 * ch2 * ch3 * (-1.0 + 2.0 * sh12) * sh2 * sh3 + 2.0 * ch1 * sh1 * (-1.0 + 2.0 * sh32),
            4.0 * ch1 * ch3 * sh1 * sh3 - 2.0 * ch2 * (-1.0 + 2.0 * sh12) * sh2 * (-1.0 + 2.0 * sh32),
        ],
        [
            2.0 * ch1 * sh1 * (1.0 - 2.0 * sh22),
            -8.0 * ch1 * ch2 * ch3 * sh1 * sh2 * sh3 + (-1.0 + 2.0 * sh12) * (-1.0 + 2.0 * sh32),
            -2.0 * ch3 * sh3 + 4.0 * sh1 * (ch3 * sh1 * sh3 + ch1 * ch2 * sh2 * (-1.0 + 2.0 * sh32)),
        ],
        [2.0 * ch2 * sh2, 2.0 * ch3 * (1.0 - 2.0 * sh22) * sh3, (-1.0 + 2.0 * sh22) * (-1.0 + 2.0 * sh32)],
    ]);
    Svd { u, sigma: V3([s11, s22, s33]), v }
}

#[inline(always)]
fn clamp_away(a: f64) -> f64 {
    if a >= 0.0 {
        a.max(GRAD_CLAMP)
    } else {
        a.min(-GRAD_CLAMP)
    }
}

/// Adjoint of [`svd3`]: given `dL/dU`, `dL/dσ`, `dL/dV`, returns `dL/dF`.
pub fn svd3_backward(s: &Svd, gu: M3<f64>, gsigma: V3<f64>, gv: M3<f64>) -> M3<f64> {
    let (u, v) = (s.u, s.v);
    let sig = s.sigma.0;
    let s2 = [sig[0] * sig[0], sig[1] * sig[1], sig[2] * sig[2]];
    let mut ff = [[0.0f64; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            if i != j {
                ff[i][j] = 1.0 / clamp_away(s2[j] - s2[i]);
            }
        }
    }
    let ut = u.t();
    let vt = v.t();
    let ku = ut.mul(gu) - gu.t().mul(u);
    let kv = vt.mul(gv) - gv.t().mul(v);
    let mut core = M3::diag(gsigma);
    for i in 0..3 {
        for j in 0..3 {
            if i != j {
                // (FF∘K_U) Σ + Σ (FF∘K_V)
                core.0[i][j] += ff[i][j] * ku.0[i][j] * sig[j] + sig[i] * ff[i][j] * kv.0[i][j];
            }
        }
    }
    u.mul(core).mul(vt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Pcg32;

    fn random_m(rng: &mut Pcg32, scale: f64) -> M3<f64> {
        let mut m = M3::identity();
        for r in 0..3 {
            for c in 0..3 {
                m.0[r][c] += scale * (rng.uniform_f64() * 2.0 - 1.0);
            }
        }
        m
    }

    fn max_abs(m: M3<f64>) -> f64 {
        m.to_array().iter().fold(0.0f64, |a, b| a.max(b.abs()))
    }

    #[test]
    fn reconstructs_and_is_orthonormal_including_degenerate_inputs() {
        let mut rng = Pcg32::new(3, 1);
        let mut cases: alloc::vec::Vec<M3<f64>> = (0..200).map(|_| random_m(&mut rng, 0.8)).collect();
        cases.push(M3::identity());
        cases.push(M3::zero());
        cases.push(M3::diag(V3([2.0, 2.0, 1e-9])));
        cases.push(M3::diag(V3([1.0, -1.0, 1.0]))); // inverted
        cases.push(M3::diag(V3([1e-20, 1e-20, 1e-20])));
        let mut rank1 = M3::zero();
        rank1.0[0] = [1.0, 2.0, 3.0];
        cases.push(rank1);
        for a in cases {
            let s = svd3(a);
            let rec = s.u.mul(M3::diag(s.sigma)).mul(s.v.t());
            assert!(max_abs(rec - a) < 1e-9 * (1.0 + max_abs(a)), "reconstruction {a:?}");
            assert!(max_abs(s.u.t().mul(s.u) - M3::identity()) < 1e-9);
            assert!(max_abs(s.v.t().mul(s.v) - M3::identity()) < 1e-9);
            assert!((s.u.det() - 1.0).abs() < 1e-9 && (s.v.det() - 1.0).abs() < 1e-9);
            assert!(s.sigma.0[0] >= s.sigma.0[1].abs() - 1e-12);
            assert!(s.sigma.0[1] >= s.sigma.0[2].abs() - 1e-12);
            assert!(s.sigma.is_finite());
        }
        // Inversion shows up as a negative last singular value.
        let s = svd3(M3::diag(V3([1.0, -0.5, 0.8])));
        assert!(s.sigma.0[2] < 0.0 && (s.sigma.0[2] + 0.5).abs() < 1e-12);
    }

    #[test]
    fn backward_matches_central_differences() {
        // L = <A, U> + <b, σ> + <C, V> for random A, b, C on matrices with distinct singular values.
        let mut rng = Pcg32::new(5, 2);
        for _ in 0..20 {
            let f = random_m(&mut rng, 0.5);
            let ga = random_m(&mut rng, 1.0);
            let gc = random_m(&mut rng, 1.0);
            let gb = V3([rng.uniform_f64(), rng.uniform_f64(), rng.uniform_f64()]);
            let loss = |f: M3<f64>| {
                let s = svd3(f);
                s.u.ddot(ga) + s.sigma.dot(gb) + s.v.ddot(gc)
            };
            let s = svd3(f);
            let sg = s.sigma.0;
            let gap = (sg[0] - sg[1]).abs().min((sg[1] - sg[2]).abs()).min((sg[0] + sg[1]).abs());
            if gap < 0.05 {
                continue;
            }
            let g = svd3_backward(&s, ga, gb, gc);
            let h = 1e-6;
            for r in 0..3 {
                for c in 0..3 {
                    let mut fp = f;
                    fp.0[r][c] += h;
                    let mut fm = f;
                    fm.0[r][c] -= h;
                    let fd = (loss(fp) - loss(fm)) / (2.0 * h);
                    assert!(
                        (fd - g.0[r][c]).abs() < 1e-6 * (1.0 + fd.abs()),
                        "{r}{c}: fd {fd} vs {}",
                        g.0[r][c]
                    );
                }
            }
        }
    }
}
