//! ConvONet's local occupancy decoder (`LocalDecoder`): bilinear features of the three planes at each
//! query point, summed, added into a ResNet MLP at every block, and read out as three class logits
//! (free, object, hand).

use alloc::vec::Vec;

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::ops::Affine;

use super::ops::{points_tensor, PlaneSamples, ResnetBlockFc};

/// Occupancy classes of a query point.
pub const CLASSES: usize = 3;
/// Class of free space.
pub const FREE: u32 = 0;
/// Class of points inside an object.
pub const OBJECT: u32 = 1;
/// Class of points inside a hand.
pub const HAND: u32 = 2;

/// Sizes of an [`OccupancyDecoder`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OccupancyDecoderConfig {
    /// Plane channels (the encoder's `c_dim`). Paper: 64.
    pub c_dim: usize,
    /// Hidden width. Paper: 32.
    pub hidden: usize,
    /// ResNet-FC blocks. Paper: 5.
    pub blocks: usize,
    /// Plane resolution R (must equal the encoder's).
    pub plane_reso: usize,
    /// ConvONet's padding (0.1).
    pub padding: f32,
}

impl OccupancyDecoderConfig {
    /// The original's sizes.
    pub fn paper() -> Self {
        Self { c_dim: 64, hidden: 32, blocks: 5, plane_reso: 128, padding: 0.1 }
    }

    /// The default, matching [`super::SceneEncoderConfig::small`]: c_dim 16, hidden 32, 5 blocks, 32².
    pub fn small() -> Self {
        Self { c_dim: 16, hidden: 32, blocks: 5, plane_reso: 32, padding: 0.1 }
    }
}

impl Default for OccupancyDecoderConfig {
    fn default() -> Self {
        Self::small()
    }
}

/// Query points prepared for decoding: bilinear sampling tables and the centred coordinates.
#[derive(Clone, Debug)]
pub struct Queries {
    /// Plane sampling rows and weights.
    pub samples: PlaneSamples,
    /// Centred coordinates `[B, N, 3]` (`p − 0.5`).
    pub coords: Tensor,
}

impl Queries {
    /// Prepare `points` (`[B][N]`, unit cube) for planes of resolution `reso`.
    pub fn new(points: &[Vec<[f32; 3]>], reso: usize, padding: f32, dev: &Device) -> Result<Self> {
        let samples = PlaneSamples::new(points, reso, padding);
        let coords = (points_tensor(points, dev)? - 0.5)?;
        Ok(Self { samples, coords })
    }
}

/// The occupancy decoder.
#[derive(Clone, Debug)]
pub struct OccupancyDecoder {
    cfg: OccupancyDecoderConfig,
    fc_p: Affine,
    fc_c: Vec<Affine>,
    blocks: Vec<ResnetBlockFc>,
    fc_out: Affine,
}

impl OccupancyDecoder {
    /// Build under `vb`.
    pub fn new(cfg: OccupancyDecoderConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden;
        let fc_p = super::ops::affine(3, h, vb.pp("fc_p"))?;
        let fc_c = (0..cfg.blocks)
            .map(|i| super::ops::affine(cfg.c_dim, h, vb.pp(alloc::format!("fc_c{i}"))))
            .collect::<Result<_>>()?;
        let blocks = (0..cfg.blocks)
            .map(|i| ResnetBlockFc::new(h, h, vb.pp(alloc::format!("block{i}"))))
            .collect::<Result<_>>()?;
        let fc_out = super::ops::affine(h, CLASSES, vb.pp("fc_out"))?;
        Ok(Self { cfg, fc_p, fc_c, blocks, fc_out })
    }

    /// The same decoder with detached weights (shared storage): a backward pass through it computes
    /// gradients for its inputs only (the planner optimises skills, not weights).
    pub fn detached(&self) -> Self {
        Self {
            cfg: self.cfg,
            fc_p: self.fc_p.detached(),
            fc_c: self.fc_c.iter().map(Affine::detached).collect(),
            blocks: self.blocks.iter().map(ResnetBlockFc::detached).collect(),
            fc_out: self.fc_out.detached(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &OccupancyDecoderConfig {
        &self.cfg
    }

    /// Class logits `[B, N, 3]` of the queries under triplanes `[B, 3, C, R, R]`.
    pub fn forward(&self, planes: &Tensor, q: &Queries) -> Result<Tensor> {
        let c = q.samples.sample(planes)?;
        let mut net = self.fc_p.forward(&q.coords)?;
        for (fc_c, block) in self.fc_c.iter().zip(&self.blocks) {
            net = (net + fc_c.forward(&c)?)?;
            net = block.forward(&net)?;
        }
        self.fc_out.forward(&super::activation::relu(&net)?)
    }
}
