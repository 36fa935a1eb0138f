//! Forward kinematics of one hand (joint angles + 6-DoF base → world pose of every joint frame, collider
//! and keypoint) and its hand-written adjoint (gradients on collider poses → joint angles and base pose).
//!
//! The chain is the original's (`hand_forward_kinematics` in `mpm/hand.py`): the base pose is the
//! `robot0:wrist` body frame; joint `j`'s frame is `parent ∘ offset_j ∘ rot(axis_j, q_j)`; a collider's
//! world pose is `frame(joint) ∘ local`. Quaternion gradients are with respect to the raw (x, y, z, w)
//! components; the base quaternion is normalised first, so it need not be unit.

use glam::{Quat, Vec3, Vec4};

use super::model::{HandModel, NUM_COLLIDERS, NUM_JOINTS, NUM_KEYPOINTS};
use crate::geom::Pose;

/// Gradient of a scalar with respect to a [`Pose`]: its position and its raw quaternion components.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PoseGrad {
    /// ∂L/∂position.
    pub position: Vec3,
    /// ∂L/∂(x, y, z, w) of the rotation quaternion.
    pub rotation: Vec4,
}

impl PoseGrad {
    /// No gradient.
    pub const ZERO: PoseGrad = PoseGrad { position: Vec3::ZERO, rotation: Vec4::ZERO };
}

impl core::ops::AddAssign for PoseGrad {
    fn add_assign(&mut self, o: PoseGrad) {
        self.position += o.position;
        self.rotation += o.rotation;
    }
}

/// World poses from one forward-kinematics pass, kept for the adjoint.
#[derive(Clone, Debug, PartialEq)]
pub struct Kinematics {
    /// The base with its rotation normalised.
    pub base: Pose,
    /// Each joint's frame after its own rotation, [`super::model::JOINT_NAMES`] order.
    pub joints: [Pose; NUM_JOINTS],
    /// Each collider's world pose, original order.
    pub colliders: [Pose; NUM_COLLIDERS],
}

pub(crate) fn q4(q: Quat) -> Vec4 {
    Vec4::new(q.x, q.y, q.z, q.w)
}

pub(crate) fn quat(v: Vec4) -> Quat {
    Quat::from_xyzw(v.x, v.y, v.z, v.w)
}

/// Hamilton product on raw components (no normalisation assumed).
pub(crate) fn qmul(a: Vec4, b: Vec4) -> Vec4 {
    let (ax, ay, az, aw) = (a.x, a.y, a.z, a.w);
    let (bx, by, bz, bw) = (b.x, b.y, b.z, b.w);
    Vec4::new(
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )
}

pub(crate) fn qconj(a: Vec4) -> Vec4 {
    Vec4::new(-a.x, -a.y, -a.z, a.w)
}

/// Adjoint of `c = a ⊗ b`: returns (∂L/∂a, ∂L/∂b) given ∂L/∂c.
pub(crate) fn qmul_backward(a: Vec4, b: Vec4, gc: Vec4) -> (Vec4, Vec4) {
    (qmul(gc, qconj(b)), qmul(qconj(a), gc))
}

/// `R(q) v` as the polynomial `(w² − u·u) v + 2 (u·v) u + 2 w (u × v)`.
pub(crate) fn rotate(q: Vec4, v: Vec3) -> Vec3 {
    let u = q.truncate();
    let w = q.w;
    (w * w - u.dot(u)) * v + 2.0 * u.dot(v) * u + 2.0 * w * u.cross(v)
}

/// Adjoint of [`rotate`]: (∂L/∂q, ∂L/∂v) given ∂L/∂(R(q)v) = `g`.
pub(crate) fn rotate_backward(q: Vec4, v: Vec3, g: Vec3) -> (Vec4, Vec3) {
    let u = q.truncate();
    let w = q.w;
    let gv = g.dot(v);
    let gw = 2.0 * w * gv + 2.0 * u.dot(v.cross(g));
    let gu = -2.0 * u * gv + 2.0 * v * u.dot(g) + 2.0 * g * u.dot(v) + 2.0 * w * v.cross(g);
    // ∂/∂v of g·R(q)v is R(q)ᵀ g = R(q̄) g.
    (gu.extend(gw), rotate(qconj(q), g))
}

/// Normalise a quaternion; returns the unit quaternion and the norm.
pub(crate) fn normalize4(q: Vec4) -> (Vec4, f32) {
    let n = q.length();
    (q / n, n)
}

/// Adjoint of normalisation: ∂L/∂q from ∂L/∂q̂, with `qh` the unit result and `n` the input norm.
pub(crate) fn normalize4_backward(qh: Vec4, n: f32, g: Vec4) -> Vec4 {
    (g - qh * qh.dot(g)) / n
}

fn hinge(axis: Vec3, angle: f32) -> (Vec4, Vec4) {
    let (s, c) = (libm::sinf(0.5 * angle), libm::cosf(0.5 * angle));
    // value and derivative with respect to the angle
    ((axis * s).extend(c), (axis * (0.5 * c)).extend(-0.5 * s))
}

/// Forward kinematics of `model` with base pose `base` (rotation normalised) and joint angles `q`.
pub fn forward(model: &HandModel, base: &Pose, q: &[f32; NUM_JOINTS]) -> Kinematics {
    let (bq, _) = normalize4(q4(base.rotation));
    let base = Pose::new(base.position, quat(bq));
    let mut joints = [Pose::IDENTITY; NUM_JOINTS];
    for j in 0..NUM_JOINTS {
        let jt = &model.joints[j];
        let parent = jt.parent.map_or(base, |p| joints[p]);
        let pq = q4(parent.rotation);
        let (e, _) = hinge(jt.axis, q[j]);
        let m = qmul(q4(jt.offset_rotation), e);
        joints[j] = Pose::new(parent.position + rotate(pq, jt.offset), quat(qmul(pq, m)));
    }
    let colliders = core::array::from_fn(|c| {
        let col = &model.colliders[c];
        let f = joints[col.joint];
        let fq = q4(f.rotation);
        Pose::new(f.position + rotate(fq, col.local.position), quat(qmul(fq, q4(col.local.rotation))))
    });
    Kinematics { base, joints, colliders }
}

/// World positions of the 21 keypoints (MediaPipe order) from a forward pass.
pub fn keypoints(model: &HandModel, fk: &Kinematics) -> [Vec3; NUM_KEYPOINTS] {
    core::array::from_fn(|k| {
        let (j, local) = model.keypoints[k];
        let f = fk.joints[j];
        f.position + rotate(q4(f.rotation), local)
    })
}

/// Gradients of a forward pass's inputs.
#[derive(Clone, Debug, PartialEq)]
pub struct KinematicsGrad {
    /// ∂L/∂base (position and raw quaternion of the pose given to [`forward`]).
    pub base: PoseGrad,
    /// ∂L/∂q per joint.
    pub q: [f32; NUM_JOINTS],
}

/// Adjoint of [`forward`]: gradients on the collider poses → gradients on the base and the joint angles.
/// `base` and `q` are the inputs of the forward pass `fk`.
pub fn backward(
    model: &HandModel,
    base: &Pose,
    q: &[f32; NUM_JOINTS],
    fk: &Kinematics,
    grad_colliders: &[PoseGrad; NUM_COLLIDERS],
) -> KinematicsGrad {
    let mut gj = [PoseGrad::ZERO; NUM_JOINTS];
    for c in 0..NUM_COLLIDERS {
        let col = &model.colliders[c];
        let f = fk.joints[col.joint];
        let fq = q4(f.rotation);
        let g = grad_colliders[c];
        let (gq_rot, _) = rotate_backward(fq, col.local.position, g.position);
        let (gq_mul, _) = qmul_backward(fq, q4(col.local.rotation), g.rotation);
        gj[col.joint] += PoseGrad { position: g.position, rotation: gq_rot + gq_mul };
    }
    let mut gbase = PoseGrad::ZERO;
    let mut gqs = [0.0; NUM_JOINTS];
    for j in (0..NUM_JOINTS).rev() {
        let jt = &model.joints[j];
        let parent = jt.parent.map_or(fk.base, |p| fk.joints[p]);
        let pq = q4(parent.rotation);
        let (e, de) = hinge(jt.axis, q[j]);
        let r = q4(jt.offset_rotation);
        let m = qmul(r, e);
        let g = gj[j];
        let (gq_rot, _) = rotate_backward(pq, jt.offset, g.position);
        let (gq_mul, gm) = qmul_backward(pq, m, g.rotation);
        let (_, ge) = qmul_backward(r, e, gm);
        gqs[j] = ge.dot(de);
        let gp = PoseGrad { position: g.position, rotation: gq_rot + gq_mul };
        match jt.parent {
            Some(p) => gj[p] += gp,
            None => gbase += gp,
        }
    }
    let (bq, n) = normalize4(q4(base.rotation));
    gbase.rotation = normalize4_backward(bq, n, gbase.rotation);
    KinematicsGrad { base: gbase, q: gqs }
}

#[cfg(test)]
mod tests {
    use super::super::model::{CapsuleConvention, Side, DEFAULT_INITIAL_QPOS};
    use super::*;
    use crate::rng::Pcg32;

    fn weights(rng: &mut Pcg32) -> [PoseGrad; NUM_COLLIDERS] {
        core::array::from_fn(|_| PoseGrad {
            position: Vec3::new(rng.normal_f32(), rng.normal_f32(), rng.normal_f32()),
            rotation: Vec4::new(rng.normal_f32(), rng.normal_f32(), rng.normal_f32(), rng.normal_f32()),
        })
    }

    fn loss(w: &[PoseGrad; NUM_COLLIDERS], fk: &Kinematics) -> f64 {
        let mut s = 0.0f64;
        for (g, p) in w.iter().zip(&fk.colliders) {
            s += f64::from(g.position.dot(p.position)) + f64::from(g.rotation.dot(q4(p.rotation)));
        }
        s
    }

    #[test]
    fn identity_base_default_pose_matches_chain() {
        // With q = 0 and the identity base, FF's proximal capsule sits at palm offset + knuckle offset +
        // half its MJCF length, all scaled: (0.033, 0, 0.034 + 0.095 + 0.0225) × 2.
        let m = HandModel::new(Side::Right, 2.0, CapsuleConvention::Original);
        let fk = forward(&m, &Pose::IDENTITY, &[0.0; NUM_JOINTS]);
        let p = fk.colliders[3].position;
        assert!((p - Vec3::new(0.066, 0.0, 0.303)).length() < 1e-6, "{p}");
        // the wrist capsule is turned 90° about x: its axis lies along -y of the base
        let z = fk.colliders[0].rotation * Vec3::Z;
        assert!((z - Vec3::new(0.0, -1.0, 0.0)).length() < 1e-3, "{z}");
        // the left hand mirrors the right in x
        let ml = HandModel::new(Side::Left, 2.0, CapsuleConvention::Original);
        // (THJ2's axis is not mirrored in the MJCF, so it is held at 0 here)
        let mut q = DEFAULT_INITIAL_QPOS;
        q[21] = 0.0;
        let fr = forward(&m, &Pose::IDENTITY, &q);
        let fl = forward(&ml, &Pose::IDENTITY, &q);
        for c in 0..NUM_COLLIDERS {
            let (a, b) = (fr.colliders[c].position, fl.colliders[c].position);
            assert!((a - Vec3::new(-b.x, b.y, b.z)).length() < 2e-3, "collider {c}: {a} vs {b}");
        }
    }

    #[test]
    fn adjoint_matches_central_differences() {
        let m = HandModel::new(Side::Left, 2.5, CapsuleConvention::Original);
        let mut rng = Pcg32::new(3, 1);
        let w = weights(&mut rng);
        let base = Pose::new(Vec3::new(0.5, 0.2, 0.3), Quat::from_euler(glam::EulerRot::XYZ, 0.3, -0.7, 1.1));
        let q = DEFAULT_INITIAL_QPOS;
        let fk = forward(&m, &base, &q);
        let g = backward(&m, &base, &q, &fk, &w);
        let h = 1e-3f32;
        let tol = |a: f64, n: f64| (a - n).abs() <= 2e-3 * (1.0 + n.abs());
        for j in 0..NUM_JOINTS {
            let (mut qp, mut qm) = (q, q);
            qp[j] += h;
            qm[j] -= h;
            let num = (loss(&w, &forward(&m, &base, &qp)) - loss(&w, &forward(&m, &base, &qm)))
                / f64::from(2.0 * h);
            assert!(tol(f64::from(g.q[j]), num), "joint {j}: adjoint {} vs numeric {num}", g.q[j]);
        }
        for k in 0..7 {
            let shift = |s: f32| {
                let mut b = base;
                let mut r = q4(b.rotation);
                if k < 3 {
                    b.position[k] += s;
                } else {
                    r[k - 3] += s;
                }
                b.rotation = quat(r);
                loss(&w, &forward(&m, &b, &q))
            };
            let num = (shift(h) - shift(-h)) / f64::from(2.0 * h);
            let ana = if k < 3 { g.base.position[k] } else { g.base.rotation[k - 3] };
            assert!(tol(f64::from(ana), num), "base component {k}: adjoint {ana} vs numeric {num}");
        }
    }
}
