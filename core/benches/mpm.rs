//! Criterion benches of the MLS-MPM kernels: the SVD (f64, f32, f32 in SIMD lanes) and its adjoint,
//! one material point forward and backward, one collider contact per node, the binning, and whole substeps
//! (forward; backward including the recompute) of the Folding scene at 64³. `cargo bench -p dexdeform-core --bench mpm`.

use criterion::{criterion_group, criterion_main, Criterion};
use dexdeform_core::mpm::constitutive::{material_point, material_point_backward, Lame};
use dexdeform_core::mpm::contact::{
    contact_backward, contact_forward, interpolate, ContactConsts, PoseGrads, ShapeT,
};
use dexdeform_core::mpm::grid::Blocks;
use dexdeform_core::mpm::real::{M3, V3};
use dexdeform_core::mpm::svd::{svd3, svd3_backward, svd3_lanes, LANES};
use dexdeform_core::mpm::{scenes, ColliderPose, Episode, Params, Simulator, State};
use std::hint::black_box;

fn kernels(c: &mut Criterion) {
    let f = M3([[1.02, 0.01, -0.03], [0.02, 0.97, 0.015], [-0.01, 0.02, 1.01]]);
    c.bench_function("svd3_f64", |b| b.iter(|| svd3(black_box(f))));
    let f32m = f.cast::<f32>();
    c.bench_function("svd3_f32", |b| b.iter(|| svd3(black_box(f32m))));
    let lanes = [f32m; LANES];
    c.bench_function("svd3_lanes_f32_x32", |b| b.iter(|| svd3_lanes(black_box(&lanes))));
    let s = svd3(f);
    c.bench_function("svd3_backward", |b| {
        b.iter(|| {
            svd3_backward(black_box(&s), black_box(M3::identity()), V3([1.0, 0.5, 0.2]), M3::identity())
        })
    });
    let lame = Lame::from_young(4000.0, 0.2, 250.0);
    let ff = f.cast::<f32>();
    let cc = M3::<f32>::zero();
    c.bench_function("material_point_f32", |b| {
        b.iter(|| material_point(black_box(ff), black_box(cc), 5e-5, &lame))
    });
    let mp = material_point(ff, cc, 5e-5, &lame);
    c.bench_function("material_point_backward_f32", |b| {
        b.iter(|| {
            material_point_backward(
                black_box(ff),
                cc,
                5e-5,
                &lame,
                &mp.record(),
                M3::identity(),
                M3::identity(),
            )
        })
    });
    let shape = ShapeT::<f32>::Capsule(0.025, 0.056);
    let a = ColliderPose { position: [0.5, 0.1, 0.5], rotation: [0.0, 0.0, 0.0, 1.0] };
    let bb = ColliderPose { position: [0.5, 0.099, 0.5], rotation: [0.0, 0.0, 0.0, 1.0] };
    let cur = interpolate(&a, &bb, 0.0);
    let next = interpolate(&a, &bb, 0.025);
    let k = ContactConsts::new(666.0, 0.1, 5e-5);
    let xg = V3([0.51, 0.08, 0.52]);
    let v = V3([0.1, -0.5, 0.0]);
    c.bench_function("contact_forward_node", |b| {
        b.iter(|| contact_forward(&shape, 0.9, &cur, &next, black_box(xg), black_box(v), &k))
    });
    c.bench_function("contact_backward_node", |b| {
        b.iter(|| {
            let mut pg = PoseGrads::default();
            contact_backward(&shape, 0.9, &cur, &next, black_box(xg), v, &k, V3([1.0, 1.0, 1.0]), &mut pg)
        })
    });
}

fn substeps(c: &mut Criterion) {
    let scene = scenes::folding(2023);
    let params = Params { substeps: 1, ..scene.params };
    let mut sim =
        Simulator::<64>::new(params, scene.materials.clone(), scene.colliders.clone(), scene.objects.clone())
            .expect("scene");
    let mut group = c.benchmark_group("folding_10k_64");
    group.sample_size(10);
    let s0 = State::at_rest(scene.x.clone());
    let (p0, p1) = (scene.poses(0), scene.poses(1));
    group.bench_function("substep_forward", |b| {
        let mut s = s0.clone();
        b.iter(|| sim.step(&mut s, &p0, &p1, 0).expect("step"))
    });
    let mut blocks = Blocks::new(64);
    group.bench_function("bin", |b| b.iter(|| blocks.rebuild(black_box(&s0.x), 64.0f32)));
    let mut ep = Episode::new_with_poses(s0.clone(), p0.clone());
    ep.advance(&mut sim, &p1).expect("step");
    let mut seed = State::zeros(s0.len());
    seed.x.iter_mut().for_each(|g| g[1] = 1.0);
    group.bench_function("substep_backward_with_recompute", |b| {
        b.iter(|| ep.backward(&mut sim, &[(1, seed.clone())]).expect("backward"))
    });
    group.finish();
}

criterion_group!(benches, kernels, substeps);
criterion_main!(benches);
