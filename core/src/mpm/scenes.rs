//! Benchmark scenes: the Folding initial state with one hand's worth of colliders resting on the
//! dough, and a Rope-sized scene. Used by `dexdeform bench mpm`, the criterion benches and tests.
//!
//! Until the Shadow hand exists the "hand" is 16 capsules and 3 boxes with the DexDeform collision
//! sizes × 2.5 (docs/reference.md "Hand"), laid out like a flat hand whose fingers touch the dough.

use alloc::vec::Vec;

use glam::{Quat, Vec3};

use super::{Collider, ColliderPose, Material, Params};
use crate::geom::{Pose, Shape};
use crate::rng::Pcg32;
use crate::sampling::Solid;

/// A scene: particles, their object ids and materials, colliders and their poses at two env-step
/// boundaries (the hand pressing down slowly).
#[derive(Clone, Debug)]
pub struct Scene {
    /// Name (`folding`, `rope`).
    pub name: &'static str,
    /// Simulation parameters.
    pub params: Params,
    /// Particle positions.
    pub x: Vec<[f32; 3]>,
    /// Object id per particle.
    pub objects: Vec<u32>,
    /// Material per object id.
    pub materials: Vec<Material>,
    /// Colliders.
    pub colliders: Vec<Collider>,
    /// Collider poses at the start of the episode.
    pub start: Vec<ColliderPose>,
    /// Per env step displacement of every collider (the hand moves rigidly).
    pub velocity: Vec3,
}

impl Scene {
    /// Collider poses after `k` env steps.
    pub fn poses(&self, k: usize) -> Vec<ColliderPose> {
        self.start
            .iter()
            .map(|p| {
                let mut p = *p;
                for a in 0..3 {
                    p.position[a] += self.velocity[a] * k as f32;
                }
                p
            })
            .collect()
    }
}

/// 16 capsules + 3 boxes shaped like a flat right hand with its palm centre above `(cx, cz)` and the
/// underside of the fingers at height `y`. Scale 2.5 as in Folding.
pub fn flat_hand(cx: f32, y: f32, cz: f32, friction: f32) -> (Vec<Collider>, Vec<ColliderPose>) {
    let s = 2.5f32;
    let mut cols = Vec::new();
    let mut poses = Vec::new();
    let mut push = |shape: Shape, p: Vec3, q: Quat| {
        cols.push(Collider { shape, friction });
        poses.push(ColliderPose::from(Pose::new(p, q)));
    };
    let cap = |r: f32, h: f32| Shape::Capsule { radius: r * s, half_length: h * s };
    // Palm boxes (palm0, palm1) and the little-finger metacarpal.
    let palm_h = 0.0111 * s;
    push(
        Shape::Box { half_extents: Vec3::new(0.032, 0.0111, 0.049) * s },
        Vec3::new(cx, y + 0.035 + palm_h, cz),
        Quat::IDENTITY,
    );
    push(
        Shape::Box { half_extents: Vec3::new(0.011, 0.0111, 0.025) * s },
        Vec3::new(cx + 0.09, y + 0.035 + palm_h, cz - 0.05),
        Quat::IDENTITY,
    );
    push(
        Shape::Box { half_extents: Vec3::new(0.011, 0.0111, 0.025) * s },
        Vec3::new(cx - 0.09, y + 0.035 + palm_h, cz + 0.02),
        Quat::IDENTITY,
    );
    // Four fingers along +z: proximal, middle, distal capsules, lying flat (capsule axis = z).
    let segs = [(0.01, 0.0225), (0.00805, 0.0125), (0.00705, 0.012)];
    for f in 0..4 {
        let fx = cx - 0.06 + 0.04 * f as f32;
        let mut z = cz + 0.049 * s;
        for (i, &(r, h)) in segs.iter().enumerate() {
            let len = h * s;
            let rr = r * s;
            let zc = z + len + rr * 0.5;
            let yc = y + rr + 0.012 * (2 - i) as f32;
            push(cap(r, h), Vec3::new(fx, yc, zc), Quat::from_rotation_x(0.25));
            z = zc + len;
        }
    }
    // Thumb along −x, three segments.
    let tsegs = [(0.013, 0.019), (0.011, 0.016), (0.00918, 0.013)];
    let mut x = cx - 0.032 * s;
    for &(r, h) in &tsegs {
        let len = h * s;
        let xc = x - len - 0.01;
        push(
            cap(r, h),
            Vec3::new(xc, y + r * s + 0.01, cz - 0.03),
            Quat::from_rotation_y(core::f32::consts::FRAC_PI_2),
        );
        x = xc - len;
    }
    // Wrist.
    push(cap(0.015, 0.01), Vec3::new(cx, y + 0.07, cz - 0.049 * s - 0.03), Quat::IDENTITY);
    (cols, poses)
}

/// Folding initial state: 10,000 particles in the cylinder r 0.16, h 0.01 (half height) at
/// (0.5, 0.061875, 0.6), E 4000, τ_Y 250, gravity −10 × 30; a flat hand resting on the dough's top and
/// pressing down at 0.002 per env step.
pub fn folding(seed: u64) -> Scene {
    let solid = Solid::Cylinder { center: [0.5, 0.061875, 0.6], radius: 0.16, half_height: 0.01 };
    let mut rng = Pcg32::new(seed, 0);
    let x = solid.sample(10_000, &mut rng).iter().map(|p| p.to_array()).collect::<Vec<_>>();
    let n = x.len();
    let (colliders, start) = flat_hand(0.5, 0.061875 + 0.01, 0.48, 0.9);
    Scene {
        name: "folding",
        params: Params::default(),
        x,
        objects: alloc::vec![0; n],
        materials: alloc::vec![Material { youngs_modulus: 4000.0, poisson_ratio: 0.2, yield_stress: 250.0 }],
        colliders,
        start,
        velocity: Vec3::new(0.0, -0.002, 0.0),
    }
}

/// Rope-sized scene: two boxes 0.7 × 0.05 × 0.05 at z 0.42 and 0.58, y 0.076875, 10,000 particles each
/// (20,000), E 4000, τ_Y 250, two flat hands (38 colliders) over the two ropes.
pub fn rope(seed: u64) -> Scene {
    let mut x = Vec::new();
    let mut objects = Vec::new();
    for (i, z) in [0.42f32, 0.58].into_iter().enumerate() {
        let solid = Solid::Box { center: [0.5, 0.076875, z], size: [0.7, 0.05, 0.05] };
        let mut rng = Pcg32::new(seed, i as u64);
        x.extend(solid.sample(10_000, &mut rng).iter().map(|p| p.to_array()));
        objects.extend(core::iter::repeat_n(i as u32, 10_000));
    }
    let (mut colliders, mut start) = flat_hand(0.3, 0.076875 + 0.025, 0.42, 0.9);
    let (c2, s2) = flat_hand(0.7, 0.076875 + 0.025, 0.58, 0.9);
    colliders.extend(c2);
    start.extend(s2);
    let mat = Material { youngs_modulus: 4000.0, poisson_ratio: 0.2, yield_stress: 250.0 };
    Scene {
        name: "rope",
        params: Params::default(),
        x,
        objects,
        materials: alloc::vec![mat, mat],
        colliders,
        start,
        velocity: Vec3::new(0.0, -0.002, 0.0),
    }
}

/// A small scene for tests, the browser and golden digests (meant for a 32³ grid): a 0.2 × 0.08 × 0.2
/// block of plastic dough (`n` particles) on the floor and a slightly rotated box pressing into it at
/// 0.01 per env step of 10 substeps.
pub fn small_press(n: usize, seed: u64) -> Scene {
    let solid = Solid::Box { center: [0.5, 0.14, 0.5], size: [0.2, 0.08, 0.2] };
    let mut rng = Pcg32::new(seed, 0);
    let x = solid.sample(n, &mut rng).iter().map(|p| p.to_array()).collect::<Vec<_>>();
    let tool = Collider { shape: Shape::Box { half_extents: Vec3::new(0.05, 0.02, 0.05) }, friction: 0.9 };
    let q = Quat::from_axis_angle(Vec3::new(1.0, 0.0, 0.5).normalize(), 0.2);
    Scene {
        name: "small_press",
        params: Params { substeps: 10, dt: 1e-4, ..Params::default() },
        x,
        objects: alloc::vec![0; n],
        materials: alloc::vec![Material { youngs_modulus: 4000.0, poisson_ratio: 0.2, yield_stress: 100.0 }],
        colliders: alloc::vec![tool],
        start: alloc::vec![ColliderPose::from(Pose::new(Vec3::new(0.5, 0.2, 0.5), q))],
        velocity: Vec3::new(0.0, -0.01, 0.0),
    }
}
