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
