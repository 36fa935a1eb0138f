//! The quadratic B-spline interpolation kernel of MLS-MPM: for a particle at `x`, the base node
//! `floor(x/dx − 0.5)`, the fractional offset `fx = x/dx − base` ∈ [0.5, 1.5), and per axis the three
//! weights `0.5(1.5 − fx)²`, `0.75 − (fx − 1)²`, `0.5(fx − 0.5)²` and their derivatives.

use super::real::{Real, V3};

/// The 3×3×3 stencil of one particle.
#[derive(Clone, Copy, Debug)]
pub struct Stencil<T> {
    /// Lowest grid node touched, per axis.
    pub base: [i32; 3],
    /// `x/dx − base`, per axis.
    pub fx: V3<T>,
    /// `w[axis][i]`: weight of node `base + i` along `axis`.
    pub w: [[T; 3]; 3],
    /// `dw[axis][i]`: derivative of `w[axis][i]` with respect to `fx[axis]`.
    pub dw: [[T; 3]; 3],
}

/// The base node of a particle at `x` (the same formula everywhere, so binning and kernels agree).
#[inline(always)]
pub fn base_node<T: Real>(x: V3<T>, inv_dx: T) -> [i32; 3] {
    let h = T::from_f64(0.5);
    [0, 1, 2].map(|a| (x.0[a] * inv_dx - h).floor_i32())
}

/// The stencils of `L` particles that share a base node, one per SIMD lane: entry `[..][lane]`.
/// Every lane gets exactly the bits [`Stencil::new`] gives that particle.
#[derive(Clone, Copy, Debug)]
pub struct LaneStencil<T, const L: usize> {
    /// `x/dx − base`, per axis.
    pub fx: [[T; L]; 3],
    /// `w[axis][i]`: weight of node `base + i` along `axis`.
    pub w: [[[T; L]; 3]; 3],
    /// `dw[axis][i]`: derivative of `w[axis][i]` with respect to `fx[axis]`.
    pub dw: [[[T; L]; 3]; 3],
}

impl<T: Real, const L: usize> LaneStencil<T, L> {
    /// The stencils of particles at `x[axis][lane]`, all with base node `base`.
    #[inline(always)]
    pub fn new(x: &[[T; L]; 3], base: [i32; 3], inv_dx: T) -> Self {
        Self::new_with_base(x, &base.map(|b| [b; L]), inv_dx)
    }

    /// The stencils of particles at `x[axis][lane]` with base nodes `base[axis][lane]`.
    #[inline(always)]
    pub fn new_with_base(x: &[[T; L]; 3], base: &[[i32; L]; 3], inv_dx: T) -> Self {
        let c = |a: f64| T::from_f64(a);
        let mut fx = [[T::ZERO; L]; 3];
        let mut w = [[[T::ZERO; L]; 3]; 3];
        let mut dw = [[[T::ZERO; L]; 3]; 3];
        for a in 0..3 {
            for l in 0..L {
                // The operations of `Stencil::new`, lane by lane.
                let f = x[a][l] * inv_dx - T::from_i32(base[a][l]);
                fx[a][l] = f;
                let t0 = c(1.5) - f;
                let t1 = f - c(1.0);
                let t2 = f - c(0.5);
                w[a][0][l] = c(0.5) * t0 * t0;
                w[a][1][l] = c(0.75) - t1 * t1;
                w[a][2][l] = c(0.5) * t2 * t2;
                dw[a][0][l] = -t0;
                dw[a][1][l] = c(-2.0) * t1;
                dw[a][2][l] = t2;
            }
        }
        Self { fx, w, dw }
    }
}

impl<T: Real> Stencil<T> {
    /// The stencil of a particle at `x`.
    #[inline(always)]
    pub fn new(x: V3<T>, inv_dx: T) -> Self {
        let base = base_node(x, inv_dx);
        let c = |a: f64| T::from_f64(a);
        let mut fx = V3::zero();
        let mut w = [[T::ZERO; 3]; 3];
        let mut dw = [[T::ZERO; 3]; 3];
        for a in 0..3 {
            let f = x.0[a] * inv_dx - T::from_i32(base[a]);
            fx.0[a] = f;
            let t0 = c(1.5) - f;
            let t1 = f - c(1.0);
            let t2 = f - c(0.5);
            w[a] = [c(0.5) * t0 * t0, c(0.75) - t1 * t1, c(0.5) * t2 * t2];
            dw[a] = [-t0, c(-2.0) * t1, t2];
        }
        Self { base, fx, w, dw }
    }

    /// Weight of node `base + (i, j, k)`.
    #[inline(always)]
    pub fn weight(&self, i: usize, j: usize, k: usize) -> T {
        self.w[0][i] * self.w[1][j] * self.w[2][k]
    }

    /// Gradient of [`Stencil::weight`] with respect to the particle position (includes `1/dx`).
    #[inline(always)]
    pub fn weight_grad(&self, i: usize, j: usize, k: usize, inv_dx: T) -> V3<T> {
        let w = &self.w;
        let d = &self.dw;
        V3([
            d[0][i] * w[1][j] * w[2][k] * inv_dx,
            w[0][i] * d[1][j] * w[2][k] * inv_dx,
            w[0][i] * w[1][j] * d[2][k] * inv_dx,
        ])
    }

    /// `(i, j, k) − fx`: the node offset in cells.
    #[inline(always)]
    pub fn offset(&self, i: usize, j: usize, k: usize) -> V3<T> {
        V3([
            T::from_i32(i as i32) - self.fx.0[0],
            T::from_i32(j as i32) - self.fx.0[1],
            T::from_i32(k as i32) - self.fx.0[2],
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_partition_unity_and_reproduce_position() {
        let inv_dx = 64.0f64;
        for &x in &[0.3f64, 0.30001, 0.5 / 64.0 * 9.3, 0.123456] {
            let p = V3([x, x * 1.1, x * 0.9]);
            let s = Stencil::new(p, inv_dx);
            let mut sum = 0.0;
            let mut first = V3::zero();
            for i in 0..3 {
                for j in 0..3 {
                    for k in 0..3 {
                        let w = s.weight(i, j, k);
                        sum += w;
                        first += s.offset(i, j, k).scale(w);
                    }
                }
            }
            assert!((sum - 1.0).abs() < 1e-12);
            // Σ w (i − fx) = 0: the kernel reproduces linear functions.
            assert!(first.norm() < 1e-12);
            // Derivative check.
            let h = 1e-7;
            let g = s.weight_grad(0, 1, 2, inv_dx);
            for a in 0..3 {
                let mut pp = p;
                pp.0[a] += h;
                let mut pm = p;
                pm.0[a] -= h;
                let fd = (Stencil::new(pp, inv_dx).weight(0, 1, 2)
                    - Stencil::new(pm, inv_dx).weight(0, 1, 2))
                    / (2.0 * h);
                assert!((fd - g.0[a]).abs() < 1e-5, "{fd} {}", g.0[a]);
            }
        }
    }
}
