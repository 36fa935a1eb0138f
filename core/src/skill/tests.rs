//! Training-level tests of the skill model and the planner on tiny configurations.

use alloc::vec::Vec;

use candle_core::{DType, Device};
use candle_nn::VarMap;

use super::*;
use crate::perception::checkpoint::{self, Adam};
use crate::perception::data::{synthetic_trajectory, SyntheticConfig, Trajectory};
use crate::rng::Pcg32;

/// A stand-in scene latent for these tests (the pipeline uses the scene VAE's mean): hand position,
/// object centroid and the object's top height, 7 numbers centred near 0.
pub(crate) fn features(t: &Trajectory, f: usize) -> Vec<f32> {
    let h = &t.hand_points[f];
    let p = &t.particles[f];
    let mean = |v: &[[f32; 3]], k: usize| v.iter().map(|x| x[k]).sum::<f32>() / v.len() as f32;
    let top = p.iter().map(|x| x[1]).fold(0.0f32, f32::max);
    alloc::vec![
        4.0 * (mean(h, 0) - 0.5),
        4.0 * (mean(h, 1) - 0.2),
        4.0 * (mean(h, 2) - 0.5),
        4.0 * (mean(p, 0) - 0.5),
        4.0 * (mean(p, 1) - 0.05),
        4.0 * (mean(p, 2) - 0.5),
        4.0 * (top - 0.1)
    ]
}

pub(crate) fn tiny(encoder: SkillEncoderKind) -> SkillConfig {
    SkillConfig {
        state_dim: 7,
        act_dim: 3,
        latent_dim: 8,
        horizon: 10,
        skills: 5,
        encoder,
        lstm: (2, 16),
        step_mlp: (32, 8),
        head: 64,
        dynamics_hidden: alloc::vec![64, 64],
        decoder_hidden: alloc::vec![64, 64],
        kl_weight: 1e-4,
        state_mean: Vec::new(),
        state_std: Vec::new(),
        phase: true,
        state_noise: 0.0,
        proprio_dim: 0,
        proprio_mean: Vec::new(),
        proprio_std: Vec::new(),
    }
}

/// Per trajectory: rows of actions or states.
type Rows = Vec<Vec<Vec<f32>>>;

pub(crate) fn data(n: usize, seed: u64) -> (Rows, Rows) {
    let sc = SyntheticConfig { particles: 200, hand_points: 40, frames: 51, ..Default::default() };
    let mut rng = Pcg32::new(seed, 0);
    let mut acts = Vec::new();
    let mut states = Vec::new();
    for _ in 0..n {
        let t = synthetic_trajectory(&sc, &mut rng);
        states.push((0..t.frames()).map(|f| features(&t, f)).collect());
        acts.push(t.actions.clone());
    }
    (acts, states)
}

fn batch_of(acts: &[Vec<Vec<f32>>], states: &[Vec<Vec<f32>>]) -> SkillBatch {
    let a: Vec<&[Vec<f32>]> = acts.iter().map(|x| x.as_slice()).collect();
    let s: Vec<&[Vec<f32>]> = states.iter().map(|x| x.as_slice()).collect();
    SkillBatch::new(&a, &s, &Device::Cpu).unwrap()
}

fn train(cfg: SkillConfig, b: &SkillBatch, iters: usize) -> (SkillModel, Vec<f32>) {
    let vm = VarMap::new();
    let model =
        SkillModel::new(cfg, checkpoint::seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu)).unwrap();
    let mut opt = Adam::new(&vm, 3e-3).unwrap();
    let mut rng = Pcg32::new(8, 0);
    let mut curve = Vec::new();
    for _ in 0..iters {
        let l = model.loss(b, Some(&mut rng)).unwrap();
        opt.step(&l.total.backward().unwrap()).unwrap();
        curve.push(l.total.to_scalar::<f32>().unwrap());
    }
    (model, curve)
}

#[test]
fn decoding_a_trajectorys_own_skill_embeddings_reproduces_its_actions() {
    // 8 demonstrations of 5 skills: after training, decoding each skill's posterior mean at the true
    // states reproduces the actions with RMS error below 0.1 (actions lie in [−1, 1]; predicting the
    // mean action would give an RMS error above 0.4).
    let (acts, states) = data(8, 1);
    let b = batch_of(&acts, &states);
    let (model, _) = train(tiny(SkillEncoderKind::Mlp), &b, 500);
    let z = model.embed(&b).unwrap(); // [B, N, Z]
    let k = 10;
    let mut se = 0f64;
    let mut base = 0f64;
    let all: Vec<f32> = b.actions.flatten_all().unwrap().to_vec1().unwrap();
    let mean = [0, 1, 2].map(|c| all.iter().skip(c).step_by(3).sum::<f32>() / (all.len() / 3) as f32);
    let mut count = 0usize;
    for i in 0..5 {
        let st = b.states.narrow(1, i * k, k).unwrap();
        let pred = model.decode_actions(&z.narrow(1, i, 1).unwrap().squeeze(1).unwrap(), &st, None).unwrap();
        let want = b.actions.narrow(1, i * k, k).unwrap();
        let p: Vec<f32> = pred.flatten_all().unwrap().to_vec1().unwrap();
        let w: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
        for (j, (x, y)) in p.iter().zip(&w).enumerate() {
            se += f64::from((x - y).powi(2));
            base += f64::from((mean[j % 3] - y).powi(2));
            count += 1;
        }
    }
    let rmse = (se / count as f64).sqrt();
    let rbase = (base / count as f64).sqrt();
    std::println!("action RMS error {rmse}, mean-action baseline {rbase}");
    assert!(rmse < 0.1 && rbase > 0.4, "rmse {rmse}, baseline {rbase}");
}

/// The teacher-forced action RMS error of decoding every skill's posterior mean at the batch's states.
fn reconstruction_rmse(model: &SkillModel, b: &SkillBatch) -> f64 {
    let z = model.embed(b).unwrap();
    let k = model.config().horizon;
    let n = b.actions.dim(1).unwrap() / k;
    let (mut se, mut count) = (0f64, 0usize);
    for i in 0..n {
        let st = b.states.narrow(1, i * k, k).unwrap();
        let p = b.proprio.as_ref().map(|p| p.narrow(1, i * k, k).unwrap());
        let pred =
            model.decode_actions(&z.narrow(1, i, 1).unwrap().squeeze(1).unwrap(), &st, p.as_ref()).unwrap();
        let want = b.actions.narrow(1, i * k, k).unwrap();
        let d = (pred - want).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        se += d.iter().map(|x| f64::from(x * x)).sum::<f64>();
        count += d.len();
    }
    (se / count as f64).sqrt()
}

#[test]
fn with_latents_held_over_several_steps_only_the_phase_input_reproduces_each_action() {
    // The demonstrations store a frame every 5th step, so the scene latent is held over 5 steps:
    // a decoder without the step within its skill gets one input for 5 different actions and can
    // fit only their mean. With the one-hot step it reproduces the actions.
    let (mut acts, states) = data(8, 1);
    // A sawtooth within every 5-step hold (RMS 0.21): what only the step index can tell apart.
    for t in &mut acts {
        for (i, a) in t.iter_mut().enumerate() {
            let saw = 0.3 * ((i % 5) as f32 - 2.0) / 2.0;
            a.iter_mut().for_each(|x| *x = (*x + saw).clamp(-1.0, 1.0));
        }
    }
    let held: Rows = states.iter().map(|t| (0..t.len()).map(|f| t[f / 5 * 5].clone()).collect()).collect();
    let b = batch_of(&acts, &held);
    let with = reconstruction_rmse(&train(tiny(SkillEncoderKind::Mlp), &b, 500).0, &b);
    let without = reconstruction_rmse(
        &train(SkillConfig { phase: false, ..tiny(SkillEncoderKind::Mlp) }, &b, 500).0,
        &b,
    );
    std::println!("held latents: action RMS error {with} with the phase input, {without} without");
    assert!(with < 0.1 && with < 0.6 * without, "with {with}, without {without}");
}

#[test]
fn with_proprioception_the_decoder_follows_the_hand_state_the_latent_does_not_show() {
    // Actions that answer the hand's state (a = −0.5·p, p a random walk the scene latents do not
    // carry): a decoder with the proprioception input reproduces them, one without cannot.
    let (acts, states) = data(8, 4);
    let mut rng = Pcg32::new(9, 0);
    let proprio: Vec<Vec<Vec<f32>>> = acts
        .iter()
        .map(|t| {
            let mut p = [0.0f32; 3];
            (0..t.len())
                .map(|_| {
                    p.iter_mut().for_each(|x| *x = (*x + 0.3 * rng.normal_f32()).clamp(-1.5, 1.5));
                    p.to_vec()
                })
                .collect()
        })
        .collect();
    let acts: Rows =
        proprio.iter().map(|t| t.iter().map(|p| p.iter().map(|x| -0.5 * x).collect()).collect()).collect();
    let rows: Vec<&[Vec<f32>]> = proprio.iter().map(Vec::as_slice).collect();
    let b = batch_of(&acts, &states).with_proprio(&rows).unwrap();
    let flat: Vec<&[f32]> = proprio.iter().flatten().map(Vec::as_slice).collect();
    let (mean, std) = StateNorm::statistics(&flat);
    let cfg =
        SkillConfig { proprio_dim: 3, proprio_mean: mean, proprio_std: std, ..tiny(SkillEncoderKind::Mlp) };
    let with = reconstruction_rmse(&train(cfg, &b, 500).0, &b);
    let without = reconstruction_rmse(&train(tiny(SkillEncoderKind::Mlp), &b, 500).0, &b);
    std::println!("hand-state actions: RMS error {with} with proprioception, {without} without");
    assert!(with < 0.1 && with < 0.5 * without, "with {with}, without {without}");
    // A proprioception of the wrong width is refused; none at all decodes at the training mean.
    let vm = VarMap::new();
    let cfg = SkillConfig {
        proprio_dim: 3,
        proprio_mean: alloc::vec![0.0; 3],
        proprio_std: alloc::vec![1.0; 3],
        ..tiny(SkillEncoderKind::Mlp)
    };
    let model =
        SkillModel::new(cfg, checkpoint::seeded_var_builder(&vm, 4, DType::F32, &Device::Cpu)).unwrap();
    let s = Tensor::zeros((1, 7), DType::F32, &Device::Cpu).unwrap();
    let z = Tensor::zeros((1, 8), DType::F32, &Device::Cpu).unwrap();
    let p = Tensor::zeros((1, 3), DType::F32, &Device::Cpu).unwrap();
    let wide = Tensor::zeros((1, 4), DType::F32, &Device::Cpu).unwrap();
    assert!(model.decoder.forward(&s, &z, &[0], Some(&wide)).is_err());
    let at_mean = model.decoder.forward(&s, &z, &[0], Some(&p)).unwrap().flatten_all().unwrap();
    let unknown = model.decoder.forward(&s, &z, &[0], None).unwrap().flatten_all().unwrap();
    assert_eq!(at_mean.to_vec1::<f32>().unwrap(), unknown.to_vec1::<f32>().unwrap());
    // Statistics that do not fit proprio_dim are refused.
    let bad =
        SkillConfig { proprio_dim: 3, proprio_mean: alloc::vec![0.0; 2], ..tiny(SkillEncoderKind::Mlp) };
    assert!(SkillModel::new(bad, checkpoint::seeded_var_builder(&vm, 4, DType::F32, &Device::Cpu)).is_err());
}

#[test]
fn the_phase_input_is_checked() {
    let vm = VarMap::new();
    let model = SkillModel::new(
        tiny(SkillEncoderKind::Mlp),
        checkpoint::seeded_var_builder(&vm, 4, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let s = Tensor::zeros((2, 7), DType::F32, &Device::Cpu).unwrap();
    let z = Tensor::zeros((2, 8), DType::F32, &Device::Cpu).unwrap();
    assert!(model.decoder.forward(&s, &z, &[0, 9], None).is_ok());
    assert!(model.decoder.forward(&s, &z, &[0], None).is_err(), "one step for two rows");
    assert!(model.decoder.forward(&s, &z, &[0, 10], None).is_err(), "step K");
}

#[test]
fn lstm_skill_encoder_trains_and_dynamics_loss_falls() {
    let (acts, states) = data(4, 2);
    let b = batch_of(&acts, &states);
    let (model, curve) = train(tiny(SkillEncoderKind::Lstm), &b, 300);
    let first = curve[0];
    let last = *curve.last().unwrap();
    assert!(last < 0.3 * first, "loss {first} → {last}");
    let l = model.loss(&b, None).unwrap();
    let dyn_loss: f32 = l.dynamics.to_scalar().unwrap();
    let var: f32 = {
        let s = b.states.narrow(1, 10, 41).unwrap();
        let m = s.mean_keepdim(1).unwrap();
        s.broadcast_sub(&m).unwrap().sqr().unwrap().mean_all().unwrap().to_scalar().unwrap()
    };
    assert!(dyn_loss < 0.5 * var, "dynamics MSE {dyn_loss} vs state variance {var}");
}

#[test]
fn skill_batch_rejects_ragged_samples() {
    let (acts, states) = data(1, 3);
    let short = states[0][..40].to_vec();
    let a: Vec<&[Vec<f32>]> = alloc::vec![acts[0].as_slice()];
    let s: Vec<&[Vec<f32>]> = alloc::vec![short.as_slice()];
    assert!(SkillBatch::new(&a, &s, &Device::Cpu).is_err());
}

#[test]
fn standardised_latents_make_the_model_blind_to_the_latents_scale_and_offset() {
    // With the same weights, a model standardising with (m, σ) on latents x·σ + m behaves as the
    // unstandardised model on x: the same posteriors and actions, dynamics outputs mapped back by
    // y·σ + m, and the same losses. A wrong standardisation (missing, on one network only, or the
    // dynamics target left unscaled) breaks one of these.
    let (acts, states) = data(3, 5);
    let b = batch_of(&acts, &states);
    let s = 7;
    let mean: Vec<f32> = (0..s).map(|i| 10.0 - 3.0 * i as f32).collect();
    let std: Vec<f32> = (0..s).map(|i| 0.5 + 4.0 * i as f32).collect();
    let scaled: Rows = states
        .iter()
        .map(|t| {
            t.iter().map(|r| r.iter().enumerate().map(|(i, x)| x * std[i] + mean[i]).collect()).collect()
        })
        .collect();
    let bs = batch_of(&acts, &scaled);
    let build = |cfg: SkillConfig| {
        let vm = VarMap::new();
        SkillModel::new(cfg, checkpoint::seeded_var_builder(&vm, 4, DType::F32, &Device::Cpu)).unwrap()
    };
    let plain = build(tiny(SkillEncoderKind::Mlp));
    let normed = build(SkillConfig {
        state_mean: mean.clone(),
        state_std: std.clone(),
        ..tiny(SkillEncoderKind::Mlp)
    });
    let close = |a: &Tensor, b: &Tensor, what: &str| {
        let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
        let err = a.iter().zip(&b).map(|(x, y)| (x - y).abs() / (1.0 + y.abs())).fold(0.0f32, f32::max);
        assert!(err < 1e-4, "{what}: relative error {err}");
    };
    close(&normed.embed(&bs).unwrap(), &plain.embed(&b).unwrap(), "posterior means");
    let z = plain.embed(&b).unwrap().narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let st = |x: &SkillBatch| x.states.narrow(1, 0, 10).unwrap();
    close(
        &normed.decode_actions(&z, &st(&bs), None).unwrap(),
        &plain.decode_actions(&z, &st(&b), None).unwrap(),
        "actions",
    );
    let s0 = |x: &SkillBatch| x.states.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let y = plain.dynamics.forward(&s0(&b), &z).unwrap();
    let m = Tensor::from_slice(&mean, (1, s), &Device::Cpu).unwrap();
    let d = Tensor::from_slice(&std, (1, s), &Device::Cpu).unwrap();
    let back = y.broadcast_mul(&d).unwrap().broadcast_add(&m).unwrap();
    close(&normed.dynamics.forward(&s0(&bs), &z).unwrap(), &back, "dynamics");
    let (ln, lp) = (normed.loss(&bs, None).unwrap(), plain.loss(&b, None).unwrap());
    close(&ln.total, &lp.total, "loss");
    close(&ln.dynamics, &lp.dynamics, "dynamics loss");
    // The statistics of rows: mean and (population) deviation per dimension.
    let rows = [[1.0f32, 5.0], [3.0, 5.0]];
    let r: Vec<&[f32]> = rows.iter().map(|x| x.as_slice()).collect();
    assert_eq!(StateNorm::statistics(&r), (alloc::vec![2.0, 5.0], alloc::vec![1.0, 1e-3]));
    // A config whose statistics do not fit the latent is refused.
    let vm = VarMap::new();
    let bad = SkillConfig {
        state_mean: alloc::vec![0.0; 3],
        state_std: alloc::vec![1.0; 3],
        ..tiny(SkillEncoderKind::Mlp)
    };
    assert!(SkillModel::new(bad, checkpoint::seeded_var_builder(&vm, 4, DType::F32, &Device::Cpu)).is_err());
}

#[test]
fn the_posterior_log_variance_stays_bounded_on_huge_inputs() {
    // Latents of 1e4 without standardisation: the KL term stays finite.
    let (acts, states) = data(2, 6);
    let huge: Rows =
        states.iter().map(|t| t.iter().map(|r| r.iter().map(|x| x * 1e4).collect()).collect()).collect();
    let b = batch_of(&acts, &huge);
    let vm = VarMap::new();
    let model = SkillModel::new(
        tiny(SkillEncoderKind::Mlp),
        checkpoint::seeded_var_builder(&vm, 4, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let (_, logvar) = model
        .encoder
        .encode(&b.actions.narrow(1, 0, 10).unwrap(), &b.states.narrow(1, 0, 10).unwrap())
        .unwrap();
    let lv: Vec<f32> = logvar.flatten_all().unwrap().to_vec1().unwrap();
    assert!(lv.iter().all(|v| v.abs() <= LOGVAR_LIMIT as f32), "{lv:?}");
    assert!(lv.iter().any(|v| v.abs() == LOGVAR_LIMIT as f32), "these inputs reach the bound");
    let kl: f32 = model.loss(&b, None).unwrap().kl.to_scalar().unwrap();
    assert!(kl.is_finite(), "KL {kl}");
}
