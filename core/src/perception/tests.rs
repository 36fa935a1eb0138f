//! Training-level tests of the scene model on tiny configurations (each runs in seconds).

use alloc::vec::Vec;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

use super::checkpoint::{self, Adam, CheckpointError};
use super::data::{synthetic_trajectory, OccupancyConfig, OccupancySet, SyntheticConfig};
use super::*;
use crate::rng::Pcg32;

/// A tiny configuration: 8² planes, U-Net depth 2 with 8 filters, c_dim 8, hidden 16.
pub(crate) fn tiny() -> PerceptionConfig {
    PerceptionConfig {
        encoder: SceneEncoderConfig {
            hidden: 16,
            c_dim: 8,
            blocks: 3,
            plane_reso: 8,
            unet_depth: 2,
            unet_filters: 8,
            padding: 0.1,
        },
        decoder: OccupancyDecoderConfig { c_dim: 8, hidden: 16, blocks: 3, plane_reso: 8, padding: 0.1 },
        vae: SceneVaeConfig {
            c_dim: 8,
            plane_reso: 8,
            channels: alloc::vec![8, 16],
            z_dim: 16,
            kl_weight: 1e-4,
        },
    }
}

fn tiny_data(trajs: usize, frames: usize, queries: usize, seed: u64) -> OccupancySet {
    let sc = SyntheticConfig { particles: 600, hand_points: 150, frames, ..Default::default() };
    let mut rng = Pcg32::new(seed, 0);
    let t: Vec<_> = (0..trajs).map(|_| synthetic_trajectory(&sc, &mut rng)).collect();
    let oc = OccupancyConfig { object_points: 128, hand_points: 32, queries, ..Default::default() };
    OccupancySet::from_trajectories(&t, &oc, &mut rng)
}

fn batch(set: &OccupancySet, idx: &[usize], cfg: &PerceptionConfig) -> OccupancyBatch {
    let s: Vec<_> = idx.iter().map(|&i| &set.samples[i]).collect();
    OccupancyBatch::new(&s, cfg.encoder.plane_reso, cfg.encoder.padding, &Device::Cpu).unwrap()
}

fn train_perception(
    cfg: &PerceptionConfig,
    set: &OccupancySet,
    iters: usize,
    bs: usize,
    lr: f64,
) -> (VarMap, ScenePerception, f32) {
    let vm = VarMap::new();
    let model =
        ScenePerception::new(cfg, checkpoint::seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu)).unwrap();
    let mut opt = Adam::new(&vm, lr).unwrap();
    let mut rng = Pcg32::new(11, 0);
    let mut last = f32::NAN;
    for _ in 0..iters {
        let idx: Vec<usize> = (0..bs).map(|_| rng.below(set.samples.len() as u32) as usize).collect();
        let (loss, _) = model.loss(&batch(set, &idx, cfg), &Device::Cpu).unwrap();
        opt.step(&loss.backward().unwrap()).unwrap();
        last = loss.to_scalar().unwrap();
    }
    (vm, model, last)
}

#[test]
fn scene_model_overfits_a_tiny_dataset() {
    // Two frames, 256 labelled queries each: cross-entropy must fall from ln 3 ≈ 1.10 to below 0.15.
    let cfg = tiny();
    let set = tiny_data(1, 2, 256, 1);
    let (_, model, _) = train_perception(&cfg, &set, 300, 2, 3e-3);
    let (loss, acc) = model.loss(&batch(&set, &[0, 1], &cfg), &Device::Cpu).unwrap();
    let loss: f32 = loss.to_scalar().unwrap();
    std::println!("overfit cross-entropy {loss}, accuracy {acc}");
    assert!(loss < 0.15, "training loss {loss} (accuracy {acc})");
}

#[test]
fn occupancy_accuracy_on_held_out_frames_beats_the_majority_class() {
    // Train on 6 trajectories × 4 frames, test on 2 unseen trajectories: accuracy must exceed 0.7
    // and beat always-"free" by at least 0.2 (16² planes; 8² cells are wider than the objects).
    // Measured: 0.837 (AVX-512 GEMM) and 0.822 (the `gemm` crate's kernels) against a majority class
    // of 0.454. 300 steps at lr 2e-3: at 200 steps and 5e-3 the outcome swung 0.64–0.76 with
    // rounding-level changes in the products.
    let mut cfg = tiny();
    cfg.encoder.plane_reso = 16;
    cfg.decoder.plane_reso = 16;
    cfg.vae.plane_reso = 16;
    let train = tiny_data(6, 4, 384, 2);
    let test = tiny_data(2, 4, 384, 99);
    let (_, model, _) = train_perception(&cfg, &train, 300, 4, 2e-3);
    let idx: Vec<usize> = (0..test.samples.len()).collect();
    let b = batch(&test, &idx, &cfg);
    let (_, acc) = model.loss(&b, &Device::Cpu).unwrap();
    let free = b.labels.iter().filter(|&&l| l == decoder::FREE).count() as f32 / b.labels.len() as f32;
    std::println!("held-out accuracy {acc}, majority (free) {free}");
    assert!(acc > 0.7 && acc > free + 0.2, "accuracy {acc}, majority {free}");
}

#[test]
fn checkpoint_save_load_gives_identical_outputs_and_resumes_adam() {
    let cfg = tiny();
    let set = tiny_data(1, 2, 64, 3);
    let (vm, model, _) = train_perception(&cfg, &set, 3, 2, 3e-3);
    let b = batch(&set, &[0, 1], &cfg);
    let before: Vec<f32> = model.logits(&b, &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let mut opt = Adam::new(&vm, 1e-3).unwrap();
    let (loss, _) = model.loss(&b, &Device::Cpu).unwrap();
    opt.step(&loss.backward().unwrap()).unwrap();
    let after_step: Vec<f32> =
        model.logits(&b, &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let dir = std::env::temp_dir().join(alloc::format!("dexdeform-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("perception.safetensors");
    checkpoint::save(&path, &vm, &opt.state().unwrap()).unwrap();
    let vm2 = VarMap::new();
    let model2 =
        ScenePerception::new(&cfg, checkpoint::seeded_var_builder(&vm2, 0, DType::F32, &Device::Cpu))
            .unwrap();
    let state = checkpoint::load(&path, &vm2).unwrap();
    let loaded: Vec<f32> = model2.logits(&b, &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(loaded, after_step, "loaded model differs");
    assert_ne!(before, after_step);
    // The optimiser state comes back: one more step from both gives the same bits.
    let mut opt2 = Adam::new(&vm2, 1e-3).unwrap();
    opt2.load_state(&state).unwrap();
    assert_eq!(opt2.steps(), 1);
    for (m, o) in [(&model, &mut opt), (&model2, &mut opt2)] {
        let (loss, _) = m.loss(&b, &Device::Cpu).unwrap();
        o.step(&loss.backward().unwrap()).unwrap();
    }
    let x1: Vec<f32> = model.logits(&b, &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let x2: Vec<f32> = model2.logits(&b, &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(x1, x2);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn mismatched_checkpoint_is_refused_naming_the_tensor_and_both_shapes() {
    let cfg = tiny();
    let vm = VarMap::new();
    ScenePerception::new(&cfg, checkpoint::seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu)).unwrap();
    let dir = std::env::temp_dir().join(alloc::format!("dexdeform-ckpt-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("p.safetensors");
    checkpoint::save(&path, &vm, &Default::default()).unwrap();
    let mut other = tiny();
    other.decoder.hidden = 24;
    let vm2 = VarMap::new();
    ScenePerception::new(&other, checkpoint::seeded_var_builder(&vm2, 0, DType::F32, &Device::Cpu)).unwrap();
    let err = checkpoint::load(&path, &vm2).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, CheckpointError::ShapeMismatch { .. }), "{msg}");
    // Sorted names: the first mismatching tensor is decoder.block0.fc_0.bias, [24] wanted, [16] stored.
    assert!(
        msg.contains("`decoder.block0.fc_0.bias`") && msg.contains("[16]") && msg.contains("[24]"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn scene_vae_reconstructs_triplanes_of_a_tiny_set() {
    // Overfit four fixed random smooth triplanes: relative MSE falls below 0.1 of the planes' energy.
    let cfg = tiny();
    let vm = VarMap::new();
    let vae =
        SceneVae::new(cfg.vae.clone(), checkpoint::seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu))
            .unwrap();
    let mut rng = Pcg32::new(4, 0);
    let n = 4 * 3 * 8 * 8 * 8;
    // Smooth planes: random 2×2 fields upsampled to 8×8 (encoder planes are smooth, not white noise).
    let v: Vec<f32> = (0..n / 16).map(|_| rng.normal_f32()).collect();
    let target = Tensor::from_vec(v, (4 * 3, 8, 2, 2), &Device::Cpu)
        .unwrap()
        .upsample_nearest2d(8, 8)
        .unwrap()
        .reshape((4, 3, 8, 8, 8))
        .unwrap();
    let energy: f32 = (target.sqr().unwrap().sum_all().unwrap() / (4.0 * 24.0)).unwrap().to_scalar().unwrap();
    let mut opt = Adam::new(&vm, 3e-3).unwrap();
    let mut mse = f32::NAN;
    for _ in 0..600 {
        let out = vae.forward(&target, Some(&mut rng)).unwrap();
        let (total, m, _) = vae.loss(&out, &target).unwrap();
        opt.step(&total.backward().unwrap()).unwrap();
        mse = m.to_scalar().unwrap();
    }
    std::println!("vae mse {mse}, plane energy {energy}");
    assert!(mse < 0.1 * energy, "mse {mse}, energy {energy}");
}

#[test]
fn vae_decoder_gradient_matches_central_differences() {
    // The decoder's up-convolutions (zero insertion + GEMM convolution), w.r.t. latent and kernel.
    let vm = VarMap::new();
    let vae_cfg =
        SceneVaeConfig { c_dim: 2, plane_reso: 4, channels: alloc::vec![3], z_dim: 2, kl_weight: 0.0 };
    let vae =
        SceneVae::new(vae_cfg, checkpoint::seeded_var_builder(&vm, 0, DType::F64, &Device::Cpu)).unwrap();
    let mut rng = Pcg32::new(5, 0);
    let z: Vec<f64> = (0..4).map(|_| f64::from(rng.normal_f32())).collect();
    let z = Tensor::from_vec(z, (2, 2), &Device::Cpu).unwrap();
    let w: Vec<f64> = (0..2 * 3 * 2 * 4 * 4).map(|_| f64::from(rng.normal_f32())).collect();
    let w = Tensor::from_vec(w, (2, 3, 2, 4, 4), &Device::Cpu).unwrap();
    let err = super::ops::tests::grad_check(&z, &|z| (vae.decode(z)? * &w)?.sum_all()).unwrap();
    assert!(err < 1e-6, "decoder gradient error {err}");
    // And with respect to a transposed-convolution kernel.
    let data = vm.data().lock().unwrap();
    let kernel = data.get("final_up.weight").unwrap().clone();
    drop(data);
    let k0 = kernel.as_tensor().copy().unwrap();
    let f = |k: &Tensor| -> candle_core::Result<Tensor> {
        kernel.set(k)?;
        (vae.decode(&z)? * &w)?.sum_all()
    };
    let grads = f(&k0).unwrap().backward().unwrap();
    let g: Vec<f64> = grads.get(kernel.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let base: Vec<f64> = k0.flatten_all().unwrap().to_vec1().unwrap();
    let mut worst = 0f64;
    for i in 0..base.len() {
        let mut p = base.clone();
        p[i] += 1e-6;
        let mut m = base.clone();
        m[i] -= 1e-6;
        let fp: f64 =
            f(&Tensor::from_vec(p, k0.shape(), &Device::Cpu).unwrap()).unwrap().to_scalar().unwrap();
        let fm: f64 =
            f(&Tensor::from_vec(m, k0.shape(), &Device::Cpu).unwrap()).unwrap().to_scalar().unwrap();
        let fd = (fp - fm) / 2e-6;
        worst = worst.max((g[i] - fd).abs() / fd.abs().max(1.0));
    }
    assert!(worst < 1e-6, "kernel gradient error {worst}");
}

#[test]
fn in_place_adam_gives_the_composed_candle_updates_bit_for_bit() {
    // The composed form the in-place update replaced, as a reference.
    fn reference(w: &Tensor, m: &Tensor, v: &Tensor, g: &Tensor, t: i32) -> (Tensor, Tensor, Tensor) {
        let (b1, b2, eps, lr) = (0.9, 0.999, 1e-8, 1e-3);
        let (c1, c2) = (1.0 - f64::powi(b1, t), 1.0 - f64::powi(b2, t));
        let m = ((m * b1).unwrap() + (g * (1.0 - b1)).unwrap()).unwrap();
        let v = ((v * b2).unwrap() + (g.sqr().unwrap() * (1.0 - b2)).unwrap()).unwrap();
        let upd = ((&m / c1).unwrap() / ((&v / c2).unwrap().sqrt().unwrap() + eps).unwrap()).unwrap();
        ((w - (upd * lr).unwrap()).unwrap(), m, v)
    }
    let mut rng = Pcg32::new(5, 0);
    for dtype in [DType::F32, DType::F64] {
        let vm = VarMap::new();
        let vb = checkpoint::seeded_var_builder(&vm, 3, dtype, &Device::Cpu);
        let w = vb.get_with_hints((7, 5), "w", candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 }).unwrap();
        let mut opt = Adam::new(&vm, 1e-3).unwrap();
        let (mut rw, mut rm, mut rv) = (w.copy().unwrap(), w.zeros_like().unwrap(), w.zeros_like().unwrap());
        for t in 1..=4 {
            let x: Vec<f32> = (0..35).map(|_| rng.normal_f32()).collect();
            let x = Tensor::from_vec(x, (7, 5), &Device::Cpu).unwrap().to_dtype(dtype).unwrap();
            let loss = (&w * &x).unwrap().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            let g = grads.get(&w).unwrap().clone();
            // A snapshot of the state must not follow later in-place updates.
            let snap = opt.state().unwrap();
            opt.step(&grads).unwrap();
            (rw, rm, rv) = reference(&rw, &rm, &rv, &g, t);
            let bits = |a: &Tensor| -> Vec<f64> {
                a.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()
            };
            assert_eq!(bits(&w), bits(&rw), "{dtype:?} step {t}: weights");
            let state = opt.state().unwrap();
            assert_eq!(bits(&state["__adam.m.w"]), bits(&rm), "{dtype:?} step {t}: first moment");
            assert_eq!(bits(&state["__adam.v.w"]), bits(&rv), "{dtype:?} step {t}: second moment");
            if t > 1 {
                assert_ne!(bits(&snap["__adam.m.w"]), bits(&state["__adam.m.w"]));
            }
        }
    }
}
