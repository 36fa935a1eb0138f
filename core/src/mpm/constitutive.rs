//! Elastoplastic material of one particle: the trial deformation gradient `F* = (I + dt·C)F`, its SVD,
//! the von Mises return mapping in Hencky strain, and the fixed-corotated Kirchhoff stress
//! `2μ(F − R)Fᵀ + λJ(J − 1)I` (docs/reference.md "Simulator"), with its hand-written adjoint.
//!
//! Since `F − R = U(Σ − I)Vᵀ`, the stress is `U diag(2μ(σᵢ − 1)σᵢ + λJ(J − 1)) Uᵀ`: computed that way
//! (equal in exact arithmetic to the original's expression, symmetric by construction). All of it
//! runs in the state's scalar type: `f32` for the simulator, `f64` for the gradient checks.
//! Deviation (docs/reference.md "Simulator": the original's SVD runs in f64): f32 here, for SIMD width
//! (the material pass took 1.6 → 0.9 ms per Folding substep); its tested error is ≤ 4e-6·(1 + ‖F‖).

use super::real::{Real, M3, V3};
use super::svd::{clamp_away, svd3, svd3_backward, svd3_soa, Svd, SvdSoa};

/// Lower clip of the singular values before the logarithm (the original's `SIG_CLIP_EPS`).
pub const SIGMA_CLIP: f64 = 0.05;
/// Added under the square root of the deviatoric strain norm (the original's `NORM_EPS`).
pub const NORM_EPS: f64 = 1e-8;

/// Lamé parameters and yield stress of one object, in simulation units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lame {
    /// Shear modulus μ = E / (2(1 + ν)).
    pub mu: f64,
    /// First Lamé parameter λ = Eν / ((1 + ν)(1 − 2ν)).
    pub lambda: f64,
    /// von Mises yield stress τ_Y.
    pub yield_stress: f64,
}

impl Lame {
    /// From Young's modulus `e`, Poisson's ratio `nu` and yield stress.
    pub fn from_young(e: f64, nu: f64, yield_stress: f64) -> Self {
        Self { mu: e / (2.0 * (1.0 + nu)), lambda: e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), yield_stress }
    }
}

/// [`Lame`] in the kernels' scalar type, with the derived constants they use (the simulator keeps
/// one per object rather than converting, with an f64 division, per particle; measured neutral).
#[derive(Clone, Copy, Debug)]
pub(crate) struct LameT<T> {
    two_mu: T,
    lambda: T,
    /// The yield strain `τ_Y / 2μ`.
    cy: T,
}

impl<T: Real> LameT<T> {
    #[inline(always)]
    pub(crate) fn new(m: &Lame) -> Self {
        Self {
            two_mu: T::from_f64(2.0 * m.mu),
            lambda: T::from_f64(m.lambda),
            cy: T::from_f64(m.yield_stress / (2.0 * m.mu)),
        }
    }
}

/// Everything the forward pass computed that the adjoint needs again.
#[derive(Clone, Copy, Debug)]
pub struct MaterialPoint<T = f64> {
    /// SVD of the trial `F*`.
    pub svd: Svd<T>,
    /// Whether the return mapping projected (Δγ > 0).
    pub yielded: bool,
    /// Singular values after the return mapping.
    pub sigma_new: V3<T>,
    /// Diagonal of the stress in the `U` basis.
    pub k: V3<T>,
    /// Deformation gradient after plasticity.
    pub f_new: M3<T>,
    /// Kirchhoff stress `2μ(F − R)Fᵀ + λJ(J − 1)I`.
    pub stress: M3<T>,
    /// Deviatoric Hencky strain of the trial state.
    pub eps_hat: V3<T>,
    /// Its regularised norm `sqrt(‖ε̂‖² + 1e-8)`.
    pub eps_hat_norm: T,
}

/// What the adjoint of one material point needs from its forward pass: the tape's record (116 B in
/// `f32`; the stress diagonal is recomputed from `sigma_new`, `F_new` and the stress are not needed).
#[derive(Clone, Copy, Debug)]
pub struct MaterialRecord<T = f64> {
    /// SVD of the trial `F*`.
    pub svd: Svd<T>,
    /// Whether the return mapping projected (Δγ > 0).
    pub yielded: bool,
    /// Singular values after the return mapping.
    pub sigma_new: V3<T>,
    /// Deviatoric Hencky strain of the trial state.
    pub eps_hat: V3<T>,
    /// Its regularised norm `sqrt(‖ε̂‖² + 1e-8)`.
    pub eps_hat_norm: T,
}

impl<T: Real> MaterialPoint<T> {
    /// The part of the material point its adjoint needs.
    #[inline(always)]
    pub fn record(&self) -> MaterialRecord<T> {
        MaterialRecord {
            svd: self.svd,
            yielded: self.yielded,
            sigma_new: self.sigma_new,
            eps_hat: self.eps_hat,
            eps_hat_norm: self.eps_hat_norm,
        }
    }
}

#[inline(always)]
fn log_strain<T: Real>(sigma: V3<T>) -> (V3<T>, V3<T>, T) {
    let s = sigma.0;
    let clip = T::from_f64(SIGMA_CLIP);
    let eps = V3([s[0].max(clip).ln(), s[1].max(clip).ln(), s[2].max(clip).ln()]);
    let mean = (eps.0[0] + eps.0[1] + eps.0[2]) / T::from_f64(3.0);
    let hat = eps - V3::splat(mean);
    let n = (hat.norm2() + T::from_f64(NORM_EPS)).sqrt();
    (eps, hat, n)
}

/// Whether a material point with trial singular values `sigma` yields (the scalar test).
#[cfg(test)]
pub(crate) fn yields<T: Real>(sigma: V3<T>, m: &Lame) -> bool {
    let (_, _, n) = log_strain(sigma);
    n - LameT::<T>::new(m).cy > T::ZERO
}

#[inline(always)]
fn stress_diag<T: Real>(m: &LameT<T>, sn: V3<T>) -> (V3<T>, T) {
    let one = T::ONE;
    let j = sn.0[0] * sn.0[1] * sn.0[2];
    let vol = m.lambda * j * (j - one);
    let k = V3([
        m.two_mu * (sn.0[0] - one) * sn.0[0] + vol,
        m.two_mu * (sn.0[1] - one) * sn.0[1] + vol,
        m.two_mu * (sn.0[2] - one) * sn.0[2] + vol,
    ]);
    (k, j)
}

/// The trial deformation gradient `F* = (I + dt·C)F`.
#[inline(always)]
pub fn trial<T: Real>(f: M3<T>, c: M3<T>, dt: T) -> M3<T> {
    (M3::identity() + c.scale(dt)).mul(f)
}

/// Forward: trial `F* = (I + dt·C)F`, return mapping and stress.
#[inline]
pub fn material_point<T: Real>(f: M3<T>, c: M3<T>, dt: T, m: &Lame) -> MaterialPoint<T> {
    let f_trial = trial(f, c, dt);
    material_point_from_svd(f_trial, svd3(f_trial), m)
}

/// Return mapping and stress given the trial `F*` and its SVD (so SVDs can be batched).
#[inline]
pub fn material_point_from_svd<T: Real>(f_trial: M3<T>, svd: Svd<T>, m: &Lame) -> MaterialPoint<T> {
    let mt = LameT::<T>::new(m);
    let (eps, hat, n) = log_strain(svd.sigma);
    let delta_gamma = n - mt.cy;
    let (yielded, sigma_new, f_new) = if delta_gamma > T::ZERO {
        let en = eps - hat.scale(delta_gamma / n);
        let sn = V3([en.0[0].exp(), en.0[1].exp(), en.0[2].exp()]);
        (true, sn, svd.u.mul_diag(sn).mul(svd.v.t()))
    } else {
        (false, svd.sigma, f_trial)
    };
    let (k, _) = stress_diag(&mt, sigma_new);
    let stress = svd.u.mul_diag(k).mul(svd.u.t());
    MaterialPoint { svd, yielded, sigma_new, k, f_new, stress, eps_hat: hat, eps_hat_norm: n }
}

/// Adjoint of [`material_point`]: from `dL/dF_new` and `dL/dstress` to `(dL/dF, dL/dC)`.
#[inline]
pub fn material_point_backward<T: Real>(
    f: M3<T>,
    c: M3<T>,
    dt: T,
    m: &Lame,
    mp: &MaterialRecord<T>,
    g_f_new: M3<T>,
    g_stress: M3<T>,
) -> (M3<T>, M3<T>) {
    let mt = LameT::<T>::new(m);
    let (one, two) = (T::ONE, T::from_f64(2.0));
    let (u, v) = (mp.svd.u, mp.svd.v);
    let sn = mp.sigma_new;
    let (k, _) = stress_diag(&mt, sn);
    // stress = U diag(k) Uᵀ: dL/dk = diag(Uᵀ G U), dL/dU = (G + Gᵀ) U diag(k).
    let gsu = g_stress.mul(u);
    let g_k = u.tmul_diagonal(gsu);
    let mut g_u = (gsu + g_stress.t().mul(u)).mul_diag(k);
    let j = sn.0[0] * sn.0[1] * sn.0[2];
    let dj = V3([sn.0[1] * sn.0[2], sn.0[0] * sn.0[2], sn.0[0] * sn.0[1]]);
    let g_vol = (g_k.0[0] + g_k.0[1] + g_k.0[2]) * mt.lambda * (two * j - one);
    let mut g_sn = V3([
        g_k.0[0] * mt.two_mu * (two * sn.0[0] - one) + g_vol * dj.0[0],
        g_k.0[1] * mt.two_mu * (two * sn.0[1] - one) + g_vol * dj.0[1],
        g_k.0[2] * mt.two_mu * (two * sn.0[2] - one) + g_vol * dj.0[2],
    ]);
    let mut g_v = M3::zero();
    let mut g_trial = M3::zero();
    let g_sigma = if mp.yielded {
        // F_new = U diag(σn) Vᵀ.
        let gfv = g_f_new.mul(v);
        g_u += gfv.mul_diag(sn);
        g_v = g_f_new.t().mul(u).mul_diag(sn);
        g_sn += u.tmul_diagonal(gfv);
        // σn = exp(ε − (1 − c/n) ε̂), c = τ_Y / 2μ.
        let sigma = mp.svd.sigma;
        let (hat, n) = (mp.eps_hat, mp.eps_hat_norm);
        let cy = mt.cy;
        let g_en = g_sn.cmul(sn);
        let mut g_eps = g_en;
        let mut g_hat = g_en.scale(cy / n - one);
        let g_n = -cy / (n * n) * hat.dot(g_en);
        g_hat += hat.scale(g_n / n);
        let mean = (g_hat.0[0] + g_hat.0[1] + g_hat.0[2]) / T::from_f64(3.0);
        g_eps += g_hat - V3::splat(mean);
        let mut gs = V3::zero();
        let clip = T::from_f64(SIGMA_CLIP);
        for i in 0..3 {
            if sigma.0[i] >= clip {
                gs.0[i] = g_eps.0[i] / sigma.0[i];
            }
        }
        gs
    } else {
        g_trial = g_f_new;
        g_sn
    };
    g_trial += svd3_backward(&mp.svd, g_u, g_sigma, g_v);
    let a = M3::identity() + c.scale(dt);
    let g_f = a.t().mul(g_trial);
    let g_c = g_trial.mul(f.t()).scale(dt);
    (g_f, g_c)
}

/// Per-lane material constants of [`material_lanes`] (from [`Lame`], as the scalar code derives them).
#[derive(Clone, Copy)]
pub(crate) struct LameLanes<T, const W: usize> {
    pub two_mu: [T; W],
    pub lambda: [T; W],
    pub cy: [T; W],
}

impl<T: Real, const W: usize> LameLanes<T, W> {
    /// The constants `lame(l)` in lane `l`.
    #[inline(always)]
    pub(crate) fn new<'a>(lame: impl Fn(usize) -> &'a LameT<T>) -> Self
    where
        T: 'a,
    {
        let mut r = Self { two_mu: [T::ZERO; W], lambda: [T::ZERO; W], cy: [T::ZERO; W] };
        for l in 0..W {
            let m = lame(l);
            (r.two_mu[l], r.lambda[l], r.cy[l]) = (m.two_mu, m.lambda, m.cy);
        }
        r
    }
}

/// What the adjoint needs from the material points of `W` particles (one group of the material
/// pass, in particle order), in structure-of-arrays form: the SVD of the trial `F*` (the return
/// mapping is recomputed from its σ, [`return_map_lanes`]).
#[derive(Clone, Copy, Debug)]
pub(crate) struct MaterialTape<T, const W: usize> {
    /// SVD of the trial `F*`.
    pub svd: SvdSoa<T, W>,
}

impl<T: Real, const W: usize> MaterialTape<T, W> {
    /// All zeros.
    pub(crate) fn zeroed() -> Self {
        let m = [[[T::ZERO; W]; 3]; 3];
        Self { svd: SvdSoa { u: m, sigma: [[T::ZERO; W]; 3], v: m } }
    }

    /// From per-particle records.
    #[cfg(test)]
    pub(crate) fn from_records(r: &[MaterialRecord<T>; W]) -> Self {
        let mut t = Self::zeroed();
        for (l, r) in r.iter().enumerate() {
            for i in 0..3 {
                for j in 0..3 {
                    t.svd.u[i][j][l] = r.svd.u.0[i][j];
                    t.svd.v[i][j][l] = r.svd.v.0[i][j];
                }
                t.svd.sigma[i][l] = r.svd.sigma.0[i];
            }
        }
        t
    }
}

/// What [`material_lanes`] computes for `W` particles, in structure-of-arrays form (the tape goes
/// to its own slot).
#[derive(Clone, Copy)]
pub(crate) struct MaterialLanes<T, const W: usize> {
    /// Deformation gradient after plasticity, `[row][col][lane]`.
    pub f_new: [[[T; W]; 3]; 3],
    /// APIC affine term `stress_scale·τ + mass·C`.
    pub affine: [[[T; W]; 3]; 3],
}

impl<T: Real, const W: usize> MaterialLanes<T, W> {
    /// All zeros (an output buffer).
    pub(crate) fn zeroed() -> Self {
        let m = [[[T::ZERO; W]; 3]; 3];
        Self { f_new: m, affine: m }
    }
}

/// Whether no lane of a material group can yield, judged from the singular values alone: then
/// the group skips the logarithms, the return mapping and the exponentials, whose results it would
/// discard (its lanes keep σ and F*, the bits the full path gives them). For three strains with
/// range R = ln(c_max/c_min) (c = max(σ, clip)), ‖ε̂‖² ≤ (2/3)R², and R ≤ c_max/c_min − 1; a lane is
/// calm when (2/3)(c_max/c_min − 1)² + NORM_EPS ≤ (0.9·c_Y)². The 10 % margin of c_Y (≥ 1e-3 here,
/// else no lane is calm) is far above the rounding of the computed ‖ε̂‖ (about 1e-6·(1 + max|ε|),
/// and |ε| < 89 in `f32`), so a calm lane's computed Δγ is negative: skipping changes no bits.
/// NaN or infinite σ is never calm. In the tape, a calm group's ε̂ is 0 and its ‖ε̂‖ 1 (read only
/// by the yielded branch of the adjoint, which no lane of it takes).
#[inline(always)]
fn calm<T: Real, const W: usize>(sigma: &[[T; W]; 3], cy: &[T; W]) -> bool {
    let clip = T::from_f64(SIGMA_CLIP);
    let (two_thirds, norm_eps) = (T::from_f64(2.0 / 3.0), T::from_f64(NORM_EPS));
    let (margin, min_cy) = (T::from_f64(0.9), T::from_f64(1e-3));
    let mut all = true;
    for l in 0..W {
        let c = [sigma[0][l].max(clip), sigma[1][l].max(clip), sigma[2][l].max(clip)];
        let hi = c[0].max(c[1]).max(c[2]);
        let lo = if c[1] < c[0] { c[1] } else { c[0] };
        let lo = if c[2] < lo { c[2] } else { lo };
        let q = hi / lo - T::ONE;
        let lim = margin * cy[l];
        all &= (two_thirds * q * q + norm_eps <= lim * lim) & (cy[l] >= min_cy);
    }
    all
}

/// The von Mises return mapping of `W` lanes in Hencky strain, from the singular values of the
/// trial `F*`: ε = ln max(σ, clip), its deviatoric part ε̂ and norm; where Δγ = ‖ε̂‖ − c_Y > 0,
/// σn = exp(ε − (Δγ/‖ε̂‖) ε̂), elsewhere σn = σ. [`calm`] groups skip the logarithms (ε̂ = 0,
/// ‖ε̂‖ = 1 there, read by nobody). The forward and the adjoint both call it, so the adjoint
/// recomputes it from the tape's σ with the forward's bits instead of storing 28 B per particle.
pub(crate) struct ReturnMap<T, const W: usize> {
    pub yielded: [bool; W],
    pub sn: [[T; W]; 3],
    pub hat: [[T; W]; 3],
    pub norm: [T; W],
}

#[inline(always)]
fn return_map_lanes<T: Real, const W: usize>(sigma: &[[T; W]; 3], cy: &[T; W]) -> ReturnMap<T, W> {
    let (zero, one, three) = (T::ZERO, T::ONE, T::from_f64(3.0));
    let clip = T::from_f64(SIGMA_CLIP);
    let norm_eps = T::from_f64(NORM_EPS);
    let mut rm = ReturnMap { yielded: [false; W], sn: *sigma, hat: [[zero; W]; 3], norm: [one; W] };
    if calm(sigma, cy) {
        return rm;
    }
    let mut eps = [[zero; W]; 3];
    for i in 0..3 {
        for l in 0..W {
            eps[i][l] = sigma[i][l].max(clip);
        }
        T::ln_lanes(&mut eps[i]);
    }
    // Lanes that do not yield take exp(1), on the fast path, and keep σ.
    let mut en = [[zero; W]; 3];
    for l in 0..W {
        let mean = (eps[0][l] + eps[1][l] + eps[2][l]) / three;
        let h = [eps[0][l] - mean, eps[1][l] - mean, eps[2][l] - mean];
        let n = (h[0] * h[0] + h[1] * h[1] + h[2] * h[2] + norm_eps).sqrt();
        let dg = n - cy[l];
        let y = dg > zero;
        rm.yielded[l] = y;
        let r = dg / n;
        for i in 0..3 {
            en[i][l] = if y { eps[i][l] - h[i] * r } else { one };
            rm.hat[i][l] = h[i];
        }
        rm.norm[l] = n;
    }
    for i in 0..3 {
        T::exp_lanes(&mut en[i]);
        for l in 0..W {
            if rm.yielded[l] {
                rm.sn[i][l] = en[i][l];
            }
        }
    }
    rm
}

/// [`material_point`] for `W` particles at once, one per lane, inputs `F`, `C` in
/// structure-of-arrays form (`[row][col][lane]`), and the APIC affine term
/// `stress_scale·τ + mass·C` with it. Each lane runs the scalar recipe's operations in its order (the
/// trial `(I + dt·C)F`, [`svd3_soa`], the return mapping, the stress), branches as per-lane selects,
/// so every lane gets [`material_point`]'s bits. The logarithms and exponentials stay `libm`'s.
/// Written into `out` and, when given, the adjoint's record into `tape` (in place: returning them
/// by value had cost two copies of 6 KB per group).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn material_lanes<T: Real, const W: usize>(
    f: &[[[T; W]; 3]; 3],
    c: &[[[T; W]; 3]; 3],
    dt: T,
    mass: T,
    stress_scale: T,
    m: &LameLanes<T, W>,
    out: &mut MaterialLanes<T, W>,
    tape: Option<&mut MaterialTape<T, W>>,
) {
    let (zero, one) = (T::ZERO, T::ONE);
    // F* = (I + dt·C) F, with the identity's zeros added as in the scalar code.
    let mut a = LM(*c).scale(dt);
    for i in 0..3 {
        for j in 0..3 {
            let id = if i == j { one } else { zero };
            for l in 0..W {
                a.0[i][j][l] = id + a.0[i][j][l];
            }
        }
    }
    let ft = a.mul(LM(*f));
    let svd = svd3_soa(&ft.0);
    // The return mapping; F_new = U diag(σn) Vᵀ where it projected, else F*.
    let rm = return_map_lanes(&svd.sigma, &m.cy);
    let ReturnMap { yielded, sn, .. } = rm;
    let mut f_new = ft;
    if yielded.iter().any(|&y| y) {
        let projected = LM(svd.u).mul_diag(&LV(sn)).mul(LM(svd.v).t());
        for i in 0..3 {
            for j in 0..3 {
                for l in 0..W {
                    if yielded[l] {
                        f_new.0[i][j][l] = projected.0[i][j][l];
                    }
                }
            }
        }
    }
    let u = LM(svd.u);
    // τ = U diag(k) Uᵀ, k from σn ([`stress_diag`]); `U·diag(k)` as 9 products, not a full
    // product with the diagonal matrix's zeros (27 products and 18 sums; it differed only in the
    // sign of zero entries, which the sums with nonzero terms after it drop).
    let mut k = [[zero; W]; 3];
    for l in 0..W {
        let j = sn[0][l] * sn[1][l] * sn[2][l];
        let vol = m.lambda[l] * j * (j - one);
        for i in 0..3 {
            k[i][l] = m.two_mu[l] * (sn[i][l] - one) * sn[i][l] + vol;
        }
    }
    let stress = u.mul_diag(&LV(k)).mul(u.t());
    let affine = stress.scale(stress_scale).add(LM(*c).scale(mass));
    (out.f_new, out.affine) = (f_new.0, affine.0);
    if let Some(t) = tape {
        *t = MaterialTape { svd };
    }
}

/// [`material_lanes`] compiled for the widest SIMD the CPU has (IEEE add, mul, div and sqrt give
/// the same bits at any width and nothing is fused; `libm` is plain Rust), written into `out` and
/// `tape`.
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) fn material_lanes_simd<T: Real, const W: usize>(
    f: &[[[T; W]; 3]; 3],
    c: &[[[T; W]; 3]; 3],
    dt: T,
    mass: T,
    stress_scale: T,
    m: &LameLanes<T, W>,
    out: &mut MaterialLanes<T, W>,
    tape: Option<&mut MaterialTape<T, W>>,
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        #[target_feature(enable = "avx512f")]
        #[allow(clippy::too_many_arguments)]
        unsafe fn avx512<T: Real, const W: usize>(
            f: &[[[T; W]; 3]; 3],
            c: &[[[T; W]; 3]; 3],
            dt: T,
            mass: T,
            stress_scale: T,
            m: &LameLanes<T, W>,
            out: &mut MaterialLanes<T, W>,
            tape: Option<&mut MaterialTape<T, W>>,
        ) {
            super::grid::realign_frame!();
            material_lanes(f, c, dt, mass, stress_scale, m, out, tape)
        }
        #[target_feature(enable = "avx2")]
        #[allow(clippy::too_many_arguments)]
        unsafe fn avx2<T: Real, const W: usize>(
            f: &[[[T; W]; 3]; 3],
            c: &[[[T; W]; 3]; 3],
            dt: T,
            mass: T,
            stress_scale: T,
            m: &LameLanes<T, W>,
            out: &mut MaterialLanes<T, W>,
            tape: Option<&mut MaterialTape<T, W>>,
        ) {
            super::grid::realign_frame!();
            material_lanes(f, c, dt, mass, stress_scale, m, out, tape)
        }
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above).
            return unsafe { avx512(f, c, dt, mass, stress_scale, m, out, tape) };
        }
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { avx2(f, c, dt, mass, stress_scale, m, out, tape) };
        }
    }
    material_lanes(f, c, dt, mass, stress_scale, m, out, tape)
}

/// Lane matrices of the batched material adjoint: entry `[row][col][lane]`.
#[derive(Clone, Copy)]
struct LM<T, const L: usize>([[[T; L]; 3]; 3]);
/// Lane 3-vectors: entry `[component][lane]`.
#[derive(Clone, Copy)]
struct LV<T, const L: usize>([[T; L]; 3]);

impl<T: Real, const L: usize> LM<T, L> {
    #[inline(always)]
    fn zero() -> Self {
        LM([[[T::ZERO; L]; 3]; 3])
    }
    #[cfg(test)]
    fn load(m: &[M3<T>; L]) -> Self {
        let mut r = Self::zero();
        for i in 0..3 {
            for j in 0..3 {
                for l in 0..L {
                    r.0[i][j][l] = m[l].0[i][j];
                }
            }
        }
        r
    }
    #[cfg(test)]
    fn store(&self, out: &mut [M3<T>; L]) {
        for i in 0..3 {
            for j in 0..3 {
                for l in 0..L {
                    out[l].0[i][j] = self.0[i][j][l];
                }
            }
        }
    }
    #[inline(always)]
    fn zip(self, o: Self, f: impl Fn(T, T) -> T) -> Self {
        let mut r = self;
        for i in 0..3 {
            for j in 0..3 {
                for l in 0..L {
                    r.0[i][j][l] = f(self.0[i][j][l], o.0[i][j][l]);
                }
            }
        }
        r
    }
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        self.zip(o, |a, b| a + b)
    }
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        self.zip(o, |a, b| a - b)
    }
    #[inline(always)]
    fn t(self) -> Self {
        let mut r = self;
        for i in 0..3 {
            for j in 0..3 {
                r.0[i][j] = self.0[j][i];
            }
        }
        r
    }
    /// Matrix product, per lane in [`M3::mul`]'s order.
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        let (a, b) = (&self.0, &o.0);
        let mut r = Self::zero();
        for i in 0..3 {
            for j in 0..3 {
                for l in 0..L {
                    r.0[i][j][l] =
                        a[i][0][l] * b[0][j][l] + a[i][1][l] * b[1][j][l] + a[i][2][l] * b[2][j][l];
                }
            }
        }
        r
    }
    /// [`M3::mul_diag`] per lane.
    #[inline(always)]
    fn mul_diag(self, d: &LV<T, L>) -> Self {
        let mut r = self;
        for i in 0..3 {
            for j in 0..3 {
                for l in 0..L {
                    r.0[i][j][l] = self.0[i][j][l] * d.0[j][l];
                }
            }
        }
        r
    }
    /// [`M3::tmul_diagonal`] per lane.
    #[inline(always)]
    fn tmul_diagonal(&self, o: &Self) -> LV<T, L> {
        let (a, b) = (&self.0, &o.0);
        let mut r = LV([[T::ZERO; L]; 3]);
        for j in 0..3 {
            for l in 0..L {
                r.0[j][l] = a[0][j][l] * b[0][j][l] + a[1][j][l] * b[1][j][l] + a[2][j][l] * b[2][j][l];
            }
        }
        r
    }
    #[inline(always)]
    fn scale(self, s: T) -> Self {
        let mut r = self;
        for i in 0..3 {
            for j in 0..3 {
                for l in 0..L {
                    r.0[i][j][l] = self.0[i][j][l] * s;
                }
            }
        }
        r
    }
}

/// [`material_point_backward`] for `L` particles at once, one per lane, with the same operations in
/// the same order per lane (so the same bits; branches become per-lane selects), laid out so that
/// each operation is an `L`-wide loop the compiler turns into SIMD instructions. Returns
/// `(dL/dF, dL/dC)` per lane in `g_f`, `g_c`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn material_point_backward_lanes_impl<T: Real, const L: usize>(
    f: &[[[T; L]; 3]; 3],
    c: &[[[T; L]; 3]; 3],
    dt: T,
    m: &LameLanes<T, L>,
    tape: &MaterialTape<T, L>,
    g_f_new: &[[[T; L]; 3]; 3],
    g_stress: &[[[T; L]; 3]; 3],
    g_f: &mut [[[T; L]; 3]; 3],
    g_c: &mut [[[T; L]; 3]; 3],
) {
    let (one, two, three) = (T::ONE, T::from_f64(2.0), T::from_f64(3.0));
    let z = [T::ZERO; L];
    let (two_mu, lambda, cy) = (m.two_mu, m.lambda, m.cy);
    let ReturnMap { yielded, sn, hat, norm: n } = return_map_lanes(&tape.svd.sigma, &cy);
    let u = LM(tape.svd.u);
    let v = LM(tape.svd.v);
    let sn: LV<T, L> = LV(sn);
    let sigma: LV<T, L> = LV(tape.svd.sigma);
    let hat: LV<T, L> = LV(hat);
    let gs_m = LM(*g_stress);
    let gfn = LM(*g_f_new);
    // stress_diag.
    let mut j = z;
    let mut k = LV([z; 3]);
    for l in 0..L {
        j[l] = sn.0[0][l] * sn.0[1][l] * sn.0[2][l];
        let vol = lambda[l] * j[l] * (j[l] - one);
        for i in 0..3 {
            k.0[i][l] = two_mu[l] * (sn.0[i][l] - one) * sn.0[i][l] + vol;
        }
    }
    let gsu = gs_m.mul(u);
    let g_k = u.tmul_diagonal(&gsu);
    let g_u = gsu.add(gs_m.t().mul(u)).mul_diag(&k);
    let mut g_sn = LV([z; 3]);
    for l in 0..L {
        let dj = [sn.0[1][l] * sn.0[2][l], sn.0[0][l] * sn.0[2][l], sn.0[0][l] * sn.0[1][l]];
        let g_vol = (g_k.0[0][l] + g_k.0[1][l] + g_k.0[2][l]) * lambda[l] * (two * j[l] - one);
        for i in 0..3 {
            g_sn.0[i][l] = g_k.0[i][l] * two_mu[l] * (two * sn.0[i][l] - one) + g_vol * dj[i];
        }
    }
    // Yielded lanes: F_new = U diag(σn) Vᵀ and the return mapping; a group where no lane yielded
    // skips them (the selects below would discard all of it: same bits).
    // The yielded lanes' values are selected into fresh arrays, against an opaque zero: selecting in
    // place (`g_u = if y { g_u_y } else { g_u }`), or against a zero the compiler knows is already
    // there, compiled to masked stores (`vmaskmovps`, slow on AMD), 76 per group.
    let (g_sigma, g_u, g_v) = if yielded.iter().any(|&y| y) {
        let zero = core::hint::black_box(T::ZERO);
        let mut g_sigma = LV([z; 3]);
        let gfv = gfn.mul(v);
        let g_u_y = g_u.add(gfv.mul_diag(&sn));
        let g_v_y = gfn.t().mul(u).mul_diag(&sn);
        let d_sn = u.tmul_diagonal(&gfv);
        let clip = T::from_f64(SIGMA_CLIP);
        for l in 0..L {
            let g_sn_y =
                [g_sn.0[0][l] + d_sn.0[0][l], g_sn.0[1][l] + d_sn.0[1][l], g_sn.0[2][l] + d_sn.0[2][l]];
            let g_en = [g_sn_y[0] * sn.0[0][l], g_sn_y[1] * sn.0[1][l], g_sn_y[2] * sn.0[2][l]];
            let h = [hat.0[0][l], hat.0[1][l], hat.0[2][l]];
            let nl = n[l];
            let f_hat = cy[l] / nl - one;
            let mut g_hat = [g_en[0] * f_hat, g_en[1] * f_hat, g_en[2] * f_hat];
            let g_n = -cy[l] / (nl * nl) * (h[0] * g_en[0] + h[1] * g_en[1] + h[2] * g_en[2]);
            let s = g_n / nl;
            for i in 0..3 {
                g_hat[i] += h[i] * s;
            }
            let mean = (g_hat[0] + g_hat[1] + g_hat[2]) / three;
            for i in 0..3 {
                let g_eps = g_en[i] + (g_hat[i] - mean);
                let gs = if sigma.0[i][l] >= clip { g_eps / sigma.0[i][l] } else { zero };
                g_sigma.0[i][l] = if yielded[l] { gs } else { g_sn.0[i][l] };
            }
        }
        let (mut g_u_sel, mut g_v) = (LM::zero(), LM::zero());
        for r in 0..3 {
            for cc in 0..3 {
                for l in 0..L {
                    let y = yielded[l];
                    g_u_sel.0[r][cc][l] = if y { g_u_y.0[r][cc][l] } else { g_u.0[r][cc][l] };
                    g_v.0[r][cc][l] = if y { g_v_y.0[r][cc][l] } else { zero };
                }
            }
        }
        (g_sigma, g_u_sel, g_v)
    } else {
        (g_sn, g_u, LM::zero())
    };
    // svd3_backward, per lane.
    let mut ff = [[z; 3]; 3];
    for (i, jx) in [(0usize, 1usize), (0, 2), (1, 2)] {
        for l in 0..L {
            let d = sigma.0[jx][l] * sigma.0[jx][l] - sigma.0[i][l] * sigma.0[i][l];
            let fij = T::ONE / clamp_away(d);
            ff[i][jx][l] = fij;
            ff[jx][i][l] = if d == T::ZERO { fij } else { -fij };
        }
    }
    let (ut, vt) = (u.t(), v.t());
    let au = ut.mul(g_u);
    let av = vt.mul(g_v);
    let ku = au.sub(au.t());
    let kv = av.sub(av.t());
    let mut core_m = LM::zero();
    for i in 0..3 {
        for jx in 0..3 {
            for l in 0..L {
                core_m.0[i][jx][l] = if i == jx {
                    g_sigma.0[i][l]
                } else {
                    T::ZERO
                        + (ff[i][jx][l] * ku.0[i][jx][l] * sigma.0[jx][l]
                            + sigma.0[i][l] * ff[i][jx][l] * kv.0[i][jx][l])
                };
            }
        }
    }
    let svd_g = u.mul(core_m).mul(vt);
    // g_trial = (non-yielded: dL/dF_new) + the SVD's adjoint.
    let mut g_trial = svd_g;
    for r in 0..3 {
        for cc in 0..3 {
            for l in 0..L {
                let base = if yielded[l] { T::ZERO } else { gfn.0[r][cc][l] };
                g_trial.0[r][cc][l] = base + svd_g.0[r][cc][l];
            }
        }
    }
    let mut a = LM(*c).scale(dt);
    for i in 0..3 {
        for l in 0..L {
            a.0[i][i][l] = one + a.0[i][i][l];
        }
    }
    // Identity + c·dt: off-diagonal entries are 0 + c·dt in the scalar code.
    for i in 0..3 {
        for jx in 0..3 {
            if i != jx {
                for l in 0..L {
                    a.0[i][jx][l] = T::ZERO + a.0[i][jx][l];
                }
            }
        }
    }
    *g_f = a.t().mul(g_trial).0;
    *g_c = g_trial.mul(LM(*f).t()).scale(dt).0;
}

/// [`material_point_backward_lanes_impl`] compiled for the widest SIMD the CPU has (IEEE add, mul,
/// div give the same bits at any width and nothing is fused, so the path does not change results),
/// on structure-of-arrays inputs and outputs (`[row][col][lane]`) and the material pass's tape.
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) fn material_backward_lanes<T: Real, const L: usize>(
    f: &[[[T; L]; 3]; 3],
    c: &[[[T; L]; 3]; 3],
    dt: T,
    m: &LameLanes<T, L>,
    tape: &MaterialTape<T, L>,
    g_f_new: &[[[T; L]; 3]; 3],
    g_stress: &[[[T; L]; 3]; 3],
    g_f: &mut [[[T; L]; 3]; 3],
    g_c: &mut [[[T; L]; 3]; 3],
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        #[target_feature(enable = "avx512f")]
        #[allow(clippy::too_many_arguments)]
        unsafe fn avx512<T: Real, const L: usize>(
            f: &[[[T; L]; 3]; 3],
            c: &[[[T; L]; 3]; 3],
            dt: T,
            m: &LameLanes<T, L>,
            tape: &MaterialTape<T, L>,
            g_f_new: &[[[T; L]; 3]; 3],
            g_stress: &[[[T; L]; 3]; 3],
            g_f: &mut [[[T; L]; 3]; 3],
            g_c: &mut [[[T; L]; 3]; 3],
        ) {
            super::grid::realign_frame!();
            material_point_backward_lanes_impl(f, c, dt, m, tape, g_f_new, g_stress, g_f, g_c)
        }
        #[target_feature(enable = "avx2")]
        #[allow(clippy::too_many_arguments)]
        unsafe fn avx2<T: Real, const L: usize>(
            f: &[[[T; L]; 3]; 3],
            c: &[[[T; L]; 3]; 3],
            dt: T,
            m: &LameLanes<T, L>,
            tape: &MaterialTape<T, L>,
            g_f_new: &[[[T; L]; 3]; 3],
            g_stress: &[[[T; L]; 3]; 3],
            g_f: &mut [[[T; L]; 3]; 3],
            g_c: &mut [[[T; L]; 3]; 3],
        ) {
            super::grid::realign_frame!();
            material_point_backward_lanes_impl(f, c, dt, m, tape, g_f_new, g_stress, g_f, g_c)
        }
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above).
            return unsafe { avx512(f, c, dt, m, tape, g_f_new, g_stress, g_f, g_c) };
        }
        if std::is_x86_feature_detected!("avx2") {
            if L == PARTS * PART {
                // SAFETY: the CPU supports AVX2 (checked just above); L = PARTS·PART (checked just
                // above), so the casts only rename the array lengths.
                return unsafe {
                    let r = |a: &[[[T; L]; 3]; 3]| &*(a as *const [[[T; L]; 3]; 3]).cast();
                    let w = |a: &mut [[[T; L]; 3]; 3]| &mut *(a as *mut [[[T; L]; 3]; 3]).cast();
                    avx2_halves(
                        r(f),
                        r(c),
                        dt,
                        &*(m as *const LameLanes<T, L>).cast(),
                        &*(tape as *const MaterialTape<T, L>).cast(),
                        r(g_f_new),
                        r(g_stress),
                        w(g_f),
                        w(g_c),
                    )
                };
            }
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { avx2(f, c, dt, m, tape, g_f_new, g_stress, g_f, g_c) };
        }
    }
    material_point_backward_lanes_impl(f, c, dt, m, tape, g_f_new, g_stress, g_f, g_c)
}

/// Parts of a [`LANES`]-lane material group for the AVX2 adjoint, and lanes per part (one AVX2
/// register of f32).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
const PARTS: usize = 4;
#[cfg(all(feature = "std", target_arch = "x86_64"))]
const PART: usize = super::svd::LANES / PARTS;

/// [`material_point_backward_lanes_impl`] in AVX2 on the parts of a group of `PARTS·PART` lanes,
/// one after the other (lanes are independent: same bits). At 32 lanes the kernel's lane arrays
/// (1.2 KB per matrix, some twenty live) outgrew the 32 KB L1 cache: the material adjoint's stage
/// went 0.62 → 0.56 ms per substep in two parts of 16, → 0.53 in four of 8 (Zen 3, 1 thread,
/// three alternating runs each). AVX-512 keeps 32 lanes.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn avx2_halves<T: Real>(
    f: &[[[T; PARTS * PART]; 3]; 3],
    c: &[[[T; PARTS * PART]; 3]; 3],
    dt: T,
    m: &LameLanes<T, { PARTS * PART }>,
    tape: &MaterialTape<T, { PARTS * PART }>,
    g_f_new: &[[[T; PARTS * PART]; 3]; 3],
    g_stress: &[[[T; PARTS * PART]; 3]; 3],
    g_f: &mut [[[T; PARTS * PART]; 3]; 3],
    g_c: &mut [[[T; PARTS * PART]; 3]; 3],
) {
    super::grid::realign_frame!();
    #[inline(always)]
    fn lanes<T: Copy>(a: &[T; PARTS * PART], h: usize) -> [T; PART] {
        core::array::from_fn(|l| a[h * PART + l])
    }
    #[inline(always)]
    fn vec3<T: Copy>(a: &[[T; PARTS * PART]; 3], h: usize) -> [[T; PART]; 3] {
        [lanes(&a[0], h), lanes(&a[1], h), lanes(&a[2], h)]
    }
    #[inline(always)]
    fn mat<T: Copy>(a: &[[[T; PARTS * PART]; 3]; 3], h: usize) -> [[[T; PART]; 3]; 3] {
        [vec3(&a[0], h), vec3(&a[1], h), vec3(&a[2], h)]
    }
    #[inline(always)]
    fn put<T: Copy>(a: &[[[T; PART]; 3]; 3], out: &mut [[[T; PARTS * PART]; 3]; 3], h: usize) {
        for i in 0..3 {
            for j in 0..3 {
                out[i][j][h * PART..(h + 1) * PART].copy_from_slice(&a[i][j]);
            }
        }
    }
    for h in 0..PARTS {
        let mh = LameLanes { two_mu: lanes(&m.two_mu, h), lambda: lanes(&m.lambda, h), cy: lanes(&m.cy, h) };
        let th = MaterialTape {
            svd: SvdSoa { u: mat(&tape.svd.u, h), sigma: vec3(&tape.svd.sigma, h), v: mat(&tape.svd.v, h) },
        };
        let z = [[[T::ZERO; PART]; 3]; 3];
        let (mut gf, mut gc) = (z, z);
        material_point_backward_lanes_impl(
            &mat(f, h),
            &mat(c, h),
            dt,
            &mh,
            &th,
            &mat(g_f_new, h),
            &mat(g_stress, h),
            &mut gf,
            &mut gc,
        );
        put(&gf, g_f, h);
        put(&gc, g_c, h);
    }
}

/// [`material_backward_lanes`] on per-particle matrices and records (for tests).
#[cfg(test)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn material_point_backward_lanes<T: Real, const L: usize>(
    f: &[M3<T>; L],
    c: &[M3<T>; L],
    dt: T,
    lame: &[&Lame; L],
    mp: &[MaterialRecord<T>; L],
    g_f_new: &[M3<T>; L],
    g_stress: &[M3<T>; L],
    g_f: &mut [M3<T>; L],
    g_c: &mut [M3<T>; L],
) {
    let soa = |m: &[M3<T>; L]| LM::load(m).0;
    let tape = MaterialTape::from_records(mp);
    let (mut gf, mut gc) = ([[[T::ZERO; L]; 3]; 3], [[[T::ZERO; L]; 3]; 3]);
    let lt: [LameT<T>; L] = core::array::from_fn(|l| LameT::new(lame[l]));
    let m = LameLanes::new(|l| &lt[l]);
    material_backward_lanes(&soa(f), &soa(c), dt, &m, &tape, &soa(g_f_new), &soa(g_stress), &mut gf, &mut gc);
    LM(gf).store(g_f);
    LM(gc).store(g_c);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Pcg32;

    fn rand_m(rng: &mut Pcg32, s: f64) -> M3<f64> {
        M3::from_array(core::array::from_fn(|_| s * (2.0 * rng.uniform_f64() - 1.0)))
    }

    /// Central differences of L = <A, F_new> + <B, stress> against the adjoint, in both the elastic
    /// and the yielding regime (f64 throughout).
    #[test]
    fn material_point_adjoint_matches_central_differences() {
        let mut rng = Pcg32::new(11, 0);
        let mut seen = [0usize; 2];
        for case in 0..40 {
            let yield_stress = if case % 2 == 0 { 1e9 } else { 50.0 };
            let m = Lame::from_young(4000.0, 0.2, yield_stress);
            let f = M3::identity() + rand_m(&mut rng, 0.25);
            let c = rand_m(&mut rng, 20.0);
            let dt = 5e-4;
            let ga = rand_m(&mut rng, 1.0);
            let gb = rand_m(&mut rng, 1e-3);
            let mp = material_point(f, c, dt, &m);
            let s = mp.svd.sigma.0;
            if (s[0] - s[1]).abs() < 0.03 || (s[1] - s[2]).abs() < 0.03 || s[2] < 0.1 {
                continue;
            }
            seen[mp.yielded as usize] += 1;
            let loss = |f: M3<f64>, c: M3<f64>| {
                let p = material_point(f, c, dt, &m);
                p.f_new.ddot(ga) + p.stress.ddot(gb)
            };
            let (gf, gc) = material_point_backward(f, c, dt, &m, &mp.record(), ga, gb);
            let h = 1e-6;
            for i in 0..9 {
                let mut fp = f.to_array();
                fp[i] += h;
                let mut fm = f.to_array();
                fm[i] -= h;
                let fd = (loss(M3::from_array(fp), c) - loss(M3::from_array(fm), c)) / (2.0 * h);
                let an = gf.to_array()[i];
                assert!(
                    (fd - an).abs() < 1e-5 * (1.0 + fd.abs()),
                    "F[{i}] yielded {}: {fd} vs {an}",
                    mp.yielded
                );
                let mut cp = c.to_array();
                cp[i] += h;
                let mut cm = c.to_array();
                cm[i] -= h;
                let fd = (loss(f, M3::from_array(cp)) - loss(f, M3::from_array(cm))) / (2.0 * h);
                let an = gc.to_array()[i];
                assert!((fd - an).abs() < 1e-5 * (1.0 + fd.abs()), "C[{i}]: {fd} vs {an}");
            }
        }
        assert!(seen[0] >= 5 && seen[1] >= 5, "both regimes exercised: {seen:?}");
    }

    /// The batched adjoint gives every lane the scalar adjoint's bits (f32 and f64, both regimes,
    /// mixed materials, a short group).
    #[test]
    fn material_adjoint_lanes_match_scalar_bits() {
        fn check<T: Real>(rng: &mut Pcg32) {
            let soft = Lame::from_young(4000.0, 0.2, 1e9);
            let hard = Lame::from_young(4000.0, 0.2, 50.0);
            let m = |r: &mut Pcg32, s: f64| {
                M3::<T>::from_array(core::array::from_fn(|_| T::from_f64(s * (2.0 * r.uniform_f64() - 1.0))))
            };
            let f: [M3<T>; 16] = core::array::from_fn(|_| M3::identity() + m(rng, 0.25));
            let c: [M3<T>; 16] = core::array::from_fn(|_| m(rng, 20.0));
            let lame: [&Lame; 16] = core::array::from_fn(|l| if l % 3 == 0 { &soft } else { &hard });
            let dt = T::from_f64(5e-4);
            let rec: [MaterialRecord<T>; 16] =
                core::array::from_fn(|l| material_point(f[l], c[l], dt, lame[l]).record());
            let ga: [M3<T>; 16] = core::array::from_fn(|_| m(rng, 1.0));
            let gb: [M3<T>; 16] = core::array::from_fn(|_| m(rng, 1e-3));
            let (mut gf, mut gc) = ([M3::zero(); 16], [M3::zero(); 16]);
            material_point_backward_lanes(&f, &c, dt, &lame, &rec, &ga, &gb, &mut gf, &mut gc);
            assert!(rec.iter().any(|r| r.yielded) && rec.iter().any(|r| !r.yielded));
            for l in 0..16 {
                let (sf, sc) = material_point_backward(f[l], c[l], dt, lame[l], &rec[l], ga[l], gb[l]);
                let bits = |m: M3<T>| m.to_array().map(|e| e.to_f64().to_bits());
                assert_eq!(bits(sf), bits(gf[l]), "dL/dF lane {l}");
                assert_eq!(bits(sc), bits(gc[l]), "dL/dC lane {l}");
            }
        }
        let mut rng = Pcg32::new(5, 2);
        for _ in 0..4 {
            check::<f32>(&mut rng);
            check::<f64>(&mut rng);
        }
    }

    #[test]
    fn return_mapping_caps_the_deviatoric_strain_and_keeps_the_volume() {
        let m = Lame::from_young(4000.0, 0.2, 250.0);
        let f = M3::diag(V3([1.5, 1.0, 1.0 / 1.5]));
        let mp = material_point(f, M3::zero(), 0.0, &m);
        assert!(mp.yielded);
        let (_, hat, n) = log_strain(mp.sigma_new);
        let _ = hat;
        // After projection the deviatoric norm sits on the yield surface.
        assert!((n - m.yield_stress / (2.0 * m.mu)).abs() < 1e-6, "{n}");
        assert!((mp.f_new.det() - 1.0).abs() < 1e-9);
        // Undeformed: no stress.
        let rest = material_point(M3::<f64>::identity(), M3::zero(), 0.0, &m);
        assert!(rest.stress.to_array().iter().all(|e| e.abs() < 1e-9));
    }

    /// The batched material pass against the scalar recipe, bit for bit, forward (F_new, the
    /// affine term, the tape's SVD, σn and yield flags) and through the adjoint from the lanes'
    /// own tape: for groups that take the calm path (no lane can yield: near rest, a uniform
    /// stretch) and groups that do not (some lanes yield; lanes just inside the yield surface; an
    /// inverted element), in f32 and f64.
    #[test]
    fn material_lanes_match_scalar_bits_calm_or_not() {
        fn check<T: Real>(rng: &mut Pcg32, kind: usize) -> bool {
            const W: usize = 32;
            let hard = Lame::from_young(4000.0, 0.2, 50.0);
            let soft = Lame::from_young(5000.0, 0.3, 80.0);
            let cy = hard.yield_stress / (2.0 * hard.mu);
            let m = |r: &mut Pcg32, s: f64| {
                M3::<T>::from_array(core::array::from_fn(|_| T::from_f64(s * (2.0 * r.uniform_f64() - 1.0))))
            };
            let f: [M3<T>; W] = core::array::from_fn(|l| match kind {
                // Near rest.
                0 => M3::identity() + m(rng, 1e-4),
                // A uniform stretch of 3 (large strains, no deviator).
                1 => M3::<T>::identity().scale(T::from_f64(3.0)) + m(rng, 1e-6),
                // Stretched along x by just under the yield strain: ‖ε̂‖ = sqrt(2/3)·ln s.
                2 => {
                    let s = (0.97 * cy / (2.0f64 / 3.0).sqrt()).exp();
                    M3::<T>::diag(V3([T::from_f64(s), T::ONE, T::ONE])) + m(rng, 1e-7)
                }
                // Large random deformations in odd lanes (one inverted), near rest in even ones.
                _ => {
                    let a = M3::identity() + m(rng, if l % 2 == 1 { 0.25 } else { 1e-4 });
                    if l == 5 {
                        M3::<T>::diag(V3([T::ONE, T::ONE, -T::ONE])).mul(a)
                    } else {
                        a
                    }
                }
            });
            let c: [M3<T>; W] = core::array::from_fn(|_| m(rng, if kind == 3 { 20.0 } else { 1e-3 }));
            let lame: [&Lame; W] = core::array::from_fn(|l| if l % 4 == 1 { &soft } else { &hard });
            let (dt, mass, ss) = (T::from_f64(5e-5), T::from_f64(1.3e-5), T::from_f64(-0.7));
            let soa = |a: &[M3<T>; W]| LM::load(a).0;
            let lt: [LameT<T>; W] = core::array::from_fn(|l| LameT::new(lame[l]));
            let ml = LameLanes::<T, W>::new(|l| &lt[l]);
            let mut out = MaterialLanes::<T, W>::zeroed();
            let mut tape = MaterialTape::<T, W>::zeroed();
            material_lanes_simd(&soa(&f), &soa(&c), dt, mass, ss, &ml, &mut out, Some(&mut tape));
            let took_calm = calm(&tape.svd.sigma, &ml.cy);
            let rm = return_map_lanes(&tape.svd.sigma, &ml.cy);
            let bits = |m: M3<T>| m.to_array().map(|e| e.to_f64().to_bits());
            let (mut f_new, mut affine) = ([M3::zero(); W], [M3::zero(); W]);
            LM(out.f_new).store(&mut f_new);
            LM(out.affine).store(&mut affine);
            let ga: [M3<T>; W] = core::array::from_fn(|_| m(rng, 1.0));
            let gb: [M3<T>; W] = core::array::from_fn(|_| m(rng, 1e-3));
            let (mut gf, mut gc) = ([[[T::ZERO; W]; 3]; 3], [[[T::ZERO; W]; 3]; 3]);
            material_backward_lanes(
                &soa(&f),
                &soa(&c),
                dt,
                &ml,
                &tape,
                &soa(&ga),
                &soa(&gb),
                &mut gf,
                &mut gc,
            );
            let (mut gfl, mut gcl) = ([M3::zero(); W], [M3::zero(); W]);
            LM(gf).store(&mut gfl);
            LM(gc).store(&mut gcl);
            for l in 0..W {
                let mp = material_point(f[l], c[l], dt, lame[l]);
                assert_eq!(bits(mp.f_new), bits(f_new[l]), "F_new, kind {kind}, lane {l}");
                let want = mp.stress.scale(ss) + c[l].scale(mass);
                assert_eq!(bits(want), bits(affine[l]), "affine, kind {kind}, lane {l}");
                assert_eq!(mp.yielded, rm.yielded[l], "yield, kind {kind}, lane {l}");
                for i in 0..3 {
                    assert_eq!(mp.sigma_new.0[i].to_f64().to_bits(), rm.sn[i][l].to_f64().to_bits());
                    assert_eq!(mp.svd.sigma.0[i].to_f64().to_bits(), tape.svd.sigma[i][l].to_f64().to_bits());
                }
                let (sf, sc) = material_point_backward(f[l], c[l], dt, lame[l], &mp.record(), ga[l], gb[l]);
                assert_eq!(bits(sf), bits(gfl[l]), "dL/dF, kind {kind}, lane {l}");
                assert_eq!(bits(sc), bits(gcl[l]), "dL/dC, kind {kind}, lane {l}");
            }
            if kind == 3 {
                assert!(rm.yielded.iter().any(|&y| y) && rm.yielded.iter().any(|&y| !y));
            }
            if kind == 2 {
                // Close to the surface: the full path ran, and nothing yielded.
                assert!(rm.yielded.iter().all(|&y| !y));
            }
            took_calm
        }
        let mut rng = Pcg32::new(9, 4);
        for _ in 0..3 {
            for (kind, calm_expected) in [(0, true), (1, true), (2, false), (3, false)] {
                assert_eq!(check::<f32>(&mut rng, kind), calm_expected, "f32 group kind {kind}");
                assert_eq!(check::<f64>(&mut rng, kind), calm_expected, "f64 group kind {kind}");
            }
        }
    }
}
