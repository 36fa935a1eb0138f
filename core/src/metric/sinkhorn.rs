//! The debiased Sinkhorn divergence of geomloss `SamplesLoss("sinkhorn", p=1, blur=1e-4)`
//! (docs/reference.md, "Score"), computed on the fly for clouds of tens of thousands of points.
//!
//! The algorithm is geomloss 0.3.1's `sinkhorn_tensorized` + `sinkhorn_loop`, step for step:
//! - cost `C(x, y) = sqrt(max(|x - y|², 1e-8))` (p = 1, so geomloss's `1/p` factor is 1; the clamp
//!   is its `distances` routine's `clamp_min(·, 1e-8)`, which makes `C(x, x) = 1e-4`);
//! - uniform weights, `log a_i = ln(1/N)`;
//! - the ε schedule of `epsilon_schedule`: `[d, exp(arange(ln d, ln blur, ln scaling))…, blur]`
//!   with `d` the diagonal of the two clouds' joint bounding box;
//! - initial potentials by one softmin at `ε = d`, then for each ε a symmetric update of the four
//!   potentials (`a↔b`, `b↔a`, `a↔a`, `b↔b`) averaged with the previous value, then one final
//!   plain update at `ε = blur`;
//! - `S = ⟨a, f_ba − f_aa⟩ + ⟨b, g_ab − g_bb⟩`.
//!
//! The softmin `f_i = −ε log Σ_j exp(h_j − C_ij / ε)` runs over f32 structure-of-arrays blocks of
//! [`BLOCK`] points sorted along a Morton curve, with a max-shifted log-sum-exp in base-2 exponent
//! units (f32 terms from a portable `2^x`, the shift taken from each row's first block and raised
//! only when a later block holds a term more than 2^64 larger), whose sums are carried in f64. Blocks whose every term lies more than [`SinkhornParams::truncation`]
//! below the row's running maximum (an upper bound from the blocks' bounding boxes) are skipped:
//! each skipped term is below `e^-truncation` of the largest one, under f32 resolution at the
//! default. Potentials and all final sums are f64, reduced in a fixed order, so the result is
//! the same bits on one thread or many, with or without SIMD, natively and in wasm.

use alloc::string::String;
use alloc::vec;
use alloc::vec::Vec;

use crate::rng::Pcg32;

/// Points per structure-of-arrays block (columns) and per row group (rows).
pub const BLOCK: usize = 64;
/// Lanes of the f32 partial sums inside a block; fixes the order of the additions on every target.
const LANES: usize = 16;

/// Smallest accepted blur (metres): 1e-12, eight orders below the default. Below it `1/ε` and the
/// kernels' f32 exponents `C·log₂e/ε` leave f32's range (at 1e-39 `log₂e/ε` is infinite and the
/// score came out NaN).
pub const MIN_BLUR: f64 = 1e-12;

/// Largest accepted ratio of the clouds' diameter to the blur: 1e30. It keeps every f32 exponent
/// `C·log₂e/ε` of the kernels below about 1.5e30, far inside f32's range, and the default schedule
/// (scaling 0.5) at most about 100 temperatures.
pub const MAX_DIAMETER_OVER_BLUR: f64 = 1e30;

/// Most temperatures of an ε schedule: 1,000 (the defaults give 15 on the unit cube; scaling 0.99
/// from a diameter 10⁴ blurs wide about 920). Each costs four softmins over all pairs.
pub const MAX_SCHEDULE: usize = 1000;

/// Tunables of the Sinkhorn divergence. Defaults are geomloss's as DexDeform calls it.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SinkhornParams {
    /// Target blur radius (metres); the final temperature is `ε = blur^p = blur`.
    /// Default 1e-4, the value DexDeform passes to geomloss.
    pub blur: f64,
    /// Ratio between successive blur radii of the ε-scaling descent, in (0, 1).
    /// Default 0.5, geomloss's default.
    pub scaling: f64,
    /// Lower clamp of the squared distance (m²) inside the cost, as geomloss's tensorized
    /// `distances` does (`clamp_min(·, 1e-8)`). Default 1e-8. Set 0 for the KeOps backends' cost.
    pub min_sq_distance: f32,
    /// Log-domain cut-off (dimensionless): blocks whose every exponent is more than this below the
    /// row's running maximum are skipped. Default 32 (e^-32 ≈ 1.3e-14, far below f32 resolution);
    /// `f32::INFINITY` evaluates every pair.
    pub truncation: f32,
}

impl Default for SinkhornParams {
    fn default() -> Self {
        Self { blur: 1e-4, scaling: 0.5, min_sq_distance: 1e-8, truncation: 32.0 }
    }
}

/// Why a Sinkhorn divergence could not be computed.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum SinkhornError {
    /// One of the clouds has no points.
    #[error("point cloud {cloud} is empty")]
    EmptyCloud {
        /// Which cloud: "a" (first argument) or "b".
        cloud: &'static str,
    },
    /// A coordinate is NaN or infinite.
    #[error("point {index} of cloud {cloud} has a non-finite coordinate")]
    NonFinite {
        /// Which cloud: "a" or "b".
        cloud: &'static str,
        /// Index of the point in the input.
        index: usize,
    },
    /// A parameter is outside its allowed range.
    #[error("invalid Sinkhorn parameter: {what}")]
    InvalidParams {
        /// Which parameter and why.
        what: String,
    },
    /// The clouds span too much for the blur: their diameter is not finite in f32 (coordinates whose
    /// squared differences overflow), or more than [`MAX_DIAMETER_OVER_BLUR`] blurs, or the ε
    /// schedule would exceed [`MAX_SCHEDULE`] temperatures.
    #[error(
        "the clouds' diameter {diameter:e} m is out of range for blur {blur:e} m and scaling {scaling} \
         (at most {MAX_DIAMETER_OVER_BLUR:e} blurs and {MAX_SCHEDULE} temperatures; are the points in metres?)"
    )]
    Diameter {
        /// Diagonal of the clouds' joint bounding box (f32 arithmetic, may be infinite).
        diameter: f64,
        /// The blur.
        blur: f64,
        /// The schedule's scaling.
        scaling: f64,
    },
    /// The computed divergence is NaN or infinite (never reported as a score).
    #[error("the Sinkhorn divergence came out {value} (non-finite)")]
    NonFiniteResult {
        /// The value.
        value: f64,
    },
}

/// geomloss's `epsilon_schedule` for p = 1: `[d] + [exp(e) for e in arange(ln d, ln blur, ln scaling)]
/// + [blur]`, reproducing numpy's `arange` (length `ceil((stop − start)/step)`, values
/// `start + i·((start + step) − start)`). A diameter below `blur` is raised to `blur`.
///
/// The length is bounded by construction: a non-finite diameter, blur or scaling, a blur below
/// [`MIN_BLUR`], a diameter more than [`MAX_DIAMETER_OVER_BLUR`] blurs or a schedule of more than
/// [`MAX_SCHEDULE`] temperatures is an error.
pub fn epsilon_schedule(diameter: f64, blur: f64, scaling: f64) -> Result<Vec<f64>, SinkhornError> {
    let out_of_range = SinkhornError::Diameter { diameter, blur, scaling };
    if !(blur.is_finite() && blur >= MIN_BLUR) {
        return Err(SinkhornError::InvalidParams { what: blur_message(blur) });
    }
    if !(scaling > 0.0 && scaling < 1.0) {
        return Err(SinkhornError::InvalidParams { what: scaling_message(scaling) });
    }
    if diameter.is_nan() || diameter / blur > MAX_DIAMETER_OVER_BLUR {
        return Err(out_of_range);
    }
    let diameter = if diameter > blur { diameter } else { blur };
    let start = libm::log(diameter);
    let stop = libm::log(blur);
    let step = libm::log(scaling);
    let len = libm::ceil((stop - start) / step);
    // Finite logs (both radii positive and finite, scaling in (0, 1)), so `len` is finite; capped.
    if !(len.is_finite() && len <= MAX_SCHEDULE as f64) {
        return Err(out_of_range);
    }
    let len = if len > 0.0 { len as usize } else { 0 };
    let mut eps = Vec::with_capacity(len + 2);
    eps.push(diameter);
    let second = start + step;
    let delta = second - start;
    for i in 0..len {
        let e = match i {
            0 => start,
            1 => second,
            _ => start + i as f64 * delta,
        };
        eps.push(libm::exp(e));
    }
    eps.push(blur);
    Ok(eps)
}

/// The diagonal of the joint bounding box of two clouds, in f32 as geomloss's `max_diameter`
/// computes it on float32 tensors.
pub fn max_diameter(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in a.iter().chain(b) {
        for k in 0..3 {
            lo[k] = if p[k] < lo[k] { p[k] } else { lo[k] };
            hi[k] = if p[k] > hi[k] { p[k] } else { hi[k] };
        }
    }
    let d = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    f64::from(sqrt32(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]))
}

/// `n` points drawn without replacement (partial Fisher–Yates on a PCG32 stream seeded by `seed`),
/// in draw order. Returns the whole cloud, in its order, when `n >= points.len()`.
pub fn subsample(points: &[[f32; 3]], n: usize, seed: u64) -> Vec<[f32; 3]> {
    subsample_indices(points.len(), n, seed).iter().map(|&i| points[i]).collect()
}

/// The indices [`subsample`] picks from a cloud of `len` points: `n` of `0..len` in draw order, or
/// all of them in order when `n >= len`.
pub fn subsample_indices(len: usize, n: usize, seed: u64) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..len).collect();
    if n >= len {
        return idx;
    }
    let mut rng = Pcg32::new(seed, 0x5ca1_ab1e);
    for i in 0..n {
        let j = i + rng.below((len - i) as u32) as usize;
        idx.swap(i, j);
    }
    idx.truncate(n);
    idx
}

/// The score of `points` against `goal` as the project reports it: the Sinkhorn divergence between
/// seeded subsamples of `n` points each (seed 1 for `points`, 2 for `goal`, so a goal is subsampled
/// the same way every time), or between the full clouds when `n` is 0.
pub fn score_against(
    points: &[[f32; 3]],
    goal: &[[f32; 3]],
    n: usize,
    params: &SinkhornParams,
) -> Result<f64, SinkhornError> {
    if n == 0 {
        return sinkhorn_divergence(points, goal, params);
    }
    sinkhorn_divergence(&subsample(points, n, 1), &subsample(goal, n, 2), params)
}

/// The debiased Sinkhorn divergence `S(a, b)` between two uniformly weighted clouds (metres),
/// as geomloss `SamplesLoss("sinkhorn", p=1, blur, scaling, debias=True)` (tensorized backend).
pub fn sinkhorn_divergence(
    a: &[[f32; 3]],
    b: &[[f32; 3]],
    params: &SinkhornParams,
) -> Result<f64, SinkhornError> {
    Sinkhorn::new(a, b, params)?.run()
}

/// A prepared problem: both clouds sorted into blocks, with the potential buffers reused across
/// the ε schedule.
struct Sinkhorn {
    x: Cloud,
    y: Cloud,
    params: SinkhornParams,
    eps_list: Vec<f64>,
}

impl Sinkhorn {
    fn new(a: &[[f32; 3]], b: &[[f32; 3]], params: &SinkhornParams) -> Result<Self, SinkhornError> {
        params.validate()?;
        for (name, c) in [("a", a), ("b", b)] {
            if c.is_empty() {
                return Err(SinkhornError::EmptyCloud { cloud: name });
            }
            if let Some(index) = c.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
                return Err(SinkhornError::NonFinite { cloud: name, index });
            }
        }
        let eps_list = epsilon_schedule(max_diameter(a, b), params.blur, params.scaling)?;
        Ok(Self { x: Cloud::new(a), y: Cloud::new(b), params: *params, eps_list })
    }

    fn run(&self) -> Result<f64, SinkhornError> {
        finite(self.solve().value)
    }

    /// The ε-scaling loop; returns the value and the final extrapolation's potentials (sorted order).
    fn solve(&self) -> Solution {
        let (n, m) = (self.x.n, self.y.n);
        let a_log = libm::log(1.0 / n as f64);
        let b_log = libm::log(1.0 / m as f64);
        let (x, y) = (&self.x, &self.y);
        let mut f_ba = vec![0.0; n];
        let mut g_ab = vec![0.0; m];
        let mut f_aa = vec![0.0; n];
        let mut g_bb = vec![0.0; m];
        let mut ft_ba = vec![0.0; n];
        let mut gt_ab = vec![0.0; m];
        let mut ft_aa = vec![0.0; n];
        let mut gt_bb = vec![0.0; m];
        let mut hx = vec![0.0f32; x.padded()];
        let mut hy = vec![0.0f32; y.padded()];
        let p = &self.params;

        // Initial potentials at the coarsest temperature (h = log-weights only).
        let eps0 = self.eps_list[0];
        fill_h(&mut hx, n, a_log, None, eps0);
        fill_h(&mut hy, m, b_log, None, eps0);
        softmin(eps0, y, x, &hx, p, &mut g_ab);
        softmin(eps0, x, y, &hy, p, &mut f_ba);
        softmin(eps0, x, x, &hx, p, &mut f_aa);
        softmin(eps0, y, y, &hy, p, &mut g_bb);

        // ε-scaling descent with symmetric, averaged updates.
        for &eps in &self.eps_list {
            fill_h(&mut hy, m, b_log, Some(&g_ab), eps);
            softmin(eps, x, y, &hy, p, &mut ft_ba);
            fill_h(&mut hx, n, a_log, Some(&f_ba), eps);
            softmin(eps, y, x, &hx, p, &mut gt_ab);
            fill_h(&mut hx, n, a_log, Some(&f_aa), eps);
            softmin(eps, x, x, &hx, p, &mut ft_aa);
            fill_h(&mut hy, m, b_log, Some(&g_bb), eps);
            softmin(eps, y, y, &hy, p, &mut gt_bb);
            average(&mut f_ba, &ft_ba);
            average(&mut g_ab, &gt_ab);
            average(&mut f_aa, &ft_aa);
            average(&mut g_bb, &gt_bb);
        }

        // Final plain update at ε = blur (geomloss's "last extrapolation").
        let eps = *self.eps_list.last().expect("schedule is never empty");
        fill_h(&mut hy, m, b_log, Some(&g_ab), eps);
        softmin(eps, x, y, &hy, p, &mut ft_ba);
        fill_h(&mut hx, n, a_log, Some(&f_ba), eps);
        softmin(eps, y, x, &hx, p, &mut gt_ab);
        fill_h(&mut hx, n, a_log, Some(&f_aa), eps);
        softmin(eps, x, x, &hx, p, &mut ft_aa);
        fill_h(&mut hy, m, b_log, Some(&g_bb), eps);
        softmin(eps, y, y, &hy, p, &mut gt_bb);

        let wa = 1.0 / n as f64;
        let wb = 1.0 / m as f64;
        let mut s = 0.0f64;
        for i in 0..n {
            s += wa * (ft_ba[i] - ft_aa[i]);
        }
        for j in 0..m {
            s += wb * (gt_ab[j] - gt_bb[j]);
        }
        Solution { value: s, eps, g_ab, f_aa, ft_ba, ft_aa }
    }

    /// `∂S/∂x_i` (input order) from the last extrapolation: the envelope gradient of
    /// `OT(α, β) − ½ OT(α, α)`, `Σ_j π^ab_ij ∇C(x_i, y_j) − Σ_k π^aa_ik ∇C(x_i, x_k)`, with the plans'
    /// rows `π_ij = a_i exp((h_j − C_ij)/ε + f_i/ε)` normalised by the new row potentials `f`. Exact
    /// at convergence; ε-scaling with one update per scale stops short of it (see the test). (The
    /// mean with the column-normalised plans, equal at convergence, followed the value's central
    /// differences less closely at the default blur: cosine 0.947 against 0.956.)
    fn gradient(&self, sol: &Solution) -> Vec<[f64; 3]> {
        let n = self.x.n;
        let (x, y) = (&self.x, &self.y);
        let a_log = libm::log(1.0 / n as f64);
        let b_log = libm::log(1.0 / y.n as f64);
        let eps = sol.eps;
        let base2 = |log_w: f64, pot: &[f64], len: usize| -> Vec<f32> {
            let mut h = vec![0.0f32; len];
            fill_h(&mut h, pot.len(), log_w, Some(pot), eps);
            h
        };
        // log₂ of each row's normaliser: Σ_j 2^(h_j − C_ij·log₂e/ε) = 2^(−f_i·log₂e/ε).
        let shift =
            |pot: &[f64]| -> Vec<f64> { pot.iter().map(|&v| -v * core::f64::consts::LOG2_E / eps).collect() };
        let p = &self.params;
        let ab = directions(eps, x, y, &base2(b_log, &sol.g_ab, y.padded()), &shift(&sol.ft_ba), p);
        let aa = directions(eps, x, x, &base2(a_log, &sol.f_aa, x.padded()), &shift(&sol.ft_aa), p);
        let wa = 1.0 / n as f64;
        let mut out = vec![[0.0f64; 3]; n];
        for s in 0..n {
            out[x.index[s] as usize] = core::array::from_fn(|k| wa * (ab[s][k] - aa[s][k]));
        }
        out
    }
}

/// The value and the potentials the gradient needs (sorted order).
struct Solution {
    value: f64,
    eps: f64,
    g_ab: Vec<f64>,
    f_aa: Vec<f64>,
    ft_ba: Vec<f64>,
    ft_aa: Vec<f64>,
}

/// For every row `x_i`: `Σ_j 2^(h_j − C_ij·log₂e/ε − shift_i) (x_i − y_j)/|x_i − y_j|` (`h` and
/// `shift` in base-2 exponent units, sorted order). Pairs closer than the cost's clamp have no
/// gradient (the cost is constant there); blocks whose terms all lie more than the truncation below
/// 1 are skipped (the plans' weights are at most about 1). f64 sums.
fn directions(
    eps: f64,
    rows: &Cloud,
    cols: &Cloud,
    h: &[f32],
    shift: &[f64],
    p: &SinkhornParams,
) -> Vec<[f64; 3]> {
    let hmax: Vec<f32> = h
        .chunks_exact(BLOCK)
        .map(|c| c.iter().fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m }))
        .collect();
    let k2 = core::f64::consts::LOG2_E / eps;
    let cut = f64::from(p.truncation) * core::f64::consts::LOG2_E;
    let row = |s: usize| -> [f64; 3] {
        let (px, py, pz) = (rows.xs[s], rows.ys[s], rows.zs[s]);
        let shift = shift[s];
        let mut acc = [0.0f64; 3];
        for b in 0..cols.blocks() {
            let (lo, hi) = (cols.lo[b], cols.hi[b]);
            let d2 = [0, 1, 2]
                .iter()
                .map(|&k| {
                    let q = [px, py, pz][k];
                    let g = f64::from(gap(q, q, lo[k], hi[k]));
                    g * g
                })
                .sum::<f64>();
            if f64::from(hmax[b]) - libm::sqrt(d2) * k2 - shift < -cut {
                continue;
            }
            for j in b * BLOCK..((b + 1) * BLOCK).min(cols.n) {
                let d = [
                    f64::from(px) - f64::from(cols.xs[j]),
                    f64::from(py) - f64::from(cols.ys[j]),
                    f64::from(pz) - f64::from(cols.zs[j]),
                ];
                let r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                if r2 <= f64::from(p.min_sq_distance) || r2 == 0.0 {
                    continue;
                }
                let r = libm::sqrt(r2);
                let w = libm::exp2(f64::from(h[j]) - r * k2 - shift);
                for k in 0..3 {
                    acc[k] += w * d[k] / r;
                }
            }
        }
        acc
    };
    #[cfg(feature = "rayon")]
    {
        use rayon::prelude::*;
        (0..rows.n).into_par_iter().map(row).collect()
    }
    #[cfg(not(feature = "rayon"))]
    {
        (0..rows.n).map(row).collect()
    }
}

/// The Sinkhorn divergence of [`sinkhorn_divergence`] and its gradient with respect to every point
/// of `a` (input order, metres per metre): the direction each point of `a` moves to lower the
/// score, for trajectory optimisation toward a goal cloud `b`.
pub fn sinkhorn_with_gradient(
    a: &[[f32; 3]],
    b: &[[f32; 3]],
    params: &SinkhornParams,
) -> Result<(f64, Vec<[f64; 3]>), SinkhornError> {
    let problem = Sinkhorn::new(a, b, params)?;
    let sol = problem.solve();
    let value = finite(sol.value)?;
    let g = problem.gradient(&sol);
    if g.iter().flatten().any(|v| !v.is_finite()) {
        return Err(SinkhornError::NonFiniteResult { value: f64::NAN });
    }
    Ok((value, g))
}

/// `value`, or [`SinkhornError::NonFiniteResult`] when it is NaN or infinite.
fn finite(value: f64) -> Result<f64, SinkhornError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(SinkhornError::NonFiniteResult { value })
    }
}

fn blur_message(blur: f64) -> String {
    alloc::format!("blur {blur:e}: expected a finite number ≥ {MIN_BLUR:e} m")
}

fn scaling_message(scaling: f64) -> String {
    alloc::format!("scaling {scaling}: expected a number in (0, 1)")
}

impl SinkhornParams {
    /// Check every field's range: `blur` finite and ≥ [`MIN_BLUR`], `scaling` in (0, 1),
    /// `min_sq_distance` finite and ≥ 0, `truncation` > 0 (infinity allowed).
    pub fn validate(&self) -> Result<(), SinkhornError> {
        let bad = |what: String| Err(SinkhornError::InvalidParams { what });
        if !(self.blur.is_finite() && self.blur >= MIN_BLUR) {
            return bad(blur_message(self.blur));
        }
        if !(self.scaling > 0.0 && self.scaling < 1.0) {
            return bad(scaling_message(self.scaling));
        }
        if !(self.min_sq_distance >= 0.0 && self.min_sq_distance.is_finite()) {
            return bad(alloc::format!(
                "min_sq_distance {}: expected a finite number ≥ 0",
                self.min_sq_distance
            ));
        }
        if self.truncation.is_nan() || self.truncation <= 0.0 {
            return bad(alloc::format!(
                "truncation {}: expected a number > 0 (or infinity)",
                self.truncation
            ));
        }
        Ok(())
    }
}

/// `h_j = (log w + pot_j / ε) · log₂e` (base-2 exponent units) in sorted order (f32; `pot = None`
/// means zero potentials), `-inf` on the padding.
fn fill_h(h: &mut [f32], n: usize, log_w: f64, pot: Option<&[f64]>, eps: f64) {
    match pot {
        Some(pot) => {
            for (hj, &pj) in h[..n].iter_mut().zip(pot) {
                *hj = ((log_w + pj / eps) * core::f64::consts::LOG2_E) as f32;
            }
        }
        None => h[..n].fill((log_w * core::f64::consts::LOG2_E) as f32),
    }
    h[n..].fill(f32::NEG_INFINITY);
}

fn average(f: &mut [f64], ft: &[f64]) {
    for (a, &b) in f.iter_mut().zip(ft) {
        *a = 0.5 * (*a + b);
    }
}

/// A cloud sorted along a Morton curve, in structure-of-arrays blocks of [`BLOCK`] points.
struct Cloud {
    n: usize,
    /// Input index of each sorted point.
    index: Vec<u32>,
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Per-block bounding boxes (valid points only).
    lo: Vec<[f32; 3]>,
    hi: Vec<[f32; 3]>,
}

impl Cloud {
    fn new(points: &[[f32; 3]]) -> Self {
        let n = points.len();
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let mut keyed: Vec<(u32, u32)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let mut q = [0u32; 3];
                for k in 0..3 {
                    let ext = hi[k] - lo[k];
                    let t = if ext > 0.0 { (p[k] - lo[k]) / ext } else { 0.0 };
                    q[k] = ((t * 1023.0) as u32).min(1023);
                }
                (morton3(q), i as u32)
            })
            .collect();
        keyed.sort_unstable();
        let nb = n.div_ceil(BLOCK);
        let padded = nb * BLOCK;
        let mut xs = vec![0.0; padded];
        let mut ys = vec![0.0; padded];
        let mut zs = vec![0.0; padded];
        for s in 0..padded {
            let p = points[keyed[s.min(n - 1)].1 as usize];
            xs[s] = p[0];
            ys[s] = p[1];
            zs[s] = p[2];
        }
        let mut blo = Vec::with_capacity(nb);
        let mut bhi = Vec::with_capacity(nb);
        for b in 0..nb {
            let mut l = [f32::INFINITY; 3];
            let mut h = [f32::NEG_INFINITY; 3];
            for s in b * BLOCK..((b + 1) * BLOCK).min(n) {
                let p = [xs[s], ys[s], zs[s]];
                for k in 0..3 {
                    l[k] = l[k].min(p[k]);
                    h[k] = h[k].max(p[k]);
                }
            }
            blo.push(l);
            bhi.push(h);
        }
        let index = keyed.iter().map(|k| k.1).collect();
        Self { n, index, xs, ys, zs, lo: blo, hi: bhi }
    }

    fn blocks(&self) -> usize {
        self.lo.len()
    }

    fn padded(&self) -> usize {
        self.xs.len()
    }
}

fn morton3(q: [u32; 3]) -> u32 {
    fn spread(mut v: u32) -> u32 {
        v &= 0x3ff;
        v = (v | (v << 16)) & 0x0300_00ff;
        v = (v | (v << 8)) & 0x0300_f00f;
        v = (v | (v << 4)) & 0x030c_30c3;
        v = (v | (v << 2)) & 0x0924_9249;
        v
    }
    spread(q[0]) | (spread(q[1]) << 1) | (spread(q[2]) << 2)
}

#[inline(always)]
fn sqrt32(x: f32) -> f32 {
    #[cfg(feature = "std")]
    {
        x.sqrt()
    }
    #[cfg(not(feature = "std"))]
    {
        libm::sqrtf(x)
    }
}

/// `2^x` in f32 for `x <= SAFE`: round `x` to the nearest integer `n` (magic-number trick),
/// a degree-5 polynomial for `2^r`, `|r| <= 1/2` (relative error < 2e-7), times `2^n` built
/// from its bits. Below -126 it returns `2^-126`-ish (negligible next to the row's largest term, 1).
/// Plain adds and multiplies only (no FMA), so it gives the same bits on every target and
/// vectorises.
#[inline(always)]
fn pow2(x: f32) -> f32 {
    const LO: f32 = -126.0;
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23: adding it rounds to an integer in the mantissa
    let x = if x < LO { LO } else { x };
    let t = x + MAGIC;
    let n = t - MAGIC;
    let ni = (t.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    let r = x - n;
    // Degree-5 fit of 2^r on [−1/2, 1/2] with the constant fixed at 1 (Lawson's weighted least
    // squares on the relative error): 1.8e-7 in f32, as good as degree-6 Taylor, one step cheaper.
    let mut p = 1.326_472_7e-3f32;
    p = p * r + 9.671_513e-3;
    p = p * r + 5.550_733_6e-2;
    p = p * r + 2.402_224_2e-1;
    p = p * r + f32::from_bits(0x3f31_7215); // 0.693_147_0, three ulps below ln 2: the fit's value
    let e = p * r + 1.0;
    e * f32::from_bits((ni.wrapping_add(127) as u32) << 23)
}

/// Largest exponent (base 2) above the running shift that a single-pass block may hold before it
/// is recomputed with a new shift.
const SAFE: f32 = 64.0;

/// Everything one row group needs, shared by every SIMD flavour of the kernel.
struct Kernel<'a> {
    rows: &'a Cloud,
    cols: &'a Cloud,
    h: &'a [f32],
    hmax: &'a [f32],
    /// `log₂e / ε`: cost to base-2 exponent.
    k2: f32,
    eps: f64,
    min_sq: f32,
    cut: f32,
}

/// `out_i = −ε log Σ_j exp(h_j − C(x_i, y_j)/ε)` for every row `x_i` of `rows` (sorted order).
fn softmin(eps: f64, rows: &Cloud, cols: &Cloud, h: &[f32], p: &SinkhornParams, out: &mut [f64]) {
    softmin_with(eps, rows, cols, h, p, out, run_group)
}

type GroupFn = fn(&Kernel<'_>, usize, &mut [f64], &mut [f32], &mut [u32]);

/// [`softmin`] with a chosen row-group kernel (the SIMD dispatcher, or the portable one in tests).
fn softmin_with(
    eps: f64,
    rows: &Cloud,
    cols: &Cloud,
    h: &[f32],
    p: &SinkhornParams,
    out: &mut [f64],
    group: GroupFn,
) {
    debug_assert_eq!(h.len(), cols.padded());
    let hmax: Vec<f32> = h
        .chunks_exact(BLOCK)
        .map(|c| c.iter().fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m }))
        .collect();
    let k = Kernel {
        rows,
        cols,
        h,
        hmax: &hmax,
        k2: (core::f64::consts::LOG2_E / eps) as f32,
        eps,
        min_sq: p.min_sq_distance,
        cut: p.truncation * core::f32::consts::LOG2_E,
    };
    let nb = cols.blocks();
    #[cfg(feature = "rayon")]
    {
        use rayon::prelude::*;
        out.par_chunks_mut(BLOCK).enumerate().for_each_init(
            || (vec![0.0f32; nb], vec![0u32; nb]),
            |(ub, order), (g, o)| group(&k, g, o, ub, order),
        );
    }
    #[cfg(not(feature = "rayon"))]
    {
        let mut ub = vec![0.0f32; nb];
        let mut order = vec![0u32; nb];
        for (g, o) in out.chunks_mut(BLOCK).enumerate() {
            group(&k, g, o, &mut ub, &mut order);
        }
    }
}

fn run_group(k: &Kernel<'_>, g: usize, out: &mut [f64], ub: &mut [f32], order: &mut [u32]) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above).
            unsafe { group_avx512(k, g, out, ub, order) };
            return;
        }
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { group_avx2(k, g, out, ub, order) };
            return;
        }
    }
    group_generic(k, g, out, ub, order);
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx512f")]
unsafe fn group_avx512(k: &Kernel<'_>, g: usize, out: &mut [f64], ub: &mut [f32], order: &mut [u32]) {
    group_generic(k, g, out, ub, order)
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
unsafe fn group_avx2(k: &Kernel<'_>, g: usize, out: &mut [f64], ub: &mut [f32], order: &mut [u32]) {
    group_generic(k, g, out, ub, order)
}

#[inline(always)]
fn gap(lo: f32, hi: f32, l2: f32, h2: f32) -> f32 {
    let a = l2 - hi;
    let b = lo - h2;
    let m = if a > b { a } else { b };
    if m > 0.0 {
        m
    } else {
        0.0
    }
}

#[inline(always)]
fn group_generic(k: &Kernel<'_>, g: usize, out: &mut [f64], ub: &mut [f32], order: &mut [u32]) {
    let rows = k.rows;
    let cols = k.cols;
    let (glo, ghi) = (rows.lo[g], rows.hi[g]);
    // Upper bound of every exponent in each column block, for the whole row group.
    for (b, u) in ub.iter_mut().enumerate() {
        let (lo, hi) = (cols.lo[b], cols.hi[b]);
        let dx = gap(glo[0], ghi[0], lo[0], hi[0]);
        let dy = gap(glo[1], ghi[1], lo[1], hi[1]);
        let dz = gap(glo[2], ghi[2], lo[2], hi[2]);
        let d2 = dx * dx + dy * dy + dz * dz;
        let d2 = if d2 < k.min_sq { k.min_sq } else { d2 };
        *u = k.hmax[b] - sqrt32(d2) * k.k2;
    }
    for (i, o) in order.iter_mut().enumerate() {
        *o = i as u32;
    }
    order.sort_unstable_by(|&p, &q| ub[q as usize].total_cmp(&ub[p as usize]).then(p.cmp(&q)));

    // Every point of the row group lies within `diam` of the group's box corner-to-corner, so its
    // own bound on a column block is at least the group's bound minus `diam·k2`: where that still
    // clears the cut (with a margin of one exponent unit for rounding) the per-row test is skipped
    // — it could not skip the block.
    let diam = {
        let d = [ghi[0] - glo[0], ghi[1] - glo[1], ghi[2] - glo[2]];
        sqrt32(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) * k.k2 + 1.0
    };
    let mut buf = [0.0f32; BLOCK];
    for (r, o) in out.iter_mut().enumerate() {
        let s = g * BLOCK + r;
        let p = [rows.xs[s], rows.ys[s], rows.zs[s]];
        let (m, acc) = row(k, order, ub, p, diam, &mut buf);
        *o = -k.eps * (f64::from(m) * core::f64::consts::LN_2 + libm::log(reduce_lanes(acc)));
    }
}

/// Whether column block `b` can be skipped for the row point `p`: its exponents' upper bound from
/// the distance of `p` to the block's box lies more than the cut below the running maximum `m`.
#[inline(always)]
fn row_skips(k: &Kernel<'_>, b: usize, p: [f32; 3], m: f32) -> bool {
    let (lo, hi) = (k.cols.lo[b], k.cols.hi[b]);
    let dx = gap(p[0], p[0], lo[0], hi[0]);
    let dy = gap(p[1], p[1], lo[1], hi[1]);
    let dz = gap(p[2], p[2], lo[2], hi[2]);
    let d2 = dx * dx + dy * dy + dz * dz;
    let d2 = if d2 < k.min_sq { k.min_sq } else { d2 };
    k.hmax[b] - sqrt32(d2) * k.k2 < m - k.cut
}

/// One row's shift (base-2 exponent) and f64 lane sums: the first block evaluated sets the shift;
/// later blocks take one pass with it, and one holding a term more than [`SAFE`] above it is redone
/// in two passes with a raised shift.
#[inline(always)]
fn row(
    k: &Kernel<'_>,
    order: &[u32],
    ub: &[f32],
    p: [f32; 3],
    diam: f32,
    buf: &mut [f32; BLOCK],
) -> (f32, [f64; LANES]) {
    let cols = k.cols;
    let (px, py, pz) = (p[0], p[1], p[2]);
    let mut m = f32::NEG_INFINITY;
    let mut acc = [0.0f64; LANES];
    for &b in order.iter() {
        let b = b as usize;
        if ub[b] < m - k.cut {
            break;
        }
        if ub[b] - diam < m - k.cut && row_skips(k, b, p, m) {
            continue;
        }
        let range = b * BLOCK..(b + 1) * BLOCK;
        let (xs, ys, zs, h) =
            (&cols.xs[range.clone()], &cols.ys[range.clone()], &cols.zs[range.clone()], &k.h[range]);
        if m > f32::NEG_INFINITY {
            let (part, over) = block_single(px, py, pz, xs, ys, zs, h, k.k2, k.min_sq, m);
            if !over {
                for l in 0..LANES {
                    acc[l] += f64::from(part[l]);
                }
                continue;
            }
        }
        let bm = block_exponents(px, py, pz, xs, ys, zs, h, k.k2, k.min_sq, buf);
        if bm > m {
            if m > f32::NEG_INFINITY {
                let scale = f64::from(pow2(m - bm));
                for a in &mut acc {
                    *a *= scale;
                }
            }
            m = bm;
        }
        block_sum(buf, m, &mut acc);
    }
    (m, acc)
}

/// Sum of the lanes in a fixed pairwise order.
#[inline(always)]
fn reduce_lanes(mut acc: [f64; LANES]) -> f64 {
    let mut w = LANES / 2;
    while w > 0 {
        for l in 0..w {
            acc[l] += acc[l + w];
        }
        w /= 2;
    }
    acc[0]
}

/// Writes the base-2 exponents `h_j − C(p, y_j)·log₂e/ε` of one block into `buf`; returns their
/// maximum.
#[inline(always)]
fn block_exponents(
    px: f32,
    py: f32,
    pz: f32,
    xs: &[f32],
    ys: &[f32],
    zs: &[f32],
    h: &[f32],
    k2: f32,
    min_sq: f32,
    buf: &mut [f32; BLOCK],
) -> f32 {
    let (xs, ys, zs, h) = (&xs[..BLOCK], &ys[..BLOCK], &zs[..BLOCK], &h[..BLOCK]);
    for j in 0..BLOCK {
        let dx = xs[j] - px;
        let dy = ys[j] - py;
        let dz = zs[j] - pz;
        let d2 = dx * dx + dy * dy + dz * dz;
        let d2 = if d2 < min_sq { min_sq } else { d2 };
        buf[j] = h[j] - sqrt32(d2) * k2;
    }
    let mut mx = [f32::NEG_INFINITY; LANES];
    for c in buf.chunks_exact(LANES) {
        for l in 0..LANES {
            mx[l] = if c[l] > mx[l] { c[l] } else { mx[l] };
        }
    }
    let mut w = LANES / 2;
    while w > 0 {
        for l in 0..w {
            mx[l] = if mx[l + w] > mx[l] { mx[l + w] } else { mx[l] };
        }
        w /= 2;
    }
    mx[0]
}

/// `acc_l += Σ 2^(buf_j − m)` over the block's entries `j ≡ l (mod LANES)`: f32 partial sums
/// of a few terms, added into the f64 lanes.
#[inline(always)]
fn block_sum(buf: &[f32; BLOCK], m: f32, acc: &mut [f64; LANES]) {
    let mut part = [0.0f32; LANES];
    for c in buf.chunks_exact(LANES) {
        for l in 0..LANES {
            part[l] += pow2(c[l] - m);
        }
    }
    for l in 0..LANES {
        acc[l] += f64::from(part[l]);
    }
}

/// One pass over a block with shift `m`: the f32 lane partial sums of `2^(w_j − m)` and the largest
/// `w_j − m` (when it exceeds [`SAFE`] the partial sums are meaningless and the caller redoes the
/// block).
#[inline(always)]
fn block_single(
    px: f32,
    py: f32,
    pz: f32,
    xs: &[f32],
    ys: &[f32],
    zs: &[f32],
    h: &[f32],
    k2: f32,
    min_sq: f32,
    m: f32,
) -> ([f32; LANES], bool) {
    let (xs, ys, zs, h) = (&xs[..BLOCK], &ys[..BLOCK], &zs[..BLOCK], &h[..BLOCK]);
    let mut part = [0.0f32; LANES];
    let mut mx = [f32::NEG_INFINITY; LANES];
    for c in 0..BLOCK / LANES {
        for l in 0..LANES {
            let j = c * LANES + l;
            let dx = xs[j] - px;
            let dy = ys[j] - py;
            let dz = zs[j] - pz;
            let d2 = dx * dx + dy * dy + dz * dz;
            let d2 = if d2 < min_sq { min_sq } else { d2 };
            let x = (h[j] - sqrt32(d2) * k2) - m;
            mx[l] = if x > mx[l] { x } else { mx[l] };
            part[l] += pow2(x);
        }
    }
    let mut over = 0u32;
    for x in mx {
        over |= u32::from(x > SAFE);
    }
    (part, over != 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize, seed: u64, lo: [f32; 3], hi: [f32; 3]) -> Vec<[f32; 3]> {
        let mut r = Pcg32::new(seed, 11);
        (0..n)
            .map(|_| [r.range_f32(lo[0], hi[0]), r.range_f32(lo[1], hi[1]), r.range_f32(lo[2], hi[2])])
            .collect()
    }

    fn s(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
        sinkhorn_divergence(a, b, &SinkhornParams::default()).unwrap()
    }

    #[test]
    fn gradient_matches_central_differences() {
        // The envelope gradient from the last extrapolation's plans against central differences
        // of the value (h = 1e-3 m). Converged (blur 0.01, scaling 0.95: 60 updates) they must
        // agree within 3 %: that checks the formula. With one update per scale (scaling 0.5) the
        // value also depends on the unconverged path and, at blur 1e-4, is rough at 1e-3 m
        // (assignments switch): there the gradient must still point the same way (measured:
        // cosine 0.987 / 0.956, norm ratio 0.93 / 0.92).
        let a = cloud(120, 21, [0.3, 0.0, 0.3], [0.5, 0.1, 0.5]);
        let b = cloud(100, 22, [0.35, 0.05, 0.32], [0.6, 0.15, 0.52]);
        for (blur, scaling, min_cos, ratio) in
            [(1e-2, 0.95, 0.995, 0.97..1.03), (1e-2, 0.5, 0.98, 0.88..1.12), (1e-4, 0.5, 0.94, 0.85..1.15)]
        {
            let p = SinkhornParams { blur, scaling, ..SinkhornParams::default() };
            let val = |a: &[[f32; 3]]| sinkhorn_divergence(a, &b, &p).unwrap();
            let (v, g) = sinkhorn_with_gradient(&a, &b, &p).unwrap();
            assert_eq!(v.to_bits(), val(&a).to_bits(), "same value as sinkhorn_divergence");
            let h = 1e-3f32;
            let (mut dot, mut nf, mut ng) = (0.0, 0.0, 0.0);
            for i in (0..a.len()).step_by(7) {
                for k in 0..3 {
                    let (mut plus, mut minus) = (a.clone(), a.clone());
                    plus[i][k] += h;
                    minus[i][k] -= h;
                    let fd = (val(&plus) - val(&minus)) / (2.0 * f64::from(h));
                    dot += fd * g[i][k];
                    nf += fd * fd;
                    ng += g[i][k] * g[i][k];
                }
            }
            let cos = dot / (nf.sqrt() * ng.sqrt());
            let scale = (ng / nf).sqrt();
            assert!(cos > min_cos && ratio.contains(&scale), "blur {blur}: cosine {cos}, norm ratio {scale}");
            // Moving a against the gradient lowers the score.
            let step: Vec<[f32; 3]> =
                a.iter().zip(&g).map(|(p, d)| [0, 1, 2].map(|k| p[k] - 0.5 * d[k] as f32)).collect();
            assert!(val(&step) < v, "blur {blur}: {} vs {v}", val(&step));
        }
    }

    #[test]
    fn epsilon_schedule_matches_numpy() {
        // numpy 2.4: [np.exp(e) for e in np.arange(np.log(d), np.log(1e-4), np.log(0.5))]
        // for d = 0.5303300858899106: 13 values, first 0x1.0f876ccdf6cd9p-1, last 0x1.0f876ccdf6ce6p-13.
        let d = 0.530_330_085_889_910_6;
        let e = epsilon_schedule(d, 1e-4, 0.5).unwrap();
        assert_eq!(e.len(), 13 + 2);
        assert_eq!(e[0], d);
        assert_eq!(*e.last().unwrap(), 1e-4);
        let first = f64::from_bits(0x3fe0_f876_ccdf_6cd9);
        let last = f64::from_bits(0x3f20_f876_ccdf_6ce6);
        assert!((e[1] / first - 1.0).abs() < 4e-16, "{:e}", e[1]);
        assert!((e[13] / last - 1.0).abs() < 4e-16, "{:e} vs {last:e}", e[13]);
        // d = sqrt(3): 15 values, d = 0.3: 12 values.
        assert_eq!(epsilon_schedule(3f64.sqrt(), 1e-4, 0.5).unwrap().len(), 15 + 2);
        assert_eq!(epsilon_schedule(0.3, 1e-4, 0.5).unwrap().len(), 12 + 2);
        // Below the blur: only the blur itself (twice, as the loop and the final step use it).
        assert_eq!(epsilon_schedule(0.0, 1e-4, 0.5).unwrap(), vec![1e-4, 1e-4]);
    }

    #[test]
    fn pow2_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -125.0f32;
        while x <= SAFE {
            let want = libm::exp2(f64::from(x));
            let got = f64::from(pow2(x));
            worst = worst.max((got - want).abs() / want);
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst:e}");
        assert_eq!(pow2(0.0), 1.0);
        assert_eq!(pow2(-3.0), 0.125);
        assert!(pow2(f32::NEG_INFINITY) < 1e-37);
    }

    #[test]
    fn identical_clouds_give_zero() {
        let a = cloud(400, 1, [0.3, 0.0, 0.3], [0.7, 0.2, 0.7]);
        let v = s(&a, &a);
        assert!(v.abs() < 1e-6, "S(a, a) = {v:e}");
    }

    #[test]
    fn rigid_translation_gives_its_length() {
        // W1 between a cloud and its translate is exactly |t|. geomloss's one-update-per-scale
        // ε-scaling stops short of convergence for p = 1 and lands somewhat below (its own value on
        // the fixture's 300-point box translated by 3.7 cm is 0.82 |t|); ours must do the same.
        let a = cloud(400, 2, [0.3, 0.0, 0.3], [0.7, 0.2, 0.7]);
        for t in [[0.01f32, 0.0, 0.0], [0.02, 0.03, -0.01], [0.05, 0.0, 0.0], [0.0, 0.0, 0.1]] {
            let b: Vec<[f32; 3]> = a.iter().map(|p| [p[0] + t[0], p[1] + t[1], p[2] + t[2]]).collect();
            let len = f64::from((t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt());
            let v = s(&a, &b);
            assert!(v / len > 0.7 && v / len < 1.01, "S = {v} for |t| = {len}");
        }
    }

    #[test]
    fn symmetric_in_its_arguments() {
        let a = cloud(300, 3, [0.3, 0.0, 0.3], [0.7, 0.2, 0.7]);
        let b = cloud(250, 4, [0.4, 0.1, 0.2], [0.6, 0.3, 0.6]);
        let (ab, ba) = (s(&a, &b), s(&b, &a));
        assert!(ab > 0.05, "{ab}");
        assert!((ab - ba).abs() < 1e-6 * ab, "{ab} vs {ba}");
    }

    #[test]
    fn truncation_changes_nothing_visible() {
        let a = cloud(300, 5, [0.3, 0.0, 0.3], [0.7, 0.2, 0.7]);
        let b = cloud(300, 6, [0.35, 0.05, 0.3], [0.75, 0.25, 0.6]);
        let exact = SinkhornParams { truncation: f32::INFINITY, ..SinkhornParams::default() };
        let t = s(&a, &b);
        let e = sinkhorn_divergence(&a, &b, &exact).unwrap();
        assert!((t - e).abs() < 1e-9 * e, "{t} vs {e}");
    }

    #[test]
    fn clamp_of_the_self_cost_matters_like_geomloss() {
        // With geomloss's tensorized clamp C(x, x) = 1e-4 the value differs from the unclamped cost
        // by about the blur: both are computed, and they are not the same.
        let a = cloud(200, 7, [0.3, 0.0, 0.3], [0.7, 0.2, 0.7]);
        let b = cloud(200, 8, [0.3, 0.0, 0.3], [0.7, 0.2, 0.7]);
        let raw = SinkhornParams { min_sq_distance: 0.0, ..SinkhornParams::default() };
        let v = s(&a, &b);
        let w = sinkhorn_divergence(&a, &b, &raw).unwrap();
        assert!((v - w).abs() > 1e-7 && (v - w).abs() < 1e-3, "{v} vs {w}");
    }

    #[test]
    fn bad_inputs_are_named() {
        let a = cloud(10, 9, [0.0; 3], [1.0; 3]);
        let p = SinkhornParams::default();
        assert_eq!(sinkhorn_divergence(&[], &a, &p), Err(SinkhornError::EmptyCloud { cloud: "a" }));
        assert_eq!(sinkhorn_divergence(&a, &[], &p), Err(SinkhornError::EmptyCloud { cloud: "b" }));
        let mut b = a.clone();
        b[4][1] = f32::NAN;
        assert_eq!(sinkhorn_divergence(&a, &b, &p), Err(SinkhornError::NonFinite { cloud: "b", index: 4 }));
        let q = SinkhornParams { scaling: 1.0, ..p };
        assert!(matches!(sinkhorn_divergence(&a, &a, &q), Err(SinkhornError::InvalidParams { .. })));
    }

    #[test]
    fn epsilon_schedule_is_bounded_by_construction() {
        // A diameter whose f32 squares overflowed (points near 1e30) used to give `inf as usize`
        // temperatures; now every out-of-range radius is an error, and the length is capped.
        let p = SinkhornParams::default();
        for d in [f64::INFINITY, f64::NAN, 1e27] {
            assert!(
                matches!(epsilon_schedule(d, p.blur, p.scaling), Err(SinkhornError::Diameter { .. })),
                "{d}"
            );
        }
        assert!(matches!(epsilon_schedule(1.0, 1e-39, 0.5), Err(SinkhornError::InvalidParams { .. })));
        assert!(matches!(epsilon_schedule(1.0, f64::NAN, 0.5), Err(SinkhornError::InvalidParams { .. })));
        assert!(matches!(epsilon_schedule(1.0, 1e-4, 1.0 - 1e-15), Err(SinkhornError::Diameter { .. })));
        assert!(epsilon_schedule(1.0, 1e-4, 0.99).unwrap().len() <= MAX_SCHEDULE + 2);
    }

    #[test]
    fn points_near_1e30_return_promptly() {
        // Finite coordinates whose differences' squares overflow f32: an error naming the diameter,
        // at once (this used to allocate without bound and never end).
        let a = cloud(50, 14, [0.0; 3], [1.0; 3]);
        let far: Vec<[f32; 3]> = a.iter().map(|p| [p[0] * 1e30, p[1], -p[2] * 1e30]).collect();
        let e = sinkhorn_divergence(&a, &far, &SinkhornParams::default()).unwrap_err();
        assert!(matches!(e, SinkhornError::Diameter { diameter, .. } if diameter.is_infinite()), "{e}");
        assert!(e.to_string().contains("diameter inf m"), "{e}");
        // All points at one place near 1e30: a finite value (zero), not a hang.
        let one = vec![[1e30f32, 1e30, 1e30]; 10];
        let v = sinkhorn_divergence(&one, &one, &SinkhornParams::default()).unwrap();
        assert!(v.is_finite(), "{v}");
    }

    #[test]
    fn a_blur_below_the_minimum_is_refused() {
        // blur 1e-39 made log₂e/ε infinite in f32 and the score NaN (printed as `null`).
        let a = cloud(30, 15, [0.0; 3], [1.0; 3]);
        let b = cloud(30, 16, [0.0; 3], [1.0; 3]);
        for blur in [1e-39, 0.0, -1.0, f64::NAN, f64::INFINITY, MIN_BLUR / 2.0] {
            let p = SinkhornParams { blur, ..SinkhornParams::default() };
            let e = sinkhorn_divergence(&a, &b, &p).unwrap_err();
            assert!(matches!(e, SinkhornError::InvalidParams { .. }), "blur {blur}: {e}");
            assert!(e.to_string().contains("blur"), "{e}");
            assert!(p.validate().is_err());
        }
        let p = SinkhornParams { blur: MIN_BLUR, ..SinkhornParams::default() };
        assert!(sinkhorn_divergence(&a, &b, &p).unwrap().is_finite());
        assert_eq!(SinkhornParams::default().validate(), Ok(()));
    }

    #[test]
    fn a_nan_point_is_refused_with_its_index() {
        let a = cloud(20, 17, [0.0; 3], [1.0; 3]);
        let mut b = a.clone();
        b[13][2] = f32::NAN;
        let e = sinkhorn_divergence(&b, &a, &SinkhornParams::default()).unwrap_err();
        assert_eq!(e, SinkhornError::NonFinite { cloud: "a", index: 13 });
        assert_eq!(e.to_string(), "point 13 of cloud a has a non-finite coordinate");
        b[13][2] = f32::INFINITY;
        assert_eq!(
            sinkhorn_with_gradient(&a, &b, &SinkhornParams::default()).unwrap_err(),
            SinkhornError::NonFinite { cloud: "b", index: 13 }
        );
    }

    #[test]
    fn subsample_is_seeded_and_without_replacement() {
        let a: Vec<[f32; 3]> = (0..1000).map(|i| [i as f32, 0.0, 0.0]).collect();
        let s1 = subsample(&a, 100, 3);
        assert_eq!(s1, subsample(&a, 100, 3));
        assert_ne!(s1, subsample(&a, 100, 4));
        let mut ids: Vec<u32> = s1.iter().map(|p| p[0] as u32).collect();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), 100);
        assert_eq!(subsample(&a, 5000, 3), a);
    }

    #[test]
    fn simd_and_portable_kernels_give_the_same_bits() {
        fn portable(k: &Kernel<'_>, g: usize, o: &mut [f64], ub: &mut [f32], order: &mut [u32]) {
            group_generic(k, g, o, ub, order)
        }
        let a = Cloud::new(&cloud(300, 12, [0.3, 0.0, 0.3], [0.7, 0.2, 0.7]));
        let b = Cloud::new(&cloud(200, 13, [0.4, 0.1, 0.2], [0.6, 0.3, 0.6]));
        let p = SinkhornParams::default();
        let mut r = Pcg32::new(1, 2);
        let pot: Vec<f64> = (0..b.n).map(|_| 0.05 * r.uniform_f64()).collect();
        for eps in [0.5, 0.01, 1e-4] {
            let mut h = vec![0.0f32; b.padded()];
            fill_h(&mut h, b.n, -5.3, Some(&pot), eps);
            let mut o1 = vec![0.0; a.n];
            let mut o2 = vec![0.0; a.n];
            softmin_with(eps, &a, &b, &h, &p, &mut o1, run_group);
            softmin_with(eps, &a, &b, &h, &p, &mut o2, portable);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&o1), bits(&o2), "eps {eps}");
        }
    }

    #[cfg(feature = "rayon")]
    #[test]
    fn one_and_two_threads_give_the_same_bits() {
        let a = cloud(700, 10, [0.3, 0.0, 0.3], [0.7, 0.2, 0.7]);
        let b = cloud(650, 11, [0.4, 0.1, 0.2], [0.6, 0.3, 0.6]);
        let run =
            |t: usize| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap().install(|| s(&a, &b));
        assert_eq!(run(1).to_bits(), run(2).to_bits());
        assert_eq!(run(1).to_bits(), run(3).to_bits());
    }
}
