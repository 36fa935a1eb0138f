//! `train bc` on two short recorded demonstrations, then the closed-loop rollout and its errors.

use std::path::{Path, PathBuf};

use dexdeform_core::task::{Env, EnvParams, TaskKind};

use super::*;
use crate::cmd::train::{self, EncoderArg, Preset, Stage};

const PARTICLES: usize = 200;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dexdeform-bc-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn env(kind: TaskKind) -> Env<64> {
    Env::<64>::new(kind, EnvParams { particles_per_object: Some(PARTICLES), ..EnvParams::default() }).unwrap()
}

/// The first `steps` steps of Folding demonstration `index` of `variant`, written to `dir` as
/// `dexdeform demos` names it.
fn record(dir: &Path, variant: &str, index: u64, steps: usize) {
    let t = crate::cmd::testing::folding_demo(&mut env(TaskKind::Folding), variant, index, steps);
    crate::cmd::traj::write(&dir.join(format!("folding_{variant}_{index:04}.npz")), &t).unwrap();
}

fn train_args(data: &Path, run: &Path, iters: u64) -> train::Args {
    train::Args {
        data: data.to_path_buf(),
        output: run.to_path_buf(),
        preset: Preset::Small,
        iterations: Some(iters),
        batch: Some(8),
        lr: Some(1e-3),
        seed: 0,
        resume: false,
        synthetic: 0,
        val_fraction: 0.5,
        validate_every: 10,
        checkpoint_every: 10,
        skill_encoder: EncoderArg::Mlp,
    }
}

#[test]
fn train_bc_then_rollout_is_deterministic_and_errors_name_the_file() {
    let data = tmp("data");
    record(&data, "front", 0, 20);
    record(&data, "back", 1, 20);
    let run = tmp("run");
    train::run(Stage::Bc(train_args(&data, &run, 30))).unwrap();
    assert!(run.join("bc.safetensors").exists() && run.join("bc-loss.png").exists());
    let cfg = learn::read_config(&run).unwrap();
    assert_eq!(cfg["bc"]["model"]["act_dim"], 26);
    assert_eq!(cfg["bc"]["lr"], 1e-3);
    let hist: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("bc-history.json")).unwrap()).unwrap();
    let train_curve = hist["train"].as_array().unwrap();
    assert_eq!(train_curve.len(), 30);
    let loss = |i: usize| train_curve[i][1].as_f64().unwrap();
    let (early, late) = ((0..5).map(loss).sum::<f64>(), (25..30).map(loss).sum::<f64>());
    assert!(late < early, "training loss {early} → {late} (sums of 5)");
    // A second run into the same folder is refused without --resume.
    assert!(train::run(Stage::Bc(train_args(&data, &run, 30))).is_err());

    let policy = load(&run).unwrap();
    let goal: Vec<[f32; 3]> = {
        let mut e = env(TaskKind::Folding);
        e.reset(7).unwrap();
        e.particles().iter().map(|p| [p[0], p[1] + 0.05, p[2]]).collect()
    };
    let go = |seed: u64| {
        let mut e = env(TaskKind::Folding);
        e.reset(0).unwrap();
        let mut seen = 0;
        let acts = rollout_steps(&mut e, &policy, &goal, seed, Some(4), &mut |_, _| seen += 1).unwrap();
        assert_eq!((seen, e.step_index()), (4, 4));
        (acts, e.particles().to_vec())
    };
    let (a, pa) = go(3);
    assert_eq!(a.len(), 4);
    assert!(a.iter().all(|x| x.len() == 26 && x.iter().all(|v| v.abs() <= 1.0)));
    let (b, pb) = go(3);
    assert_eq!(a, b, "same seed, same actions");
    assert_eq!(pa, pb, "same seed, same particles");
    assert_ne!(go(4).0, a, "the seed draws the observed subsamples");

    // A run folder without a bc stage, and a task whose action size differs.
    let empty = tmp("empty");
    let e = load(&empty).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("train bc first"), "{e}");
    let mut bun = env(TaskKind::Bun);
    let e = rollout_steps(&mut bun, &policy, &goal, 0, None, &mut |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("26") && e.contains("52"), "{e}");
    std::fs::remove_file(run.join("bc.safetensors")).unwrap();
    let e = load(&run).unwrap_err().to_string();
    assert!(e.contains("bc.safetensors"), "{e}");
    for d in [data, run, empty] {
        let _ = std::fs::remove_dir_all(d);
    }
}
