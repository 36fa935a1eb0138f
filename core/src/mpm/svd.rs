//! 3×3 singular value decomposition, in the structure of the original's (McAdams et al. 2011,
//! "Computing the singular value decomposition of 3×3 matrices with minimal branching and elementary
//! floating point operations"): Jacobi eigenanalysis of `FᵀF`, sorting, then a Givens QR of `F V`.
//! `U` and `V` are rotations (det +1); an inverted `F` shows up as a negative last singular value
//! ("signed SVD", what MPM wants). Generic over the scalar: the `f32` simulator decomposes in `f32`
//! (a deviation from the original's f64 SVD, for twice the SIMD lanes; see `constitutive`), `f64`
//! serves the gradient checks.
//!
//! Deviation, for speed on a CPU: the original's approximate Givens quaternions (designed for SIMD
//! lanes without branches) converge slowly when singular values are nearly equal — the common case
//! for dough near rest — so it runs 8 fixed sweeps. We use exact Jacobi rotations (quadratic
//! convergence whatever the spectrum) for a fixed 4 sweeps, branch-free and [`LANES`] matrices at a
//! time in SIMD lanes. The decomposition is the same to the scalar's precision.
//!
//! The adjoint is the standard one (Townsend 2016, as in the original's `compute_svd_grad`), with the
//! `1/(σⱼ² − σᵢ²)` factors clamped away from zero at `1e-6` so that repeated singular values stay
//! finite.

use super::real::{Real, M3, V3};

/// Pivot threshold of the QR Givens rotations (McAdams' ε).
const QR_EPS: f64 = 1e-6;
/// Off-diagonal entries of `FᵀF` below this are left alone by the Jacobi sweeps: their rotation would
/// move the diagonal by less than `a_pq²/|d|` (nothing next to `O(1)` entries), and squaring them
/// would underflow (`2r(|d| + r)` → 0 when `d = 0`). `f64`: 1e-150; `f32` (smallest normal 1.2e-38,
/// so squares stay normal above 1.1e-19): 1e-18.
#[inline(always)]
fn jacobi_tiny<T: Real>() -> T {
    T::from_f64(if core::mem::size_of::<T>() == 4 { 1e-18 } else { 1e-150 })
}
/// In `f32`, off-diagonal entries below this fraction of `trace(FᵀF) = ‖F‖²` are also left alone and
/// set to zero: they perturb the decomposition by far less than f32 round-off (6e-8), and carrying
/// them makes later sweeps square them into subnormals, which the CPU handles ~100× slower (measured:
/// the f32 SVD ran no faster than the f64 one until this). `f64` keeps every bit (0: off).
#[inline(always)]
fn jacobi_relative<T: Real>() -> T {
    T::from_f64(if core::mem::size_of::<T>() == 4 { 1e-10 } else { 0.0 })
}
/// Clamp of the `σⱼ² − σᵢ²` differences in the adjoint (the original's value).
const GRAD_CLAMP: f64 = 1e-6;

/// The decomposition `F = U diag(σ) Vᵀ`.
#[derive(Clone, Copy, Debug)]
pub struct Svd<T = f64> {
    /// Left rotation.
    pub u: M3<T>,
    /// Singular values, sorted by decreasing magnitude; the last may be negative.
    pub sigma: V3<T>,
    /// Right rotation.
    pub v: M3<T>,
}

/// Jacobi sweeps (each three exact rotations). Exact rotations converge quadratically: after four
/// sweeps the off-diagonal of `FᵀF` is below 1e-20 of its largest entry for random `F` with entries
/// of `I ± 0.8` (three leave 1e-5), so four is f64 round-off; the tests check reconstruction to 1e-9.
pub const SWEEPS: usize = 4;

/// Number of matrices decomposed together by [`svd3_lanes`] (two AVX-512 registers of f32, four of
/// f64: independent chains that keep the divider and square-root units busy; 16 f32 lanes, a single
/// chain, ran no faster than 16 f64 lanes).
pub const LANES: usize = 32;

/// `W` decompositions side by side, in structure-of-arrays form so that every operation is a
/// W-wide loop the compiler turns into SIMD instructions. Branch-free (selects), a fixed number of
/// sweeps: each lane gets exactly the bits the scalar [`svd3`] gives it.
pub fn svd3_lanes<T: Real, const W: usize>(a: &[M3<T>; W]) -> [Svd<T>; W] {
    // Same code compiled for wider registers when the CPU has them: IEEE add, mul, div and sqrt
    // give the same bits at any width, and nothing is fused, so results do not depend on the path.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above).
            return unsafe { svd3_lanes_avx512(a) };
        }
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { svd3_lanes_avx2(a) };
        }
    }
    svd3_lanes_impl(a)
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx512f")]
unsafe fn svd3_lanes_avx512<T: Real, const W: usize>(a: &[M3<T>; W]) -> [Svd<T>; W] {
    svd3_lanes_impl(a)
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
unsafe fn svd3_lanes_avx2<T: Real, const W: usize>(a: &[M3<T>; W]) -> [Svd<T>; W] {
    svd3_lanes_impl(a)
}

#[inline(always)]
fn svd3_lanes_impl<T: Real, const W: usize>(a: &[M3<T>; W]) -> [Svd<T>; W] {
    // The inputs in structure-of-arrays form, copied matrix by matrix: the lane loops then load
    // whole registers, where reading `a[l]` in them compiled to gathers (stride 36 B), which took
    // most of the decomposition's time.
    let mut aa = [[[T::ZERO; W]; 3]; 3];
    soa_in(a, &mut aa);
    let d = svd3_soa(&aa);
    let mut out = [Svd { u: M3::zero(), sigma: V3::zero(), v: M3::zero() }; W];
    soa_out(&d.u, &d.sigma, &d.v, &mut out);
    out
}

/// `W` decompositions in structure-of-arrays form: entry `[row][col][lane]`, singular values
/// `[i][lane]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct SvdSoa<T, const W: usize> {
    pub u: [[[T; W]; 3]; 3],
    pub sigma: [[T; W]; 3],
    pub v: [[[T; W]; 3]; 3],
}

/// The decomposition of [`svd3_lanes`] on inputs and outputs in structure-of-arrays form
/// (`aa[i][j][l]` is entry `(i, j)` of matrix `l`); callers compile it into their SIMD code.
#[inline(always)]
pub(crate) fn svd3_soa<T: Real, const W: usize>(aa: &[[[T; W]; 3]; 3]) -> SvdSoa<T, W> {
    type L<T, const W: usize> = [T; W];
    #[inline(always)]
    fn map<T: Real, const W: usize>(f: impl Fn(usize) -> T) -> L<T, W> {
        // A plain loop, not `core::array::from_fn`: whether the latter's `try_from_fn` got inlined
        // into the AVX-512 copy depended on unrelated code elsewhere in the crate (when not, every
        // lane ran through a call in baseline SSE: the material pass took 2.1 ms, not 1.0).
        let mut r = [T::ZERO; W];
        for (l, e) in r.iter_mut().enumerate() {
            *e = f(l);
        }
        r
    }
    let (zero, one) = (T::ZERO, T::ONE);
    let two = T::from_f64(2.0);
    let (four, eight) = (T::from_f64(4.0), T::from_f64(8.0));
    let tiny = jacobi_tiny::<T>();
    // s[i][j] = (AᵀA)ᵢⱼ, v = I.
    let mut s: [[L<T, W>; 3]; 3] = [[[zero; W]; 3]; 3];
    // The upper triangle and diagonal (the rotations read no more).
    for i in 0..3 {
        for j in i..3 {
            s[i][j] =
                map(|l| aa[0][i][l] * aa[0][j][l] + aa[1][i][l] * aa[1][j][l] + aa[2][i][l] * aa[2][j][l]);
        }
    }
    let mut v: [[L<T, W>; 3]; 3] = [[[zero; W]; 3]; 3];
    for i in 0..3 {
        v[i][i] = [one; W];
    }
    let rel = jacobi_relative::<T>();
    let flush = rel > zero;
    let thr: L<T, W> = map(|l| {
        let t = rel * (s[0][0][l] + s[1][1][l] + s[2][2][l]);
        if t > tiny {
            t
        } else {
            tiny
        }
    });
    // Each rotation with constant indices (a const-generic function, not a loop over the pairs):
    // indexed by loop variables, `s` and `v` lived on the stack, and the decomposition ran twice
    // the instructions it needs. Same operations, same order.
    #[inline(always)]
    fn rotate<T: Real, const W: usize, const P: usize, const Q: usize>(
        s: &mut [[[T; W]; 3]; 3],
        v: &mut [[[T; W]; 3]; 3],
        thr: &[T; W],
        flush: bool,
    ) {
        let (zero, one) = (T::ZERO, T::ONE);
        let (two, half) = (T::from_f64(2.0), T::from_f64(0.5));
        let (p, q) = (P, Q);
        let r = 3 - p - q;
        // `s` is symmetric bit for bit (each pair of entries is computed and written together),
        // so only its upper triangle and diagonal are read and written: entries (r, p) and (r, q)
        // as (row, column) with row < column.
        let rp = if r < p { (r, p) } else { (p, r) };
        let rq = if r < q { (r, q) } else { (q, r) };
        // The rotation zeroing a_pq, with r = sqrt(d² + (2a_pq)²), d = a_qq − a_pp: the tangent
        // t = sgn·|2a_pq|/(|d| + r) is the smaller root of t² + 2θt − 1 = 0 (θ = d/(2a_pq)); since
        // (|d| + r)² + (2a_pq)² = 2r(|d| + r), cos = (|d| + r)·g and sin = sgn·|2a_pq|·g with
        // g = 1/sqrt(2r(|d| + r)), and the eigenvalue shift t·a_pq = sgn(d)(r − |d|)/2: two square
        // roots and one division per rotation. A negligible a_pq gives the identity (selected).
        // Two lane loops: the factors first (per lane a long chain through two square roots and a
        // division; with nothing else in the loop the CPU overlaps several lanes' chains), then
        // their application. One loop for both ran the chains one after the other; the split took
        // the material pass 0.467 → 0.419 ms per substep (Zen 3, 1 thread). The factors are written whole
        // with `select_unpredictable`: `c = [1; W]` then `c[l] = if small { 1 } else { … }`, or a
        // plain `if` into an array, compiled to masked stores (`vmaskmovps`, slow on AMD), 45 per
        // group. Same operations in the same order per lane.
        let (mut cs, mut sns, mut shifts) = ([zero; W], [zero; W], [zero; W]);
        for l in 0..W {
            let apq = s[p][q][l];
            let d = s[q][q][l] - s[p][p][l];
            let a2 = two * apq;
            let rr = (d * d + a2 * a2).sqrt();
            let den = d.abs() + rr;
            let g = one / (two * rr * den).sqrt();
            let sgn = if (d >= zero) == (apq >= zero) { one } else { -one };
            let small = apq.abs() < thr[l];
            let h = half * (rr - d.abs());
            let sh = if d >= zero { h } else { -h };
            cs[l] = core::hint::select_unpredictable(small, one, den * g);
            sns[l] = core::hint::select_unpredictable(small, zero, sgn * a2.abs() * g);
            shifts[l] = core::hint::select_unpredictable(small, zero, sh);
        }
        for l in 0..W {
            let (c, sn, shift) = (cs[l], sns[l], shifts[l]);
            let (arp, arq) = (s[rp.0][rp.1][l], s[rq.0][rq.1][l]);
            s[p][p][l] -= shift;
            s[q][q][l] += shift;
            s[p][q][l] = zero;
            let mut nrp = c * arp - sn * arq;
            let mut nrq = sn * arp + c * arq;
            if flush {
                nrp = if nrp.abs() < thr[l] { zero } else { nrp };
                nrq = if nrq.abs() < thr[l] { zero } else { nrq };
            }
            s[rp.0][rp.1][l] = nrp;
            s[rq.0][rq.1][l] = nrq;
            for row in v.iter_mut() {
                let (vp, vq) = (row[p][l], row[q][l]);
                row[p][l] = c * vp - sn * vq;
                row[q][l] = sn * vp + c * vq;
            }
        }
    }
    // Once every lane's off-diagonal is below its threshold, the remaining rotations are all the
    // identity (selected above: c = 1, sn = 0, no shift), which leave `v` bit for bit as it is
    // (`v` holds no −0: rotations with c > 0 do not make one from +0) and the diagonal of `s`
    // too (never −0), and nothing reads the off-diagonal after the sweeps: so stopping changes no
    // bits. Checked before every rotation, not only every sweep: in the Folding bench 81 % of the
    // groups enter a third sweep, which this can cut short.
    #[inline(always)]
    fn converged<T: Real, const W: usize>(s: &[[[T; W]; 3]; 3], thr: &[T; W]) -> bool {
        let mut done = true;
        for l in 0..W {
            let t = thr[l];
            done &= (s[0][1][l].abs() < t) & (s[1][2][l].abs() < t) & (s[0][2][l].abs() < t);
        }
        done
    }
    for _ in 0..SWEEPS {
        if converged(&s, &thr) {
            break;
        }
        rotate::<T, W, 0, 1>(&mut s, &mut v, &thr, flush);
        if converged(&s, &thr) {
            break;
        }
        rotate::<T, W, 1, 2>(&mut s, &mut v, &thr, flush);
        if converged(&s, &thr) {
            break;
        }
        rotate::<T, W, 0, 2>(&mut s, &mut v, &thr, flush);
    }
    // B = A V.
    let mut b: [[L<T, W>; 3]; 3] = [[[zero; W]; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            b[i][j] = map(|l| aa[i][0][l] * v[0][j][l] + aa[i][1][l] * v[1][j][l] + aa[i][2][l] * v[2][j][l]);
        }
    }
    // Sort columns by decreasing norm, negating the moved column to keep det V = +1.
    #[inline(always)]
    fn norm2<T: Real, const W: usize>(b: &[[L<T, W>; 3]; 3], j: usize) -> L<T, W> {
        map(|l| b[0][j][l] * b[0][j][l] + b[1][j][l] * b[1][j][l] + b[2][j][l] * b[2][j][l])
    }
    let rho = [norm2(&b, 0), norm2(&b, 1), norm2(&b, 2)];
    // Each compare-and-swap with constant columns (as `rotate`) and `select_unpredictable`, which
    // keeps both loads: a plain `if` on two loaded values became a load from the selected address,
    // scalar per lane with the columns as loop variables and vector gathers with constant ones
    // (31 % of the material kernel's samples on Zen 4, which runs gathers microcoded). Same selects.
    // Out of place, into fresh arrays: in place, `row[I] = if c { y } else { row[I] }` compiled to
    // masked stores (`vmaskmovps`, slow on AMD), 24 per group.
    #[inline(always)]
    fn swap_cols<T: Real, const W: usize, const I: usize, const J: usize>(
        m: &[[L<T, W>; 3]; 3],
        ri: &L<T, W>,
        rj: &L<T, W>,
    ) -> [[L<T, W>; 3]; 3] {
        let mut o = *m;
        for (orow, row) in o.iter_mut().zip(m) {
            for l in 0..W {
                let c = ri[l] < rj[l];
                let (x, y) = (row[I][l], row[J][l]);
                orow[I][l] = core::hint::select_unpredictable(c, y, x);
                orow[J][l] = core::hint::select_unpredictable(c, -x, y);
            }
        }
        o
    }
    type Sorted<T, const W: usize> = ([[L<T, W>; 3]; 3], [[L<T, W>; 3]; 3], [L<T, W>; 3]);
    #[inline(always)]
    fn sort_pair<T: Real, const W: usize, const I: usize, const J: usize>(
        (b, v, rho): &Sorted<T, W>,
    ) -> Sorted<T, W> {
        let (ri, rj) = (rho[I], rho[J]);
        let mut r = *rho;
        for l in 0..W {
            let c = ri[l] < rj[l];
            r[I][l] = if c { rj[l] } else { ri[l] };
            r[J][l] = if c { ri[l] } else { rj[l] };
        }
        (swap_cols::<T, W, I, J>(b, &ri, &rj), swap_cols::<T, W, I, J>(v, &ri, &rj), r)
    }
    let sorted = sort_pair::<T, W, 0, 1>(&(b, v, rho));
    let sorted = sort_pair::<T, W, 0, 2>(&sorted);
    let (b, v, _) = sort_pair::<T, W, 1, 2>(&sorted);
    // QR of B by three Givens rotations (McAdams' listing).
    // A nested function, not a closure: a closure the compiler declines to inline runs without
    // the caller's AVX-512 (it did: 10 % of the decomposition in SSE).
    #[inline(always)]
    fn qr_givens<T: Real, const W: usize>(a1: L<T, W>, a2: L<T, W>) -> (L<T, W>, L<T, W>) {
        let (zero, one) = (T::ZERO, T::ONE);
        let qr_eps = T::from_f64(QR_EPS);
        let mut ch = [zero; W];
        let mut sh = [zero; W];
        for l in 0..W {
            let rho2 = a1[l] * a1[l] + a2[l] * a2[l];
            let rho = rho2.sqrt();
            let big = rho > qr_eps;
            let s0 = if big { a2[l] } else { zero };
            let c0 = a1[l].abs() + if big { rho } else { qr_eps };
            let neg = a1[l] < zero;
            let (c1, s1) = if neg { (s0, c0) } else { (c0, s0) };
            let w = one / (c1 * c1 + s1 * s1).sqrt();
            ch[l] = c1 * w;
            sh[l] = s1 * w;
        }
        (ch, sh)
    }
    let (ch1, sh1) = qr_givens(b[0][0], b[1][0]);
    let a1: L<T, W> = map(|l| one - two * sh1[l] * sh1[l]);
    let b1: L<T, W> = map(|l| two * ch1[l] * sh1[l]);
    let mut r: [[L<T, W>; 3]; 3] = [[[zero; W]; 3]; 3];
    for j in 0..3 {
        r[0][j] = map(|l| a1[l] * b[0][j][l] + b1[l] * b[1][j][l]);
        r[1][j] = map(|l| -b1[l] * b[0][j][l] + a1[l] * b[1][j][l]);
        r[2][j] = b[2][j];
    }
    let (ch2, sh2) = qr_givens(r[0][0], r[2][0]);
    let a2: L<T, W> = map(|l| one - two * sh2[l] * sh2[l]);
    let b2: L<T, W> = map(|l| two * ch2[l] * sh2[l]);
    let mut r2: [[L<T, W>; 3]; 3] = [[[zero; W]; 3]; 3];
    for j in 0..3 {
        r2[0][j] = map(|l| a2[l] * r[0][j][l] + b2[l] * r[2][j][l]);
        r2[1][j] = r[1][j];
        r2[2][j] = map(|l| -b2[l] * r[0][j][l] + a2[l] * r[2][j][l]);
    }
    let (ch3, sh3) = qr_givens(r2[1][1], r2[2][1]);
    let m1 = -one;
    // Plain loops again (see `map`): a `from_fn` here was inlined or not depending on unrelated
    // code (cell-group G2P moved the material pass 0.84 → 0.98 ms through it).
    let mut uu: [[L<T, W>; 3]; 3] = [[[zero; W]; 3]; 3];
    let mut ss: [L<T, W>; 3] = [[zero; W]; 3];
    for l in 0..W {
        let (ch1, sh1, ch2, sh2, ch3, sh3) = (ch1[l], sh1[l], ch2[l], sh2[l], ch3[l], sh3[l]);
        let (a3, b3) = (one - two * sh3 * sh3, two * ch3 * sh3);
        let s11 = r2[0][0][l];
        let s22 = a3 * r2[1][1][l] + b3 * r2[2][1][l];
        let s33 = -b3 * r2[1][2][l] + a3 * r2[2][2][l];
        let (sh12, sh22, sh32) = (sh1 * sh1, sh2 * sh2, sh3 * sh3);
        let u = M3([
            [
                (m1 + two * sh12) * (m1 + two * sh22),
                four * ch2 * ch3 * (m1 + two * sh12) * sh2 * sh3 + two * ch1 * sh1 * (m1 + two * sh32),
                four * ch1 * ch3 * sh1 * sh3 - two * ch2 * (m1 + two * sh12) * sh2 * (m1 + two * sh32),
            ],
            [
                two * ch1 * sh1 * (one - two * sh22),
                -eight * ch1 * ch2 * ch3 * sh1 * sh2 * sh3 + (m1 + two * sh12) * (m1 + two * sh32),
                -two * ch3 * sh3 + four * sh1 * (ch3 * sh1 * sh3 + ch1 * ch2 * sh2 * (m1 + two * sh32)),
            ],
            [two * ch2 * sh2, two * ch3 * (one - two * sh22) * sh3, (m1 + two * sh22) * (m1 + two * sh32)],
        ]);
        for i in 0..3 {
            for j in 0..3 {
                uu[i][j][l] = u.0[i][j];
            }
        }
        (ss[0][l], ss[1][l], ss[2][l]) = (s11, s22, s33);
    }
    SvdSoa { u: uu, sigma: ss, v }
}

/// Matrices to structure-of-arrays form (`out[i][j][l] = a[l][i][j]`). Not inlined, so that it
/// compiles without the caller's AVX features: in the caller, the compiler made these copies
/// gathers (stride 36 B), which cost more than the arithmetic.
#[inline(never)]
fn soa_in<T: Real, const W: usize>(a: &[M3<T>; W], out: &mut [[[T; W]; 3]; 3]) {
    for (l, m) in a.iter().enumerate() {
        for i in 0..3 {
            for j in 0..3 {
                out[i][j][l] = m.0[i][j];
            }
        }
    }
}

/// Row-major matrices `src` (at most `W`) to structure-of-arrays form, lanes past `src.len()` set
/// to `pad` (not inlined, see [`soa_in`]). A full group of 32 four-byte matrices goes through
/// AVX-512 permutes, or AVX2 shuffles, where the CPU has them (the scalar copy was 6 % of the
/// simulator's time).
#[inline(never)]
pub(crate) fn rows_to_soa<T: Real, const W: usize>(src: &[[T; 9]], pad: [T; 9], out: &mut [[[T; W]; 3]; 3]) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if core::mem::size_of::<T>() == 4 && W == 32 && src.len() == W && std::is_x86_feature_detected!("avx512f")
    {
        // SAFETY: AVX-512F is present; `src` holds 32 × 9 and `out` 9 × 32 four-byte words, and
        // the permutes move bits without reading them as numbers.
        unsafe { transpose512::rows_to_soa32(src.as_ptr().cast(), (out as *mut [[[T; W]; 3]; 3]).cast()) };
        return;
    }
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if core::mem::size_of::<T>() == 4 && W == 32 && src.len() == W && std::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present; as above.
        unsafe { transpose256::rows_to_soa32(src.as_ptr().cast(), (out as *mut [[[T; W]; 3]; 3]).cast()) };
        return;
    }
    for l in 0..W {
        let m = src.get(l).unwrap_or(&pad);
        for i in 0..3 {
            for j in 0..3 {
                out[i][j][l] = m[3 * i + j];
            }
        }
    }
}

/// The first `out.len()` lanes of structure-of-arrays matrices back to matrices: [`soa_to_rows`]
/// on the same words.
pub(crate) fn soa_to_m3<T: Real, const W: usize>(src: &[[[T; W]; 3]; 3], out: &mut [M3<T>]) {
    // SAFETY: `M3<T>` is `repr(transparent)` over `[[T; 3]; 3]`, which has the layout of `[T; 9]`.
    let rows = unsafe { core::slice::from_raw_parts_mut(out.as_mut_ptr().cast::<[T; 9]>(), out.len()) };
    soa_to_rows(src, rows);
}

/// The first `out.len()` lanes of structure-of-arrays matrices back to row-major arrays (not
/// inlined, see [`soa_in`]; AVX-512 for a full group of 32, as [`rows_to_soa`]).
#[inline(never)]
pub(crate) fn soa_to_rows<T: Real, const W: usize>(src: &[[[T; W]; 3]; 3], out: &mut [[T; 9]]) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if core::mem::size_of::<T>() == 4 && W == 32 && out.len() == W && std::is_x86_feature_detected!("avx512f")
    {
        // SAFETY: as in `rows_to_soa`.
        unsafe {
            transpose512::soa_to_rows32((src as *const [[[T; W]; 3]; 3]).cast(), out.as_mut_ptr().cast())
        };
        return;
    }
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if core::mem::size_of::<T>() == 4 && W == 32 && out.len() == W && std::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present; as above.
        unsafe {
            transpose256::soa_to_rows32((src as *const [[[T; W]; 3]; 3]).cast(), out.as_mut_ptr().cast())
        };
        return;
    }
    for (l, o) in out.iter_mut().enumerate() {
        for i in 0..3 {
            for j in 0..3 {
                o[3 * i + j] = src[i][j][l];
            }
        }
    }
}

/// 32 row-major 3×3 matrices of four-byte words to and from structure-of-arrays form (9 rows of 32
/// lanes) with AVX-512 two-source permutes: per 16 matrices, each of the 9 output registers takes
/// its lanes from the 9 input registers in 5 pairs (5 permutes, 4 masked blends) instead of 144
/// scalar loads and stores. The words are moved, never computed on.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod transpose512 {
    use core::arch::x86_64::*;

    /// Rows → SoA: output row `k`, lane `l` is input word `9l + k` of the half; its register is
    /// `(9l + k) / 16`, so pair `(9l + k) / 32`, and the permute index its low 5 bits.
    const fn fwd() -> ([[i32; 16]; 9], [[u16; 5]; 9]) {
        let mut idx = [[0i32; 16]; 9];
        let mut mask = [[0u16; 5]; 9];
        let mut k = 0;
        while k < 9 {
            let mut l = 0;
            while l < 16 {
                let w = 9 * l + k;
                idx[k][l] = (w % 32) as i32;
                mask[k][w / 32] |= 1 << l;
                l += 1;
            }
            k += 1;
        }
        (idx, mask)
    }
    /// SoA → rows: output register `j`, lane `i` is word `w = 16j + i`, that is row `w % 9`, lane
    /// `w / 9`; rows pair up as (0, 1), (2, 3), …, (8).
    const fn inv() -> ([[i32; 16]; 9], [[u16; 5]; 9]) {
        let mut idx = [[0i32; 16]; 9];
        let mut mask = [[0u16; 5]; 9];
        let mut j = 0;
        while j < 9 {
            let mut i = 0;
            while i < 16 {
                let w = 16 * j + i;
                let (k, l) = (w % 9, w / 9);
                idx[j][i] = (((k % 2) << 4) | l) as i32;
                mask[j][k / 2] |= 1 << i;
                i += 1;
            }
            j += 1;
        }
        (idx, mask)
    }
    const FWD: ([[i32; 16]; 9], [[u16; 5]; 9]) = fwd();
    const INV: ([[i32; 16]; 9], [[u16; 5]; 9]) = inv();

    /// Pick each lane of the output from five register pairs.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn combine(r: &[__m512; 9], idx: &[i32; 16], mask: &[u16; 5]) -> __m512 {
        // SAFETY: `idx` holds 16 words.
        let ix = unsafe { _mm512_loadu_si512(idx.as_ptr().cast()) };
        let mut o = _mm512_permutex2var_ps(r[0], ix, r[1]);
        o = _mm512_mask_blend_ps(mask[1], o, _mm512_permutex2var_ps(r[2], ix, r[3]));
        o = _mm512_mask_blend_ps(mask[2], o, _mm512_permutex2var_ps(r[4], ix, r[5]));
        o = _mm512_mask_blend_ps(mask[3], o, _mm512_permutex2var_ps(r[6], ix, r[7]));
        _mm512_mask_blend_ps(mask[4], o, _mm512_permutex2var_ps(r[8], ix, r[8]))
    }

    /// `src`: 32 × 9 words (row-major matrices); `out`: 9 rows of 32 lanes.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn rows_to_soa32(src: *const f32, out: *mut f32) {
        for h in 0..2 {
            // SAFETY: the caller gives 288 words at `src` and at `out`.
            unsafe {
                let mut r = [_mm512_setzero_ps(); 9];
                for (j, r) in r.iter_mut().enumerate() {
                    *r = _mm512_loadu_ps(src.add(144 * h + 16 * j));
                }
                for k in 0..9 {
                    _mm512_storeu_ps(out.add(32 * k + 16 * h), combine(&r, &FWD.0[k], &FWD.1[k]));
                }
            }
        }
    }

    /// `src`: 9 rows of 32 lanes; `out`: 32 × 9 words (row-major matrices).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn soa_to_rows32(src: *const f32, out: *mut f32) {
        for h in 0..2 {
            // SAFETY: as above.
            unsafe {
                let mut r = [_mm512_setzero_ps(); 9];
                for (k, r) in r.iter_mut().enumerate() {
                    *r = _mm512_loadu_ps(src.add(32 * k + 16 * h));
                }
                for j in 0..9 {
                    _mm512_storeu_ps(out.add(144 * h + 16 * j), combine(&r, &INV.0[j], &INV.1[j]));
                }
            }
        }
    }
}

/// [`transpose512`] for CPUs with AVX2 but not AVX-512, 8 matrices at a time: their first eight
/// words go through an 8 × 8 transpose (unpacks, shuffles, 128-bit swaps), the ninth through a
/// gather (or, back, single stores). Moves only. (The scalar copy had been 6 % of the simulator's
/// time on Zen 3.)
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod transpose256 {
    use core::arch::x86_64::*;

    /// 8 × 8 transpose: lane `l` of output `k` is lane `k` of input `l`.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn t8(r: [__m256; 8]) -> [__m256; 8] {
        let t = [
            _mm256_unpacklo_ps(r[0], r[1]),
            _mm256_unpackhi_ps(r[0], r[1]),
            _mm256_unpacklo_ps(r[2], r[3]),
            _mm256_unpackhi_ps(r[2], r[3]),
            _mm256_unpacklo_ps(r[4], r[5]),
            _mm256_unpackhi_ps(r[4], r[5]),
            _mm256_unpacklo_ps(r[6], r[7]),
            _mm256_unpackhi_ps(r[6], r[7]),
        ];
        let u = [
            _mm256_shuffle_ps::<0x44>(t[0], t[2]),
            _mm256_shuffle_ps::<0xee>(t[0], t[2]),
            _mm256_shuffle_ps::<0x44>(t[1], t[3]),
            _mm256_shuffle_ps::<0xee>(t[1], t[3]),
            _mm256_shuffle_ps::<0x44>(t[4], t[6]),
            _mm256_shuffle_ps::<0xee>(t[4], t[6]),
            _mm256_shuffle_ps::<0x44>(t[5], t[7]),
            _mm256_shuffle_ps::<0xee>(t[5], t[7]),
        ];
        [
            _mm256_permute2f128_ps::<0x20>(u[0], u[4]),
            _mm256_permute2f128_ps::<0x20>(u[1], u[5]),
            _mm256_permute2f128_ps::<0x20>(u[2], u[6]),
            _mm256_permute2f128_ps::<0x20>(u[3], u[7]),
            _mm256_permute2f128_ps::<0x31>(u[0], u[4]),
            _mm256_permute2f128_ps::<0x31>(u[1], u[5]),
            _mm256_permute2f128_ps::<0x31>(u[2], u[6]),
            _mm256_permute2f128_ps::<0x31>(u[3], u[7]),
        ]
    }

    /// `src`: 32 × 9 words (row-major matrices); `out`: 9 rows of 32 lanes.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn rows_to_soa32(src: *const f32, out: *mut f32) {
        let ninth = _mm256_setr_epi32(8, 17, 26, 35, 44, 53, 62, 71);
        for g in 0..4 {
            // SAFETY: the caller gives 288 words at `src` and at `out`; matrix 8g + l's words are
            // 72g + 9l + (0..9).
            unsafe {
                let m = src.add(72 * g);
                let t = t8(core::array::from_fn(|l| _mm256_loadu_ps(m.add(9 * l))));
                for (k, t) in t.iter().enumerate() {
                    _mm256_storeu_ps(out.add(32 * k + 8 * g), *t);
                }
                _mm256_storeu_ps(out.add(32 * 8 + 8 * g), _mm256_i32gather_ps::<4>(m, ninth));
            }
        }
    }

    /// `src`: 9 rows of 32 lanes; `out`: 32 × 9 words (row-major matrices).
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn soa_to_rows32(src: *const f32, out: *mut f32) {
        for g in 0..4 {
            // SAFETY: as above.
            unsafe {
                let m = out.add(72 * g);
                let t = t8(core::array::from_fn(|k| _mm256_loadu_ps(src.add(32 * k + 8 * g))));
                for (l, t) in t.iter().enumerate() {
                    _mm256_storeu_ps(m.add(9 * l), *t);
                }
                let mut ninth = [0.0f32; 8];
                _mm256_storeu_ps(ninth.as_mut_ptr(), _mm256_loadu_ps(src.add(32 * 8 + 8 * g)));
                for (l, w) in ninth.iter().enumerate() {
                    *m.add(9 * l + 8) = *w;
                }
            }
        }
    }
}

/// The decompositions back from structure-of-arrays form (not inlined, see [`soa_in`]).
#[inline(never)]
fn soa_out<T: Real, const W: usize>(
    u: &[[[T; W]; 3]; 3],
    sigma: &[[T; W]; 3],
    v: &[[[T; W]; 3]; 3],
    out: &mut [Svd<T>; W],
) {
    for (l, o) in out.iter_mut().enumerate() {
        for i in 0..3 {
            for j in 0..3 {
                o.u.0[i][j] = u[i][j][l];
                o.v.0[i][j] = v[i][j][l];
            }
            o.sigma.0[i] = sigma[i][l];
        }
    }
}

/// Decompose `a`: one lane of [`svd3_lanes`], so scalar and batched paths agree bitwise.
pub fn svd3<T: Real>(a: M3<T>) -> Svd<T> {
    svd3_lanes::<T, 1>(&[a])[0]
}

/// `a` moved away from zero to at least the adjoint's clamp, keeping its sign (`+` for zero).
#[inline(always)]
pub(crate) fn clamp_away<T: Real>(a: T) -> T {
    let c = T::from_f64(GRAD_CLAMP);
    if a >= T::ZERO {
        a.max(c)
    } else {
        a.min(-c)
    }
}

/// Adjoint of [`svd3`]: given `dL/dU`, `dL/dσ`, `dL/dV`, returns `dL/dF`.
pub fn svd3_backward<T: Real>(s: &Svd<T>, gu: M3<T>, gsigma: V3<T>, gv: M3<T>) -> M3<T> {
    let (u, v) = (s.u, s.v);
    let sig = s.sigma.0;
    let s2 = [sig[0] * sig[0], sig[1] * sig[1], sig[2] * sig[2]];
    let mut ff = [[T::ZERO; 3]; 3];
    for (i, j) in [(0usize, 1usize), (0, 2), (1, 2)] {
        // ff[j][i] = 1/clamp(s2[i] − s2[j]) = −ff[i][j] exactly (IEEE negation), except for equal
        // values, where both differences are +0 and clamp to +1e-6: three divisions, not six.
        let d = s2[j] - s2[i];
        ff[i][j] = T::ONE / clamp_away(d);
        ff[j][i] = if d == T::ZERO { ff[i][j] } else { -ff[i][j] };
    }
    let ut = u.t();
    let vt = v.t();
    // guᵀu = (uᵀgu)ᵀ bit for bit (the same products summed in the same order): one product each.
    let au = ut.mul(gu);
    let av = vt.mul(gv);
    let ku = au - au.t();
    let kv = av - av.t();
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

    /// The transpositions (AVX-512 or AVX2 for full groups of 32 f32 matrices where the CPU has it, scalar
    /// otherwise) move every word, NaN payloads included, to where the definition puts it, for
    /// full and partial groups.
    #[test]
    fn soa_transpositions_move_every_word() {
        let mut rng = Pcg32::new(77, 3);
        for w in [32usize, 31, 17, 16, 1] {
            let src: Vec<[f32; 9]> =
                (0..w).map(|_| core::array::from_fn(|_| f32::from_bits(rng.next_u32()))).collect();
            let pad: [f32; 9] = core::array::from_fn(|k| k as f32 + 0.5);
            let mut soa = [[[0f32; 32]; 3]; 3];
            rows_to_soa::<f32, 32>(&src, pad, &mut soa);
            for l in 0..32 {
                let m = src.get(l).unwrap_or(&pad);
                for k in 0..9 {
                    assert_eq!(soa[k / 3][k % 3][l].to_bits(), m[k].to_bits(), "w {w} lane {l} entry {k}");
                }
            }
            let mut rows = alloc::vec![[0f32; 9]; w];
            soa_to_rows::<f32, 32>(&soa, &mut rows);
            let mut m3 = alloc::vec![M3([[0f32; 3]; 3]); w];
            soa_to_m3::<f32, 32>(&soa, &mut m3);
            for l in 0..w {
                for k in 0..9 {
                    assert_eq!(rows[l][k].to_bits(), src[l][k].to_bits());
                    assert_eq!(m3[l].0[k / 3][k % 3].to_bits(), src[l][k].to_bits());
                }
            }
            // The AVX2 transpositions directly (the dispatch above takes AVX-512 where it runs).
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            if w == 32 && std::is_x86_feature_detected!("avx2") {
                let mut soa2 = [[[f32::NAN; 32]; 3]; 3];
                let mut rows2 = alloc::vec![[f32::NAN; 9]; 32];
                // SAFETY: AVX2 is present; 288 words at each pointer.
                unsafe {
                    transpose256::rows_to_soa32(
                        src.as_ptr().cast(),
                        (&mut soa2 as *mut [[[f32; 32]; 3]; 3]).cast(),
                    );
                    transpose256::soa_to_rows32(
                        (&soa2 as *const [[[f32; 32]; 3]; 3]).cast(),
                        rows2.as_mut_ptr().cast(),
                    );
                }
                let bits = |a: &[[[f32; 32]; 3]; 3]| {
                    a.as_flattened().as_flattened().iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                };
                assert_eq!(bits(&soa2), bits(&soa), "AVX2 rows to lanes");
                for l in 0..32 {
                    assert_eq!(
                        rows2[l].map(f32::to_bits),
                        src[l].map(f32::to_bits),
                        "AVX2 lanes to rows, matrix {l}"
                    );
                }
            }
        }
    }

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
    fn near_rest_and_nearly_repeated_inputs_reconstruct_and_lanes_match_scalar_bits() {
        // Dough near rest: F = R(I + ε) with tiny ε, where singular values nearly coincide and the
        // Jacobi rotations are large; plus exactly repeated and inverted cases, 16 lanes at a time.
        let mut rng = Pcg32::new(9, 4);
        let mut cases: alloc::vec::Vec<M3<f64>> = alloc::vec::Vec::new();
        for k in 0..320 {
            let scale = [1e-2, 1e-4, 1e-7, 1e-12][k % 4];
            let mut m = random_m(&mut rng, scale);
            if k % 5 == 0 {
                m.0[2] = [-m.0[2][0], -m.0[2][1], -m.0[2][2]]; // inverted
            }
            if k % 7 == 0 {
                m = M3::diag(V3([1.0 + scale, 1.0 + scale, 1.0])); // exactly repeated pair
            }
            cases.push(m);
        }
        // Found by the plastic-dent test: equal diagonal and a 1e-11 off-diagonal whose rotations
        // leave a_02 ≈ 1e-170, whose square underflows.
        cases[0] = M3::from_array([
            1.0,
            0.0,
            0.0,
            2.384185791015625e-11,
            0.9999896910190582,
            -4.76837158203125e-11,
            0.0,
            0.0,
            1.0,
        ]);
        cases[1] = M3::from_array([1.0, 1e-160, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        for group in cases.chunks_exact(LANES) {
            let lanes: [M3<f64>; LANES] = core::array::from_fn(|l| group[l]);
            let out = svd3_lanes(&lanes);
            for (a, s) in group.iter().zip(out.iter()) {
                let one = svd3(*a);
                assert_eq!(one.sigma.0.map(f64::to_bits), s.sigma.0.map(f64::to_bits));
                assert_eq!(one.u.to_array().map(f64::to_bits), s.u.to_array().map(f64::to_bits));
                assert_eq!(one.v.to_array().map(f64::to_bits), s.v.to_array().map(f64::to_bits));
                let rec = s.u.mul(M3::diag(s.sigma)).mul(s.v.t());
                assert!(max_abs(rec - *a) < 1e-13, "reconstruction {a:?}: {}", max_abs(rec - *a));
                assert!(max_abs(s.u.t().mul(s.u) - M3::identity()) < 1e-13);
                assert!(max_abs(s.v.t().mul(s.v) - M3::identity()) < 1e-13);
                assert!(s.sigma.0[0] >= s.sigma.0[1].abs() - 1e-14);
                assert!(s.sigma.0[1] >= s.sigma.0[2].abs() - 1e-14);
                assert_eq!(s.sigma.0[2] < 0.0, a.det() < 0.0, "inversion shows in the last value");
            }
        }
    }

    /// Largest |entry| of `U diag(σ) Vᵀ − F`, of `UᵀU − I` and of `VᵀV − I`, in f64.
    fn errors_f32(a: M3<f32>, s: &Svd<f32>) -> (f64, f64, f64) {
        let (u, v, sg) = (s.u.cast::<f64>(), s.v.cast::<f64>(), s.sigma.0.map(f64::from));
        let rec = u.mul(M3::diag(V3(sg))).mul(v.t()) - a.cast::<f64>();
        (max_abs(rec), max_abs(u.t().mul(u) - M3::identity()), max_abs(v.t().mul(v) - M3::identity()))
    }

    /// The f32 decomposition the simulator runs. Bound: ~40 rotations and products, each exact to
    /// half an ulp (6e-8) relative to the O(‖F‖) entries it touches, give a worst case of a few
    /// 1e-6·(1 + ‖F‖); we require 4e-6 (the worst of these cases measures 5.6e-7), for random, near-rest, repeated,
    /// rank-deficient, tiny and inverted inputs, all finite, lanes bit-equal to the scalar path.
    #[test]
    fn f32_reconstructs_within_bound_including_degenerate_inputs_and_lanes_match_scalar_bits() {
        let mut rng = Pcg32::new(21, 3);
        let mut cases: alloc::vec::Vec<M3<f32>> = alloc::vec::Vec::new();
        for k in 0..400 {
            let scale = [0.8, 1e-2, 1e-4, 1e-7][k % 4];
            let mut m = random_m(&mut rng, scale).cast::<f32>();
            if k % 5 == 0 {
                m.0[1] = [-m.0[1][0], -m.0[1][1], -m.0[1][2]]; // inverted
            }
            if k % 11 == 0 {
                // Exactly repeated pair.
                m = M3::diag(V3([1.0 + scale as f32, 1.0 + scale as f32, 0.5]));
            }
            cases.push(m);
        }
        let mut rank1 = M3::zero();
        rank1.0[0] = [1.0f32, 2.0, 3.0];
        let extra = [
            M3::identity(),
            M3::zero(),
            M3::diag(V3([2.0f32, 2.0, 1e-9])),
            M3::diag(V3([1.0f32, -1.0, 1.0])),
            M3::diag(V3([1e-20f32, 1e-20, 1e-20])),
            M3::from_array([1.0f32, 1e-30, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]),
            M3::from_array([1.0f32, 0.0, 0.0, 2.4e-11, 0.99999, -4.8e-11, 0.0, 0.0, 1.0]),
            rank1,
        ];
        cases[..extra.len()].copy_from_slice(&extra);
        let mut worst = 0.0f64;
        for group in cases.chunks_exact(LANES) {
            let lanes: [M3<f32>; LANES] = core::array::from_fn(|l| group[l]);
            let out = svd3_lanes(&lanes);
            for (a, s) in group.iter().zip(out.iter()) {
                let one = svd3(*a);
                assert_eq!(one.sigma.0.map(f32::to_bits), s.sigma.0.map(f32::to_bits));
                assert_eq!(one.u.to_array().map(f32::to_bits), s.u.to_array().map(f32::to_bits));
                assert_eq!(one.v.to_array().map(f32::to_bits), s.v.to_array().map(f32::to_bits));
                assert!(s.sigma.is_finite() && s.u.is_finite() && s.v.is_finite(), "finite {a:?}");
                let (rec, uo, vo) = errors_f32(*a, s);
                let scale = 1.0 + max_abs(a.cast::<f64>());
                worst = worst.max(rec / scale);
                assert!(rec < 4e-6 * scale, "reconstruction {a:?}: {rec}");
                assert!(uo < 4e-6 && vo < 4e-6, "orthonormality {a:?}: {uo} {vo}");
                assert!((f64::from(s.u.det()) - 1.0).abs() < 4e-6);
                assert!((f64::from(s.v.det()) - 1.0).abs() < 4e-6);
                assert!(s.sigma.0[0] >= s.sigma.0[1].abs() - 1e-6);
                assert!(s.sigma.0[1] >= s.sigma.0[2].abs() - 1e-6);
                if f64::from(a.det()).abs() > 1e-3 {
                    assert_eq!(s.sigma.0[2] < 0.0, a.det() < 0.0, "inversion shows in the last value");
                }
            }
        }
        assert!(worst > 0.0, "some rounding is seen, so the bound is exercised");
        std::eprintln!("worst f32 SVD reconstruction error / (1 + max abs F): {worst:e}");
    }

    /// The f32 adjoint agrees with the f64 one (checked against central differences below) on the
    /// same inputs to f32 precision amplified by the `1/(σᵢ² − σⱼ²)` factors (gap ≥ 0.05 here).
    #[test]
    fn f32_backward_matches_f64_backward() {
        let mut rng = Pcg32::new(8, 6);
        let mut tested = 0;
        for _ in 0..40 {
            let f = random_m(&mut rng, 0.5).cast::<f32>().cast::<f64>();
            let s = svd3(f);
            let sg = s.sigma.0;
            let gap = (sg[0] - sg[1]).abs().min((sg[1] - sg[2]).abs()).min((sg[0] + sg[1]).abs());
            if gap < 0.05 {
                continue;
            }
            tested += 1;
            let (ga, gc) = (random_m(&mut rng, 1.0), random_m(&mut rng, 1.0));
            let gb = V3([rng.uniform_f64(), rng.uniform_f64(), rng.uniform_f64()]);
            let g64 = svd3_backward(&s, ga, gb, gc);
            let s32 = svd3(f.cast::<f32>());
            let g32 = svd3_backward(&s32, ga.cast::<f32>(), V3(gb.0.map(|e| e as f32)), gc.cast::<f32>());
            let err = max_abs(g32.cast::<f64>() - g64);
            assert!(err < 2e-3 * (1.0 + max_abs(g64)), "{err} vs {}", max_abs(g64));
        }
        assert!(tested >= 10);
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
