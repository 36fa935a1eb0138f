//! Guards that the Sinkhorn score reproduces geomloss `SamplesLoss("sinkhorn", p=1, blur=1e-4)`
//! (tensorized backend) within 1e-3 relative, on the clouds and values that
//! `bench/anchors/geomloss_ref.py` stored in `tests/fixtures/geomloss_ref.json`.
#![cfg(not(target_family = "wasm"))]

use dexdeform_core::metric::{sinkhorn_divergence, SinkhornParams};

fn fixture() -> serde_json::Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/geomloss_ref.json");
    let text = std::fs::read_to_string(path).expect("reading the geomloss fixture");
    serde_json::from_str(&text).expect("parsing the geomloss fixture")
}

fn cloud(v: &serde_json::Value) -> Vec<[f32; 3]> {
    v.as_array()
        .expect("a list of points")
        .iter()
        .map(|p| {
            let p = p.as_array().expect("a point");
            [0, 1, 2].map(|k| p[k].as_f64().expect("a coordinate") as f32)
        })
        .collect()
}

#[test]
fn small_clouds_match_geomloss_within_1e_3() {
    let doc = fixture();
    let cases = doc["cases"].as_array().expect("cases");
    assert!(cases.len() >= 4);
    for c in cases {
        let (x, y) = (cloud(&c["x"]), cloud(&c["y"]));
        let want = c["value"].as_f64().expect("value");
        let got = sinkhorn_divergence(&x, &y, &SinkhornParams::default()).expect("sinkhorn");
        let rel = (got - want).abs() / want.abs();
        assert!(rel < 1e-3, "{}: ours {got} vs geomloss {want} (rel {rel:e})", c["name"]);
        // geomloss in float64 runs the same algorithm without float32 round-off: far closer.
        let w64 = c["value_f64"].as_f64().expect("value_f64");
        let rel64 = (got - w64).abs() / w64.abs();
        assert!(rel64 < 1e-5, "{}: ours {got} vs geomloss float64 {w64} (rel {rel64:e})", c["name"]);
    }
}

/// The 2,000-point bench clouds of `dexdeform bench emd` (PCG32 seed 7, streams 1 and 2).
fn box_cloud(n: usize, seed: u64, stream: u64, bx: [[f32; 2]; 3]) -> Vec<[f32; 3]> {
    let mut rng = dexdeform_core::rng::Pcg32::new(seed, stream);
    (0..n).map(|_| [0, 1, 2].map(|k| rng.range_f32(bx[k][0], bx[k][1]))).collect()
}

#[test]
fn bench_clouds_match_geomloss_within_1e_3() {
    let doc = fixture();
    let recipe = &doc["bench_recipe"];
    let bx = |key: &str| -> [[f32; 2]; 3] {
        let b = recipe[key].as_array().expect("box");
        [0, 1, 2].map(|k| [0, 1].map(|e| b[k][e].as_f64().expect("bound") as f32))
    };
    let entry = doc["bench"]
        .as_array()
        .expect("bench")
        .iter()
        .find(|e| e["points"] == 2000)
        .expect("a 2,000-point bench entry");
    let seed = entry["seed"].as_u64().expect("seed");
    let x = box_cloud(2000, seed, recipe["stream_a"].as_u64().unwrap(), bx("box_a"));
    let y = box_cloud(2000, seed, recipe["stream_b"].as_u64().unwrap(), bx("box_b"));
    let got = sinkhorn_divergence(&x, &y, &SinkhornParams::default()).expect("sinkhorn");
    let want = entry["value"].as_f64().expect("value");
    let rel = (got - want).abs() / want;
    assert!(rel < 1e-3, "ours {got} vs geomloss {want} (rel {rel:e})");
    if let Some(w64) = entry["value_f64"].as_f64() {
        let rel = (got - w64).abs() / w64;
        assert!(rel < 1e-5, "ours {got} vs geomloss in float64 {w64} (rel {rel:e})");
    }
}
