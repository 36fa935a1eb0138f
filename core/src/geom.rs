//! Rigid geometry shared by the simulator's colliders and the hands: poses and analytic primitives
//! with signed distance functions.
//!
//! Conventions: a [`Pose`] maps local to world, `x_world = rotation * x_local + position`; rotations
//! are unit quaternions. Capsules lie along their local **z** axis (MJCF's convention) from
//! `-half_length` to `+half_length`; boxes are centred with `half_extents`.

use glam::{Quat, Vec3};

/// A rigid transform, local → world.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pose {
    /// Translation (simulation units).
    pub position: Vec3,
    /// Unit quaternion rotation.
    pub rotation: Quat,
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose {
    /// No translation, no rotation.
    pub const IDENTITY: Pose = Pose { position: Vec3::ZERO, rotation: Quat::IDENTITY };

    /// A pose from a position and a rotation.
    pub fn new(position: Vec3, rotation: Quat) -> Self {
        Self { position, rotation }
    }

    /// Map a local point to world coordinates.
    pub fn transform_point(&self, p: Vec3) -> Vec3 {
        self.rotation * p + self.position
    }

    /// Map a world point to local coordinates.
    pub fn inverse_transform_point(&self, p: Vec3) -> Vec3 {
        self.rotation.conjugate() * (p - self.position)
    }

    /// Composition `self ∘ other` (apply `other` first).
    pub fn mul_pose(&self, other: &Pose) -> Pose {
        Pose { position: self.transform_point(other.position), rotation: self.rotation * other.rotation }
    }
}

/// An analytic collision primitive in its local frame.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Shape {
    /// Ball of `radius` around the origin.
    Sphere {
        /// Radius.
        radius: f32,
    },
    /// Segment from `(0, 0, -half_length)` to `(0, 0, half_length)` swept by a ball of `radius`.
    Capsule {
        /// Radius.
        radius: f32,
        /// Half of the segment's length (not counting the caps).
        half_length: f32,
    },
    /// Centred box.
    Box {
        /// Half of each edge length.
        half_extents: Vec3,
    },
}

impl Shape {
    /// Signed distance from the local point `p` to the surface (negative inside).
    pub fn sdf(&self, p: Vec3) -> f32 {
        match *self {
            Shape::Sphere { radius } => p.length() - radius,
            Shape::Capsule { radius, half_length } => {
                let z = p.z.clamp(-half_length, half_length);
                Vec3::new(p.x, p.y, p.z - z).length() - radius
            }
            Shape::Box { half_extents } => {
                let q = p.abs() - half_extents;
                q.max(Vec3::ZERO).length() + q.max_element().min(0.0)
            }
        }
    }

    /// Radius of a ball around the local origin that contains the shape (for broad-phase culling).
    pub fn bounding_radius(&self) -> f32 {
        match *self {
            Shape::Sphere { radius } => radius,
            Shape::Capsule { radius, half_length } => radius + half_length,
            Shape::Box { half_extents } => half_extents.length(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sdf_values() {
        let s = Shape::Sphere { radius: 0.5 };
        assert!((s.sdf(Vec3::new(1.0, 0.0, 0.0)) - 0.5).abs() < 1e-6);
        let c = Shape::Capsule { radius: 0.1, half_length: 0.2 };
        assert!((c.sdf(Vec3::new(0.3, 0.0, 0.1)) - 0.2).abs() < 1e-6);
        assert!((c.sdf(Vec3::new(0.0, 0.0, 0.5)) - 0.2).abs() < 1e-6);
        let b = Shape::Box { half_extents: Vec3::new(0.1, 0.2, 0.3) };
        assert!((b.sdf(Vec3::new(0.0, 0.0, 0.0)) + 0.1).abs() < 1e-6);
        assert!((b.sdf(Vec3::new(0.4, 0.0, 0.0)) - 0.3).abs() < 1e-6);
        assert!((b.sdf(Vec3::new(0.4, 0.6, 0.0)) - 0.5).abs() < 1e-6);
    }

    #[test]
    fn pose_round_trip() {
        let p = Pose::new(Vec3::new(0.1, 0.2, 0.3), Quat::from_rotation_y(0.7));
        let x = Vec3::new(0.5, -0.2, 0.9);
        assert!((p.inverse_transform_point(p.transform_point(x)) - x).length() < 1e-6);
    }
}
