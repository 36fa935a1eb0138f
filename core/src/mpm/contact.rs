//! Kinematic rigid colliders and their soft contact with grid nodes (the original's `grid_op_v2`),
//! with the adjoint, and the interpolation of collider poses across the substeps of an environment
//! step.
//!
//! Per node and per collider in sequence: transform the node into the collider frame, evaluate the
//! analytic signed distance `d`; influence `min(exp(−softness·d), 1)`; contact if influence exceeds the
//! threshold or `d ≤ 0`. The collider's velocity at the node is `(T_next·T_cur⁻¹·x − x)/dt`. The
//! relative velocity is split into normal and tangential parts; when approaching, the tangential part
//! is scaled by `max(0, |v_t| + μ·v_n)/|v_t|`; `v = v_body + v_rel(1 − influence) + v_t·influence`.

use crate::geom::{Pose, Shape};

use super::real::{Qt, Real, V3};

/// A kinematic collider: an analytic shape and its friction coefficient with the material.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Collider {
    /// Shape in the collider's local frame (capsules along local z).
    pub shape: Shape,
    /// Coulomb friction coefficient μ against the material (DexDeform: 0.9; 0.5 in Flip).
    pub friction: f32,
}

/// A collider pose as the simulator takes it and as its gradient comes back: position and a raw
/// quaternion `(x, y, z, w)` (glam's order). The simulator normalises the quaternion (it interpolates
/// by normalised lerp), so the gradient with respect to the raw components is tangent to the sphere
/// for unit inputs.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ColliderPose<T = f32> {
    /// Position (simulation units).
    pub position: [T; 3],
    /// Rotation quaternion `(x, y, z, w)`, not necessarily normalised.
    pub rotation: [T; 4],
}

impl<T: Real> ColliderPose<T> {
    /// A pose from a [`Pose`] (converting the scalar type).
    pub fn from_pose(p: &Pose) -> Self {
        let c = |v: f32| T::from_f64(f64::from(v));
        Self {
            position: [c(p.position.x), c(p.position.y), c(p.position.z)],
            rotation: [c(p.rotation.x), c(p.rotation.y), c(p.rotation.z), c(p.rotation.w)],
        }
    }
}

impl From<Pose> for ColliderPose<f32> {
    fn from(p: Pose) -> Self {
        Self::from_pose(&p)
    }
}

/// A collider shape in the simulator's scalar type.
#[derive(Clone, Copy, Debug)]
pub enum ShapeT<T> {
    /// Ball.
    Sphere(T),
    /// Capsule along local z: radius, half length.
    Capsule(T, T),
    /// Box: half extents.
    Box(V3<T>),
}

impl<T: Real> ShapeT<T> {
    /// Convert a [`Shape`].
    pub fn from_shape(s: &Shape) -> Self {
        let c = |v: f32| T::from_f64(f64::from(v));
        match *s {
            Shape::Sphere { radius } => ShapeT::Sphere(c(radius)),
            Shape::Capsule { radius, half_length } => ShapeT::Capsule(c(radius), c(half_length)),
            Shape::Box { half_extents } => {
                ShapeT::Box(V3([c(half_extents.x), c(half_extents.y), c(half_extents.z)]))
            }
        }
    }

    /// Signed distance, unit outward normal (the SDF's gradient) and the data the normal's Jacobian
    /// needs, at the local point `p`.
    #[inline(always)]
    fn eval(&self, p: V3<T>) -> Sdf<T> {
        let tiny = T::from_f64(1e-30);
        match *self {
            ShapeT::Sphere(r) => {
                let len2 = p.norm2();
                let s = (len2 + tiny).sqrt();
                Sdf { d: len2.sqrt() - r, n: p.scale(T::ONE / s), u: p, s, mask: [true; 3] }
            }
            ShapeT::Capsule(r, h) => {
                let z = p.0[2].max(-h).min(h);
                let u = V3([p.0[0], p.0[1], p.0[2] - z]);
                let len2 = u.norm2();
                let s = (len2 + tiny).sqrt();
                let outside = p.0[2] > h || p.0[2] < -h;
                Sdf { d: len2.sqrt() - r, n: u.scale(T::ONE / s), u, s, mask: [true, true, outside] }
            }
            ShapeT::Box(h) => {
                let sign = |v: T| if v < T::ZERO { -T::ONE } else { T::ONE };
                let sg = V3([sign(p.0[0]), sign(p.0[1]), sign(p.0[2])]);
                let q = V3([p.0[0].abs() - h.0[0], p.0[1].abs() - h.0[1], p.0[2].abs() - h.0[2]]);
                let qmax = q.0[0].max(q.0[1]).max(q.0[2]);
                if qmax <= T::ZERO {
                    // Inside: the face(s) of the largest q.
                    let mut g = V3::zero();
                    for a in 0..3 {
                        if q.0[a] == qmax {
                            g.0[a] = sg.0[a];
                        }
                    }
                    let s = (g.norm2() + tiny).sqrt();
                    Sdf { d: qmax, n: g.scale(T::ONE / s), u: g, s, mask: [false; 3] }
                } else {
                    let q2 = V3([q.0[0].max(T::ZERO), q.0[1].max(T::ZERO), q.0[2].max(T::ZERO)]);
                    let u = q2.cmul(sg);
                    let len2 = u.norm2();
                    let s = (len2 + tiny).sqrt();
                    Sdf {
                        d: len2.sqrt(),
                        n: u.scale(T::ONE / s),
                        u,
                        s,
                        mask: [q.0[0] > T::ZERO, q.0[1] > T::ZERO, q.0[2] > T::ZERO],
                    }
                }
            }
        }
    }
}

/// Signed distance evaluation: `n = u/s` with `∂u/∂p = diag(mask)`.
#[derive(Clone, Copy, Debug)]
struct Sdf<T> {
    d: T,
    n: V3<T>,
    u: V3<T>,
    s: T,
    mask: [bool; 3],
}

impl<T: Real> Sdf<T> {
    /// `(∂n/∂p)ᵀ g`.
    #[inline(always)]
    fn normal_vjp(&self, g: V3<T>) -> V3<T> {
        let inv = T::ONE / self.s;
        let r = g.scale(inv) - self.u.scale(self.u.dot(g) * inv * inv * inv);
        V3([
            if self.mask[0] { r.0[0] } else { T::ZERO },
            if self.mask[1] { r.0[1] } else { T::ZERO },
            if self.mask[2] { r.0[2] } else { T::ZERO },
        ])
    }
}

/// A unit-quaternion pose in the simulator's scalar type.
#[derive(Clone, Copy, Debug, Default)]
pub struct RigidPose<T> {
    /// Position.
    pub p: V3<T>,
    /// Unit rotation.
    pub q: Qt<T>,
}

/// Pose at fraction `alpha` of an environment step: lerp of positions, normalised lerp of quaternions
/// (taking the shorter arc).
#[inline]
pub fn interpolate<T: Real>(a: &ColliderPose<T>, b: &ColliderPose<T>, alpha: T) -> RigidPose<T> {
    let (q, _, _) = nlerp_raw(a, b, alpha);
    let oma = T::ONE - alpha;
    let p = V3(a.position).scale(oma) + V3(b.position).scale(alpha);
    RigidPose { p, q }
}

#[inline(always)]
fn nlerp_raw<T: Real>(a: &ColliderPose<T>, b: &ColliderPose<T>, alpha: T) -> (Qt<T>, T, T) {
    let qa = Qt(a.rotation);
    let qb = Qt(b.rotation);
    let sign = if qa.dot4(qb) < T::ZERO { -T::ONE } else { T::ONE };
    let oma = T::ONE - alpha;
    let mut r = [T::ZERO; 4];
    for i in 0..4 {
        r[i] = qa.0[i] * oma + qb.0[i] * alpha * sign;
    }
    let n = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3]).sqrt();
    let inv = T::ONE / n;
    (Qt([r[0] * inv, r[1] * inv, r[2] * inv, r[3] * inv]), n, sign)
}

/// Adjoint of [`interpolate`]: accumulates `dL/da` and `dL/db` from `dL/dp` and `dL/dq`.
#[inline]
pub fn interpolate_backward<T: Real>(
    a: &ColliderPose<T>,
    b: &ColliderPose<T>,
    alpha: T,
    g_p: V3<T>,
    g_q: Qt<T>,
    g_a: &mut ColliderPose<T>,
    g_b: &mut ColliderPose<T>,
) {
    let (q, n, sign) = nlerp_raw(a, b, alpha);
    let oma = T::ONE - alpha;
    for i in 0..3 {
        g_a.position[i] += g_p.0[i] * oma;
        g_b.position[i] += g_p.0[i] * alpha;
    }
    let d = q.dot4(g_q);
    for i in 0..4 {
        let g_raw = (g_q.0[i] - q.0[i] * d) / n;
        g_a.rotation[i] += g_raw * oma;
        g_b.rotation[i] += g_raw * alpha * sign;
    }
}

/// Contact constants shared by all colliders.
#[derive(Clone, Copy, Debug)]
pub struct ContactConsts<T> {
    /// Softness of the influence `exp(−softness·d)`.
    pub softness: T,
    /// Influence above which a node is in contact.
    pub threshold: T,
    /// Substep length.
    pub dt: T,
    /// A distance beyond which no node is in contact (the cut-off `ln(1/threshold)/softness` plus a
    /// margin); only lets kernels skip work, never changes a result.
    pub far: T,
}

impl<T: Real> ContactConsts<T> {
    /// Constants for `softness`, `threshold` and `dt`.
    pub fn new(softness: T, threshold: T, dt: T) -> Self {
        let (k, th) = (softness.to_f64(), threshold.to_f64());
        let far = if k > 0.0 && th > 0.0 && th < 1.0 { 1.01 * libm::log(1.0 / th) / k + 1e-6 } else { 1e-6 };
        Self { softness, threshold, dt, far: T::from_f64(far) }
    }
}

/// Whether the node at local point `xl` with signed distance `d` is in contact.
#[inline(always)]
fn in_contact<T: Real>(d: T, infl: T, k: &ContactConsts<T>) -> bool {
    (k.softness > T::ZERO && infl > k.threshold) || d <= T::ZERO
}

/// Contact of one collider at one node (position `xg`, velocity `v`); returns the new velocity.
#[inline]
pub fn contact_forward<T: Real>(
    shape: &ShapeT<T>,
    mu: T,
    cur: &RigidPose<T>,
    next: &RigidPose<T>,
    xg: V3<T>,
    v: V3<T>,
    k: &ContactConsts<T>,
) -> V3<T> {
    let xl = cur.q.rotate_inv(xg - cur.p);
    let sdf = shape.eval(xl);
    // Clearly beyond the influence cut-off (with a margin for rounding): skip the exponential.
    if sdf.d > k.far {
        return v;
    }
    let infl = (-(sdf.d * k.softness)).exp().min(T::ONE);
    if !in_contact(sdf.d, infl, k) {
        return v;
    }
    let nw = cur.q.rotate(sdf.n);
    let bv = (next.q.rotate(xl) + next.p - xg).scale(T::ONE / k.dt);
    let rel = v - bv;
    let vn = rel.dot(nw);
    let mut vt = rel - nw.scale(vn.min(T::ZERO));
    let l2 = vt.norm2();
    if vn < T::ZERO && l2 > T::from_f64(1e-30) {
        let l = l2.sqrt();
        vt = vt.scale((l + mu * vn).max(T::ZERO) / l);
    }
    bv + rel.scale(T::ONE - infl) + vt.scale(infl)
}

/// Gradients of one contact with respect to the two poses.
#[derive(Clone, Copy, Debug, Default)]
pub struct PoseGrads<T> {
    /// dL/d(current position).
    pub p_cur: V3<T>,
    /// dL/d(current unit quaternion).
    pub q_cur: Qt<T>,
    /// dL/d(next position).
    pub p_next: V3<T>,
    /// dL/d(next unit quaternion).
    pub q_next: Qt<T>,
}

impl<T: Real> PoseGrads<T> {
    /// Add another set.
    #[inline(always)]
    pub fn add(&mut self, o: &Self) {
        self.p_cur += o.p_cur;
        self.p_next += o.p_next;
        for i in 0..4 {
            self.q_cur.0[i] += o.q_cur.0[i];
            self.q_next.0[i] += o.q_next.0[i];
        }
    }
}

/// Adjoint of [`contact_forward`]: from `g = dL/dv_out` returns `dL/dv_in`, and adds the pose
/// gradients to `pg`. Returns `None` when the node was not in contact (then `dL/dv_in = g`).
#[inline]
pub fn contact_backward<T: Real>(
    shape: &ShapeT<T>,
    mu: T,
    cur: &RigidPose<T>,
    next: &RigidPose<T>,
    xg: V3<T>,
    v: V3<T>,
    k: &ContactConsts<T>,
    g: V3<T>,
    pg: &mut PoseGrads<T>,
) -> Option<V3<T>> {
    let w = xg - cur.p;
    let xl = cur.q.rotate_inv(w);
    let sdf = shape.eval(xl);
    if sdf.d > k.far {
        return None;
    }
    let e = (-(sdf.d * k.softness)).exp();
    let infl = e.min(T::ONE);
    if !in_contact(sdf.d, infl, k) {
        return None;
    }
    let inv_dt = T::ONE / k.dt;
    let nw = cur.q.rotate(sdf.n);
    let bv = (next.q.rotate(xl) + next.p - xg).scale(inv_dt);
    let rel = v - bv;
    let vn = rel.dot(nw);
    let vt0 = rel - nw.scale(vn.min(T::ZERO));
    let l2 = vt0.norm2();
    let friction = vn < T::ZERO && l2 > T::from_f64(1e-30);
    let (vt, l, b) = if friction {
        let l = l2.sqrt();
        let b = l + mu * vn;
        (vt0.scale(b.max(T::ZERO) / l), l, b)
    } else {
        (vt0, T::ONE, T::ONE)
    };
    // out = bv + rel (1 − infl) + vt infl
    let mut g_bv = g;
    let mut g_rel = g.scale(T::ONE - infl);
    let g_vt = g.scale(infl);
    let g_infl = g.dot(vt - rel);
    let mut g_vn = T::ZERO;
    let g_vt0 = if friction {
        if b > T::ZERO {
            // vt = vt0 · s, s = 1 + μ vn / l.
            let s = b / l;
            let g_s = g_vt.dot(vt0);
            g_vn += g_s * mu / l;
            // ds/dl = −μ vn / l², dl/dvt0 = vt0 / l.
            g_vt.scale(s) + vt0.scale(-g_s * mu * vn / (l * l * l))
        } else {
            V3::zero()
        }
    } else {
        g_vt
    };
    // vt0 = rel − min(vn, 0) nw
    g_rel += g_vt0;
    let mut g_nw = V3::zero();
    if vn < T::ZERO {
        g_vn -= g_vt0.dot(nw);
        g_nw -= g_vt0.scale(vn);
    }
    // vn = rel · nw
    g_rel += nw.scale(g_vn);
    g_nw += rel.scale(g_vn);
    // rel = v − bv
    let g_v = g_rel;
    g_bv -= g_rel;
    // bv = (R(q') xl + p' − xg) / dt
    let g_bv = g_bv.scale(inv_dt);
    pg.p_next += g_bv;
    let (gq_next, mut g_xl) = next.q.rotate_backward(xl, g_bv);
    for i in 0..4 {
        pg.q_next.0[i] += gq_next.0[i];
    }
    // nw = R(q) n
    let (gq_n, g_n) = cur.q.rotate_backward(sdf.n, g_nw);
    g_xl += sdf.normal_vjp(g_n);
    // infl = min(exp(−k d), 1); ∂d/∂xl = n
    if e < T::ONE {
        let g_d = -k.softness * e * g_infl;
        g_xl += sdf.n.scale(g_d);
    }
    // xl = R(q)ᵀ (xg − p)
    let (gq_x, g_w) = cur.q.rotate_inv_backward(w, g_xl);
    pg.p_cur -= g_w;
    for i in 0..4 {
        pg.q_cur.0[i] += gq_n.0[i] + gq_x.0[i];
    }
    Some(g_v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Pcg32;

    fn rand_pose(rng: &mut Pcg32, center: [f64; 3], spread: f64) -> ColliderPose<f64> {
        let mut q = [0.0; 4];
        for e in q.iter_mut() {
            *e = rng.uniform_f64() * 2.0 - 1.0;
        }
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        ColliderPose {
            position: core::array::from_fn(|i| center[i] + spread * (rng.uniform_f64() - 0.5)),
            rotation: q.map(|v| v / n),
        }
    }

    /// Central-difference check of the contact adjoint with respect to the input velocity and both
    /// raw poses (through the interpolation), for every shape, at many nodes around the surface.
    #[test]
    fn contact_adjoint_matches_central_differences() {
        let mut rng = Pcg32::new(21, 4);
        let shapes = [ShapeT::Sphere(0.05), ShapeT::Capsule(0.03, 0.04), ShapeT::Box(V3([0.05, 0.03, 0.04]))];
        let k = ContactConsts::new(666.0, 0.1, 5e-5);
        let mut checked = 0;
        for shape in &shapes {
            for _ in 0..60 {
                let a = rand_pose(&mut rng, [0.5, 0.5, 0.5], 0.01);
                let mut b = a;
                for i in 0..3 {
                    b.position[i] += 1e-4 * (rng.uniform_f64() - 0.5);
                }
                for i in 0..4 {
                    b.rotation[i] += 0.01 * (rng.uniform_f64() - 0.5);
                }
                let xg = V3(core::array::from_fn(|_| 0.5 + 0.12 * (rng.uniform_f64() - 0.5)));
                let v = V3(core::array::from_fn(|_| 2.0 * (rng.uniform_f64() - 0.5)));
                let gout = V3(core::array::from_fn(|_| rng.uniform_f64() - 0.5));
                let (a0, a1) = (0.25, 0.5);
                let f = |a: &ColliderPose<f64>, b: &ColliderPose<f64>, v: V3<f64>| {
                    let cur = interpolate(a, b, a0);
                    let next = interpolate(a, b, a1);
                    contact_forward(shape, 0.9, &cur, &next, xg, v, &k).dot(gout)
                };
                let cur = interpolate(&a, &b, a0);
                let next = interpolate(&a, &b, a1);
                let mut pg = PoseGrads::default();
                let Some(gv) = contact_backward(shape, 0.9, &cur, &next, xg, v, &k, gout, &mut pg) else {
                    continue;
                };
                let (mut ga, mut gb) = (ColliderPose::default(), ColliderPose::default());
                interpolate_backward(&a, &b, a0, pg.p_cur, pg.q_cur, &mut ga, &mut gb);
                interpolate_backward(&a, &b, a1, pg.p_next, pg.q_next, &mut ga, &mut gb);
                let h = 1e-7;
                let scale = 1.0 / k.dt;
                let close = |fd: f64, an: f64| (fd - an).abs() <= 1e-4 * (scale + fd.abs());
                // Skip nodes so close to a kink (contact switch, friction cone, box edge) that the
                // difference straddles it: the first and second halves of the difference disagree.
                let kinky =
                    |fp: f64, f0: f64, fm: f64| ((fp - f0) - (f0 - fm)).abs() > 1e-6 * scale * h * 1e3;
                let f0 = f(&a, &b, v);
                for i in 0..3 {
                    let mut vp = v;
                    vp.0[i] += h;
                    let mut vm = v;
                    vm.0[i] -= h;
                    let (fp, fm) = (f(&a, &b, vp), f(&a, &b, vm));
                    if kinky(fp, f0, fm) {
                        continue;
                    }
                    let fd = (fp - fm) / (2.0 * h);
                    assert!(close(fd, gv.0[i]), "v[{i}] {fd} {}", gv.0[i]);
                    checked += 1;
                }
                for which in 0..2 {
                    for i in 0..7 {
                        let bump = |pose: &ColliderPose<f64>, d: f64| {
                            let mut p = *pose;
                            if i < 3 {
                                p.position[i] += d;
                            } else {
                                p.rotation[i - 3] += d;
                            }
                            p
                        };
                        let (fp, fm) = if which == 0 {
                            (f(&bump(&a, h), &b, v), f(&bump(&a, -h), &b, v))
                        } else {
                            (f(&a, &bump(&b, h), v), f(&a, &bump(&b, -h), v))
                        };
                        if kinky(fp, f0, fm) {
                            continue;
                        }
                        let fd = (fp - fm) / (2.0 * h);
                        let g = if which == 0 { ga } else { gb };
                        let an = if i < 3 { g.position[i] } else { g.rotation[i - 3] };
                        assert!(close(fd, an), "pose {which} comp {i}: fd {fd} vs {an} ({shape:?})");
                        checked += 1;
                    }
                }
            }
        }
        assert!(checked > 300, "only {checked} components checked");
    }
}
