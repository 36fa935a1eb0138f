//! Guards that the planner (Algorithm 1's Adam optimisation of skill sequences) and the action
//! decoder give the same outputs natively and in headless Chromium, from the same weights: seeded
//! weights go through `.safetensors` bytes (as the browser receives a trained model), then five Adam
//! iterations on a fixed goal and the action decoder on fixed inputs are compared with
//! `tests/fixtures/learn_parity.json`, which a native run wrote.
//!
//! Regenerate the fixture (after a deliberate change to the models or the planner):
//! `DEXDEFORM_BLESS=1 cargo test -p dexdeform-tests --features learn --test learn_parity`.
//! Run in the browser: `cargo test -p dexdeform-tests --features learn --test learn_parity --target
//! wasm32-unknown-unknown`.
//!
//! Tolerance: every value within [`RTOL`] = 1e-4 of the fixture, relative to its own size or, for
//! values under 10 % of the largest in their list, to that 10 % (see [`check`]: a value that is
//! the small difference of larger terms carries their rounding). The weights must match exactly
//! (digest). Why not bits: the GEMM kernels differ — AVX2/AVX-512 with FMA natively (per
//! machine), SIMD128 without FMA in wasm — so reductions round differently (~1e-7 relative per
//! reduction), and five Adam steps through the dynamics, the VAE decoder and bilinear sampling
//! carry that further. Measured in headless Chromium against this machine's native fixture: worst
//! 1.3e-5 with a 1 % floor (decoded actions), 1.5e-6 with the 10 % floor. 1e-4 keeps that margin
//! yet is far below what a wrong weight, layer or gradient step produces (≥ 1e-2).
use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use dexdeform_core::digest::Fnv64;
use dexdeform_core::perception::checkpoint;
use dexdeform_core::perception::{OccupancyDecoder, OccupancyDecoderConfig, SceneVae, SceneVaeConfig};
use dexdeform_core::plan::{PlanConfig, Planner};
use dexdeform_core::rng::Pcg32;
use dexdeform_core::skill::{SkillConfig, SkillEncoderKind, SkillModel};
use dexdeform_tests::portable_test;

#[cfg(target_family = "wasm")]
wasm_bindgen_test::wasm_bindgen_test_configure!(run_in_browser);

/// Print a line (natively to stdout, in the browser to the console the runner shows).
macro_rules! say {
    ($($t:tt)*) => {{
        #[cfg(target_family = "wasm")]
        wasm_bindgen_test::console_log!($($t)*);
        #[cfg(not(target_family = "wasm"))]
        println!($($t)*);
    }};
}

/// Largest accepted error, relative (see the module documentation).
const RTOL: f64 = 1e-4;

const FIXTURE: &str = include_str!("../fixtures/learn_parity.json");

/// The three models the planner needs, at small sizes (one Shadow hand: 26 actions).
struct Models {
    vae: SceneVae,
    occupancy: OccupancyDecoder,
    skill: SkillModel,
}

fn build(vb: candle_nn::VarBuilder) -> Models {
    let vae = SceneVae::new(
        SceneVaeConfig { c_dim: 8, plane_reso: 16, channels: vec![8, 16], z_dim: 16, kl_weight: 1e-4 },
        vb.pp("vae"),
    )
    .expect("scene VAE");
    let occupancy = OccupancyDecoder::new(
        OccupancyDecoderConfig { c_dim: 8, hidden: 16, blocks: 3, plane_reso: 16, padding: 0.1 },
        vb.pp("occupancy"),
    )
    .expect("occupancy decoder");
    let mut sc = SkillConfig::small(26);
    sc.state_dim = 16;
    sc.latent_dim = 8;
    sc.encoder = SkillEncoderKind::Mlp;
    sc.step_mlp = (16, 8);
    sc.head = 16;
    sc.dynamics_hidden = vec![32, 32];
    sc.decoder_hidden = vec![32, 32];
    sc.phase = false; // the fixture's decoder: π(a | z, s), as the original
    let skill = SkillModel::new(sc, vb.pp("skill")).expect("skill model");
    Models { vae, occupancy, skill }
}

/// Seed-0 weights, serialised to `.safetensors` bytes and loaded into models built from another
/// seed (so the loaded bytes, not the initialisation, decide the weights). Returns the models and
/// the FNV-1a digest of every weight's bits in name order.
fn models_from_bytes() -> (Models, u64) {
    let dev = Device::Cpu;
    let seeded = VarMap::new();
    build(checkpoint::seeded_var_builder(&seeded, 0, DType::F32, &dev));
    let bytes = checkpoint::to_bytes(&seeded, &HashMap::new(), "parity weights").expect("serialising");
    let vars = VarMap::new();
    let models = build(checkpoint::seeded_var_builder(&vars, 99, DType::F32, &dev));
    checkpoint::load_bytes(&bytes, "parity weights", &vars).expect("loading the weights from bytes");
    let data = vars.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut h = Fnv64::default();
    for name in names {
        let v: Vec<f32> = data[name].as_tensor().flatten_all().and_then(|t| t.to_vec1()).expect(name);
        h.f32s(&v);
    }
    (models, h.finish())
}

/// Everything the comparison covers.
struct Outputs {
    weights: u64,
    initial: Vec<f64>,
    last: Vec<f64>,
    history: Vec<f64>,
    best: usize,
    skills: Vec<f64>,
    plan_actions: Vec<f64>,
    decoded: Vec<f64>,
}

fn f64s<'a>(v: impl IntoIterator<Item = &'a f32>) -> Vec<f64> {
    v.into_iter().map(|&x| f64::from(x)).collect()
}

fn run() -> Outputs {
    let (m, weights) = models_from_bytes();
    let dev = Device::Cpu;
    let mut rng = Pcg32::new(11, 0);
    let s0: Vec<f32> = (0..16).map(|_| rng.normal_f32()).collect();
    let s0 = Tensor::from_vec(s0, (1, 16), &dev).expect("s0");
    let goal: Vec<[f32; 3]> = (0..64)
        .map(|_| [rng.range_f32(0.35, 0.65), rng.range_f32(0.0, 0.15), rng.range_f32(0.35, 0.65)])
        .collect();
    let planner = Planner { vae: &m.vae, occupancy: &m.occupancy, skill: &m.skill };
    let cfg =
        PlanConfig { candidates: 3, skills: 2, iterations: 5, lr: 0.1, seed: 7, ..PlanConfig::released() };
    let plan = planner.plan(&s0, &goal, &cfg).expect("planning");
    // The action decoder alone on fixed skills [2, Z] and scene latents [2, K, S].
    let z: Vec<f32> = (0..2 * 8).map(|_| rng.normal_f32()).collect();
    let st: Vec<f32> = (0..2 * 10 * 16).map(|_| rng.normal_f32()).collect();
    let z = Tensor::from_vec(z, (2, 8), &dev).expect("z");
    let st = Tensor::from_vec(st, (2, 10, 16), &dev).expect("states");
    let decoded: Vec<f32> = m
        .skill
        .decode_actions(&z, &st, None)
        .and_then(|a| a.flatten_all())
        .and_then(|a| a.to_vec1())
        .expect("decoding actions");
    Outputs {
        weights,
        initial: f64s(&plan.initial),
        last: f64s(&plan.last),
        history: f64s(&plan.history),
        best: plan.best,
        skills: f64s(plan.skills.iter().flatten()),
        plan_actions: f64s(plan.actions.iter().flatten()),
        decoded: f64s(&decoded),
    }
}

/// The largest error of `got` against `want`: |g − w| / max(|w|, 10 % of max |want|).
fn check(name: &str, got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "{name}: {} values, the fixture has {}", got.len(), want.len());
    let floor = 0.1 * want.iter().fold(0.0f64, |a, w| a.max(w.abs()));
    let mut worst = (0.0f64, 0usize);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(g.is_finite(), "{name}[{i}] is {g}");
        let e = (g - w).abs() / w.abs().max(floor).max(f64::MIN_POSITIVE);
        if e > worst.0 {
            worst = (e, i);
        }
    }
    let (e, i) = worst;
    assert!(e <= RTOL, "{name}[{i}]: {} vs fixture {} (error {e:.2e} > {RTOL:e})", got[i], want[i]);
    e
}

fn list(doc: &serde_json::Value, key: &str) -> Vec<f64> {
    doc[key]
        .as_array()
        .unwrap_or_else(|| panic!("fixture: `{key}` is not a list"))
        .iter()
        .map(|v| v.as_f64().unwrap_or_else(|| panic!("fixture: `{key}` holds a non-number")))
        .collect()
}

#[cfg(not(target_family = "wasm"))]
fn bless(o: &Outputs) {
    let doc = serde_json::json!({
        "generator": "tests/tests/learn_parity.rs",
        "regenerate": "DEXDEFORM_BLESS=1 cargo test -p dexdeform-tests --features learn --test learn_parity",
        "weights_fnv64": format!("{:#018x}", o.weights),
        "best": o.best,
        "initial": o.initial, "last": o.last, "history": o.history,
        "skills": o.skills, "plan_actions": o.plan_actions, "decoded": o.decoded,
    });
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/learn_parity.json");
    let tmp = format!("{path}.tmp{}", std::process::id());
    std::fs::write(&tmp, serde_json::to_string(&doc).expect("json") + "\n").expect("writing the fixture");
    std::fs::rename(&tmp, path).expect("renaming the fixture");
    println!("wrote {path}");
}

portable_test! {
    /// Same weights → the planner's objectives, optimised skills and decoded actions, and the action
    /// decoder's outputs on fixed inputs, agree with the native fixture within 1e-4 relative.
    fn planner_and_action_decoder_match_the_native_fixture() {
        let o = run();
        #[cfg(not(target_family = "wasm"))]
        if std::env::var_os("DEXDEFORM_BLESS").is_some() {
            bless(&o);
            return;
        }
        let doc: serde_json::Value = serde_json::from_str(FIXTURE).expect("parsing learn_parity.json");
        let digest = format!("{:#018x}", o.weights);
        assert_eq!(digest, doc["weights_fnv64"].as_str().unwrap_or(""), "the weights differ");
        // The five iterations lower the objective (else the comparison would cover a no-op).
        assert!(o.history[4] < o.history[0], "objective {:?}", o.history);
        let mut worst = 0.0f64;
        for (name, got) in [
            ("initial", &o.initial),
            ("last", &o.last),
            ("history", &o.history),
            ("skills", &o.skills),
            ("plan_actions", &o.plan_actions),
            ("decoded", &o.decoded),
        ] {
            let e = check(name, got, &list(&doc, name));
            say!("{name}: max error {e:.2e}");
            worst = worst.max(e);
        }
        assert_eq!(o.best as u64, doc["best"].as_u64().expect("fixture: best"), "best candidate");
        say!("worst error {worst:.2e} (tolerance {RTOL:e})");
    }
}
