//! Whole-simulator tests: conservation, physical behaviour, errors, and central-difference checks of
//! the adjoint through full substeps and a multi-step rollout with contact and plasticity (in f64,
//! where differences with h = 1e-6 resolve the gradient to ~1e-8 relative).

use alloc::vec::Vec;

use glam::{Quat, Vec3};

use super::svd::LANES;
use super::*;
use crate::geom::{Pose, Shape};
use crate::rng::Pcg32;
use crate::sampling::Solid;

fn block_particles<T: Real>(center: [f32; 3], size: [f32; 3], n: usize, seed: u64) -> Vec<[T; 3]> {
    let mut rng = Pcg32::new(seed, 0);
    Solid::Box { center, size }
        .sample(n, &mut rng)
        .iter()
        .map(|p| [p.x, p.y, p.z].map(|e| T::from_f64(f64::from(e))))
        .collect()
}

fn pose<T: Real>(p: [f32; 3], q: Quat) -> ColliderPose<T> {
    ColliderPose::from_pose(&Pose::new(Vec3::from(p), q))
}

fn grid_mass<const N: usize, T: Real>(sim: &Simulator<N, T>) -> f64 {
    sim.nodes.iter().map(|n| n.m.to_f64()).sum()
}

#[test]
fn mass_is_conserved_on_the_grid_every_substep() {
    let params = Params { gravity: [0.0, -300.0, 0.0], ..Params::default() };
    let x = block_particles::<f64>([0.5, 0.2, 0.5], [0.2, 0.1, 0.2], 3000, 1);
    let n = x.len();
    let mut sim =
        Simulator::<32, f64>::new(params, alloc::vec![Material::default()], Vec::new(), alloc::vec![0; n])
            .unwrap();
    let mut s = State::at_rest(x);
    let total = n as f64 * f64::from(params.particle_mass);
    for step in 0..20 {
        sim.substep(&mut s, &[], &[], 0, step).unwrap();
        // Every particle binned exactly once.
        let mut seen = alloc::vec![false; n];
        for &p in &sim.blocks.order {
            assert!(!seen[p as usize]);
            seen[p as usize] = true;
        }
        assert!(seen.iter().all(|&b| b));
        let m = grid_mass(&sim);
        assert!((m - total).abs() <= 1e-12 * total, "substep {step}: grid mass {m} vs {total}");
    }
}

#[test]
fn linear_momentum_is_conserved_without_gravity_walls_or_colliders() {
    let params =
        Params { gravity: [0.0; 3], wall_band: 0, ground_friction: 0.0, dt: 1e-4, ..Params::default() };
    let x = block_particles::<f64>([0.5, 0.5, 0.5], [0.2, 0.15, 0.2], 2000, 2);
    let n = x.len();
    let mut rng = Pcg32::new(3, 3);
    let mut s = State::at_rest(x);
    for p in 0..n {
        s.v[p] = [0.3, -0.2, 0.1].map(|b| b + 0.5 * (rng.uniform_f64() - 0.5));
        for e in s.f[p].iter_mut() {
            *e += 0.05 * (rng.uniform_f64() - 0.5);
        }
        for e in s.c[p].iter_mut() {
            *e = 2.0 * (rng.uniform_f64() - 0.5);
        }
    }
    let mat = Material { yield_stress: 50.0, ..Material::default() };
    let mut sim = Simulator::<32, f64>::new(params, alloc::vec![mat], Vec::new(), alloc::vec![0; n]).unwrap();
    let momentum = |s: &State<f64>| {
        let mut m = [0.0f64; 3];
        for v in &s.v {
            for a in 0..3 {
                m[a] += v[a];
            }
        }
        m
    };
    let p0 = momentum(&s);
    let v0 = s.v.clone();
    for step in 0..30 {
        sim.substep(&mut s, &[], &[], 0, step).unwrap();
    }
    let p1 = momentum(&s);
    for a in 0..3 {
        assert!((p1[a] - p0[a]).abs() < 1e-9 * n as f64, "axis {a}: {} -> {}", p0[a], p1[a]);
    }
    // The velocities did change (stress and C are not zero), so the test is not vacuous.
    let dv = s.v.iter().zip(&v0).map(|(a, b)| (a[0] - b[0]).abs()).fold(0.0f64, f64::max);
    assert!(dv > 1e-2, "largest velocity change {dv}");
}

fn gyration(s: &State<f32>) -> ([f64; 3], [f64; 3]) {
    let n = s.len() as f64;
    let mut c = [0.0f64; 3];
    for x in &s.x {
        for a in 0..3 {
            c[a] += f64::from(x[a]) / n;
        }
    }
    let mut g = [0.0f64; 3];
    for x in &s.x {
        for a in 0..3 {
            g[a] += (f64::from(x[a]) - c[a]).powi(2) / n;
        }
    }
    (c, g.map(libm::sqrt))
}

fn mean_det(s: &State<f32>) -> f64 {
    s.f.iter().map(|f| f64::from(super::real::M3::from_array(*f).det())).sum::<f64>() / s.len() as f64
}

#[test]
fn elastic_ball_dropped_on_the_floor_keeps_its_volume_and_shape() {
    let params = Params { substeps: 40, ..Params::default() };
    let mut rng = Pcg32::new(4, 0);
    let ball = Solid::Sphere { center: [0.5, 0.3, 0.5], radius: 0.08 };
    let x: Vec<[f32; 3]> = ball.sample(1200, &mut rng).iter().map(|p| p.to_array()).collect();
    let n = x.len();
    let mat = Material { youngs_modulus: 4000.0, poisson_ratio: 0.2, yield_stress: 1e9 };
    let mut sim = Simulator::<32>::new(params, alloc::vec![mat], Vec::new(), alloc::vec![0; n]).unwrap();
    let mut s = State::at_rest(x);
    let (c0, g0) = gyration(&s);
    // 0.08 s: the fall (0.3 − 0.08 − 3dx above the floor takes ~0.03 s at 300), then rest.
    for k in 0..40 {
        sim.step(&mut s, &[], &[], k * 40).unwrap();
    }
    let (c1, g1) = gyration(&s);
    let j = mean_det(&s);
    let floor = 3.0 / 32.0;
    assert!(c1[1] < c0[1] - 0.1, "it fell: {c0:?} -> {c1:?}");
    assert!(s.x.iter().all(|x| f64::from(x[1]) >= floor - 1e-6), "nothing below the floor");
    assert!((j - 1.0).abs() < 0.05, "volume kept: mean det F = {j}");
    for a in 0..3 {
        assert!((g1[a] / g0[a] - 1.0).abs() < 0.15, "shape kept on axis {a}: {g0:?} -> {g1:?}");
    }
    // No particle yielded: the elastic F has no large deviatoric strain left in a resting ball.
    assert!(s.f.iter().all(|f| f.iter().all(|e| e.is_finite())));
}

/// A box pressed into a block of dough and lifted away again leaves a dent (plastic, τ_Y low) that
/// an elastic block (τ_Y huge) does not keep.
#[test]
fn plastic_block_pressed_by_a_box_keeps_its_dent_after_the_box_leaves() {
    let at = |y: f32| pose::<f32>([0.5, y, 0.5], Quat::IDENTITY);
    let run = |yield_stress: f32| -> (f64, f64) {
        let params = Params { substeps: 20, dt: 1e-4, ..Params::default() };
        // Block 0.3 × 0.1 × 0.3 standing on the floor band (3dx = 0.094 at N = 32).
        let x = block_particles::<f32>([0.5, 0.15, 0.5], [0.3, 0.1, 0.3], 2500, 7);
        let n = x.len();
        let mat = Material { youngs_modulus: 4000.0, poisson_ratio: 0.2, yield_stress };
        let tool =
            Collider { shape: Shape::Box { half_extents: Vec3::new(0.05, 0.05, 0.05) }, friction: 0.9 };
        let mut sim =
            Simulator::<32>::new(params, alloc::vec![mat], alloc::vec![tool], alloc::vec![0; n]).unwrap();
        // Box bottom 0.03 above the top; press it 0.04 into the dough over 12 steps, lift it back
        // over 12, then wait 8.
        let y_up = 0.2 + 0.05 + 0.03;
        let mut ys: Vec<f32> = alloc::vec![y_up; 6];
        ys.extend((1..=12).map(|i| y_up - 0.07 * i as f32 / 12.0));
        ys.extend((1..=12).map(|i| y_up - 0.07 + 0.07 * i as f32 / 12.0));
        ys.extend([y_up; 8]);
        let mut ep = Episode::new_with_poses(State::at_rest(x), alloc::vec![at(y_up)]);
        for y in &ys {
            ep.advance(&mut sim, &[at(*y)]).unwrap();
        }
        let s = ep.last();
        let height = |r0: f32, r1: f32| {
            let mut h = 0.0f32;
            for x in &s.x {
                let r = ((x[0] - 0.5).powi(2) + (x[2] - 0.5).powi(2)).sqrt();
                if r >= r0 && r < r1 {
                    h = h.max(x[1]);
                }
            }
            f64::from(h)
        };
        (height(0.0, 0.03), height(0.1, 0.14))
    };
    let (centre_p, rim_p) = run(50.0);
    let (centre_e, rim_e) = run(1e9);
    let dent_p = rim_p - centre_p;
    let dent_e = rim_e - centre_e;
    assert!(dent_p > 0.01, "plastic dent {dent_p} (centre {centre_p}, rim {rim_p})");
    assert!(dent_e < 0.5 * dent_p, "elastic block recovers: dent {dent_e} vs plastic {dent_p}");
}

#[test]
fn non_finite_state_is_an_error_naming_substep_and_particle() {
    let x = block_particles::<f32>([0.5, 0.3, 0.5], [0.1, 0.1, 0.1], 300, 9);
    let n = x.len();
    let mut sim = Simulator::<16>::new(
        Params::default(),
        alloc::vec![Material::default()],
        Vec::new(),
        alloc::vec![0; n],
    )
    .unwrap();
    let mut s = State::at_rest(x);
    s.f[17][0] = f32::NAN;
    let e = sim.step(&mut s, &[], &[], 80).unwrap_err();
    // Particle 17's NaN spreads to its neighbours through the grid within the substep, but the
    // reported one is the lowest index, deterministically; the substep is the first one.
    match e {
        MpmError::NonFinite { substep, particle } => {
            assert_eq!(substep, 80);
            assert!(particle <= 17);
        }
        other => panic!("unexpected {other:?}"),
    }
    // Out-of-domain input is refused before stepping.
    let mut s = State::at_rest(block_particles::<f32>([0.5, 0.3, 0.5], [0.1, 0.1, 0.1], 300, 9));
    s.x[5] = [0.01, 0.5, 0.5];
    assert_eq!(sim.step(&mut s, &[], &[], 0), Err(MpmError::OutOfDomain { particle: 5 }));
}

#[test]
fn cfl_violation_is_an_error() {
    let x = block_particles::<f32>([0.5, 0.5, 0.5], [0.1, 0.1, 0.1], 300, 9);
    let n = x.len();
    let params = Params { gravity: [0.0; 3], ..Params::default() };
    let mut sim =
        Simulator::<16>::new(params, alloc::vec![Material::default()], Vec::new(), alloc::vec![0; n])
            .unwrap();
    let mut s = State::at_rest(x);
    // 2000 units/s × 5e-5 s = 0.1 = 1.6 cells at N = 16.
    s.v.iter_mut().for_each(|v| *v = [2000.0, 0.0, 0.0]);
    match sim.step(&mut s, &[], &[], 0) {
        Err(MpmError::Cfl { substep: 0, particle: 0, cells, .. }) => assert!(cells > 1.0),
        other => panic!("unexpected {other:?}"),
    }
}

/// A small f64 scene with plastic flow, gravity, the floor and a rotated box collider moving into
/// the dough, for the gradient checks.
struct GradScene {
    sim: Simulator<16, f64>,
    s0: State<f64>,
    poses: Vec<Vec<ColliderPose<f64>>>,
    /// Loss weights: L = Σ wx·x + wv·v + wf·F + wc·C over the seeded states.
    w: State<f64>,
}

fn grad_scene(substeps: usize, steps: usize, with_collider: bool) -> GradScene {
    let params = Params { substeps, dt: 1e-4, ..Params::default() };
    let x = block_particles::<f64>([0.5, 0.28, 0.5], [0.16, 0.1, 0.16], 120, 12);
    let n = x.len();
    let mut rng = Pcg32::new(13, 1);
    let mut s0 = State::at_rest(x);
    for p in 0..n {
        s0.v[p] = core::array::from_fn(|_| 0.4 * (rng.uniform_f64() - 0.5));
        // Half the particles start beyond the yield surface, half inside it.
        let base = if p % 2 == 0 {
            [1.25, 0.0, 0.0, 0.0, 0.85, 0.0, 0.0, 0.0, 1.0]
        } else {
            [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        };
        s0.f[p] = core::array::from_fn(|i| base[i] + 0.1 * (rng.uniform_f64() - 0.5));
        s0.c[p] = core::array::from_fn(|_| 4.0 * (rng.uniform_f64() - 0.5));
    }
    let mat = Material { youngs_modulus: 4000.0, poisson_ratio: 0.2, yield_stress: 150.0 };
    let colliders = if with_collider {
        alloc::vec![Collider {
            shape: Shape::Box { half_extents: Vec3::new(0.06, 0.02, 0.05) },
            friction: 0.9
        }]
    } else {
        Vec::new()
    };
    let sim = Simulator::<16, f64>::new(params, alloc::vec![mat], colliders, alloc::vec![0; n]).unwrap();
    let poses = (0..=steps)
        .map(|k| {
            if with_collider {
                let q = Quat::from_axis_angle(Vec3::new(0.3, 1.0, 0.2).normalize(), 0.3 + 0.05 * k as f32);
                alloc::vec![pose([0.5 + 0.004 * k as f32, 0.355 - 0.006 * k as f32, 0.5], q)]
            } else {
                Vec::new()
            }
        })
        .collect();
    let mut w = State::zeros(n);
    for p in 0..n {
        w.x[p] = core::array::from_fn(|_| rng.uniform_f64() - 0.5);
        w.v[p] = core::array::from_fn(|_| 0.01 * (rng.uniform_f64() - 0.5));
        w.f[p] = core::array::from_fn(|_| 0.01 * (rng.uniform_f64() - 0.5));
        w.c[p] = core::array::from_fn(|_| 1e-4 * (rng.uniform_f64() - 0.5));
    }
    GradScene { sim, s0, poses, w }
}

fn dot_state(a: &State<f64>, b: &State<f64>) -> f64 {
    let mut s = 0.0;
    for p in 0..a.len() {
        s += (0..3).map(|i| a.x[p][i] * b.x[p][i] + a.v[p][i] * b.v[p][i]).sum::<f64>();
        s += (0..9).map(|i| a.f[p][i] * b.f[p][i] + a.c[p][i] * b.c[p][i]).sum::<f64>();
    }
    s
}

impl GradScene {
    fn rollout(&mut self, s0: &State<f64>, poses: &[Vec<ColliderPose<f64>>]) -> Episode<f64> {
        let mut ep = Episode::new_with_poses(s0.clone(), poses[0].clone());
        for k in 1..poses.len() {
            ep.advance(&mut self.sim, &poses[k]).unwrap();
        }
        ep
    }
    /// Loss on the last state and (half weight) on the first intermediate one.
    fn loss(&mut self, s0: &State<f64>, poses: &[Vec<ColliderPose<f64>>]) -> f64 {
        let ep = self.rollout(s0, poses);
        let k = ep.steps();
        dot_state(ep.state(k), &self.w) + 0.5 * dot_state(ep.state(1), &self.w)
    }
}

/// Which scalar of the inputs a check perturbs.
#[derive(Clone, Copy, Debug)]
enum Input {
    X(usize, usize),
    V(usize, usize),
    F(usize, usize),
    C(usize, usize),
    Pose(usize, usize, usize),
}

fn perturb(s: &mut State<f64>, poses: &mut [Vec<ColliderPose<f64>>], what: Input, h: f64) {
    match what {
        Input::X(p, i) => s.x[p][i] += h,
        Input::V(p, i) => s.v[p][i] += h,
        Input::F(p, i) => s.f[p][i] += h,
        Input::C(p, i) => s.c[p][i] += h,
        Input::Pose(k, c, i) if i < 3 => poses[k][c].position[i] += h,
        Input::Pose(k, c, i) => poses[k][c].rotation[i - 3] += h,
    }
}

fn analytic(g: &EpisodeGrad<f64>, what: Input) -> f64 {
    match what {
        Input::X(p, i) => g.initial.x[p][i],
        Input::V(p, i) => g.initial.v[p][i],
        Input::F(p, i) => g.initial.f[p][i],
        Input::C(p, i) => g.initial.c[p][i],
        Input::Pose(k, c, i) if i < 3 => g.poses[k][c].position[i],
        Input::Pose(k, c, i) => g.poses[k][c].rotation[i - 3],
    }
}

/// Central differences against the adjoint. Components whose difference quotient changes between
/// h and h/2 straddle a kink (a particle crossing a cell boundary, a node switching contact, a
/// particle starting to yield) and are skipped; at most a fifth may be.
fn check_gradients(scene: &mut GradScene, inputs: &[Input], rel: f64) {
    let s0 = scene.s0.clone();
    let poses = scene.poses.clone();
    let ep = scene.rollout(&s0, &poses);
    let k = ep.steps();
    let mut w_half = scene.w.clone();
    w_half.x.iter_mut().flatten().for_each(|e| *e *= 0.5);
    w_half.v.iter_mut().flatten().for_each(|e| *e *= 0.5);
    w_half.f.iter_mut().flatten().for_each(|e| *e *= 0.5);
    w_half.c.iter_mut().flatten().for_each(|e| *e *= 0.5);
    let g = ep.backward(&mut scene.sim, &[(k, scene.w.clone()), (1, w_half)]).unwrap();
    let mut skipped = 0;
    let mut scale = 0.0f64;
    let mut results = Vec::new();
    for &what in inputs {
        let h = 1e-6;
        let mut quot = [0.0; 2];
        for (j, hh) in [h, 0.5 * h].into_iter().enumerate() {
            let (mut sp, mut pp) = (s0.clone(), poses.clone());
            perturb(&mut sp, &mut pp, what, hh);
            let lp = scene.loss(&sp, &pp);
            let (mut sm, mut pm) = (s0.clone(), poses.clone());
            perturb(&mut sm, &mut pm, what, -hh);
            let lm = scene.loss(&sm, &pm);
            quot[j] = (lp - lm) / (2.0 * hh);
        }
        let an = analytic(&g, what);
        scale = scale.max(an.abs());
        results.push((what, quot, an));
    }
    for (what, quot, an) in &results {
        let tol = rel * (an.abs() + 1e-3 * scale) + 1e-9;
        if (quot[0] - quot[1]).abs() > tol {
            skipped += 1;
            continue;
        }
        assert!((quot[0] - an).abs() <= tol, "{what:?}: central difference {} vs adjoint {an}", quot[0]);
    }
    assert!(skipped * 5 <= results.len(), "{skipped} of {} components straddle kinks", results.len());
}

fn particle_inputs(n: usize, every: usize) -> Vec<Input> {
    let mut v = Vec::new();
    for (j, p) in (0..n).step_by(every).enumerate() {
        v.push(Input::X(p, j % 3));
        v.push(Input::V(p, (j + 1) % 3));
        v.push(Input::F(p, j % 9));
        v.push(Input::C(p, (j + 4) % 9));
    }
    v
}

/// One substep without colliders: P2G (mass, momentum, stress), grid update (gravity, floor band)
/// and G2P adjoints together.
#[test]
fn substep_gradient_matches_central_differences() {
    let mut scene = grad_scene(1, 1, false);
    let n = scene.s0.len();
    check_gradients(&mut scene, &particle_inputs(n, 7), 1e-5);
}

/// Two environment steps of 4 substeps with a rotated box pressing into plastic dough: gradients
/// with respect to initial x, v, F, C and every pose component (position and raw quaternion) of
/// every step boundary.
#[test]
fn rollout_gradient_with_contact_and_plasticity_matches_central_differences() {
    let mut scene = grad_scene(4, 2, true);
    let n = scene.s0.len();
    let mut inputs = particle_inputs(n, 11);
    for k in 0..3 {
        for i in 0..7 {
            inputs.push(Input::Pose(k, 0, i));
        }
    }
    let g = {
        let ep = scene.rollout(&scene.s0.clone(), &scene.poses.clone());
        ep.backward(&mut scene.sim, &[(2, scene.w.clone())]).unwrap()
    };
    let pose_norm: f64 =
        g.poses.iter().flatten().map(|p| p.position.iter().map(|e| e * e).sum::<f64>()).sum();
    assert!(pose_norm > 0.0, "the collider touches the dough");
    // The last reverse substep (the first substep) cached its material points: both regimes occur.
    // (The tape keeps the SVD; the return mapping is recomputed from its σ, one material here.)
    assert_eq!(scene.sim.lame.len(), 1);
    let yielded = (0..n)
        .filter(|&p| {
            let sigma = real::V3([0, 1, 2].map(|i| scene.sim.mp[p / LANES].svd.sigma[i][p % LANES]));
            constitutive::yields(sigma, &scene.sim.lame[0])
        })
        .count();
    assert!(yielded > 0 && yielded < n, "{yielded} of {n} particles yield");
    check_gradients(&mut scene, &inputs, 1e-4);
}

/// The caller's particle order is only a labelling: [`Simulator::step`] and [`Episode::backward`]
/// run the particles sorted by block and cell, in an order of their own. A shuffled state, with two
/// very different materials interleaved, gives the same motion and gradients particle for particle,
/// to f64 rounding (P2G's sums add in another order). A step that kept the caller's object ids
/// against the sorted particles, or an adjoint that mixed the orders, fails this: the check that
/// mislabelled materials move the particles far more than the tolerance guards it.
#[test]
fn caller_particle_order_is_only_a_labelling() {
    let params = Params { substeps: 10, dt: 1e-4, ..Params::default() };
    let a = block_particles::<f64>([0.42, 0.2, 0.5], [0.12, 0.1, 0.16], 300, 21);
    let b = block_particles::<f64>([0.58, 0.2, 0.5], [0.12, 0.1, 0.16], 300, 22);
    let x: Vec<[f64; 3]> = a.iter().chain(&b).copied().collect();
    let n = x.len();
    let objects: Vec<u32> = (0..n).map(|p| u32::from(p >= a.len())).collect();
    let soft = Material { youngs_modulus: 2000.0, poisson_ratio: 0.2, yield_stress: 60.0 };
    let stiff = Material { youngs_modulus: 20000.0, poisson_ratio: 0.3, yield_stress: 1e4 };
    let tool = Collider { shape: Shape::Box { half_extents: Vec3::new(0.15, 0.02, 0.05) }, friction: 0.9 };
    let poses: Vec<Vec<ColliderPose<f64>>> = (0..=3)
        .map(|k| alloc::vec![pose([0.5, 0.272 - 0.012 * k as f32, 0.5], Quat::from_rotation_z(0.1))])
        .collect();
    // perm[p]: where the shuffled state keeps particle p.
    let mut perm: Vec<usize> = (0..n).collect();
    let mut rng = Pcg32::new(5, 0);
    for i in (1..n).rev() {
        perm.swap(i, rng.below(i as u32 + 1) as usize);
    }
    let shuffle = |s: &State<f64>| {
        let mut o = s.clone();
        for (p, &q) in perm.iter().enumerate() {
            (o.x[q], o.v[q], o.f[q], o.c[q]) = (s.x[p], s.v[p], s.f[p], s.c[p]);
        }
        o
    };
    let mut seed = State::zeros(n);
    for p in 0..n {
        seed.x[p] = core::array::from_fn(|i| ((p * 3 + i) % 7) as f64 - 3.0);
        seed.f[p][4] = 0.1;
    }
    let run = |s0: State<f64>, objects: Vec<u32>, seed: State<f64>| {
        let mut sim =
            Simulator::<16, f64>::new(params, alloc::vec![soft, stiff], alloc::vec![tool], objects).unwrap();
        let mut ep = Episode::new_with_poses(s0, poses[0].clone());
        for p in &poses[1..] {
            ep.advance(&mut sim, p).unwrap();
        }
        let g = ep.backward(&mut sim, &[(3, seed)]).unwrap();
        (ep.last().clone(), g)
    };
    let shuffled_objects = {
        let mut o = objects.clone();
        for (p, &q) in perm.iter().enumerate() {
            o[q] = objects[p];
        }
        o
    };
    let s0 = State::at_rest(x);
    let (end, g) = run(s0.clone(), objects.clone(), seed.clone());
    let (end_s, g_s) = run(shuffle(&s0), shuffled_objects, shuffle(&seed));
    let back = |v: &[[f64; 3]]| perm.iter().map(|&q| v[q]).collect::<Vec<_>>();
    let worst = |a: &[[f64; 3]], b: &[[f64; 3]]| {
        a.iter().zip(b).flat_map(|(a, b)| (0..3).map(move |i| (a[i] - b[i]).abs())).fold(0.0, f64::max)
    };
    let moved = worst(&end.x, &s0.x);
    let dx = worst(&end.x, &back(&end_s.x));
    assert!(moved > 1e-3, "the box pressed the dough ({moved})");
    assert!(dx < 1e-12, "positions differ by {dx} after shuffling");
    let gmax = g.initial.x.iter().flatten().fold(0.0f64, |m, e| m.max(e.abs()));
    let dg = worst(&g.initial.x, &back(&g_s.initial.x));
    assert!(dg < 1e-9 * gmax, "dL/dx0 differs by {dg} (largest {gmax})");
    let dgf = perm
        .iter()
        .enumerate()
        .flat_map(|(p, &q)| (0..9).map(move |i| (p, q, i)))
        .map(|(p, q, i)| (g.initial.f[p][i] - g_s.initial.f[q][i]).abs())
        .fold(0.0, f64::max);
    assert!(dgf < 1e-9 * gmax.max(1.0), "dL/dF0 differs by {dgf}");
    for (pa, pb) in g.poses.iter().flatten().zip(g_s.poses.iter().flatten()) {
        for i in 0..3 {
            let d = (pa.position[i] - pb.position[i]).abs();
            assert!(d <= 1e-9 * pa.position[i].abs().max(1.0), "pose gradient differs by {d}");
        }
    }
    // Guard: with the materials swapped between the objects the motion differs far beyond that.
    let swapped: Vec<u32> = objects.iter().map(|&o| 1 - o).collect();
    let (end_w, _) = run(s0.clone(), swapped, seed);
    let dw = worst(&end.x, &end_w.x);
    assert!(dw > 1e-6, "materials matter: {dw}");
}

/// A 3000-particle block of dough with a low yield stress and random velocity, `C` and `F` (so
/// material groups take the yielded branch), pressed by a box from above: the simulator, the box's
/// poses at the start and end of the step, and the state.
#[allow(clippy::type_complexity)]
fn pressed_block(
    substeps: usize,
    seed: u64,
    rng_seed: u64,
) -> (Params, Simulator<32>, [ColliderPose<f32>; 1], [ColliderPose<f32>; 1], State<f32>) {
    let params = Params { gravity: [0.0, -300.0, 0.0], substeps, ..Params::default() };
    let x = block_particles::<f32>([0.5, 0.2, 0.5], [0.2, 0.1, 0.2], 3000, seed);
    let n = x.len();
    let mat = Material { yield_stress: 20.0, ..Material::default() };
    let tool = Collider { shape: Shape::Box { half_extents: Vec3::new(0.08, 0.03, 0.08) }, friction: 0.9 };
    let sim = Simulator::<32>::new(params, alloc::vec![mat], alloc::vec![tool], alloc::vec![0; n]).unwrap();
    let (start, end) =
        ([pose::<f32>([0.5, 0.34, 0.5], Quat::IDENTITY)], [pose([0.5, 0.30, 0.5], Quat::IDENTITY)]);
    let mut rng = Pcg32::new(rng_seed, rng_seed);
    let mut s = State::at_rest(x);
    for p in 0..n {
        s.v[p] = [0.0, -0.5, 0.0].map(|b| b + 0.2 * (rng.uniform_f32() - 0.5));
        for e in s.c[p].iter_mut() {
            *e = 4.0 * (rng.uniform_f32() - 0.5);
        }
        for e in s.f[p].iter_mut() {
            *e += 0.1 * (rng.uniform_f32() - 0.5);
        }
    }
    (params, sim, start, end, s)
}

/// The recompute runs each substep from one buffer into the next instead of copying the state and
/// stepping it in place: every output bit, the tape and the error of a bad particle must be the
/// in-place substep's, whatever the destination held before.
#[test]
fn a_substep_into_another_buffer_matches_the_in_place_substep_bits() {
    let (params, mut sim, start, end, mut s) = pressed_block(4, 21, 5);
    let n = s.len();
    let bits = |s: &State<f32>| -> Vec<u32> {
        let flat = |v: &[f32]| v.iter().map(|e| e.to_bits()).collect::<Vec<_>>();
        [
            flat(s.x.as_flattened()),
            flat(s.v.as_flattened()),
            flat(s.f.as_flattened()),
            flat(s.c.as_flattened()),
        ]
        .concat()
    };
    let tape_bits = |sim: &Simulator<32>, t: usize| -> Vec<u32> {
        sim.tape_mp[t]
            .iter()
            .flat_map(|t| {
                let (u, v) = (t.svd.u.as_flattened().as_flattened(), t.svd.v.as_flattened().as_flattened());
                u.iter().chain(t.svd.sigma.as_flattened()).chain(v)
            })
            .chain(sim.tape_affine[t].iter().flat_map(|a| a.0.as_flattened()))
            .map(|e| e.to_bits())
            .collect()
    };
    // A destination of the wrong size first, then one full of NaN: nothing of it may survive.
    let mut dst = State::<f32>::zeros(7);
    let mut yielded = false;
    for sub in 0..params.substeps {
        sim.substep_taped(&mut dst, Some(&s), &start, &end, sub, sub, sim::Tape::Record(0)).unwrap();
        sim.substep_taped(&mut s, None, &start, &end, sub, sub, sim::Tape::Record(1)).unwrap();
        assert!(bits(&dst) == bits(&s), "substep {sub}: states differ");
        assert!(tape_bits(&sim, 0) == tape_bits(&sim, 1), "substep {sub}: tapes differ");
        yielded |= sim.tape_mp[1].iter().any(|t| {
            (0..LANES).any(|l| {
                let sigma = real::V3([0, 1, 2].map(|i| t.svd.sigma[i][l]));
                constitutive::yields(sigma, &sim.lame[0])
            })
        });
        dst = State::zeros(n);
        dst.x.iter_mut().chain(dst.v.iter_mut()).for_each(|e| *e = [f32::NAN; 3]);
        dst.f.iter_mut().chain(dst.c.iter_mut()).for_each(|e| *e = [f32::NAN; 9]);
    }
    assert!(yielded, "no material point yielded: the scene does not test plasticity");
    // A particle gone bad gives the same error either way.
    s.v[1234] = [f32::NAN; 3];
    let e_oop = sim.substep_taped(&mut dst, Some(&s), &start, &end, 0, 9, sim::Tape::Off).unwrap_err();
    let e_in = sim.substep(&mut s, &start, &end, 0, 9).unwrap_err();
    assert_eq!(alloc::format!("{e_oop:?}"), alloc::format!("{e_in:?}"));
    // (The NaN spreads through the grid, so the lowest index hit is a neighbour's.)
    assert!(matches!(e_in, MpmError::NonFinite { substep: 9, .. }), "{e_in:?}");
}

/// G2P runs in one pass where it can (f32 with AVX-512 over cell pairs, or with AVX2 over cell
/// groups: each group advected as soon as it is gathered) and in two elsewhere (wasm, other CPUs):
/// states and errors must agree bit for bit. Each one-pass kind runs where the CPU has it.
#[test]
fn the_one_pass_g2p_matches_the_two_pass_g2p_bits_and_errors() {
    for avx2 in [false, true] {
        one_pass_g2p_matches_two_pass(avx2);
    }
}

fn one_pass_g2p_matches_two_pass(avx2: bool) {
    let (params, mut sim, start, end, mut a) = pressed_block(3, 22, 6);
    sim.avx2 = avx2;
    let bits = |s: &State<f32>| -> Vec<u32> {
        [s.x.as_flattened(), s.v.as_flattened(), s.f.as_flattened(), s.c.as_flattened()]
            .concat()
            .iter()
            .map(|e| e.to_bits())
            .collect()
    };
    let mut b = a.clone();
    let step = |sim: &mut Simulator<32>, s: &mut State<f32>, two: bool, sub: usize| {
        sim.portable = two;
        sim.substep(s, &start, &end, sub, sub)
    };
    for sub in 0..params.substeps {
        step(&mut sim, &mut a, false, sub).unwrap();
        step(&mut sim, &mut b, true, sub).unwrap();
        assert!(bits(&a) == bits(&b), "substep {sub}: states differ");
    }
    // A non-finite particle and a CFL violation give the same error either way, naming the particle:
    // it flies alone (nothing shares its nodes), and block order is not particle order, so only a
    // pass that maps ranks back to particles names it.
    for (bad, cfl) in [([f32::NAN, 0.0, 0.0], false), ([3e4, 0.0, 0.0], true)] {
        let (mut a, mut b) = (a.clone(), b.clone());
        for s in [&mut a, &mut b] {
            s.x[1234] = [0.2, 0.5, 0.2];
            s.v[1234] = bad;
        }
        let ea = step(&mut sim, &mut a, false, 0).unwrap_err();
        let eb = step(&mut sim, &mut b, true, 0).unwrap_err();
        assert!(sim.blocks.order.iter().position(|&p| p == 1234) != Some(1234));
        assert_eq!(alloc::format!("{ea:?}"), alloc::format!("{eb:?}"));
        match ea {
            MpmError::Cfl { particle, .. } if cfl => assert_eq!(particle, 1234),
            MpmError::NonFinite { particle, .. } if !cfl => assert_eq!(particle, 1234),
            e => panic!("unexpected {e:?}"),
        }
        let (ba, bb) = (bits(&a), bits(&b));
        let d = ba.iter().zip(&bb).position(|(x, y)| x != y);
        assert!(
            d.is_none(),
            "states after the error differ at word {d:?} of {}: {:?} vs {:?}",
            ba.len(),
            d.map(|d| f32::from_bits(ba[d])),
            d.map(|d| f32::from_bits(bb[d]))
        );
    }
}

/// Where the CPU has AVX-512, the adjoints' grid sides (the G2P `dL/dx` side and the P2G side) run
/// in cell pairs, 16 lanes ([`super::pairs`]); elsewhere in cell groups of at most 8. A two-step
/// episode's gradients, of the initial state and of every pose, must be the same bits either way
/// (on a CPU without AVX-512 both runs take the cell groups).
#[test]
fn the_pair_adjoints_match_the_cell_group_adjoints_bits() {
    let (_, mut sim, start, end, s) = pressed_block(4, 23, 8);
    let n = s.len();
    let mut rng = Pcg32::new(11, 4);
    let mut seed = State::zeros(n);
    for p in 0..n {
        for e in seed.x[p].iter_mut().chain(seed.v[p].iter_mut()) {
            *e = rng.range_f32(-1.0, 1.0);
        }
        for e in seed.f[p].iter_mut().chain(seed.c[p].iter_mut()) {
            *e = rng.range_f32(-0.1, 0.1);
        }
    }
    let lower = [pose::<f32>([0.5, 0.27, 0.5], Quat::from_rotation_y(0.2))];
    let mut run = |portable: bool| {
        sim.portable = portable;
        let mut ep = Episode::new_with_poses(s.clone(), start.to_vec());
        ep.advance(&mut sim, &end).unwrap();
        ep.advance(&mut sim, &lower).unwrap();
        ep.backward(&mut sim, &[(2, seed.clone())]).unwrap()
    };
    let (pairs, cells) = (run(false), run(true));
    let bits = |s: &State<f32>| -> Vec<u32> {
        [s.x.as_flattened(), s.v.as_flattened(), s.f.as_flattened(), s.c.as_flattened()]
            .concat()
            .iter()
            .map(|e| e.to_bits())
            .collect()
    };
    let (a, b) = (bits(&pairs.initial), bits(&cells.initial));
    let d = a.iter().zip(&b).position(|(x, y)| x != y);
    assert!(d.is_none(), "dL/d(initial state) differs at word {d:?} of {}", a.len());
    assert!(a.iter().any(|&w| w != 0), "a gradient that is all zeros proves nothing");
    for (k, (pa, pb)) in pairs.poses.iter().zip(&cells.poses).enumerate() {
        for (c, (ga, gb)) in pa.iter().zip(pb).enumerate() {
            assert_eq!(
                ga.position.map(f32::to_bits),
                gb.position.map(f32::to_bits),
                "pose gradient of collider {c}, step {k}"
            );
        }
    }
}

/// The backward pass replays each environment step without G2P's checks and then compares the
/// replayed end of the step with the forward's checkpoint bit for bit: reversing an episode with a
/// simulator other than the one that ran it (here a softer yield stress) is an error naming the
/// step, not a silently wrong gradient; with the simulator that ran it the same call succeeds, and
/// the checks are back on afterwards either way.
#[test]
fn backward_with_another_simulator_is_a_replay_error() {
    let (params, mut sim, start, end, s) = pressed_block(3, 5, 2);
    let n = s.len();
    let mut ep = Episode::new_with_poses(s.clone(), start.to_vec());
    ep.advance(&mut sim, &end).unwrap();
    ep.advance(&mut sim, &start).unwrap();
    let mut seed = State::zeros(n);
    seed.x.iter_mut().for_each(|g| g[1] = 1.0);
    let tool = Collider { shape: Shape::Box { half_extents: Vec3::new(0.08, 0.03, 0.08) }, friction: 0.9 };
    let softer = Material { yield_stress: 19.0, ..Material::default() };
    let mut other =
        Simulator::<32>::new(params, alloc::vec![softer], alloc::vec![tool], alloc::vec![0; n]).unwrap();
    match ep.backward(&mut other, &[(2, seed.clone())]) {
        Err(MpmError::Replay { step: 1, particle }) => assert!(particle < n),
        r => panic!("expected a replay error for step 1, got {:?}", r.map(|_| ())),
    }
    assert!(other.checks, "checks stay on after a failed backward");
    let g = ep.backward(&mut sim, &[(2, seed)]).unwrap();
    assert!(sim.checks);
    assert!(g.initial.x.iter().flatten().any(|&e| e != 0.0));
    // A forward step on the simulator still catches a non-finite state.
    let mut bad = s.clone();
    bad.f[3][0] = f32::NAN;
    assert!(matches!(sim.step(&mut bad, &start, &end, 0), Err(MpmError::NonFinite { .. })));
}
