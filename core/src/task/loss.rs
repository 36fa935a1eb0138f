//! PlasticineLab's shape loss on the grid, differentiable with respect to particle positions: the
//! particles' mass density `m` on the `N³` grid (quadratic B-spline weights, unit total mass) against
//! the goal's density `t`, as `w_density · Σ|m − t| + w_sdf · Σ m · sdf_goal`, where `sdf_goal` is the
//! Euclidean distance from each node to the nearest node the goal occupies.

use alloc::vec;
use alloc::vec::Vec;

use glam::Vec3;

use crate::geom::{Pose, Shape};

/// Weights of the shape loss. Defaults are PlasticineLab's (`loss.weight` in its env configs:
/// density 10, sdf 10).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ShapeLossParams {
    /// Weight of the L1 density difference.
    pub density: f64,
    /// Weight of the mass-weighted distance to the goal.
    pub sdf: f64,
    /// A node belongs to the goal when its goal density exceeds this fraction of the mean
    /// per-particle mass. Default 0.1.
    pub occupancy: f64,
}

impl Default for ShapeLossParams {
    fn default() -> Self {
        Self { density: 10.0, sdf: 10.0, occupancy: 0.1 }
    }
}

/// The goal's density and distance field on an `N³` grid.
#[derive(Clone, Debug, PartialEq)]
pub struct ShapeLoss<const N: usize> {
    params: ShapeLossParams,
    target: Vec<f64>,
    sdf: Vec<f64>,
}

fn weights(x: f32, n: usize) -> (isize, [f64; 3], [f64; 3]) {
    let g = f64::from(x) * n as f64;
    let base = libm::floor(g - 0.5);
    let fx = g - base;
    let w = [0.5 * (1.5 - fx) * (1.5 - fx), 0.75 - (fx - 1.0) * (fx - 1.0), 0.5 * (fx - 0.5) * (fx - 0.5)];
    let dw = [-(1.5 - fx) * n as f64, -2.0 * (fx - 1.0) * n as f64, (fx - 0.5) * n as f64];
    (base as isize, w, dw)
}

fn index<const N: usize>(i: isize, j: isize, k: isize) -> Option<usize> {
    let n = N as isize;
    if (0..n).contains(&i) && (0..n).contains(&j) && (0..n).contains(&k) {
        Some(((i * n + j) * n + k) as usize)
    } else {
        None
    }
}

/// Mass density of `points` (each of mass `1/len`) on the `N³` grid.
pub fn density<const N: usize>(points: &[[f32; 3]]) -> Vec<f64> {
    let mut m = vec![0.0f64; N * N * N];
    let mass = 1.0 / points.len().max(1) as f64;
    for p in points {
        let b: [(isize, [f64; 3], [f64; 3]); 3] = core::array::from_fn(|a| weights(p[a], N));
        for a in 0..3 {
            for c in 0..3 {
                for d in 0..3 {
                    if let Some(i) = index::<N>(b[0].0 + a as isize, b[1].0 + c as isize, b[2].0 + d as isize)
                    {
                        m[i] += mass * b[0].1[a] * b[1].1[c] * b[2].1[d];
                    }
                }
            }
        }
    }
    m
}

/// Exact squared Euclidean distance transform along one line (Felzenszwalb & Huttenlocher 2012).
fn edt_1d(f: &[f64], out: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    for q in 1..n {
        loop {
            let p = v[k];
            let s = ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
            if s <= z[k] && k > 0 {
                k -= 1;
                continue;
            }
            if s <= z[k] {
                // k == 0 and the new parabola dominates everywhere.
                v[0] = q;
                z[0] = f64::NEG_INFINITY;
                z[1] = f64::INFINITY;
                break;
            }
            k += 1;
            v[k] = q;
            z[k] = s;
            z[k + 1] = f64::INFINITY;
            break;
        }
    }
    k = 0;
    for (q, o) in out.iter_mut().enumerate().take(n) {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let d = q as f64 - v[k] as f64;
        *o = d * d + f[v[k]];
    }
}

/// Distance (simulation units) from every node to the nearest node where `occupied` holds.
pub fn distance_field<const N: usize>(occupied: &[bool]) -> Vec<f64> {
    let big = 1e12;
    let mut d: Vec<f64> = occupied.iter().map(|&o| if o { 0.0 } else { big }).collect();
    let (mut line, mut out, mut v, mut z) = (vec![0.0; N], vec![0.0; N], vec![0usize; N], vec![0.0; N + 1]);
    for axis in 0..3 {
        for a in 0..N {
            for b in 0..N {
                let at = |t: usize| match axis {
                    0 => (t * N + a) * N + b,
                    1 => (a * N + t) * N + b,
                    _ => (a * N + b) * N + t,
                };
                for t in 0..N {
                    line[t] = d[at(t)];
                }
                edt_1d(&line, &mut out, &mut v, &mut z);
                for t in 0..N {
                    d[at(t)] = out[t];
                }
            }
        }
    }
    d.iter().map(|&s| libm::sqrt(s.min(big)) / N as f64).collect()
}

impl<const N: usize> ShapeLoss<N> {
    /// The loss toward the shape of `goal` particles.
    pub fn new(goal: &[[f32; 3]], params: ShapeLossParams) -> Self {
        let target = density::<N>(goal);
        let threshold = params.occupancy / goal.len().max(1) as f64;
        let occupied: Vec<bool> = target.iter().map(|&t| t > threshold).collect();
        let sdf = distance_field::<N>(&occupied);
        Self { params, target, sdf }
    }

    /// The loss of `points` and its gradient with respect to each point's position.
    pub fn eval(&self, points: &[[f32; 3]]) -> (f64, Vec<[f64; 3]>) {
        let m = density::<N>(points);
        let mut loss = 0.0;
        let mut dm = vec![0.0f64; m.len()];
        for i in 0..m.len() {
            let diff = m[i] - self.target[i];
            loss += self.params.density * libm::fabs(diff) + self.params.sdf * m[i] * self.sdf[i];
            let sign = if diff > 0.0 {
                1.0
            } else if diff < 0.0 {
                -1.0
            } else {
                0.0
            };
            dm[i] = self.params.density * sign + self.params.sdf * self.sdf[i];
        }
        let mass = 1.0 / points.len().max(1) as f64;
        let grad = points
            .iter()
            .map(|p| {
                let b: [(isize, [f64; 3], [f64; 3]); 3] = core::array::from_fn(|a| weights(p[a], N));
                let mut g = [0.0f64; 3];
                for a in 0..3 {
                    for c in 0..3 {
                        for d in 0..3 {
                            if let Some(i) =
                                index::<N>(b[0].0 + a as isize, b[1].0 + c as isize, b[2].0 + d as isize)
                            {
                                let (wx, wy, wz) = (b[0].1[a], b[1].1[c], b[2].1[d]);
                                g[0] += dm[i] * mass * b[0].2[a] * wy * wz;
                                g[1] += dm[i] * mass * wx * b[1].2[c] * wz;
                                g[2] += dm[i] * mass * wx * wy * b[2].2[d];
                            }
                        }
                    }
                }
                g
            })
            .collect();
        (loss, grad)
    }
}

/// The contact term that lets trajectory optimisation start from actions that never touch the
/// material (PlasticineLab's contact loss, for hands): for every step boundary `k` and every
/// fingertip collider `c`, the gap `d = max(0, min_i sdf_c(x_i))` between the fingertip and the
/// nearest particle of the material at that boundary; the loss is `weight · mean_{k,c} d`. Its
/// gradient is taken with respect to the fingertip's position only (the particles and the rotation
/// are held fixed): it moves each fingertip toward the nearest material and vanishes on contact.
/// Deviation: PlasticineLab scores each tool's gap on the final state only; summed over every step,
/// the hand reaches the material early enough for the shape loss to act over the rest of the episode.
#[derive(Clone, Debug, PartialEq)]
pub struct ContactLoss {
    /// Weight (loss per metre of mean gap).
    pub weight: f64,
    /// Indices of the fingertip colliders among all colliders.
    pub fingertips: Vec<usize>,
}

impl ContactLoss {
    /// The contact term over `fingertips` (collider indices) with `weight`.
    pub fn new(weight: f64, fingertips: Vec<usize>) -> Self {
        Self { weight, fingertips }
    }

    /// The loss of collider poses `poses[k]` (every collider at boundary `k`) against the particles
    /// `particles(k)` at that boundary, and its gradient on every collider's position
    /// (`grads[k][c]`, zero for the non-fingertip colliders).
    pub fn eval<'a>(
        &self,
        shapes: &[Shape],
        poses: &[Vec<Pose>],
        particles: impl Fn(usize) -> &'a [[f32; 3]],
    ) -> (f64, Vec<Vec<Vec3>>) {
        let mut grads: Vec<Vec<Vec3>> = poses.iter().map(|p| vec![Vec3::ZERO; p.len()]).collect();
        let terms = (poses.len() * self.fingertips.len()).max(1) as f64;
        let mut loss = 0.0;
        for (k, pk) in poses.iter().enumerate() {
            let x = particles(k);
            for &c in &self.fingertips {
                let (Some(pose), Some(shape)) = (pk.get(c), shapes.get(c)) else { continue };
                // The nearest particle by signed distance to the fingertip's surface.
                let mut best = (f32::INFINITY, Vec3::ZERO);
                for p in x {
                    let v = Vec3::from(*p);
                    let d = shape.sdf(pose.inverse_transform_point(v));
                    if d < best.0 {
                        best = (d, v);
                    }
                }
                if best.0 > 0.0 && best.0.is_finite() {
                    loss += f64::from(best.0);
                    // d(gap)/d(position) = −∇sdf at the particle (moving the collider by δ moves
                    // the particle by −δ in its frame); ∇sdf by central differences of the
                    // analytic distance, 1e-4 sim units.
                    let h = 1e-4f32;
                    let g = Vec3::from_array(core::array::from_fn(|a| {
                        let mut e = Vec3::ZERO;
                        e[a] = h;
                        let plus = shape.sdf(pose.inverse_transform_point(best.1 + e));
                        let minus = shape.sdf(pose.inverse_transform_point(best.1 - e));
                        (plus - minus) / (2.0 * h)
                    }));
                    let dir = g.normalize_or_zero();
                    grads[k][c] = -dir * (self.weight / terms) as f32;
                }
            }
        }
        (self.weight * loss / terms, grads)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Pcg32;
    use crate::sampling::Solid;

    #[test]
    fn distance_field_is_euclidean() {
        const N: usize = 16;
        let mut occ = vec![false; N * N * N];
        occ[(3 * N + 4) * N + 5] = true;
        let d = distance_field::<N>(&occ);
        let at = |i: usize, j: usize, k: usize| d[(i * N + j) * N + k];
        assert_eq!(at(3, 4, 5), 0.0);
        assert!((at(6, 8, 5) - 5.0 / N as f64).abs() < 1e-12, "3-4-5 triangle");
        assert!((at(3, 4, 15) - 10.0 / N as f64).abs() < 1e-12);
    }

    #[test]
    fn density_has_unit_mass_and_loss_gradient_matches_central_differences() {
        const N: usize = 32;
        let mut rng = Pcg32::new(3, 0);
        let goal: Vec<[f32; 3]> = Solid::Box { center: [0.5, 0.2, 0.5], size: [0.2, 0.1, 0.2] }
            .sample(300, &mut rng)
            .iter()
            .map(|p| p.to_array())
            .collect();
        let pts: Vec<[f32; 3]> = Solid::Box { center: [0.56, 0.22, 0.47], size: [0.2, 0.1, 0.2] }
            .sample(200, &mut rng)
            .iter()
            .map(|p| p.to_array())
            .collect();
        let total: f64 = density::<N>(&pts).iter().sum();
        assert!((total - 1.0).abs() < 1e-12, "{total}");
        let loss = ShapeLoss::<N>::new(&goal, ShapeLossParams::default());
        let (l0, g) = loss.eval(&pts);
        assert!(l0 > 0.0);
        let h = 1e-4f32;
        let mut checked = 0;
        for p in (0..pts.len()).step_by(17) {
            for a in 0..3 {
                let mut plus = pts.clone();
                let mut minus = pts.clone();
                plus[p][a] += h;
                minus[p][a] -= h;
                let fd = (loss.eval(&plus).0 - loss.eval(&minus).0) / (2.0 * f64::from(h));
                // |m − t| has kinks; skip the rare straddling component.
                let tol = 0.05 * fd.abs().max(g[p][a].abs()) + 1e-3;
                if (fd - g[p][a]).abs() < tol {
                    checked += 1;
                }
            }
        }
        assert!(checked >= 30, "only {checked} of 36 components agree");
        // Moving the particles onto the goal lowers the loss.
        let (l_goal, _) = loss.eval(&goal);
        assert!(l_goal < 0.2 * l0, "{l_goal} vs {l0}");
    }
}
