//! Golden digests: fixed seeded scenes hash to the same bits natively and in headless Chromium.

use dexdeform_core::digest::Fnv64;
use dexdeform_core::rng::Pcg32;
use dexdeform_core::sampling::Solid;
use dexdeform_tests::portable_test;

#[cfg(target_family = "wasm")]
wasm_bindgen_test::wasm_bindgen_test_configure!(run_in_browser);

portable_test! {
    /// Seeded particle sampling (rejection sampling + libm Box–Muller) gives identical bits on
    /// every target: the foundation of "same seed, same bits".
    fn sampling_digest_is_golden() {
        let solid = Solid::Cylinder { center: [0.5, 0.061875, 0.6], radius: 0.16, half_height: 0.01 };
        let mut rng = Pcg32::new(2023, 0);
        let pts: Vec<f32> = solid.sample(4096, &mut rng).iter().flat_map(|p| p.to_array()).collect();
        let noise: Vec<f32> = (0..1024).map(|_| rng.normal_f32()).collect();
        let mut h = Fnv64::default();
        h.f32s(&pts).f32s(&noise);
        assert_eq!(h.finish(), GOLDEN_SAMPLING, "digest {:#018x}", h.finish());
    }
}

const GOLDEN_SAMPLING: u64 = 0x3daab2f2bd2c7f79;

portable_test! {
    /// A fixed MPM scene (plastic dough pressed by a rotated box, 32³, 1500 particles, 3 env steps
    /// of 10 substeps) and its adjoint hash to the same bits natively and in the browser: libm
    /// transcendentals, no FMA, fixed-order reductions.
    fn mpm_press_digest_is_golden() {
        use dexdeform_core::mpm::{scenes, Episode, Simulator, State};
        let scene = scenes::small_press(1500, 11);
        let mut sim =
            Simulator::<32>::new(scene.params, scene.materials.clone(), scene.colliders.clone(), scene.objects.clone())
                .unwrap();
        let mut ep = Episode::new_with_poses(State::at_rest(scene.x.clone()), scene.poses(0));
        for k in 1..=3 {
            ep.advance(&mut sim, &scene.poses(k)).unwrap();
        }
        let mut seed = State::zeros(scene.x.len());
        seed.x.iter_mut().for_each(|g| g[1] = 1.0);
        let g = ep.backward(&mut sim, &[(3, seed)]).unwrap();
        let mut h = Fnv64::default();
        for st in [ep.last(), &g.initial] {
            h.f32s(st.x.as_flattened()).f32s(st.v.as_flattened()).f32s(st.f.as_flattened()).f32s(st.c.as_flattened());
        }
        for p in g.poses.iter().flatten() {
            h.f32s(&p.position).f32s(&p.rotation);
        }
        assert_eq!(h.finish(), GOLDEN_MPM_PRESS, "digest {:#018x}", h.finish());
    }
}

// Changed deliberately when environment steps began running their particles in spatial order
// (P2G's per-node sums add in that order; was 0x45af6596b2189ebe).
const GOLDEN_MPM_PRESS: u64 = 0x6dc0a9086cd864b4;

portable_test! {
    /// The Sinkhorn score of two seeded 700-point clouds is the same f64 bits natively (AVX-512 or
    /// AVX2 kernel, one or more threads) and in the browser (the portable wasm32 kernel): the score a
    /// goal reports does not depend on where it was computed.
    fn sinkhorn_score_is_golden() {
        use dexdeform_core::metric::{sinkhorn_divergence, SinkhornParams};
        let cloud = |stream: u64, lo: [f32; 3], hi: [f32; 3]| -> Vec<[f32; 3]> {
            let mut rng = Pcg32::new(31, stream);
            (0..700).map(|_| [0, 1, 2].map(|k| rng.range_f32(lo[k], hi[k]))).collect()
        };
        let a = cloud(1, [0.35, 0.05, 0.45], [0.65, 0.15, 0.75]);
        let b = cloud(2, [0.40, 0.05, 0.40], [0.70, 0.25, 0.60]);
        let s = sinkhorn_divergence(&a, &b, &SinkhornParams::default()).unwrap();
        assert_eq!(s.to_bits(), GOLDEN_SINKHORN, "value {s} bits {:#018x}", s.to_bits());
    }
}

const GOLDEN_SINKHORN: u64 = 0x3fbcda0d0a834f8f;
