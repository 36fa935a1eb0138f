//! Differentiable building blocks of the triplane scene model, made of candle primitives whose
//! backward passes are known to work on CPU in candle 0.11 (`index_add`, `index_select`, `matmul`,
//! `reshape`, `max`). Each has a central-difference gradient check in the tests below.
//!
//! Plane conventions (ConvONet `normalize_coordinate` / `coordinate2index`): a point `p` in the unit
//! simulation cube is centred (`p − 0.5`), divided by `1 + padding + 1e-5` and shifted by 0.5 into
//! [0, 1); plane `xz` uses coordinates (x, z), `xy` (x, y), `yz` (y, z). A plane tensor is
//! `[C, H, W]` with the plane's first coordinate along W and its second along H. Triplanes are stored
//! as one tensor `[B, 3, C, R, R]` in the order xz, xy, yz.

use alloc::vec::Vec;

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::activation::relu;

/// The three canonical planes in ConvONet's order, as pairs of coordinate axes (first → W, second → H).
pub const PLANE_AXES: [(usize, usize); 3] = [(0, 2), (0, 1), (1, 2)];

/// Map a simulation-space point coordinate (unit cube) to ConvONet's normalised plane coordinate in
/// [0, 1 − 1e-5]; `padding` is ConvONet's padding (0.1 in the released configs).
pub fn normalize_coordinate(x: f32, padding: f32) -> f32 {
    let u = (x - 0.5) / (1.0 + padding + 1e-5) + 0.5;
    u.clamp(0.0, 1.0 - 1e-5)
}

/// For every point of every batch element and every plane, the flat cell index
/// `(b·3 + k)·R² + row·R + col` of the plane cell it falls into (nearest-lower cell, as
/// `coordinate2index`). `points` is `[B][N]` xyz; returns `3·B·N` indices ordered (k, b, n).
pub fn plane_cells(points: &[Vec<[f32; 3]>], reso: usize, padding: f32) -> Vec<u32> {
    let b = points.len();
    let n = points.first().map_or(0, Vec::len);
    let mut out = Vec::with_capacity(3 * b * n);
    for (k, &(a0, a1)) in PLANE_AXES.iter().enumerate() {
        for (bi, pts) in points.iter().enumerate() {
            for p in pts {
                let col = ((normalize_coordinate(p[a0], padding) * reso as f32) as usize).min(reso - 1);
                let row = ((normalize_coordinate(p[a1], padding) * reso as f32) as usize).min(reso - 1);
                out.push(((bi * 3 + k) * reso * reso + row * reso + col) as u32);
            }
        }
    }
    out
}

/// Scatter-mean of per-point features onto the three planes.
///
/// `feat` is `[B, N, C]`; `cells` comes from [`plane_cells`] for the same points. Returns triplanes
/// `[B, 3, C, R, R]`; an empty cell is zero (ConvONet's `scatter_mean` into zeros).
pub fn scatter_mean_planes(feat: &Tensor, cells: &[u32], reso: usize) -> Result<Tensor> {
    let (b, n, c) = feat.dims3()?;
    if cells.len() != 3 * b * n {
        candle_core::bail!("scatter_mean_planes: {} cells for {} points", cells.len(), 3 * b * n);
    }
    let rows = b * 3 * reso * reso;
    let mut counts = alloc::vec![0f32; rows];
    for &i in cells {
        counts[i as usize] += 1.0;
    }
    let inv: Vec<f32> = counts.iter().map(|&k| if k > 0.0 { 1.0 / k } else { 0.0 }).collect();
    let dev = feat.device();
    let flat = feat.reshape((b * n, c))?;
    let src = Tensor::cat(&[&flat, &flat, &flat], 0)?;
    let idx = Tensor::from_slice(cells, cells.len(), dev)?;
    let sums = Tensor::zeros((rows, c), feat.dtype(), dev)?.index_add(&idx, &src, 0)?;
    let inv = Tensor::from_vec(inv, (rows, 1), dev)?.to_dtype(feat.dtype())?;
    sums.broadcast_mul(&inv)?.reshape((b, 3, reso, reso, c))?.permute((0, 1, 4, 2, 3))?.contiguous()
}

/// ConvONet's local pooling between ResNet blocks: for every point and plane, the channel-wise
/// maximum over all points in the same plane cell, gathered back to the point and summed over the
/// three planes. `feat` is `[B, N, C]`; returns `[B, N, C]`.
///
/// The arg-max is found on the host (it carries no gradient); the values are picked with one
/// `index_select`, whose backward (`index_add`) routes the gradient to the arg-max point exactly like
/// `torch_scatter.scatter_max` + `gather`.
pub fn local_max_pool(feat: &Tensor, cells: &[u32], reso: usize) -> Result<Tensor> {
    let (b, n, c) = feat.dims3()?;
    if cells.len() != 3 * b * n {
        candle_core::bail!("local_max_pool: {} cells for {} points", cells.len(), 3 * b * n);
    }
    let values: Vec<f32> = feat.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let rows = b * 3 * reso * reso;
    let mut best = alloc::vec![(f32::NEG_INFINITY, 0u32); rows * c];
    for k in 0..3 {
        for bi in 0..b {
            for ni in 0..n {
                let cell = cells[(k * b + bi) * n + ni] as usize;
                let point = (bi * n + ni) as u32;
                let src = &values[(bi * n + ni) * c..(bi * n + ni + 1) * c];
                let dst = &mut best[cell * c..(cell + 1) * c];
                for ch in 0..c {
                    if src[ch] > dst[ch].0 {
                        dst[ch] = (src[ch], point);
                    }
                }
            }
        }
    }
    let mut idx = Vec::with_capacity(3 * b * n * c);
    for k in 0..3 {
        for bi in 0..b {
            for ni in 0..n {
                let cell = cells[(k * b + bi) * n + ni] as usize;
                for ch in 0..c {
                    idx.push(best[cell * c + ch].1 * c as u32 + ch as u32);
                }
            }
        }
    }
    let idx = Tensor::from_vec(idx, 3 * b * n * c, feat.device())?;
    feat.flatten_all()?.index_select(&idx, 0)?.reshape((3, b, n, c))?.sum(0)
}

/// Bilinear sampling weights of query points on the three planes (`grid_sample` with
/// `align_corners = True`, `padding_mode = "border"`), summed over planes by the sampler.
#[derive(Clone, Debug)]
pub struct PlaneSamples {
    /// Flat row indices into the `[B·3·R·R, C]` view of the triplanes, 12 per point (3 planes × 4
    /// corners), ordered (b, n, plane, corner).
    pub rows: Vec<u32>,
    /// Bilinear weight of each row (the 4 corner weights of one plane sum to 1).
    pub weights: Vec<f32>,
    /// Batch size B.
    pub batch: usize,
    /// Points per batch element N.
    pub points: usize,
}

impl PlaneSamples {
    /// Corner rows and weights for `points` (`[B][N]` xyz in the unit cube) on `reso`² planes.
    pub fn new(points: &[Vec<[f32; 3]>], reso: usize, padding: f32) -> Self {
        let b = points.len();
        let n = points.first().map_or(0, Vec::len);
        let mut rows = Vec::with_capacity(12 * b * n);
        let mut weights = Vec::with_capacity(12 * b * n);
        let last = (reso - 1) as f32;
        for (bi, pts) in points.iter().enumerate() {
            for p in pts {
                for (k, &(a0, a1)) in PLANE_AXES.iter().enumerate() {
                    // align_corners = True: u = 0 is the centre of the first cell, u = 1 of the last.
                    let x = normalize_coordinate(p[a0], padding) * last;
                    let y = normalize_coordinate(p[a1], padding) * last;
                    let (x0, y0) = (x.floor(), y.floor());
                    let (fx, fy) = (x - x0, y - y0);
                    let (x0, y0) = (x0 as usize, y0 as usize);
                    let (x1, y1) = ((x0 + 1).min(reso - 1), (y0 + 1).min(reso - 1));
                    let base = (bi * 3 + k) * reso * reso;
                    for (r, c, w) in [
                        (y0, x0, (1.0 - fx) * (1.0 - fy)),
                        (y0, x1, fx * (1.0 - fy)),
                        (y1, x0, (1.0 - fx) * fy),
                        (y1, x1, fx * fy),
                    ] {
                        rows.push((base + r * reso + c) as u32);
                        weights.push(w);
                    }
                }
            }
        }
        Self { rows, weights, batch: b, points: n }
    }

    /// Sample triplanes `[B, 3, C, R, R]`: bilinear features of each plane, summed over the planes.
    /// Returns `[B, N, C]`. Differentiable in the planes (the points are data).
    pub fn sample(&self, planes: &Tensor) -> Result<Tensor> {
        let (b, three, c, r, r2) = planes.dims5()?;
        if b != self.batch || three != 3 || r != r2 {
            candle_core::bail!(
                "PlaneSamples::sample: planes {:?} do not match batch {}",
                planes.dims(),
                self.batch
            );
        }
        let dev = planes.device();
        let table = planes.permute((0, 1, 3, 4, 2))?.reshape((b * 3 * r * r, c))?;
        let idx = Tensor::from_slice(&self.rows, self.rows.len(), dev)?;
        let w = Tensor::from_slice(&self.weights, (self.weights.len(), 1), dev)?.to_dtype(planes.dtype())?;
        table.index_select(&idx, 0)?.broadcast_mul(&w)?.reshape((b * self.points, 12, c))?.sum(1)?.reshape((
            b,
            self.points,
            c,
        ))
    }
}

/// 2×2 max pooling with stride 2 as reshape + max (candle's `max_pool2d` backward is mis-scaled).
/// `x` is `[B, C, H, W]` with even H and W.
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    // Bring each 2×2 window to the last axis (a reduction over it is a fast contiguous scan).
    x.reshape((b, c, h / 2, 2, w / 2, 2))?
        .permute((0, 1, 2, 4, 3, 5))?
        .contiguous()?
        .reshape((b, c, h / 2, w / 2, 4))?
        .max(4)
}

/// 2×2 transposed convolution with stride 2 (U-Net up-convolution) as one matrix product:
/// `out[b, o, 2i+di, 2j+dj] = Σ_c x[b, c, i, j]·W[c, o·4 + di·2 + dj] + bias[o]`.
#[derive(Clone, Debug)]
pub struct UpConv2x2 {
    weight: Tensor,
    bias: Tensor,
    out_channels: usize,
}

impl UpConv2x2 {
    /// Weights `weight` `[C_in, C_out·4]` and `bias` `[C_out]` under `vb` (PyTorch's default init range).
    pub fn new(in_channels: usize, out_channels: usize, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / ((out_channels * 4) as f64).sqrt();
        let init = candle_nn::Init::Uniform { lo: -bound, up: bound };
        let weight = vb.get_with_hints((in_channels, out_channels * 4), "weight", init)?;
        let bias = vb.get_with_hints(out_channels, "bias", init)?;
        Ok(Self { weight, bias, out_channels })
    }
}

impl Module for UpConv2x2 {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let o = self.out_channels;
        let rows = x.permute((0, 2, 3, 1))?.reshape((b * h * w, c))?;
        // The bias as a rank-1 product (its gradient is then a GEMM, not a strided reduction).
        let bias4 = self.bias.reshape((o, 1))?.broadcast_as((o, 4))?.reshape((1, o * 4))?;
        let ones = Tensor::ones((b * h * w, 1), x.dtype(), x.device())?;
        (rows.matmul(&self.weight)? + ones.matmul(&bias4)?)?
            .reshape((b, h, w, o, 2, 2))?
            .permute((0, 3, 1, 4, 2, 5))?
            .reshape((b, o, 2 * h, 2 * w))
    }
}

/// A k×k convolution (k odd, "same" padding k/2, stride 1 or 2) with bias, computed by the im2col +
/// GEMM operation of [`super::conv`] and its own backward (candle's conv2d backward computes the
/// kernel gradient as a convolution with an image-sized kernel, orders of magnitude slower on CPU).
///
/// Parameters as `candle_nn::Conv2d` and PyTorch: `weight` `[O, C, k, k]`, `bias` `[O]`.
#[derive(Clone, Debug)]
pub struct ConvGemm {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
}

impl ConvGemm {
    /// A `c_in → c_out` convolution with kernel `k` and `stride` under `vb` (PyTorch's default init:
    /// Kaiming-uniform with a = √5, i.e. bound 1/√fan_in, for weight and bias).
    pub fn new(c_in: usize, c_out: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        if k.is_multiple_of(2) || !(stride == 1 || stride == 2) {
            candle_core::bail!("ConvGemm: kernel {k} must be odd and stride {stride} 1 or 2");
        }
        let bound = 1.0 / ((c_in * k * k) as f64).sqrt();
        let init = candle_nn::Init::Uniform { lo: -bound, up: bound };
        let weight = vb.get_with_hints((c_out, c_in, k, k), "weight", init)?;
        let bias = vb.get_with_hints(c_out, "bias", init)?;
        Ok(Self { weight, bias, stride })
    }
}

impl ConvGemm {
    /// The same layer with its weights detached from the autodiff graph (shared storage): a
    /// backward pass through it computes no weight gradients (the planner optimises only skills).
    pub fn detached(&self) -> Self {
        Self { weight: self.weight.detach(), bias: self.bias.detach(), stride: self.stride }
    }

    /// The convolution of `x` read through `dilate` (1: plain; 2: zeros inserted after every row and
    /// column, making this the stride-2 transposed convolution of [`UpConv3x3`]).
    fn conv(&self, x: &Tensor, dilate: usize) -> Result<Tensor> {
        super::conv::conv2d_bias(x, &self.weight, &self.bias, self.stride, dilate)
    }

    /// The convolution followed by the rectifier with negative `slope` (0: ReLU), as one operation.
    pub fn forward_rectified(&self, x: &Tensor, slope: f64) -> Result<Tensor> {
        super::conv::conv2d_bias_rectified(x, &self.weight, &self.bias, self.stride, 1, Some(slope))
    }
}

impl Module for ConvGemm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv(x, 1)
    }
}

/// A 3×3 transposed convolution with stride 2, padding 1 and output padding 1 (the VAE decoder's
/// upsampling, `[B, C, H, W]` → `[B, O, 2H, 2W]`), computed as zero insertion + [`ConvGemm`]: the
/// kernel is stored as the equivalent direct-convolution kernel `[O, C, 3, 3]` (PyTorch's
/// `ConvTranspose2d` kernel flipped and transposed), which spans the same functions.
#[derive(Clone, Debug)]
pub struct UpConv3x3 {
    conv: ConvGemm,
}

impl UpConv3x3 {
    /// Build under `vb`.
    pub fn new(c_in: usize, c_out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { conv: ConvGemm::new(c_in, c_out, 3, 1, vb)? })
    }
}

impl UpConv3x3 {
    /// The same layer with detached weights (see [`ConvGemm::detached`]).
    pub fn detached(&self) -> Self {
        Self { conv: self.conv.detached() }
    }

    /// The up-convolution followed by the rectifier with negative `slope` (0: ReLU), as one operation.
    pub fn forward_rectified(&self, x: &Tensor, slope: f64) -> Result<Tensor> {
        self.up(x, Some(slope))
    }

    fn up(&self, x: &Tensor, slope: Option<f64>) -> Result<Tensor> {
        // The stored direct kernel [O, C, 3, 3] is the transposed kernel [C, O, 3, 3] flipped; the
        // transposed form skips the ¾ of taps that would read inserted zeros.
        let wt = self.conv.weight.flip(&[2, 3])?.transpose(0, 1)?;
        super::conv::conv_transpose2d_bias_rectified(x, &wt, &self.conv.bias, slope)
    }
}

impl Module for UpConv3x3 {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.up(x, None)
    }
}

/// A linear layer `y = x·Wᵀ + b` over the last axis of an input of any rank, as candle_nn's `Linear`
/// (same `weight` `[O, I]` / `bias` `[O]` names and initialisation), computed on the 2D view as one
/// operation with its own backward (`dense::affine`: the convolution's GEMM, the bias added in place
/// and its gradient a row-order column sum; candle's backward of a broadcast add reduces over strided
/// leading axes, which dominated the MLP training steps).
#[derive(Clone, Debug)]
pub struct Affine {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Affine {
    /// From a weight `[O, I]` and an optional bias `[O]`.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    /// The same layer with detached weights (see [`ConvGemm::detached`]).
    pub fn detached(&self) -> Self {
        Self { weight: self.weight.detach(), bias: self.bias.as_ref().map(Tensor::detach) }
    }
}

/// An `inp → out` [`Affine`] layer with bias under `vb` (candle_nn's `linear` initialisation).
pub fn affine(inp: usize, out: usize, vb: VarBuilder) -> Result<Affine> {
    let l = candle_nn::linear(inp, out, vb)?;
    Ok(Affine { weight: l.weight().clone(), bias: l.bias().cloned() })
}

/// An `inp → out` [`Affine`] layer without bias under `vb`.
pub fn affine_no_bias(inp: usize, out: usize, vb: VarBuilder) -> Result<Affine> {
    let l = candle_nn::linear_no_bias(inp, out, vb)?;
    Ok(Affine { weight: l.weight().clone(), bias: None })
}

impl Module for Affine {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let i = *dims.last().unwrap_or(&0);
        let m = x.elem_count() / i.max(1);
        let o = self.weight.dim(0)?;
        let y = super::dense::affine(&x.reshape((m, i))?, &self.weight, self.bias.as_ref())?;
        let mut out = dims.to_vec();
        if let Some(l) = out.last_mut() {
            *l = o;
        }
        y.reshape(out)
    }
}

/// ConvONet's fully connected ResNet block: `x_s + fc_1(relu(fc_0(relu(x))))`, with a bias-free
/// linear shortcut when the sizes differ and `fc_1` initialised to zero.
#[derive(Clone, Debug)]
pub struct ResnetBlockFc {
    fc_0: Affine,
    fc_1: Affine,
    shortcut: Option<Affine>,
}

impl ResnetBlockFc {
    /// A block `size_in → size_out` with hidden size `min(size_in, size_out)`.
    pub fn new(size_in: usize, size_out: usize, vb: VarBuilder) -> Result<Self> {
        let size_h = size_in.min(size_out);
        let fc_0 = affine(size_in, size_h, vb.pp("fc_0"))?;
        let w1 = vb.pp("fc_1").get_with_hints((size_out, size_h), "weight", candle_nn::Init::Const(0.0))?;
        let b1 = vb.pp("fc_1").get_with_hints(size_out, "bias", candle_nn::init::ZERO)?;
        let fc_1 = Affine::new(w1, Some(b1));
        let shortcut = if size_in == size_out {
            None
        } else {
            Some(affine_no_bias(size_in, size_out, vb.pp("shortcut"))?)
        };
        Ok(Self { fc_0, fc_1, shortcut })
    }

    /// The same block with detached weights (see [`ConvGemm::detached`]).
    pub fn detached(&self) -> Self {
        Self {
            fc_0: self.fc_0.detached(),
            fc_1: self.fc_1.detached(),
            shortcut: self.shortcut.as_ref().map(Affine::detached),
        }
    }
}

impl Module for ResnetBlockFc {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let net = self.fc_0.forward(&relu(x)?)?;
        let dx = self.fc_1.forward(&relu(&net)?)?;
        match &self.shortcut {
            Some(s) => s.forward(x)? + dx,
            None => x + dx,
        }
    }
}

/// Mean cross-entropy of `logits` `[M, K]` against integer classes `labels` (length M).
pub fn cross_entropy(logits: &Tensor, labels: &[u32]) -> Result<Tensor> {
    let t = Tensor::from_slice(labels, labels.len(), logits.device())?;
    candle_nn::loss::cross_entropy(logits, &t)
}

/// Fraction of rows of `logits` `[M, K]` whose arg-max equals the label.
pub fn accuracy(logits: &Tensor, labels: &[u32]) -> Result<f32> {
    let pred: Vec<u32> = logits.argmax(D::Minus1)?.to_vec1()?;
    let hits = pred.iter().zip(labels).filter(|(a, b)| a == b).count();
    Ok(hits as f32 / labels.len().max(1) as f32)
}

/// A tensor on `dev` from rows of 3-vectors, `[B, N, 3]`.
pub fn points_tensor(points: &[Vec<[f32; 3]>], dev: &Device) -> Result<Tensor> {
    let b = points.len();
    let n = points.first().map_or(0, Vec::len);
    let flat: Vec<f32> = points.iter().flat_map(|p| p.iter().flat_map(|q| q.iter().copied())).collect();
    Tensor::from_vec(flat, (b, n, 3), dev)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::perception::checkpoint;
    use crate::rng::Pcg32;
    use candle_core::Var;

    /// Central-difference check of the gradient of the scalar `f(x)` with respect to every entry of
    /// `x` (f64). Returns the largest relative error max|g − g_fd| / max(1, |g_fd|).
    pub(crate) fn grad_check(x: &Tensor, f: &dyn Fn(&Tensor) -> Result<Tensor>) -> Result<f64> {
        let var = Var::from_tensor(x)?;
        let y = f(var.as_tensor())?;
        let grads = y.backward()?;
        let g: Vec<f64> = grads.get(var.as_tensor()).expect("gradient").flatten_all()?.to_vec1()?;
        let base: Vec<f64> = x.flatten_all()?.to_vec1()?;
        let eps = 1e-6;
        let mut worst = 0.0f64;
        for i in 0..base.len() {
            let mut plus = base.clone();
            plus[i] += eps;
            let mut minus = base.clone();
            minus[i] -= eps;
            let fp: f64 = f(&Tensor::from_vec(plus, x.shape(), x.device())?)?.to_scalar()?;
            let fm: f64 = f(&Tensor::from_vec(minus, x.shape(), x.device())?)?.to_scalar()?;
            let fd = (fp - fm) / (2.0 * eps);
            worst = worst.max((g[i] - fd).abs() / fd.abs().max(1.0));
        }
        Ok(worst)
    }

    /// A tensor of unit normals in f64.
    pub(crate) fn random(shape: &[usize], rng: &mut Pcg32) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| f64::from(rng.normal_f32())).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn random_points(b: usize, n: usize, rng: &mut Pcg32) -> Vec<Vec<[f32; 3]>> {
        (0..b)
            .map(|_| (0..n).map(|_| [rng.uniform_f32(), rng.uniform_f32(), rng.uniform_f32()]).collect())
            .collect()
    }

    /// A fixed random weighting so that every output entry contributes to the checked scalar.
    fn weighted_sum(y: &Tensor, w: &Tensor) -> Result<Tensor> {
        (y * w)?.sum_all()
    }

    #[test]
    fn bilinear_plane_sampling_gradient_matches_central_differences() {
        let mut rng = Pcg32::new(1, 0);
        let (b, c, r, n) = (2, 3, 4, 5);
        let planes = random(&[b, 3, c, r, r], &mut rng);
        let pts = random_points(b, n, &mut rng);
        let s = PlaneSamples::new(&pts, r, 0.1);
        let w = random(&[b, n, c], &mut rng);
        let err = grad_check(&planes, &|p| weighted_sum(&s.sample(p)?, &w)).unwrap();
        assert!(err < 1e-6, "bilinear sampling gradient error {err}");
    }

    #[test]
    fn bilinear_sampling_reproduces_a_linear_field_exactly() {
        // A plane whose value is linear in the column index is sampled exactly by bilinear weights.
        let r = 8;
        let mut v = alloc::vec![0f32; 3 * r * r];
        for k in 0..3 {
            for row in 0..r {
                for col in 0..r {
                    v[(k * r + row) * r + col] = col as f32 + 10.0 * row as f32;
                }
            }
        }
        let planes = Tensor::from_vec(v, (1, 3, 1, r, r), &Device::Cpu).unwrap();
        let p = [0.3f32, 0.55, 0.71];
        let s = PlaneSamples::new(&[alloc::vec![p]], r, 0.1);
        let got: Vec<f32> = s.sample(&planes).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let u = |x: f32| normalize_coordinate(x, 0.1) * (r - 1) as f32;
        let want: f32 = PLANE_AXES.iter().map(|&(a, bb)| u(p[a]) + 10.0 * u(p[bb])).sum();
        assert!((got[0] - want).abs() < 1e-4, "{} vs {}", got[0], want);
    }

    #[test]
    fn scatter_mean_gradient_matches_central_differences_and_means_are_right() {
        let mut rng = Pcg32::new(2, 0);
        let (b, n, c, r) = (2, 7, 3, 2);
        let feat = random(&[b, n, c], &mut rng);
        let pts = random_points(b, n, &mut rng);
        let cells = plane_cells(&pts, r, 0.1);
        let w = random(&[b, 3, c, r, r], &mut rng);
        let err = grad_check(&feat, &|f| weighted_sum(&scatter_mean_planes(f, &cells, r)?, &w)).unwrap();
        assert!(err < 1e-6, "scatter-mean gradient error {err}");
        // The mean of a cell equals the average of the features of its points.
        let planes = scatter_mean_planes(&feat, &cells, r).unwrap();
        let fv: Vec<f64> = feat.flatten_all().unwrap().to_vec1().unwrap();
        let pv: Vec<f64> = planes.flatten_all().unwrap().to_vec1().unwrap();
        let cell0 = cells[0] as usize; // plane 0, batch 0, point 0
        let (row, col) = ((cell0 % (r * r)) / r, cell0 % r);
        let members: Vec<usize> = (0..n).filter(|&i| cells[i] as usize == cell0).collect();
        let mean: f64 = members.iter().map(|&i| fv[i * c]).sum::<f64>() / members.len() as f64;
        let got = pv[(row * r) + col]; // b 0, plane 0, channel 0
        assert!((got - mean).abs() < 1e-12, "{got} vs {mean}");
    }

    #[test]
    fn local_max_pool_gradient_matches_central_differences() {
        let mut rng = Pcg32::new(3, 0);
        let (b, n, c, r) = (2, 9, 3, 2);
        let feat = random(&[b, n, c], &mut rng);
        let pts = random_points(b, n, &mut rng);
        let cells = plane_cells(&pts, r, 0.1);
        let w = random(&[b, n, c], &mut rng);
        let err = grad_check(&feat, &|f| weighted_sum(&local_max_pool(f, &cells, r)?, &w)).unwrap();
        assert!(err < 1e-6, "local max pool gradient error {err}");
    }

    #[test]
    fn max_pool_and_up_convolution_gradients_match_central_differences() {
        let mut rng = Pcg32::new(4, 0);
        let x = random(&[2, 3, 4, 4], &mut rng);
        let w = random(&[2, 3, 2, 2], &mut rng);
        let err = grad_check(&x, &|t| weighted_sum(&max_pool2x2(t)?, &w)).unwrap();
        assert!(err < 1e-6, "max pool gradient error {err}");
        let vm = candle_nn::VarMap::new();
        let vb = checkpoint::seeded_var_builder(&vm, 0, DType::F64, &Device::Cpu);
        let up = UpConv2x2::new(3, 2, vb.pp("up2")).unwrap();
        let w2 = random(&[2, 2, 8, 8], &mut rng);
        let err = grad_check(&x, &|t| weighted_sum(&up.forward(t)?, &w2)).unwrap();
        assert!(err < 1e-6, "up-convolution gradient error {err}");
        let up3 = UpConv3x3::new(3, 2, vb.pp("up3")).unwrap();
        let err = grad_check(&x, &|t| weighted_sum(&up3.forward(t)?, &w2)).unwrap();
        assert!(err < 1e-6, "3×3 up-convolution gradient error {err}");
    }

    #[test]
    fn gemm_convolution_equals_candles_convolution_and_its_gradient_is_right() {
        let mut rng = Pcg32::new(6, 0);
        let vm = candle_nn::VarMap::new();
        let vb = checkpoint::seeded_var_builder(&vm, 0, DType::F64, &Device::Cpu);
        let x = random(&[2, 3, 6, 6], &mut rng);
        for (k, stride) in [(3, 1), (3, 2), (1, 1)] {
            let conv = ConvGemm::new(3, 4, k, stride, vb.pp(alloc::format!("c{k}{stride}"))).unwrap();
            let want = x
                .conv2d(&conv.weight, k / 2, stride, 1, 1)
                .unwrap()
                .broadcast_add(&conv.bias.reshape((1, 4, 1, 1)).unwrap())
                .unwrap();
            let got = conv.forward(&x).unwrap();
            let diff: f64 = (got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
            assert!(diff < 1e-12, "k {k} stride {stride}: {diff}");
            let w = random(want.dims(), &mut rng);
            let err = grad_check(&x, &|t| weighted_sum(&conv.forward(t)?, &w)).unwrap();
            assert!(err < 1e-6, "k {k} stride {stride}: gradient error {err}");
        }
    }

    #[test]
    fn affine_equals_candles_linear_and_its_bias_gradient_is_right() {
        let mut rng = Pcg32::new(8, 0);
        let (w, b) = (random(&[5, 4], &mut rng), random(&[5], &mut rng));
        let x = random(&[2, 3, 4], &mut rng);
        let ours = Affine::new(w.clone(), Some(b.clone()));
        let theirs = candle_nn::Linear::new(w.clone(), Some(b.clone()));
        let diff: f64 = (ours.forward(&x).unwrap() - theirs.forward(&x).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(diff < 1e-12, "{diff}");
        let m = random(&[2, 3, 5], &mut rng);
        let eb = grad_check(&b, &|t| weighted_sum(&Affine::new(w.clone(), Some(t.clone())).forward(&x)?, &m))
            .unwrap();
        let ex = grad_check(&x, &|t| weighted_sum(&ours.forward(t)?, &m)).unwrap();
        assert!(eb < 1e-6 && ex < 1e-6, "gradient errors: bias {eb}, input {ex}");
    }
}
