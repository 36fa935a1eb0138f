//! The scene VAE over triplanes (`policy/perception/scene_vae/vae_btlneck.py`): a stack of stride-2
//! 3×3 convolutions shared by the three planes and summed, a Gaussian latent, and a mirrored stack of
//! stride-2 transposed convolutions that outputs all three planes at once.
//!
//! Departures from the original: the transposed convolutions are zero insertion + 3×3 convolution
//! ([`UpConv3x3`], the same function class, stored as direct-convolution kernels); no BatchNorm (the planner decodes one latent at a time and candle's
//! batch-norm statistics would be trained as parameters); LeakyReLU slope 0.01 as PyTorch's default.

use alloc::vec::Vec;

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::ops::Affine;

use super::ops::{ConvGemm, UpConv3x3};

use crate::rng::Pcg32;

/// Sizes of a [`SceneVae`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SceneVaeConfig {
    /// Plane channels (the encoder's `c_dim`). Paper: 64.
    pub c_dim: usize,
    /// Plane resolution R; must be divisible by `2^channels.len()`. Paper: 128.
    pub plane_reso: usize,
    /// Output channels of the stride-2 convolutions. Paper: 64, 64, 128, 256, 512, 512.
    pub channels: Vec<usize>,
    /// Latent size. Paper: 128.
    pub z_dim: usize,
    /// Weight of the KL term. Paper: 1e-4.
    pub kl_weight: f64,
}

impl SceneVaeConfig {
    /// The original's sizes (128² planes → 2² after six stride-2 convolutions).
    pub fn paper() -> Self {
        Self {
            c_dim: 64,
            plane_reso: 128,
            channels: alloc::vec![64, 64, 128, 256, 512, 512],
            z_dim: 128,
            kl_weight: 1e-4,
        }
    }

    /// The default for the small encoder: 32² planes, four stride-2 convolutions (32, 32, 64, 128) to
    /// 2², latent 128.
    pub fn small() -> Self {
        Self {
            c_dim: 16,
            plane_reso: 32,
            channels: alloc::vec![32, 32, 64, 128],
            z_dim: 128,
            kl_weight: 1e-4,
        }
    }

    /// Side of the bottleneck feature map.
    pub fn bottleneck(&self) -> usize {
        self.plane_reso >> self.channels.len()
    }
}

impl Default for SceneVaeConfig {
    fn default() -> Self {
        Self::small()
    }
}

/// What [`SceneVae::forward`] returns.
#[derive(Clone, Debug)]
pub struct VaeOutput {
    /// Decoded triplanes `[B, 3, C, R, R]`.
    pub planes: Tensor,
    /// Posterior mean `[B, z]`.
    pub mu: Tensor,
    /// Posterior log-variance `[B, z]`.
    pub logvar: Tensor,
}

/// The scene VAE.
#[derive(Clone, Debug)]
pub struct SceneVae {
    cfg: SceneVaeConfig,
    enc: Vec<ConvGemm>,
    fc_mu: Affine,
    fc_logvar: Affine,
    fc_dec: Affine,
    dec: Vec<UpConv3x3>,
    final_up: UpConv3x3,
    final_conv: ConvGemm,
}

/// LeakyReLU's negative slope (PyTorch's default), applied inside each convolution's operation.
const LEAKY_SLOPE: f64 = 0.01;

impl SceneVae {
    /// Build under `vb`.
    pub fn new(cfg: SceneVaeConfig, vb: VarBuilder) -> Result<Self> {
        let s = cfg.bottleneck();
        if s == 0 || cfg.channels.is_empty() || s << cfg.channels.len() != cfg.plane_reso {
            candle_core::bail!(
                "SceneVae: plane_reso {} is not divisible by 2^{}",
                cfg.plane_reso,
                cfg.channels.len()
            );
        }
        let mut enc = Vec::new();
        let mut ins = cfg.c_dim;
        for (i, &h) in cfg.channels.iter().enumerate() {
            enc.push(ConvGemm::new(ins, h, 3, 2, vb.pp(alloc::format!("enc{i}")))?);
            ins = h;
        }
        let last = *cfg.channels.last().expect("non-empty");
        let flat = last * s * s;
        let fc_mu = super::ops::affine(flat, cfg.z_dim, vb.pp("fc_mu"))?;
        let fc_logvar = super::ops::affine(flat, cfg.z_dim, vb.pp("fc_logvar"))?;
        let fc_dec = super::ops::affine(cfg.z_dim, flat, vb.pp("fc_dec"))?;
        let rev: Vec<usize> = cfg.channels.iter().rev().copied().collect();
        let mut dec = Vec::new();
        for i in 0..rev.len() - 1 {
            dec.push(UpConv3x3::new(rev[i], rev[i + 1], vb.pp(alloc::format!("dec{i}")))?);
        }
        let first = cfg.channels[0];
        let final_up = UpConv3x3::new(first, first, vb.pp("final_up"))?;
        let final_conv = ConvGemm::new(first, 3 * cfg.c_dim, 3, 1, vb.pp("final_conv"))?;
        Ok(Self { cfg, enc, fc_mu, fc_logvar, fc_dec, dec, final_up, final_conv })
    }

    /// The same VAE with detached weights (shared storage): a backward pass through it computes
    /// gradients for its inputs only (the planner optimises skills, not weights).
    pub fn detached(&self) -> Self {
        Self {
            cfg: self.cfg.clone(),
            enc: self.enc.iter().map(ConvGemm::detached).collect(),
            fc_mu: self.fc_mu.detached(),
            fc_logvar: self.fc_logvar.detached(),
            fc_dec: self.fc_dec.detached(),
            dec: self.dec.iter().map(UpConv3x3::detached).collect(),
            final_up: self.final_up.detached(),
            final_conv: self.final_conv.detached(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &SceneVaeConfig {
        &self.cfg
    }

    /// Posterior mean and log-variance `[B, z]` of triplanes `[B, 3, C, R, R]`.
    pub fn encode(&self, planes: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, _, c, r, _) = planes.dims5()?;
        let mut h = planes.reshape((b * 3, c, r, r))?;
        for conv in &self.enc {
            h = conv.forward_rectified(&h, LEAKY_SLOPE)?;
        }
        let (_, ch, s, _) = h.dims4()?;
        let h = h.reshape((b, 3, ch * s * s))?.sum(1)?;
        Ok((self.fc_mu.forward(&h)?, self.fc_logvar.forward(&h)?))
    }

    /// Triplanes `[B, 3, C, R, R]` of latents `[B, z]`.
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        let b = z.dim(0)?;
        let s = self.cfg.bottleneck();
        let last = *self.cfg.channels.last().expect("non-empty");
        let mut h = self.fc_dec.forward(z)?.reshape((b, last, s, s))?;
        for up in &self.dec {
            h = up.forward_rectified(&h, LEAKY_SLOPE)?;
        }
        h = self.final_conv.forward(&self.final_up.forward_rectified(&h, LEAKY_SLOPE)?)?;
        let (c, r) = (self.cfg.c_dim, self.cfg.plane_reso);
        h.reshape((b, 3, c, r, r))
    }

    /// Encode, sample `z = μ + σ·ε` with ε from `rng` (or `z = μ` when `rng` is `None`), decode.
    pub fn forward(&self, planes: &Tensor, rng: Option<&mut Pcg32>) -> Result<VaeOutput> {
        let (mu, logvar) = self.encode(planes)?;
        let z = match rng {
            Some(rng) => {
                let eps = normal_like(&mu, rng)?;
                (&mu + (logvar.affine(0.5, 0.0)?.exp()? * eps)?)?
            }
            None => mu.clone(),
        };
        Ok(VaeOutput { planes: self.decode(&z)?, mu, logvar })
    }

    /// The original's loss: `Σ (decoded − target)² / (B·3C) + kl_weight · KL / B`, with the KL
    /// divergence of the posterior from N(0, I) summed over the latent. Returns (total, mse, kl).
    pub fn loss(&self, out: &VaeOutput, target: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, _, c, _, _) = target.dims5()?;
        let mse = ((&out.planes - target)?.sqr()?.sum_all()? / (b * 3 * c) as f64)?;
        let kl = (kl_normal(&out.mu, &out.logvar)? / b as f64)?;
        let total = (&mse + (&kl * self.cfg.kl_weight)?)?;
        Ok((total, mse, kl))
    }
}

/// `−½ Σ (1 + logvar − μ² − exp(logvar))`: KL divergence of N(μ, σ²) from N(0, I), summed.
pub fn kl_normal(mu: &Tensor, logvar: &Tensor) -> Result<Tensor> {
    let t = ((logvar + 1.0)? - mu.sqr()?)?.sub(&logvar.exp()?)?;
    t.sum_all()?.affine(-0.5, 0.0)
}

/// Standard-normal noise shaped like `t`, drawn from `rng` (same seed → same bits everywhere).
pub fn normal_like(t: &Tensor, rng: &mut Pcg32) -> Result<Tensor> {
    let n = t.elem_count();
    let v: Vec<f32> = (0..n).map(|_| rng.normal_f32()).collect();
    Tensor::from_vec(v, t.shape(), t.device())?.to_dtype(t.dtype())
}
