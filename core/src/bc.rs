//! The behaviour-cloning baseline of the paper's Table 1 (feature `learn`): a goal-conditioned
//! point-cloud policy trained on the demonstrations by action regression.
//!
//! Input: the scene's object points, its hand surface points and the goal's points, each point as
//! 6 numbers — xyz centred as the scene encoder centres them (`p − 0.5`) and a one-hot of its label
//! (object, hand, goal; the paper's "xyz + colour label"). A PointNet-style encoder (a shared
//! per-point MLP with ReLU, then a channel-wise max over the points) feeds an MLP head whose tanh
//! output is the action in [−1, 1]. Loss: the action MSE ([`BcPolicy::loss`]).
//!
//! The policy sees no joint angles: the hand points are the hands' collider surfaces placed by
//! forward kinematics, so the base pose and finger configuration are in the input already, and the
//! learning-form trajectories ([`crate::perception::data::Trajectory`]) carry no hand state. A
//! separate module, not part of [`crate::skill`]: BC has no skills, latents or planner.
//!
//! The max over points routes each channel's gradient to one arg-max point ([`max_over_points`],
//! PyTorch's `max(dim)` semantics): candle's `max` backward gives it to every tied point, which
//! multiplies the gradient by the number of copies when a subsample repeats a point.

use alloc::vec::Vec;

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::perception::data::Trajectory;
use crate::rng::Pcg32;
use crate::skill::Mlp;

/// Point labels of the policy input (index of the one-hot).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum PointLabel {
    /// A particle of a deformable object (any object id).
    Object = 0,
    /// A point on a hand's collider surface (any hand).
    Hand = 1,
    /// A point of the goal shape.
    Goal = 2,
}

/// Number of point labels (the one-hot's width).
pub const LABELS: usize = 3;

/// Numbers per input point: centred xyz and the one-hot label.
pub const POINT_DIM: usize = 3 + LABELS;

/// Sizes of the BC policy and of its input clouds.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BcConfig {
    /// Action size: the task's (26 one hand, 52 two hands, 20 Flip).
    pub act_dim: usize,
    /// Object points per input (a seeded subsample of the particles).
    pub object_points: usize,
    /// Hand points per input (a seeded subsample of all hands' surface points).
    pub hand_points: usize,
    /// Goal points per input (a seeded subsample of the goal shape).
    pub goal_points: usize,
    /// Widths of the shared per-point MLP (ReLU after every layer; the last is the pooled feature).
    pub point_mlp: Vec<usize>,
    /// Hidden widths of the head (output: `act_dim`, then tanh).
    pub head: Vec<usize>,
}

impl BcConfig {
    /// PointNet's widths (Qi et al. 2017: per-point 64, 128, 1024; head 512, 256) and 1024 object,
    /// 256 hand and 1024 goal points; the paper states the architecture, not its sizes.
    pub fn paper(act_dim: usize) -> Self {
        Self {
            act_dim,
            object_points: 1024,
            hand_points: 256,
            goal_points: 1024,
            point_mlp: alloc::vec![64, 128, 1024],
            head: alloc::vec![512, 256],
        }
    }

    /// The default: per-point 64, 64, 128, head 128, 128; 256 object, 64 hand and 256 goal points —
    /// batches of 128 train at a fraction of a second per step on two CPU cores.
    pub fn small(act_dim: usize) -> Self {
        Self {
            act_dim,
            object_points: 256,
            hand_points: 64,
            goal_points: 256,
            point_mlp: alloc::vec![64, 64, 128],
            head: alloc::vec![128, 128],
        }
    }

    /// Points per input.
    pub fn points(&self) -> usize {
        self.object_points + self.hand_points + self.goal_points
    }
}

/// `n` distinct points of `cloud` in a seeded random order (all of them, then repeats, when the
/// cloud is smaller than `n`).
fn subsample(cloud: &[[f32; 3]], n: usize, rng: &mut Pcg32) -> Vec<[f32; 3]> {
    let mut idx: Vec<u32> = (0..cloud.len() as u32).collect();
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        // Partial Fisher–Yates: the first `take` entries become a uniform sample without repeats.
        let take = (n - out.len()).min(idx.len());
        for i in 0..take {
            let j = i + rng.below((idx.len() - i) as u32) as usize;
            idx.swap(i, j);
            out.push(cloud[idx[i] as usize]);
        }
    }
    out
}

/// One policy input: labelled points, objects first, then hands, then the goal.
#[derive(Clone, Debug, PartialEq)]
pub struct BcInput {
    /// Points in the unit simulation cube.
    pub points: Vec<[f32; 3]>,
    /// Label per point.
    pub labels: Vec<PointLabel>,
}

impl BcInput {
    /// Subsample `objects`, `hands` and `goal` to the configured counts with `rng` (without
    /// repeats where a cloud is large enough). Errors name the empty cloud.
    pub fn new(
        objects: &[[f32; 3]],
        hands: &[[f32; 3]],
        goal: &[[f32; 3]],
        cfg: &BcConfig,
        rng: &mut Pcg32,
    ) -> Result<Self> {
        let mut points = Vec::with_capacity(cfg.points());
        let mut labels = Vec::with_capacity(cfg.points());
        for (cloud, n, label, what) in [
            (objects, cfg.object_points, PointLabel::Object, "object"),
            (hands, cfg.hand_points, PointLabel::Hand, "hand"),
            (goal, cfg.goal_points, PointLabel::Goal, "goal"),
        ] {
            if n == 0 {
                continue;
            }
            if cloud.is_empty() {
                candle_core::bail!("BcInput::new: the {what} cloud is empty ({n} points requested)");
            }
            points.extend(subsample(cloud, n, rng));
            labels.extend(core::iter::repeat_n(label, n));
        }
        Ok(Self { points, labels })
    }

    /// The training input of step `step` of a demonstration: the objects and hands of the latest
    /// stored frame at or before the step (`hold` = [`Trajectory::frame_of_step`]) and the goal =
    /// the demonstration's final frame. The target is `t.actions[step]`.
    pub fn from_trajectory(
        t: &Trajectory,
        hold: &[usize],
        step: usize,
        cfg: &BcConfig,
        rng: &mut Pcg32,
    ) -> Result<Self> {
        let f = *hold.get(step).ok_or_else(|| {
            candle_core::Error::msg(alloc::format!("BcInput::from_trajectory: no frame for step {step}"))
        })?;
        let goal = t.particles.last().map_or(&[][..], Vec::as_slice);
        Self::new(&t.particles[f], &t.hand_points[f], goal, cfg, rng)
    }
}

/// Network input `[B, N, 6]` of equal-sized inputs: centred xyz and the one-hot label.
pub fn input_tensor(inputs: &[&BcInput], dev: &Device) -> Result<Tensor> {
    let b = inputs.len();
    let n = inputs.first().map_or(0, |i| i.points.len());
    if let Some(bad) = inputs.iter().position(|i| i.points.len() != n || i.labels.len() != n) {
        candle_core::bail!(
            "bc::input_tensor: input {bad} has {} points, input 0 has {n}",
            inputs[bad].points.len()
        );
    }
    let mut v = Vec::with_capacity(b * n * POINT_DIM);
    for inp in inputs {
        for (p, &l) in inp.points.iter().zip(&inp.labels) {
            let mut hot = [0f32; LABELS];
            hot[l as usize] = 1.0;
            v.extend_from_slice(&[p[0] - 0.5, p[1] - 0.5, p[2] - 0.5]);
            v.extend_from_slice(&hot);
        }
    }
    Tensor::from_vec(v, (b, n, POINT_DIM), dev)
}

/// Channel-wise maximum over the points: `[B, N, C]` → `[B, C]`. The gradient of each output goes to
/// one arg-max point (the first in candle's `argmax` order), as PyTorch's `max(dim)`.
pub fn max_over_points(feat: &Tensor) -> Result<Tensor> {
    let (b, n, c) = feat.dims3()?;
    let arg: Vec<Vec<u32>> = feat.argmax(1)?.to_vec2()?;
    let mut idx = Vec::with_capacity(b * c);
    for (bi, row) in arg.iter().enumerate() {
        for (ch, &k) in row.iter().enumerate() {
            idx.push(((bi * n + k as usize) * c + ch) as u32);
        }
    }
    let idx = Tensor::from_vec(idx, b * c, feat.device())?;
    feat.flatten_all()?.index_select(&idx, 0)?.reshape((b, c))
}

/// The goal-conditioned point-cloud policy.
#[derive(Clone, Debug)]
pub struct BcPolicy {
    cfg: BcConfig,
    point: Mlp,
    head: Mlp,
}

impl BcPolicy {
    /// Build under `vb` (`point.*`, `head.*`).
    pub fn new(cfg: BcConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.point_mlp.is_empty() || cfg.act_dim == 0 {
            candle_core::bail!("BcPolicy: point_mlp needs a layer and act_dim must be positive");
        }
        let mut p = alloc::vec![POINT_DIM];
        p.extend(&cfg.point_mlp);
        let mut h = alloc::vec![*p.last().expect("a layer")];
        h.extend(&cfg.head);
        h.push(cfg.act_dim);
        Ok(Self { point: Mlp::new(&p, vb.pp("point"))?, head: Mlp::new(&h, vb.pp("head"))?, cfg })
    }

    /// The configuration.
    pub fn config(&self) -> &BcConfig {
        &self.cfg
    }

    /// The pooled scene feature `[B, C]` of inputs `[B, N, 6]`.
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        let feat = crate::perception::activation::relu(&self.point.forward(x)?)?;
        max_over_points(&feat)
    }

    /// Actions `[B, act_dim]` in [−1, 1] of inputs `[B, N, 6]` ([`input_tensor`]).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.head.forward(&self.encode(x)?)?.tanh()
    }

    /// Mean squared action error over the batch and the action components; `target` `[B, act_dim]`.
    pub fn loss(&self, x: &Tensor, target: &Tensor) -> Result<Tensor> {
        (self.forward(x)? - target)?.sqr()?.mean_all()
    }

    /// The action of one input.
    pub fn act(&self, input: &BcInput, dev: &Device) -> Result<Vec<f32>> {
        let a = self.forward(&input_tensor(&[input], dev)?)?;
        a.squeeze(0)?.to_dtype(candle_core::DType::F32)?.to_vec1()
    }
}

#[cfg(test)]
mod tests;
