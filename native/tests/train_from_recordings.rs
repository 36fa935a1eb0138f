//! Guards training on the project's recorded trajectories: `dexdeform train perception|vae|skill
//! --data DIR` reads trajectory `.npz` files as `demos` writes them (no hand points stored), computes
//! hand points by forward kinematics, caches the data in DIR/cache and reuses the cache next time.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::SystemTime;

use dexdeform_core::io::trajectory::{Recorder, Source};
use dexdeform_core::task::{Env, EnvParams, TaskKind};

/// A 51-step Folding episode at 600 particles, frames every 5 steps.
fn record(dir: &Path, seed: u64) {
    let params = EnvParams { particles_per_object: Some(600), ..Default::default() };
    let mut env = Env::<64>::new(TaskKind::Folding, params).unwrap();
    env.reset(seed).unwrap();
    let mut rec = Recorder::new(&env, "front", seed, Source::Scripted, serde_json::json!({}), 5);
    for i in 0..51u64 {
        let a: Vec<f32> =
            (0..env.action_dim()).map(|j| (((i / 10 + j as u64 + seed) % 3) as f32 - 1.0) * 0.5).collect();
        env.step(&a).unwrap();
        rec.record(&env, &a);
    }
    let t = rec.finish(&env);
    std::fs::write(dir.join(format!("demo_{seed}.npz")), t.to_npz()).unwrap();
}

fn train(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_dexdeform")).arg("train").args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "train {args:?} failed:\n{err}");
    err
}

fn cache_files(dir: &Path) -> BTreeMap<String, SystemTime> {
    std::fs::read_dir(dir.join("cache"))
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (e.file_name().to_string_lossy().into_owned(), e.metadata().unwrap().modified().unwrap())
        })
        .collect()
}

#[test]
fn training_reads_recorded_trajectories_and_reuses_its_cache() {
    let root = std::env::temp_dir().join(format!("dexdeform-train-rec-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let data = root.join("data");
    std::fs::create_dir_all(&data).unwrap();
    record(&data, 0);
    record(&data, 1);
    let (d, run, run2) = (data.to_str().unwrap(), root.join("run"), root.join("run2"));
    let (r, r2) = (run.to_str().unwrap(), run2.to_str().unwrap());
    let small = ["--validate-every", "2", "--checkpoint-every", "2", "--iterations", "2", "--batch", "2"];
    let first = train(&[&["perception", "--data", d, "-o", r][..], &small].concat());
    assert!(first.contains("cached the learning frames"), "{first}");
    train(&[&["vae", "--data", d, "-o", r][..], &small].concat());
    train(&[&["skill", "--data", d, "-o", r][..], &small].concat());
    for stage in ["perception", "vae", "skill"] {
        assert!(run.join(format!("{stage}.safetensors")).exists(), "{stage} checkpoint missing");
    }
    let cache = cache_files(&data);
    let count = |p: &str| cache.keys().filter(|k| k.starts_with(p)).count();
    assert_eq!((count("frames-"), count("occupancy-")), (2, 2), "{cache:?}");
    // A second run on the same files makes nothing new and rewrites nothing.
    let again = train(&[&["perception", "--data", d, "-o", r2][..], &small].concat());
    assert!(!again.contains("cached the learning frames"), "{again}");
    assert!(again.contains("reusing the train occupancy samples"), "{again}");
    assert_eq!(cache_files(&data), cache);
    let _ = std::fs::remove_dir_all(&root);
}
