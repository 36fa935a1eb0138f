//! Observation points on the hands: seeded samples on the collider surfaces, each with its hand's label,
//! to join the object particles in the point clouds the perception model reads.
//!
//! Points are spread over the union's outer surface: area-weighted over the primitives, and a sample
//! that falls inside another primitive of the same hand (where segments overlap at the joints) is
//! drawn again.

use alloc::vec::Vec;

use core::f32::consts::PI;
use glam::Vec3;

use crate::geom::{Pose, Shape};
use crate::rng::Pcg32;

/// Surface area of a primitive.
pub fn surface_area(shape: &Shape) -> f32 {
    match *shape {
        Shape::Sphere { radius } => 4.0 * PI * radius * radius,
        Shape::Capsule { radius, half_length } => 4.0 * PI * radius * (half_length + radius),
        Shape::Box { half_extents: e } => 8.0 * (e.x * e.y + e.y * e.z + e.x * e.z),
    }
}

fn unit_vector(rng: &mut Pcg32) -> Vec3 {
    let z = rng.range_f32(-1.0, 1.0);
    let phi = rng.range_f32(0.0, 2.0 * PI);
    let s = libm::sqrtf((1.0 - z * z).max(0.0));
    Vec3::new(s * libm::cosf(phi), s * libm::sinf(phi), z)
}

/// A uniformly distributed point on the surface of `shape`, in its local frame.
pub fn sample_on(shape: &Shape, rng: &mut Pcg32) -> Vec3 {
    match *shape {
        Shape::Sphere { radius } => unit_vector(rng) * radius,
        Shape::Capsule { radius, half_length } => {
            let side = 4.0 * PI * radius * half_length;
            let caps = 4.0 * PI * radius * radius;
            if rng.uniform_f32() * (side + caps) < side {
                let phi = rng.range_f32(0.0, 2.0 * PI);
                Vec3::new(
                    radius * libm::cosf(phi),
                    radius * libm::sinf(phi),
                    rng.range_f32(-half_length, half_length),
                )
            } else {
                let d = unit_vector(rng);
                d * radius + Vec3::new(0.0, 0.0, if d.z >= 0.0 { half_length } else { -half_length })
            }
        }
        Shape::Box { half_extents: e } => {
            let areas = [e.y * e.z, e.x * e.z, e.x * e.y];
            let mut pick = rng.uniform_f32() * (areas[0] + areas[1] + areas[2]);
            let mut axis = 2;
            for (i, a) in areas.iter().enumerate() {
                if pick < *a {
                    axis = i;
                    break;
                }
                pick -= a;
            }
            let mut p =
                Vec3::new(rng.range_f32(-e.x, e.x), rng.range_f32(-e.y, e.y), rng.range_f32(-e.z, e.z));
            p[axis] = if rng.uniform_f32() < 0.5 { -e[axis] } else { e[axis] };
            p
        }
    }
}

/// `n` world points on the outer surface of the primitives `shapes` at `poses` (one hand).
/// Points inside another primitive (signed distance below `-1e-4` of the largest primitive size) are
/// redrawn, up to `64 n` draws in all.
pub fn sample_surface(shapes: &[Shape], poses: &[Pose], n: usize, rng: &mut Pcg32) -> Vec<Vec3> {
    let areas: Vec<f32> = shapes.iter().map(surface_area).collect();
    let total: f32 = areas.iter().sum();
    let tol = 1e-4 * shapes.iter().map(Shape::bounding_radius).fold(0.0, f32::max);
    let mut out = Vec::with_capacity(n);
    let mut draws = 0usize;
    while out.len() < n && total > 0.0 {
        draws += 1;
        let mut pick = rng.uniform_f32() * total;
        let mut c = shapes.len() - 1;
        for (i, a) in areas.iter().enumerate() {
            if pick < *a {
                c = i;
                break;
            }
            pick -= a;
        }
        let p = poses[c].transform_point(sample_on(&shapes[c], rng));
        let covered = draws <= 64 * n
            && shapes
                .iter()
                .zip(poses)
                .enumerate()
                .any(|(i, (s, q))| i != c && s.sdf(q.inverse_transform_point(p)) < -tol);
        if !covered {
            out.push(p);
        }
    }
    out
}

/// Surface points of every hand in `shapes`/`poses` (19 primitives per hand, hands in order),
/// `per_hand` each, labelled with `labels[hand]`. Hand `h` draws from stream `h` of `seed`.
pub fn hand_points(
    shapes: &[Shape],
    poses: &[Pose],
    per_hand: usize,
    labels: &[u8],
    seed: u64,
) -> (Vec<Vec3>, Vec<u8>) {
    let per = super::model::NUM_COLLIDERS;
    let mut pts = Vec::new();
    let mut lab = Vec::new();
    for (h, label) in labels.iter().enumerate().take(shapes.len() / per) {
        let mut rng = Pcg32::new(seed, h as u64);
        let p = sample_surface(
            &shapes[h * per..(h + 1) * per],
            &poses[h * per..(h + 1) * per],
            per_hand,
            &mut rng,
        );
        lab.extend(core::iter::repeat_n(*label, p.len()));
        pts.extend(p);
    }
    (pts, lab)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hand::model::CapsuleConvention;
    use crate::hand::{HandTask, Rig};

    #[test]
    fn points_lie_on_the_outer_surface_and_are_reproducible() {
        let task = HandTask::by_name("bun").unwrap();
        let rig = Rig::for_task(task, CapsuleConvention::Original);
        let poses = rig.colliders(&Rig::initial_states(task));
        let shapes = rig.shapes();
        let (p, l) = hand_points(&shapes, &poses, 500, &[1, 2], 9);
        assert_eq!((p.len(), l.len()), (1000, 1000));
        assert_eq!((l[0], l[999]), (1, 2));
        for (i, x) in p.iter().enumerate() {
            let h = i / 500;
            let d = (h * 19..(h + 1) * 19)
                .map(|c| shapes[c].sdf(poses[c].inverse_transform_point(*x)))
                .fold(f32::INFINITY, f32::min);
            assert!(d.abs() < 1e-5, "point {i} is {d} from hand {h}'s surface");
        }
        assert_eq!(hand_points(&shapes, &poses, 500, &[1, 2], 9).0, p);
        assert_ne!(hand_points(&shapes, &poses, 500, &[1, 2], 10).0, p);
    }

    #[test]
    fn box_and_capsule_samples_are_area_uniform() {
        // the fraction of capsule samples on the caps matches their share of the area
        let s = Shape::Capsule { radius: 1.0, half_length: 1.0 };
        let mut rng = Pcg32::new(1, 0);
        let n = 20_000;
        let caps = (0..n).filter(|_| sample_on(&s, &mut rng).z.abs() > 1.0).count() as f32 / n as f32;
        assert!((caps - 0.5).abs() < 0.02, "{caps}");
        let b = Shape::Box { half_extents: Vec3::new(1.0, 2.0, 3.0) };
        let on_x = (0..n).filter(|_| sample_on(&b, &mut rng).x.abs() == 1.0).count() as f32 / n as f32;
        assert!((on_x - 6.0 / 11.0).abs() < 0.02, "{on_x}");
    }
}
