//! Seeded sampling of particles inside the primitive shapes the tasks start from (as PlasticineLab
//! and DexDeform do: uniform random points in the volume, one object id per shape).

use alloc::vec::Vec;
use glam::Vec3;

use crate::rng::Pcg32;

/// A solid shape to fill with particles. Lengths in simulation units (the unit cube is the domain).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Solid {
    /// Upright cylinder (axis +y) with `radius` and `half_height` around `center`.
    Cylinder {
        /// Centre of the cylinder.
        center: [f32; 3],
        /// Radius in the xz plane.
        radius: f32,
        /// Half of the height along y.
        half_height: f32,
    },
    /// Axis-aligned box of full `size` around `center`.
    Box {
        /// Centre of the box.
        center: [f32; 3],
        /// Full edge lengths (x, y, z).
        size: [f32; 3],
    },
    /// Ball of `radius` around `center`.
    Sphere {
        /// Centre of the ball.
        center: [f32; 3],
        /// Radius.
        radius: f32,
    },
}

impl Solid {
    /// Volume of the shape.
    pub fn volume(&self) -> f32 {
        match *self {
            Solid::Cylinder { radius, half_height, .. } => {
                core::f32::consts::PI * radius * radius * 2.0 * half_height
            }
            Solid::Box { size, .. } => size[0] * size[1] * size[2],
            Solid::Sphere { radius, .. } => 4.0 / 3.0 * core::f32::consts::PI * radius * radius * radius,
        }
    }

    /// Whether `p` lies inside (boundary included).
    pub fn contains(&self, p: Vec3) -> bool {
        match *self {
            Solid::Cylinder { center, radius, half_height } => {
                let d = p - Vec3::from(center);
                d.x * d.x + d.z * d.z <= radius * radius && d.y.abs() <= half_height
            }
            Solid::Box { center, size } => {
                let d = (p - Vec3::from(center)).abs();
                d.x <= 0.5 * size[0] && d.y <= 0.5 * size[1] && d.z <= 0.5 * size[2]
            }
            Solid::Sphere { center, radius } => (p - Vec3::from(center)).length_squared() <= radius * radius,
        }
    }

    /// Axis-aligned bounding box (min, max).
    pub fn bounds(&self) -> (Vec3, Vec3) {
        match *self {
            Solid::Cylinder { center, radius, half_height } => {
                let e = Vec3::new(radius, half_height, radius);
                (Vec3::from(center) - e, Vec3::from(center) + e)
            }
            Solid::Box { center, size } => {
                let e = 0.5 * Vec3::from(size);
                (Vec3::from(center) - e, Vec3::from(center) + e)
            }
            Solid::Sphere { center, radius } => {
                (Vec3::from(center) - Vec3::splat(radius), Vec3::from(center) + Vec3::splat(radius))
            }
        }
    }

    /// `n` points uniformly distributed inside the shape, by rejection from the bounding box. The
    /// stream is fully determined by `rng`.
    pub fn sample(&self, n: usize, rng: &mut Pcg32) -> Vec<Vec3> {
        let (lo, hi) = self.bounds();
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            let p =
                Vec3::new(rng.range_f32(lo.x, hi.x), rng.range_f32(lo.y, hi.y), rng.range_f32(lo.z, hi.z));
            if self.contains(p) {
                out.push(p);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_lie_inside_and_fill_the_volume_evenly() {
        let s = Solid::Cylinder { center: [0.5, 0.061875, 0.6], radius: 0.16, half_height: 0.01 };
        let mut rng = Pcg32::new(1, 0);
        let pts = s.sample(20_000, &mut rng);
        assert!(pts.iter().all(|p| s.contains(*p)));
        // Uniform in a disc: the fraction within r/2 of the axis is 1/4.
        let inner = pts
            .iter()
            .filter(|p| {
                let d = **p - Vec3::new(0.5, 0.0, 0.6);
                d.x * d.x + d.z * d.z <= 0.08 * 0.08
            })
            .count() as f32
            / pts.len() as f32;
        assert!((inner - 0.25).abs() < 0.015, "inner fraction {inner}");
        // Centroid at the centre.
        let c = pts.iter().copied().sum::<Vec3>() / pts.len() as f32;
        assert!((c - Vec3::from([0.5, 0.061875, 0.6])).length() < 3e-3, "centroid {c}");
    }

    #[test]
    fn volumes() {
        let b = Solid::Box { center: [0.0; 3], size: [0.7, 0.05, 0.1] };
        assert!((b.volume() - 0.0035).abs() < 1e-7);
        let sp = Solid::Sphere { center: [0.0; 3], radius: 0.06 };
        assert!((sp.volume() - 9.0478e-4).abs() < 1e-7);
    }
}
