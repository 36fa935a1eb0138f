//! The skill model of DexDeform (feature `learn`), after SkiMo and the released `policy/skill`: a
//! skill is K = 10 consecutive actions; a [`SkillEncoder`] embeds the actions and scene latents of one
//! skill into z ∈ R^Z; [`SkillDynamics`] predicts the scene latent K steps later, T(z, s) → s′; an
//! [`ActionDecoder`] π(a | z, s) reproduces each action. Trained jointly ([`SkillModel::loss`]):
//! action MSE + β·KL + the MSE of the latent dynamics chained over the N skills of a sample.
//!
//! Departures from the released code: no BatchNorm (the planner runs batch-size-1 chains), zero
//! initial LSTM states (the original draws them at random each call), and the KL term averaged over
//! the B·N skills of a batch (the original sums it) so that β does not depend on the batch size.

use alloc::vec::Vec;

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

pub mod lstm;

use lstm::LstmLayer;

use crate::perception::ops::Affine;

use crate::perception::vae::{kl_normal, normal_like};
use crate::rng::Pcg32;

/// Which skill encoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SkillEncoderKind {
    /// The paper's: a stacked LSTM over (action, state) steps.
    Lstm,
    /// The released default: per-step MLP embeddings of actions and states, concatenated.
    Mlp,
}

/// Sizes of the skill model.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SkillConfig {
    /// Scene latent size (the VAE's `z_dim`). Paper: 128.
    pub state_dim: usize,
    /// Action size. Paper: 26 per hand.
    pub act_dim: usize,
    /// Skill embedding size. Paper: 128.
    pub latent_dim: usize,
    /// Steps per skill K. Paper: 10.
    pub horizon: usize,
    /// Skills per training sample N. Paper: 5 (released configs: 3).
    pub skills: usize,
    /// Encoder variant.
    pub encoder: SkillEncoderKind,
    /// LSTM layers (paper: 5) and hidden size (paper: 128).
    pub lstm: (usize, usize),
    /// Per-step MLP widths of the `Mlp` encoder: hidden (256) and embedding (64).
    pub step_mlp: (usize, usize),
    /// Width of the encoder's head (256).
    pub head: usize,
    /// Hidden widths of T(z, s). Paper: 512, 256 (output: state_dim).
    pub dynamics_hidden: Vec<usize>,
    /// Hidden widths of π(a | z, s). Paper: 512, 256 (output: act_dim).
    pub decoder_hidden: Vec<usize>,
    /// KL weight β. Released configs: 1e-4.
    pub kl_weight: f64,
    /// Per-dimension mean of the scene latents the model is trained on (`dexdeform train skill`
    /// sets it from its training latents). With `state_std`, every network sees standardised
    /// latents and the dynamics predict the standardised next latent: the VAE's latents are not
    /// unit-scaled (per-dimension spreads of 1–5, values up to 24 seen), and on raw latents the
    /// skill loss started near 1e12–1e32 (docs/notes/skill-training.md). Empty: no
    /// standardisation (models trained before it).
    #[serde(default)]
    pub state_mean: Vec<f32>,
    /// Per-dimension standard deviation of the training latents (see `state_mean`).
    #[serde(default)]
    pub state_std: Vec<f32>,
    /// The action decoder also sees the step within its skill (one-hot of K): π(a | z, s, k).
    /// A deviation from the original, whose scene is observed every step: our demonstrations
    /// store a frame every 5th step, so the latent is held over 5 steps and without k the decoder
    /// gets the same input for 5 different actions and can only learn their mean (teacher-forced
    /// action RMS error 0.073 on a Folding training episode; docs/notes/skill-training.md).
    /// `false` for models trained before it.
    #[serde(default)]
    pub phase: bool,
    /// Training only: Gaussian noise of this many `state_std` added to every scene latent of a
    /// training sample. Re-encoding a scene from another particle draw moves its latent by 0.07–0.24
    /// standardised RMS (measured on Folding); a decoder fitted to the exact training latents
    /// turned that into 0.04 RMS action changes, which the velocity-controlled base integrates.
    /// 0 for models trained before it.
    #[serde(default)]
    pub state_noise: f32,
    /// Values of proprioception the action decoder sees per step (0: none):
    /// [`proprioception`] of the hands, standardised with `proprio_mean` / `proprio_std`. The
    /// velocity-controlled base drifted 6–12 cm from a demonstration's path when its skills were
    /// replayed from the scene latent alone, which does not locate the base that precisely
    /// (docs/notes/skill-training.md); with the hand's pose as input a drift is visible to the
    /// decoder. A deviation from the original's π(a | z, s). `dexdeform train skill` sets it when
    /// every trajectory records its hand states.
    #[serde(default)]
    pub proprio_dim: usize,
    /// Per-value mean of the training proprioception.
    #[serde(default)]
    pub proprio_mean: Vec<f32>,
    /// Per-value standard deviation of the training proprioception (at least [`PROPRIO_STD_FLOOR`]).
    #[serde(default)]
    pub proprio_std: Vec<f32>,
}

/// Smallest proprioception standard deviation used to standardise: a value the demonstrations never
/// move (a joint held still, the base's rotation) would otherwise turn a small deviation into a huge
/// input. 0.05 (sim units and radians): 5 cm, 3°.
pub const PROPRIO_STD_FLOOR: f32 = 0.05;

/// Values of proprioception per hand: base position (3), base rotation quaternion (x, y, z, w) and
/// the joint angles.
pub const PROPRIO_PER_HAND: usize = 7 + crate::hand::NUM_JOINTS;

/// The proprioception of `hands`, hand after hand: base position, base rotation (x, y, z, w), joint
/// angles ([`PROPRIO_PER_HAND`] values per hand).
pub fn proprioception(hands: &[crate::hand::HandState]) -> Vec<f32> {
    let mut out = Vec::with_capacity(hands.len() * PROPRIO_PER_HAND);
    for h in hands {
        out.extend(h.base.position.to_array());
        out.extend(h.base.rotation.to_array());
        out.extend(h.qpos);
    }
    out
}

impl SkillConfig {
    /// The original's sizes with the paper's LSTM encoder.
    pub fn paper(act_dim: usize) -> Self {
        Self {
            state_dim: 128,
            act_dim,
            latent_dim: 128,
            horizon: 10,
            skills: 5,
            encoder: SkillEncoderKind::Lstm,
            lstm: (5, 128),
            step_mlp: (256, 64),
            head: 256,
            dynamics_hidden: alloc::vec![512, 256],
            decoder_hidden: alloc::vec![512, 256],
            kl_weight: 1e-4,
            state_mean: Vec::new(),
            state_std: Vec::new(),
            phase: true,
            state_noise: 0.2,
            proprio_dim: 0,
            proprio_mean: Vec::new(),
            proprio_std: Vec::new(),
        }
    }

    /// The default: the released MLP encoder with halved widths (step MLP 128 → 32, head 128,
    /// dynamics and decoder 256, 128), latent 64, K = 10, N = 5, state 128 (the small VAE's latent).
    pub fn small(act_dim: usize) -> Self {
        Self {
            state_dim: 128,
            act_dim,
            latent_dim: 64,
            horizon: 10,
            skills: 5,
            encoder: SkillEncoderKind::Mlp,
            lstm: (2, 64),
            step_mlp: (128, 32),
            head: 128,
            dynamics_hidden: alloc::vec![256, 128],
            decoder_hidden: alloc::vec![256, 128],
            kl_weight: 1e-4,
            state_mean: Vec::new(),
            state_std: Vec::new(),
            phase: true,
            state_noise: 0.2,
            proprio_dim: 0,
            proprio_mean: Vec::new(),
            proprio_std: Vec::new(),
        }
    }
}

/// Bound of the skill posterior's log-variance: beyond it the KL term's `exp(logvar)` overflowed
/// f32 on unscaled inputs (a loss of 1e32 that never recovered).
pub const LOGVAR_LIMIT: f64 = 10.0;

/// The standardisation of scene latents, `[1, S]` mean and standard deviation.
#[derive(Clone, Debug)]
pub struct StateNorm {
    mean: Tensor,
    std: Tensor,
}

impl StateNorm {
    /// From the config's `state_mean` / `state_std` (`None` when they are empty).
    pub fn from_config(cfg: &SkillConfig, dev: &candle_core::Device) -> Result<Option<Self>> {
        if cfg.state_mean.is_empty() && cfg.state_std.is_empty() {
            return Ok(None);
        }
        Self::checked(&cfg.state_mean, &cfg.state_std, cfg.state_dim, "state", dev).map(Some)
    }

    /// `mean` and `std` of `n` values each (the config fields `{what}_mean` / `{what}_std`):
    /// finite, deviations positive.
    fn checked(mean: &[f32], std: &[f32], n: usize, what: &str, dev: &candle_core::Device) -> Result<Self> {
        if mean.len() != n || std.len() != n {
            candle_core::bail!(
                "skill config: {what}_mean has {} and {what}_std {} values, expected {n}",
                mean.len(),
                std.len()
            );
        }
        if let Some((i, v)) = std.iter().enumerate().find(|(_, v)| !(v.is_finite() && **v > 0.0)) {
            candle_core::bail!("skill config: {what}_std[{i}] = {v} (must be finite and positive)");
        }
        if let Some((i, v)) = mean.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            candle_core::bail!("skill config: {what}_mean[{i}] = {v} (must be finite)");
        }
        Ok(Self { mean: Tensor::from_slice(mean, (1, n), dev)?, std: Tensor::from_slice(std, (1, n), dev)? })
    }

    /// The mean and standard deviation of `rows` `[F][S]` per dimension (a floor of 1e-3 on the
    /// deviation, so that a constant dimension does not divide by zero).
    pub fn statistics(rows: &[&[f32]]) -> (Vec<f32>, Vec<f32>) {
        let s = rows.first().map_or(0, |r| r.len());
        let n = rows.len().max(1) as f64;
        let mut mean = alloc::vec![0.0f64; s];
        for r in rows {
            for (m, &v) in mean.iter_mut().zip(r.iter()) {
                *m += f64::from(v) / n;
            }
        }
        let mut var = alloc::vec![0.0f64; s];
        for r in rows {
            for ((q, &v), m) in var.iter_mut().zip(r.iter()).zip(&mean) {
                *q += (f64::from(v) - m) * (f64::from(v) - m) / n;
            }
        }
        (
            mean.iter().map(|&m| m as f32).collect(),
            var.iter().map(|&q| (libm::sqrt(q) as f32).max(1e-3)).collect(),
        )
    }

    /// `(x − mean) / std` of `[B, S]` (or `[B, K, S]`) latents.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (m, d) = if x.rank() == 3 {
            (self.mean.unsqueeze(0)?, self.std.unsqueeze(0)?)
        } else {
            (self.mean.clone(), self.std.clone())
        };
        x.broadcast_sub(&m)?.broadcast_div(&d)
    }

    /// `y · std + mean` of `[B, S]` standardised latents.
    pub fn inverse(&self, y: &Tensor) -> Result<Tensor> {
        y.broadcast_mul(&self.std)?.broadcast_add(&self.mean)
    }
}

fn norm(n: &Option<StateNorm>, x: &Tensor) -> Result<Tensor> {
    match n {
        Some(n) => n.forward(x),
        None => Ok(x.clone()),
    }
}

/// Affine layers with ReLU between them (none after the last).
#[derive(Clone, Debug)]
pub struct Mlp {
    layers: Vec<Affine>,
}

impl Mlp {
    /// `sizes[0] → sizes[1] → … → sizes[last]`, layers named `l0`, `l1`, … under `vb`.
    pub fn new(sizes: &[usize], vb: VarBuilder) -> Result<Self> {
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, w)| crate::perception::ops::affine(w[0], w[1], vb.pp(alloc::format!("l{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// The same MLP with detached weights (shared storage; no weight gradients in backward).
    pub fn detached(&self) -> Self {
        Self { layers: self.layers.iter().map(crate::perception::ops::Affine::detached).collect() }
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = crate::perception::activation::relu(&h)?;
            }
        }
        Ok(h)
    }
}

#[derive(Clone, Debug)]
enum EncoderBody {
    Lstm(Vec<LstmLayer>),
    Mlp { act: Mlp, state: Mlp },
}

/// q(z | a₁…a_K, s₁…s_K): the skill posterior.
#[derive(Clone, Debug)]
pub struct SkillEncoder {
    body: EncoderBody,
    head: Mlp,
    fc_mu: Affine,
    fc_logvar: Affine,
    norm: Option<StateNorm>,
}

impl SkillEncoder {
    /// Build under `vb`.
    pub fn new(cfg: &SkillConfig, vb: VarBuilder) -> Result<Self> {
        let (a, s, k) = (cfg.act_dim, cfg.state_dim, cfg.horizon);
        let (body, flat) = match cfg.encoder {
            SkillEncoderKind::Lstm => {
                let (layers, h) = cfg.lstm;
                let cells = (0..layers)
                    .map(|i| {
                        LstmLayer::new(if i == 0 { a + s } else { h }, h, vb.pp(alloc::format!("lstm{i}")))
                    })
                    .collect::<Result<_>>()?;
                (EncoderBody::Lstm(cells), h * k)
            }
            SkillEncoderKind::Mlp => {
                let (h, e) = cfg.step_mlp;
                let act = Mlp::new(&[a, h, h, e], vb.pp("act_encoder"))?;
                let state = Mlp::new(&[s, h, h, e], vb.pp("state_encoder"))?;
                (EncoderBody::Mlp { act, state }, 2 * e * k)
            }
        };
        let head = Mlp::new(&[flat, cfg.head, cfg.head], vb.pp("head"))?;
        let fc_mu = crate::perception::ops::affine(cfg.head, cfg.latent_dim, vb.pp("fc_mu"))?;
        let fc_logvar = crate::perception::ops::affine(cfg.head, cfg.latent_dim, vb.pp("fc_logvar"))?;
        Ok(Self { body, head, fc_mu, fc_logvar, norm: StateNorm::from_config(cfg, vb.device())? })
    }

    /// Posterior mean and log-variance `[B, Z]` (the latter within ±[`LOGVAR_LIMIT`]) of actions
    /// `[B, K, A]` and states `[B, K, S]`.
    pub fn encode(&self, actions: &Tensor, states: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, k, _) = actions.dims3()?;
        let states = &norm(&self.norm, states)?;
        let h = match &self.body {
            EncoderBody::Lstm(cells) => {
                let mut x = Tensor::cat(&[actions, states], 2)?;
                for cell in cells {
                    x = cell.forward(&x)?;
                }
                x.reshape((b, ()))?
            }
            EncoderBody::Mlp { act, state } => {
                let ea = act.forward(&actions.reshape((b * k, ()))?)?.reshape((b, k, ()))?;
                let es = state.forward(&states.reshape((b * k, ()))?)?.reshape((b, k, ()))?;
                // The original concatenates all action embeddings, then all state embeddings.
                Tensor::cat(&[ea.reshape((b, ()))?, es.reshape((b, ()))?], 1)?
            }
        };
        let h = self.head.forward(&h)?;
        let logvar = self.fc_logvar.forward(&h)?.clamp(-LOGVAR_LIMIT, LOGVAR_LIMIT)?;
        Ok((self.fc_mu.forward(&h)?, logvar))
    }
}

/// T(z, s): the scene latent after executing skill z for K steps from latent s.
#[derive(Clone, Debug)]
pub struct SkillDynamics {
    mlp: Mlp,
    norm: Option<StateNorm>,
}

impl SkillDynamics {
    /// Build under `vb`.
    pub fn new(cfg: &SkillConfig, vb: VarBuilder) -> Result<Self> {
        let mut sizes = alloc::vec![cfg.state_dim + cfg.latent_dim];
        sizes.extend(&cfg.dynamics_hidden);
        sizes.push(cfg.state_dim);
        let norm = StateNorm::from_config(cfg, vb.device())?;
        Ok(Self { mlp: Mlp::new(&sizes, vb)?, norm })
    }

    /// The same dynamics with detached weights (no weight gradients in backward).
    pub fn detached(&self) -> Self {
        Self { mlp: self.mlp.detached(), norm: self.norm.clone() }
    }

    /// `[B, S]`, `[B, Z]` → `[B, S]` (latents as the VAE gives them; with a standardisation the
    /// network maps standardised latents to the standardised next latent).
    pub fn forward(&self, state: &Tensor, z: &Tensor) -> Result<Tensor> {
        let y = self.mlp.forward(&Tensor::cat(&[&norm(&self.norm, state)?, z], 1)?)?;
        match &self.norm {
            Some(n) => n.inverse(&y),
            None => Ok(y),
        }
    }
}

/// π(a | z, s[, k][, p]): one action of skill z in scene latent s (at step k of the skill when the
/// config's `phase` is set; with proprioception p when `proprio_dim` > 0).
#[derive(Clone, Debug)]
pub struct ActionDecoder {
    mlp: Mlp,
    norm: Option<StateNorm>,
    /// K when the decoder sees the step within the skill.
    phase: Option<usize>,
    /// The proprioception's standardisation when the decoder sees it.
    proprio: Option<StateNorm>,
}

impl ActionDecoder {
    /// Build under `vb`.
    pub fn new(cfg: &SkillConfig, vb: VarBuilder) -> Result<Self> {
        let phase = cfg.phase.then_some(cfg.horizon);
        let proprio = match cfg.proprio_dim {
            0 => None,
            p => Some(StateNorm::checked(&cfg.proprio_mean, &cfg.proprio_std, p, "proprio", vb.device())?),
        };
        let mut sizes = alloc::vec![cfg.state_dim + cfg.latent_dim + phase.unwrap_or(0) + cfg.proprio_dim];
        sizes.extend(&cfg.decoder_hidden);
        sizes.push(cfg.act_dim);
        let norm = StateNorm::from_config(cfg, vb.device())?;
        Ok(Self { mlp: Mlp::new(&sizes, vb)?, norm, phase, proprio })
    }

    /// The same decoder with detached weights (no weight gradients in backward).
    pub fn detached(&self) -> Self {
        Self {
            mlp: self.mlp.detached(),
            norm: self.norm.clone(),
            phase: self.phase,
            proprio: self.proprio.clone(),
        }
    }

    /// Whether the decoder takes proprioception.
    pub fn takes_proprio(&self) -> bool {
        self.proprio.is_some()
    }

    /// `[M, S]`, `[M, Z]` → `[M, A]`: the actions at step `steps[m]` of each row's skill (`steps`
    /// is ignored by a decoder without the phase input; otherwise one entry per row, each < K),
    /// with proprioception `proprio` `[M, P]` (ignored by a decoder without it; `None` for one
    /// with it: the training mean, for open-loop previews where no hand state is known).
    pub fn forward(
        &self,
        state: &Tensor,
        z: &Tensor,
        steps: &[usize],
        proprio: Option<&Tensor>,
    ) -> Result<Tensor> {
        let s = norm(&self.norm, state)?;
        let m = s.dim(0)?;
        let mut parts = alloc::vec![s.clone(), z.clone()];
        if let Some(k) = self.phase {
            if steps.len() != m || steps.iter().any(|&i| i >= k) {
                candle_core::bail!(
                    "ActionDecoder::forward: {m} rows need {m} steps below K = {k}, got {steps:?}"
                );
            }
            let mut onehot = alloc::vec![0.0f32; m * k];
            for (r, &i) in steps.iter().enumerate() {
                onehot[r * k + i] = 1.0;
            }
            parts.push(Tensor::from_vec(onehot, (m, k), s.device())?.to_dtype(s.dtype())?);
        }
        if let Some(n) = &self.proprio {
            let p = n.mean.dim(1)?;
            parts.push(match proprio {
                Some(x) => {
                    if x.dims() != [m, p] {
                        candle_core::bail!(
                            "ActionDecoder::forward: proprioception {:?}, expected [{m}, {p}]",
                            x.dims()
                        );
                    }
                    n.forward(x)?
                }
                None => Tensor::zeros((m, p), s.dtype(), s.device())?,
            });
        }
        self.mlp.forward(&Tensor::cat(&parts, 1)?)
    }
}

/// A batch of skill training samples: N·K actions and the scene latents of the N·K + 1 frames.
#[derive(Clone, Debug)]
pub struct SkillBatch {
    /// `[B, N·K, A]`.
    pub actions: Tensor,
    /// `[B, N·K + 1, S]`.
    pub states: Tensor,
    /// `[B, N·K, P]`: the proprioception before each action (for decoders that take it).
    pub proprio: Option<Tensor>,
}

impl SkillBatch {
    /// Stack samples: per sample `actions` `[N·K][A]` and `states` `[N·K + 1][S]`.
    pub fn new(actions: &[&[Vec<f32>]], states: &[&[Vec<f32>]], dev: &candle_core::Device) -> Result<Self> {
        let b = actions.len();
        let t = actions.first().map_or(0, |a| a.len());
        let a = actions.first().and_then(|a| a.first()).map_or(0, Vec::len);
        let s = states.first().and_then(|s| s.first()).map_or(0, Vec::len);
        if states.len() != b
            || states.iter().any(|x| x.len() != t + 1)
            || actions.iter().any(|x| x.len() != t)
        {
            candle_core::bail!("SkillBatch::new: every sample needs {t} actions and {} states", t + 1);
        }
        let av: Vec<f32> = actions.iter().flat_map(|x| x.iter().flatten().copied()).collect();
        let sv: Vec<f32> = states.iter().flat_map(|x| x.iter().flatten().copied()).collect();
        Ok(Self {
            actions: Tensor::from_vec(av, (b, t, a), dev)?,
            states: Tensor::from_vec(sv, (b, t + 1, s), dev)?,
            proprio: None,
        })
    }

    /// The batch with per sample `proprio` `[N·K][P]` (the hand state before each action).
    pub fn with_proprio(mut self, proprio: &[&[Vec<f32>]]) -> Result<Self> {
        let (b, t, _) = self.actions.dims3()?;
        let p = proprio.first().and_then(|x| x.first()).map_or(0, Vec::len);
        if proprio.len() != b || proprio.iter().any(|x| x.len() != t || x.iter().any(|r| r.len() != p)) {
            candle_core::bail!("SkillBatch::with_proprio: every sample needs {t} rows of {p} values");
        }
        let v: Vec<f32> = proprio.iter().flat_map(|x| x.iter().flatten().copied()).collect();
        self.proprio = Some(Tensor::from_vec(v, (b, t, p), self.actions.device())?);
        Ok(self)
    }
}

/// The losses of one batch.
#[derive(Clone, Debug)]
pub struct SkillLoss {
    /// act + β·kl + dyn.
    pub total: Tensor,
    /// Σ (â − a)² / (B·N·K).
    pub act: Tensor,
    /// KL of the skill posteriors from N(0, I), averaged over the B·N skills.
    pub kl: Tensor,
    /// Σ ((ŝ − s) / σ)² / (B·N·S) of the chained dynamics (σ = `state_std`, or 1).
    pub dynamics: Tensor,
}

/// Encoder, dynamics and action decoder.
#[derive(Clone, Debug)]
pub struct SkillModel {
    cfg: SkillConfig,
    /// q(z | a, s).
    pub encoder: SkillEncoder,
    /// T(z, s).
    pub dynamics: SkillDynamics,
    /// π(a | z, s).
    pub decoder: ActionDecoder,
}

impl SkillModel {
    /// Build under `vb` (`encoder.*`, `dynamics.*`, `decoder.*`).
    pub fn new(cfg: SkillConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            encoder: SkillEncoder::new(&cfg, vb.pp("encoder"))?,
            dynamics: SkillDynamics::new(&cfg, vb.pp("dynamics"))?,
            decoder: ActionDecoder::new(&cfg, vb.pp("decoder"))?,
            cfg,
        })
    }

    /// The same model with the dynamics and the action decoder detached from the autodiff graph
    /// (shared storage; what the planner differentiates through); the skill encoder is shared as is.
    pub fn detached(&self) -> Self {
        Self {
            cfg: self.cfg.clone(),
            encoder: self.encoder.clone(),
            dynamics: self.dynamics.detached(),
            decoder: self.decoder.detached(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &SkillConfig {
        &self.cfg
    }

    /// Actions `[B, K, A]` of skill z `[B, Z]` at states `[B, K, S]` (and proprioception
    /// `[B, K, P]` for a decoder that takes it; see [`ActionDecoder::forward`] for `None`).
    pub fn decode_actions(&self, z: &Tensor, states: &Tensor, proprio: Option<&Tensor>) -> Result<Tensor> {
        let (b, k, s) = states.dims3()?;
        let zz = z.unsqueeze(1)?.broadcast_as((b, k, z.dim(1)?))?.reshape((b * k, ()))?;
        let steps: Vec<usize> = (0..b * k).map(|r| r % k).collect();
        let p = match proprio {
            Some(p) => Some(p.reshape((b * k, ()))?),
            None => None,
        };
        self.decoder.forward(&states.reshape((b * k, s))?, &zz, &steps, p.as_ref())?.reshape((b, k, ()))
    }

    /// Posterior means `[B, N, Z]` of every skill of a batch.
    pub fn embed(&self, batch: &SkillBatch) -> Result<Tensor> {
        let k = self.cfg.horizon;
        let n = batch.actions.dim(1)? / k;
        let mus = (0..n)
            .map(|i| {
                Ok(self
                    .encoder
                    .encode(&batch.actions.narrow(1, i * k, k)?, &batch.states.narrow(1, i * k, k)?)?
                    .0)
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::stack(&mus, 1)
    }

    /// The joint loss; `rng` draws the reparameterisation noise (`None`: use the posterior means).
    pub fn loss(&self, batch: &SkillBatch, mut rng: Option<&mut Pcg32>) -> Result<SkillLoss> {
        let k = self.cfg.horizon;
        let (b, nk, _) = batch.actions.dims3()?;
        let n = nk / k;
        if n * k != nk || batch.states.dim(1)? != nk + 1 {
            candle_core::bail!(
                "SkillModel::loss: {nk} actions and {} states for K = {k}",
                batch.states.dim(1)?
            );
        }
        let s_dim = batch.states.dim(2)?;
        let mut act = Vec::new();
        let mut kl = Vec::new();
        let mut dynamics = Vec::new();
        let mut s = batch.states.narrow(1, 0, 1)?.squeeze(1)?;
        for i in 0..n {
            let a = batch.actions.narrow(1, i * k, k)?;
            let st = batch.states.narrow(1, i * k, k)?;
            let (mu, logvar) = self.encoder.encode(&a, &st)?;
            let z = match rng.as_deref_mut() {
                Some(r) => (&mu + (logvar.affine(0.5, 0.0)?.exp()? * normal_like(&mu, r)?)?)?,
                None => mu.clone(),
            };
            let p = match &batch.proprio {
                Some(p) => Some(p.narrow(1, i * k, k)?),
                None => None,
            };
            act.push((self.decode_actions(&z, &st, p.as_ref())? - &a)?.sqr()?.sum_all()?);
            kl.push(kl_normal(&mu, &logvar)?);
            s = self.dynamics.forward(&s, &z)?;
            let target = batch.states.narrow(1, (i + 1) * k, 1)?.squeeze(1)?;
            // In standardised units when the model standardises (every dimension weighs alike).
            let err = match &self.dynamics.norm {
                Some(n) => (&s - target)?.broadcast_div(&n.std)?,
                None => (&s - target)?,
            };
            dynamics.push(err.sqr()?.sum_all()?);
        }
        let act = (Tensor::stack(&act, 0)?.sum_all()? / (b * n * k) as f64)?;
        let kl = (Tensor::stack(&kl, 0)?.sum_all()? / (b * n) as f64)?;
        let dynamics = (Tensor::stack(&dynamics, 0)?.sum_all()? / (b * n * s_dim) as f64)?;
        let total = ((&act + (&kl * self.cfg.kl_weight)?)? + &dynamics)?;
        Ok(SkillLoss { total, act, kl, dynamics })
    }
}

#[cfg(test)]
mod tests;
