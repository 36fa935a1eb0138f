//! The implicit scene model of DexDeform (feature `learn`): a ConvONet triplane encoder of labelled
//! point clouds ([`SceneEncoder`]), a local occupancy decoder with three classes free / object / hand
//! ([`OccupancyDecoder`]) and a VAE that compresses triplanes into a 128-d latent ([`SceneVae`]).
//!
//! Every model has a configuration struct with two presets: `paper()` — the original's sizes
//! (docs/reference.md "Learning stack") — and `small()` (the `Default`), which trains on a 2-core CPU in
//! minutes. The custom operations (plane scatter/gather, bilinear sampling, pooling) are in [`ops`],
//! each with a gradient check.

pub mod activation;
pub mod checkpoint;
pub mod conv;
pub mod data;
pub mod decoder;
mod dense;
pub mod encoder;
pub mod ops;
#[cfg(target_arch = "x86_64")]
mod sgemm;
pub mod unet;
pub mod vae;

use alloc::vec::Vec;

use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;

pub use decoder::{OccupancyDecoder, OccupancyDecoderConfig, Queries};
pub use encoder::{PointBatch, SceneEncoder, SceneEncoderConfig};
pub use vae::{SceneVae, SceneVaeConfig};

use data::OccupancySample;

/// Sizes of the whole scene model; the three parts must agree on `c_dim` and the plane resolution.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PerceptionConfig {
    /// The triplane encoder.
    pub encoder: SceneEncoderConfig,
    /// The occupancy decoder.
    pub decoder: OccupancyDecoderConfig,
    /// The scene VAE.
    pub vae: SceneVaeConfig,
}

impl PerceptionConfig {
    /// The original's sizes: 128² planes, U-Net depth 5 / 32 filters, hidden 64 / 32, c_dim 64, VAE
    /// channels 64, 64, 128, 256, 512, 512, latent 128.
    pub fn paper() -> Self {
        Self {
            encoder: SceneEncoderConfig::paper(),
            decoder: OccupancyDecoderConfig::paper(),
            vae: SceneVaeConfig::paper(),
        }
    }

    /// The default: 32² planes, U-Net depth 3 / 16 filters, hidden 32 / 32, c_dim 16, VAE channels
    /// 32, 32, 64, 128, latent 128.
    pub fn small() -> Self {
        Self {
            encoder: SceneEncoderConfig::small(),
            decoder: OccupancyDecoderConfig::small(),
            vae: SceneVaeConfig::small(),
        }
    }

    /// Check that the parts fit together; the message names the mismatching field.
    pub fn validate(&self) -> core::result::Result<(), alloc::string::String> {
        let (e, d, v) = (&self.encoder, &self.decoder, &self.vae);
        if e.c_dim != d.c_dim || e.c_dim != v.c_dim {
            return Err(alloc::format!(
                "c_dim differs: encoder {}, decoder {}, vae {}",
                e.c_dim,
                d.c_dim,
                v.c_dim
            ));
        }
        if e.plane_reso != d.plane_reso || e.plane_reso != v.plane_reso {
            return Err(alloc::format!(
                "plane_reso differs: encoder {}, decoder {}, vae {}",
                e.plane_reso,
                d.plane_reso,
                v.plane_reso
            ));
        }
        if e.unet_depth == 0 || e.plane_reso % (1 << (e.unet_depth - 1)) != 0 {
            return Err(alloc::format!("plane_reso {} is not divisible by 2^(unet_depth − 1)", e.plane_reso));
        }
        if v.bottleneck() == 0 || v.bottleneck() << v.channels.len() != v.plane_reso {
            return Err(alloc::format!(
                "vae: plane_reso {} is not divisible by 2^{}",
                v.plane_reso,
                v.channels.len()
            ));
        }
        Ok(())
    }
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self::small()
    }
}

/// A batch of occupancy samples as network inputs.
#[derive(Clone, Debug)]
pub struct OccupancyBatch {
    /// Encoder input.
    pub points: PointBatch,
    /// Decoder queries.
    pub queries: Queries,
    /// Class per query, flattened over the batch.
    pub labels: Vec<u32>,
}

impl OccupancyBatch {
    /// Batch `samples` (equal sizes) for planes of resolution `reso`.
    pub fn new(samples: &[&OccupancySample], reso: usize, padding: f32, dev: &Device) -> Result<Self> {
        let points = PointBatch {
            points: samples.iter().map(|s| s.points.clone()).collect(),
            labels: samples.iter().map(|s| s.labels.clone()).collect(),
        };
        let q: Vec<Vec<[f32; 3]>> = samples.iter().map(|s| s.queries.clone()).collect();
        let queries = Queries::new(&q, reso, padding, dev)?;
        let labels = samples.iter().flat_map(|s| s.query_labels.iter().copied()).collect();
        Ok(Self { points, queries, labels })
    }
}

/// Encoder + occupancy decoder, trained together on the cross-entropy of labelled queries.
#[derive(Clone, Debug)]
pub struct ScenePerception {
    /// The triplane encoder.
    pub encoder: SceneEncoder,
    /// The occupancy decoder.
    pub decoder: OccupancyDecoder,
}

impl ScenePerception {
    /// Build under `vb` (`encoder.*`, `decoder.*`).
    pub fn new(cfg: &PerceptionConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        Ok(Self {
            encoder: SceneEncoder::new(cfg.encoder, vb.pp("encoder"))?,
            decoder: OccupancyDecoder::new(cfg.decoder, vb.pp("decoder"))?,
        })
    }

    /// Class logits `[B·Q, 3]` of a batch's queries.
    pub fn logits(&self, batch: &OccupancyBatch, dev: &Device) -> Result<Tensor> {
        let planes = self.encoder.forward(&batch.points, dev)?;
        self.decoder.forward(&planes, &batch.queries)?.flatten_to(1)
    }

    /// Mean cross-entropy and accuracy of a batch.
    pub fn loss(&self, batch: &OccupancyBatch, dev: &Device) -> Result<(Tensor, f32)> {
        let logits = self.logits(batch, dev)?;
        Ok((ops::cross_entropy(&logits, &batch.labels)?, ops::accuracy(&logits, &batch.labels)?))
    }
}

#[cfg(test)]
mod tests;
