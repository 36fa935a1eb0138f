//! A small software renderer (no_std): particles as shaded sphere impostors and analytic colliders
//! by sphere tracing their signed distance, from a look-at camera, into an RGB8 image. Used for
//! `dexdeform render` (PNG/GIF) and anywhere a picture is wanted without a GPU.

use alloc::vec;
use alloc::vec::Vec;
use glam::Vec3;

use crate::geom::{Pose, Shape};

/// A pinhole camera looking from `eye` at `target` (y up).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Camera position (simulation units).
    pub eye: Vec3,
    /// Point the camera looks at.
    pub target: Vec3,
    /// Vertical field of view, radians.
    pub fov_y: f32,
}

impl Default for Camera {
    /// The fixed camera of the renders: in front of and above the table, looking at the dough.
    fn default() -> Self {
        Self { eye: Vec3::new(0.5, 0.75, -0.35), target: Vec3::new(0.5, 0.08, 0.55), fov_y: 0.6 }
    }
}

struct Frame {
    fwd: Vec3,
    right: Vec3,
    up: Vec3,
    tan: f32,
}

impl Camera {
    fn frame(&self) -> Frame {
        let fwd = (self.target - self.eye).normalize();
        // Looking straight down or up: take +z as the reference "up" instead of +y.
        let reference = if fwd.cross(Vec3::Y).length_squared() < 1e-6 { Vec3::Z } else { Vec3::Y };
        let right = fwd.cross(reference).normalize();
        let up = right.cross(fwd);
        Frame { fwd, right, up, tan: libm::tanf(0.5 * self.fov_y) }
    }
}

/// An RGB8 image, rows top to bottom.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `width * height * 3` bytes.
    pub rgb: Vec<u8>,
}

/// Colour of object `id` (a fixed palette; hands are grey).
pub fn object_color(id: u8) -> [f32; 3] {
    const PALETTE: [[f32; 3]; 6] = [
        [0.93, 0.72, 0.45], // dough
        [0.45, 0.70, 0.93], // second object
        [0.55, 0.85, 0.50],
        [0.90, 0.50, 0.55],
        [0.75, 0.60, 0.90],
        [0.95, 0.90, 0.50],
    ];
    PALETTE[usize::from(id) % PALETTE.len()]
}

/// What to draw: particles with object ids, and posed colliders.
pub struct Scene<'a> {
    /// Particle positions.
    pub points: &'a [Vec3],
    /// Object id per particle (same length as `points`, or empty for all 0).
    pub objects: &'a [u8],
    /// Particle radius in simulation units (splat size).
    pub point_radius: f32,
    /// Colliders and their poses.
    pub colliders: &'a [(Shape, Pose)],
}

/// What a pixel sees.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Hit {
    /// Particle index.
    Particle(usize),
    /// Collider index and the world point hit on its surface.
    Collider(usize, Vec3),
}

struct Pixel {
    hit: Hit,
    normal: Vec3,
}

/// Per pixel, the nearest particle impostor or collider surface (`None`: background).
fn rasterize(scene: &Scene<'_>, camera: &Camera, width: usize, height: usize) -> Vec<Option<Pixel>> {
    let f = camera.frame();
    let aspect = width as f32 / height as f32;
    let mut depth = vec![f32::INFINITY; width * height];
    let mut out: Vec<Option<Pixel>> = (0..width * height).map(|_| None).collect();
    let half_h = 0.5 * height as f32;
    let focal = half_h / f.tan;
    // Particles: project, splat a disc with depth test.
    for (i, &p) in scene.points.iter().enumerate() {
        let d = p - camera.eye;
        let z = d.dot(f.fwd);
        if z <= 1e-4 {
            continue;
        }
        let sx = 0.5 * width as f32 + focal * d.dot(f.right) / z;
        let sy = half_h - focal * d.dot(f.up) / z;
        let r = (focal * scene.point_radius / z).max(0.7);
        let (x0, x1) =
            (libm::floorf(sx - r).max(0.0) as usize, (libm::ceilf(sx + r).max(0.0) as usize).min(width));
        let (y0, y1) =
            (libm::floorf(sy - r).max(0.0) as usize, (libm::ceilf(sy + r).max(0.0) as usize).min(height));
        for py in y0..y1 {
            for px in x0..x1 {
                let u = (px as f32 + 0.5 - sx) / r;
                let v = (py as f32 + 0.5 - sy) / r;
                let q = u * u + v * v;
                if q > 1.0 {
                    continue;
                }
                let nz = libm::sqrtf(1.0 - q);
                let zz = z - nz * scene.point_radius;
                let k = py * width + px;
                if zz < depth[k] {
                    depth[k] = zz;
                    let normal = (f.right * u - f.up * v - f.fwd * nz).normalize_or_zero();
                    out[k] = Some(Pixel { hit: Hit::Particle(i), normal });
                }
            }
        }
    }
    if scene.colliders.is_empty() {
        return out;
    }
    // Colliders: sphere tracing of the union SDF, with per-ray bounding-sphere culling.
    let bounds: Vec<(Vec3, f32)> =
        scene.colliders.iter().map(|(s, p)| (p.position, s.bounding_radius() + 1e-3)).collect();
    let mut live: Vec<usize> = Vec::with_capacity(scene.colliders.len());
    for py in 0..height {
        for px in 0..width {
            let u = (px as f32 + 0.5) / width as f32 * 2.0 - 1.0;
            let v = 1.0 - (py as f32 + 0.5) / height as f32 * 2.0;
            let dir = (f.fwd + f.right * (u * f.tan * aspect) + f.up * (v * f.tan)).normalize();
            live.clear();
            let (mut t_near, mut t_far) = (f32::INFINITY, 0.0f32);
            for (j, &(c, r)) in bounds.iter().enumerate() {
                let oc = camera.eye - c;
                let b = oc.dot(dir);
                let disc = b * b - (oc.length_squared() - r * r);
                if disc > 0.0 {
                    let s = libm::sqrtf(disc);
                    live.push(j);
                    t_near = t_near.min(-b - s);
                    t_far = t_far.max(-b + s);
                }
            }
            if live.is_empty() {
                continue;
            }
            let k = py * width + px;
            let mut t = t_near.max(0.0);
            let limit = t_far.min(depth[k] / dir.dot(f.fwd).max(1e-6));
            for _ in 0..64 {
                if t > limit {
                    break;
                }
                let x = camera.eye + dir * t;
                let (d, j) = union_sdf(scene.colliders, &live, x);
                if d < 2e-4 {
                    let normal = sdf_normal(scene.colliders, &live, x);
                    out[k] = Some(Pixel { hit: Hit::Collider(j, x), normal });
                    break;
                }
                t += d;
            }
        }
    }
    out
}

/// Render `scene` from `camera` at `width × height`.
pub fn render(scene: &Scene<'_>, camera: &Camera, width: usize, height: usize) -> Image {
    let light = Vec3::new(-0.4, 1.0, -0.5).normalize();
    let mut rgb = vec![0u8; width * height * 3];
    for (k, px) in rasterize(scene, camera, width, height).iter().enumerate() {
        let (x, y) = (k % width, k / width);
        let c = match px {
            None => {
                // Background: a floor-like gradient.
                let t = y as f32 / height as f32;
                [0.16 + 0.10 * t, 0.17 + 0.10 * t, 0.20 + 0.10 * t]
            }
            Some(Pixel { hit: Hit::Particle(i), normal }) => {
                shade(object_color(scene.objects.get(*i).copied().unwrap_or(0)), *normal, light)
            }
            Some(Pixel { hit: Hit::Collider(..), normal }) => shade([0.62, 0.64, 0.70], *normal, light),
        };
        put(&mut rgb, width, x, y, c);
    }
    Image { width, height, rgb }
}

/// What each pixel of a `width × height` view sees (background pixels omitted), in pixel order:
/// the basis of the partial point-cloud observations.
pub fn visible(scene: &Scene<'_>, camera: &Camera, width: usize, height: usize) -> Vec<Hit> {
    rasterize(scene, camera, width, height).into_iter().flatten().map(|p| p.hit).collect()
}

/// The four virtual depth cameras of the partial observations: front, back, left and right of the
/// table, raised and looking at the middle of the workspace.
pub fn table_cameras() -> [Camera; 4] {
    let target = Vec3::new(0.5, 0.08, 0.55);
    let eye = |dx: f32, dz: f32| Camera { eye: Vec3::new(0.5 + dx, 0.55, 0.55 + dz), target, fov_y: 0.9 };
    [eye(0.0, -0.6), eye(0.0, 0.6), eye(-0.6, 0.0), eye(0.6, 0.0)]
}

fn union_sdf(colliders: &[(Shape, Pose)], live: &[usize], x: Vec3) -> (f32, usize) {
    live.iter().fold((f32::INFINITY, 0), |(m, k), &j| {
        let (s, p) = &colliders[j];
        let d = s.sdf(p.inverse_transform_point(x));
        if d < m {
            (d, j)
        } else {
            (m, k)
        }
    })
}

fn sdf_normal(colliders: &[(Shape, Pose)], live: &[usize], x: Vec3) -> Vec3 {
    let h = 1e-4;
    let g = |d: Vec3| union_sdf(colliders, live, x + d).0 - union_sdf(colliders, live, x - d).0;
    Vec3::new(g(Vec3::X * h), g(Vec3::Y * h), g(Vec3::Z * h)).normalize_or_zero()
}

fn shade(base: [f32; 3], n: Vec3, light: Vec3) -> [f32; 3] {
    let k = 0.35 + 0.65 * n.dot(light).max(0.0);
    [base[0] * k, base[1] * k, base[2] * k]
}

fn put(rgb: &mut [u8], width: usize, x: usize, y: usize, c: [f32; 3]) {
    let k = (y * width + x) * 3;
    for i in 0..3 {
        rgb[k + i] = (c[i].clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Quat;

    #[test]
    fn a_particle_in_front_is_drawn_and_one_behind_is_not() {
        let cam = Camera { eye: Vec3::new(0.5, 0.5, -1.0), target: Vec3::new(0.5, 0.5, 0.5), fov_y: 0.8 };
        let pts = [Vec3::new(0.5, 0.5, 0.5), Vec3::new(0.5, 0.5, -2.0)];
        let img = render(
            &Scene { points: &pts, objects: &[1, 0], point_radius: 0.05, colliders: &[] },
            &cam,
            64,
            64,
        );
        let centre = &img.rgb[(32 * 64 + 32) * 3..][..3];
        let corner = &img.rgb[..3];
        assert_ne!(centre, corner, "centre pixel shows the particle");
        // Blue object id 1 dominates the centre pixel.
        assert!(centre[2] > centre[0], "{centre:?}");
    }

    #[test]
    fn a_collider_occludes_particles_behind_it() {
        let cam = Camera { eye: Vec3::new(0.5, 0.5, -1.0), target: Vec3::new(0.5, 0.5, 0.5), fov_y: 0.8 };
        let pts = [Vec3::new(0.5, 0.5, 0.8)];
        let box_ = (
            Shape::Box { half_extents: Vec3::splat(0.1) },
            Pose::new(Vec3::new(0.5, 0.5, 0.3), Quat::IDENTITY),
        );
        let with = render(
            &Scene { points: &pts, objects: &[1], point_radius: 0.05, colliders: &[box_] },
            &cam,
            64,
            64,
        );
        let px = &with.rgb[(32 * 64 + 32) * 3..][..3];
        // Grey collider, not the blue particle.
        assert!((i32::from(px[0]) - i32::from(px[2])).abs() < 40, "{px:?}");
    }
}
