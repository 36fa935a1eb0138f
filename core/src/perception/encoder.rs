//! ConvONet's triplane scene encoder (`LocalPoolPointnet` with `plane_type = [xz, xy, yz]`): a shallow
//! PointNet whose ResNet-FC blocks exchange information through scatter-max pooling over plane cells,
//! then a scatter-mean of the per-point codes onto the three planes and a shared 2D U-Net per plane.

use alloc::vec::Vec;

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::ops::Affine;

use super::ops::{local_max_pool, plane_cells, scatter_mean_planes, ResnetBlockFc};
use super::unet::{UNet, UNetConfig};

/// Sizes of a [`SceneEncoder`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SceneEncoderConfig {
    /// Hidden width of the PointNet (`hidden_dim`). Paper: 64.
    pub hidden: usize,
    /// Channels of each plane (`c_dim`). Paper: 64.
    pub c_dim: usize,
    /// ResNet-FC blocks (local pooling between consecutive ones). Paper: 5.
    pub blocks: usize,
    /// Plane resolution R (R² cells per plane). Paper: 128.
    pub plane_reso: usize,
    /// U-Net levels. Paper: 5.
    pub unet_depth: usize,
    /// U-Net filters of the first level. Paper: 32.
    pub unet_filters: usize,
    /// ConvONet's padding of the unit cube (the released configs: 0.1).
    pub padding: f32,
}

impl SceneEncoderConfig {
    /// The original's sizes (docs/reference.md "Learning stack").
    pub fn paper() -> Self {
        Self {
            hidden: 64,
            c_dim: 64,
            blocks: 5,
            plane_reso: 128,
            unet_depth: 5,
            unet_filters: 32,
            padding: 0.1,
        }
    }

    /// The default: 32² planes, U-Net depth 3 with 16 filters, hidden 32, c_dim 16, 5 blocks — small
    /// enough that a few thousand iterations run in minutes on two CPU cores.
    pub fn small() -> Self {
        Self {
            hidden: 32,
            c_dim: 16,
            blocks: 5,
            plane_reso: 32,
            unet_depth: 3,
            unet_filters: 16,
            padding: 0.1,
        }
    }
}

impl Default for SceneEncoderConfig {
    fn default() -> Self {
        Self::small()
    }
}

/// A batch of labelled scene point clouds (all elements have the same number of points).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointBatch {
    /// Points in the unit simulation cube, `[B][N]`.
    pub points: Vec<Vec<[f32; 3]>>,
    /// Per point: 0 object, 1 hand (the released code's 4th input channel), `[B][N]`.
    pub labels: Vec<Vec<u8>>,
}

impl PointBatch {
    /// Network input `[B, N, 4]`: centred xyz (`p − 0.5`, ConvONet's [−0.5, 0.5] cube) and the label.
    pub fn input(&self, dev: &Device) -> Result<Tensor> {
        let b = self.points.len();
        let n = self.points.first().map_or(0, Vec::len);
        let mut v = Vec::with_capacity(b * n * 4);
        for (pts, lbs) in self.points.iter().zip(&self.labels) {
            for (p, &l) in pts.iter().zip(lbs) {
                v.extend_from_slice(&[p[0] - 0.5, p[1] - 0.5, p[2] - 0.5, f32::from(l)]);
            }
        }
        Tensor::from_vec(v, (b, n, 4), dev)
    }
}

/// The triplane scene encoder.
#[derive(Clone, Debug)]
pub struct SceneEncoder {
    cfg: SceneEncoderConfig,
    fc_pos: Affine,
    blocks: Vec<ResnetBlockFc>,
    fc_c: Affine,
    unet: UNet,
}

impl SceneEncoder {
    /// Build under `vb`.
    pub fn new(cfg: SceneEncoderConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden;
        let fc_pos = super::ops::affine(4, 2 * h, vb.pp("fc_pos"))?;
        let blocks = (0..cfg.blocks)
            .map(|i| ResnetBlockFc::new(2 * h, h, vb.pp(alloc::format!("block{i}"))))
            .collect::<Result<_>>()?;
        let fc_c = super::ops::affine(h, cfg.c_dim, vb.pp("fc_c"))?;
        let unet = UNet::new(
            UNetConfig { channels: cfg.c_dim, depth: cfg.unet_depth, start_filters: cfg.unet_filters },
            vb.pp("unet"),
        )?;
        Ok(Self { cfg, fc_pos, blocks, fc_c, unet })
    }

    /// The configuration.
    pub fn config(&self) -> &SceneEncoderConfig {
        &self.cfg
    }

    /// Encode a batch into triplanes `[B, 3, c_dim, R, R]`.
    pub fn forward(&self, batch: &PointBatch, dev: &Device) -> Result<Tensor> {
        let r = self.cfg.plane_reso;
        let cells = plane_cells(&batch.points, r, self.cfg.padding);
        let mut net = self.fc_pos.forward(&batch.input(dev)?)?;
        for (i, block) in self.blocks.iter().enumerate() {
            if i > 0 {
                let pooled = local_max_pool(&net, &cells, r)?;
                net = Tensor::cat(&[&net, &pooled], 2)?;
            }
            net = block.forward(&net)?;
        }
        let c = self.fc_c.forward(&net)?;
        let planes = scatter_mean_planes(&c, &cells, r)?;
        let (b, _, ch, _, _) = planes.dims5()?;
        self.unet.forward(&planes.reshape((b * 3, ch, r, r))?)?.reshape((b, 3, ch, r, r))
    }
}
