//! The 2D U-Net that ConvONet runs on each feature plane (jaxony/unet-pytorch as used by
//! `policy/perception/encoder/unet.py`): `depth` levels of two 3×3 convolutions + ReLU with 2×2 max
//! pooling between them, 2×2 transposed up-convolutions, concatenated skips and a final 1×1
//! convolution back to the input channel count.

use alloc::vec::Vec;

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::ops::{max_pool2x2, ConvGemm, UpConv2x2};

/// Sizes of a [`UNet`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct UNetConfig {
    /// Input and output channels (the encoder's `c_dim`).
    pub channels: usize,
    /// Number of levels (max-pools + 1). Paper: 5.
    pub depth: usize,
    /// Filters of the first level; level i has `start_filters · 2^i`. Paper: 32.
    pub start_filters: usize,
}

fn conv3x3(i: usize, o: usize, vb: VarBuilder) -> Result<ConvGemm> {
    ConvGemm::new(i, o, 3, 1, vb)
}

/// U-Net with shared weights for all three planes (the planes are stacked along the batch axis).
#[derive(Clone, Debug)]
pub struct UNet {
    down: Vec<(ConvGemm, ConvGemm)>,
    up: Vec<(UpConv2x2, ConvGemm, ConvGemm)>,
    last: ConvGemm,
}

impl UNet {
    /// Build under `vb`.
    pub fn new(cfg: UNetConfig, vb: VarBuilder) -> Result<Self> {
        let mut down = Vec::new();
        let mut outs = cfg.channels;
        for i in 0..cfg.depth {
            let ins = outs;
            outs = cfg.start_filters << i;
            let v = vb.pp(alloc::format!("down{i}"));
            down.push((conv3x3(ins, outs, v.pp("conv1"))?, conv3x3(outs, outs, v.pp("conv2"))?));
        }
        let mut up = Vec::new();
        for i in 0..cfg.depth.saturating_sub(1) {
            let ins = outs;
            outs = ins / 2;
            let v = vb.pp(alloc::format!("up{i}"));
            up.push((
                UpConv2x2::new(ins, outs, v.pp("upconv"))?,
                conv3x3(2 * outs, outs, v.pp("conv1"))?,
                conv3x3(outs, outs, v.pp("conv2"))?,
            ));
        }
        let last = ConvGemm::new(outs, cfg.channels, 1, 1, vb.pp("final"))?;
        Ok(Self { down, up, last })
    }
}

impl Module for UNet {
    /// `[B, C, R, R]` → `[B, C, R, R]`; R must be divisible by `2^(depth−1)`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut skips = Vec::with_capacity(self.down.len());
        let mut x = x.clone();
        for (i, (c1, c2)) in self.down.iter().enumerate() {
            x = c2.forward_rectified(&c1.forward_rectified(&x, 0.0)?, 0.0)?;
            if i + 1 < self.down.len() {
                skips.push(x.clone());
                x = max_pool2x2(&x)?;
            }
        }
        for (up, c1, c2) in &self.up {
            let skip = skips.pop().expect("one skip per up level");
            let u = up.forward(&x)?;
            x = c2.forward_rectified(&c1.forward_rectified(&Tensor::cat(&[&u, &skip], 1)?, 0.0)?, 0.0)?;
        }
        self.last.forward(&x)
    }
}
