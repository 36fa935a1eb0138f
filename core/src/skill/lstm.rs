//! One LSTM layer over a whole sequence as a candle custom operation with its own backward
//! (back-propagation through time), replacing `candle_nn::rnn::LSTM`'s ~15 small tensor operations
//! per time step (each with its own backward node) that dominated the LSTM encoder's training step.
//!
//! Same parameters, names, initialisation and gate order (i, f, g, o) as `candle_nn::rnn::lstm`
//! with `LSTMConfig::default()`, and zero initial states. The input projection of all time steps
//! is one GEMM done by candle (`[B·T, I]·W_ihᵀ + b_ih + b_hh`); the operation runs the recurrence:
//! per step one GEMM `h·W_hhᵀ` (`gemm` crate, one thread) and the gates with libm's `exp`/`tanh`,
//! so that results are the same bits on any thread count and in wasm. The forward keeps the
//! activated gates, the cell states and their tanh; the backward reuses them (no recurrence, no
//! transcendental function again) and accumulates `dW_hh` in one GEMM per batch element.

use alloc::sync::Arc;
use alloc::vec::Vec;
use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp2, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;

use crate::perception::conv::{gemm, Element};
use crate::perception::ops::Affine;

/// Scalar functions the recurrence needs, through libm.
trait Gate:
    Element + candle_core::WithDType + core::ops::Mul<Output = Self> + core::ops::Sub<Output = Self>
{
    fn sigmoid(self) -> Self;
    fn tanh(self) -> Self;
}
impl Gate for f32 {
    fn sigmoid(self) -> Self {
        1.0 / (1.0 + libm::expf(-self))
    }
    fn tanh(self) -> Self {
        libm::tanhf(self)
    }
}
impl Gate for f64 {
    fn sigmoid(self) -> Self {
        1.0 / (1.0 + libm::exp(-self))
    }
    fn tanh(self) -> Self {
        libm::tanh(self)
    }
}

/// Sizes of one sequence.
#[derive(Clone, Copy, Debug)]
struct Dims {
    b: usize,
    t: usize,
    h: usize,
}

/// What the forward keeps for the backward, per (b, t) row: the activated gates `[B, T, 4H]`
/// (i, f, g, o), the cell states `[B, T, H]` and their tanh `[B, T, H]`.
#[derive(Debug)]
struct Kept<T> {
    gates: Vec<T>,
    cs: Vec<T>,
    tcs: Vec<T>,
}

/// The forward recurrence from input projections `xp` `[B, T, 4H]` and `whh` `[4H, H]`. Returns
/// the hidden states `[B, T, H]` and what the backward needs.
fn recurrence<T: Gate>(d: Dims, xp: &[T], whh: &[T]) -> (Vec<T>, Kept<T>) {
    let Dims { b, t, h } = d;
    let g4 = 4 * h;
    let mut hs = alloc::vec![T::default(); b * t * h];
    let mut gates_all = alloc::vec![T::default(); b * t * g4];
    let mut cs = alloc::vec![T::default(); b * t * h];
    let mut tcs = alloc::vec![T::default(); b * t * h];
    let mut c = alloc::vec![T::default(); b * h];
    let mut gates = alloc::vec![T::default(); b * g4];
    for step in 0..t {
        for bi in 0..b {
            gates[bi * g4..(bi + 1) * g4]
                .copy_from_slice(&xp[(bi * t + step) * g4..(bi * t + step + 1) * g4]);
        }
        if step > 0 {
            // gates += h_{t−1}·W_hhᵀ: h rows at stride T·H in `hs`, W_hhᵀ element (k, j) at whh[j·H + k].
            gemm(b, g4, h, &mut gates, true, &hs[(step - 1) * h..], (t * h, 1), whh, (1, h));
        }
        for bi in 0..b {
            let gr = &mut gates[bi * g4..(bi + 1) * g4];
            let cr = &mut c[bi * h..(bi + 1) * h];
            let out = (bi * t + step) * h;
            for j in 0..h {
                let i = gr[j].sigmoid();
                let f = gr[h + j].sigmoid();
                let g = gr[2 * h + j].tanh();
                let o = gr[3 * h + j].sigmoid();
                let cn = f * cr[j] + i * g;
                cr[j] = cn;
                cs[out + j] = cn;
                let tc = cn.tanh();
                tcs[out + j] = tc;
                hs[out + j] = o * tc;
                (gr[j], gr[h + j], gr[2 * h + j], gr[3 * h + j]) = (i, f, g, o);
            }
            let dst = (bi * t + step) * g4;
            gates_all[dst..dst + g4].copy_from_slice(gr);
        }
    }
    (hs, Kept { gates: gates_all, cs, tcs })
}

/// Back-propagation through time: gradients of the input projections `[B, T, 4H]` and of `W_hh`
/// `[4H, H]` from the gradient `dhs` `[B, T, H]` of the hidden states `hs`, with the gates and
/// cell states the forward kept (no transcendental function is evaluated again).
fn backward<T: Gate>(d: Dims, hs: &[T], kept: &Kept<T>, whh: &[T], dhs: &[T]) -> (Vec<T>, Vec<T>) {
    let Dims { b, t, h } = d;
    let g4 = 4 * h;
    let Kept { gates, cs, tcs } = kept;
    let one = T::ONE;
    let mut da = alloc::vec![T::default(); b * t * g4];
    let mut dh = alloc::vec![T::default(); b * h];
    let mut dc = alloc::vec![T::default(); b * h];
    for step in (0..t).rev() {
        for bi in 0..b {
            let row = bi * t + step;
            let gr = &gates[row * g4..(row + 1) * g4];
            let dar = &mut da[row * g4..(row + 1) * g4];
            for j in 0..h {
                let (i, f, g, o) = (gr[j], gr[h + j], gr[2 * h + j], gr[3 * h + j]);
                let c_prev = if step > 0 { cs[(row - 1) * h + j] } else { T::default() };
                let tc = tcs[row * h + j];
                let dhj = dhs[row * h + j] + dh[bi * h + j];
                let dcj = dc[bi * h + j] + dhj * o * (one - tc * tc);
                dar[j] = dcj * g * i * (one - i);
                dar[h + j] = dcj * c_prev * f * (one - f);
                dar[2 * h + j] = dcj * i * (one - g * g);
                dar[3 * h + j] = dhj * tc * o * (one - o);
                dc[bi * h + j] = dcj * f;
            }
        }
        // dh_{t−1} = dA_t·W_hh: dA rows at stride T·4H, W_hh row-major [4H, H].
        if step > 0 {
            gemm(b, h, g4, &mut dh, false, &da[step * g4..], (t * g4, 1), whh, (h, 1));
        }
    }
    // dW_hh = Σ_t dA_tᵀ·h_{t−1}: over the (b, t ≥ 1) rows, in a fixed order (one GEMM per batch
    // element, accumulated in batch order).
    let mut dw = alloc::vec![T::default(); g4 * h];
    if t > 1 {
        for bi in 0..b {
            let (a0, h0) = ((bi * t + 1) * g4, bi * t * h);
            // dAᵀ [4H, T−1]: element (j, s) at da[a0 + s·4H + j]; H_prev [T−1, H] row-major.
            gemm(g4, h, t - 1, &mut dw, bi > 0, &da[a0..], (1, g4), &hs[h0..], (h, 1));
        }
    }
    (da, dw)
}

fn slice<'a, T: candle_core::WithDType>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [T]> {
    crate::perception::conv::contiguous("lstm-sequence", s, l, what)
}

/// The values of a contiguous CPU tensor.
fn values<T: candle_core::WithDType>(t: &Tensor, what: &str) -> Result<Vec<T>> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        candle_core::Storage::Cpu(s) => Ok(slice::<T>(s, layout, what)?.to_vec()),
        _ => candle_core::bail!("lstm-sequence: {what} must be on the CPU"),
    }
}

/// The forward's [`Kept`] state in the element type it ran in.
#[derive(Debug)]
enum Saved {
    F32(Kept<f32>),
    F64(Kept<f64>),
}

/// `(xp, W_hh) → hidden states` `[B, T, H]`. The forward leaves its gates and cell states in
/// `saved` for the backward of the same node (the op lives in the graph as long as its output).
#[derive(Clone, Debug)]
struct LstmSequence {
    dims: Dims,
    saved: Arc<Mutex<Option<Saved>>>,
}

impl LstmSequence {
    fn grads<T: Gate>(
        &self,
        kept: &Kept<T>,
        hs: &Tensor,
        whh: &Tensor,
        dhs: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let Dims { b, t, h } = self.dims;
        let (storage, layout) = hs.storage_and_layout();
        let candle_core::Storage::Cpu(hs_s) = &*storage else {
            candle_core::bail!("lstm-sequence: hidden states must be on the CPU")
        };
        let hs_v = slice::<T>(hs_s, layout, "hidden states")?;
        let (w, g) = (values::<T>(whh, "W_hh")?, values::<T>(dhs, "gradient")?);
        let (dxp, dw) = backward(self.dims, hs_v, kept, &w, &g);
        Ok((
            Tensor::from_vec(dxp, (b, t, 4 * h), hs.device())?,
            Tensor::from_vec(dw, (4 * h, h), hs.device())?,
        ))
    }
}

impl CustomOp2 for LstmSequence {
    fn name(&self) -> &'static str {
        "lstm-sequence"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let Dims { b, t, h } = self.dims;
        let (out, saved) = match s1 {
            CpuStorage::F32(_) => {
                let (xp, w) = (slice::<f32>(s1, l1, "input")?, slice::<f32>(s2, l2, "W_hh")?);
                let (hs, kept) = recurrence(self.dims, xp, w);
                (CpuStorage::F32(hs), Saved::F32(kept))
            }
            CpuStorage::F64(_) => {
                let (xp, w) = (slice::<f64>(s1, l1, "input")?, slice::<f64>(s2, l2, "W_hh")?);
                let (hs, kept) = recurrence(self.dims, xp, w);
                (CpuStorage::F64(hs), Saved::F64(kept))
            }
            _ => candle_core::bail!("lstm-sequence: f32 or f64 only"),
        };
        *self.saved.lock().expect("lstm state lock") = Some(saved);
        Ok((out, (b, t, h).into()))
    }

    fn bwd(
        &self,
        _xp: &Tensor,
        whh: &Tensor,
        res: &Tensor,
        dhs: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dhs = dhs.contiguous()?;
        let saved = self.saved.lock().expect("lstm state lock");
        let (dxp, dw) = match &*saved {
            Some(Saved::F32(k)) => self.grads::<f32>(k, res, whh, &dhs)?,
            Some(Saved::F64(k)) => self.grads::<f64>(k, res, whh, &dhs)?,
            None => candle_core::bail!("lstm-sequence: backward before forward"),
        };
        Ok((Some(dxp), Some(dw)))
    }
}

/// The recurrence of an LSTM layer: hidden states `[B, T, H]` from the input projections `xp`
/// `[B, T, 4H]` (biases included) and the recurrent kernel `whh` `[4H, H]`; differentiable in both.
pub fn lstm_sequence(xp: &Tensor, whh: &Tensor) -> Result<Tensor> {
    let (b, t, g4) = xp.dims3()?;
    let (r, h) = whh.dims2()?;
    if g4 != 4 * h || r != 4 * h || xp.dtype() != whh.dtype() {
        candle_core::bail!(
            "lstm-sequence: input {:?} {:?}, W_hh {:?} {:?}",
            xp.dims(),
            xp.dtype(),
            whh.dims(),
            whh.dtype()
        );
    }
    let op = LstmSequence { dims: Dims { b, t, h }, saved: Arc::new(Mutex::new(None)) };
    xp.contiguous()?.apply_op2(&whh.contiguous()?, op)
}

/// One LSTM layer (zero initial states), parameters as `candle_nn::rnn::lstm`.
#[derive(Clone, Debug)]
pub struct LstmLayer {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
}

impl LstmLayer {
    /// An `in_dim → hidden` layer under `vb`: `weight_ih_l0` `[4H, I]`, `weight_hh_l0` `[4H, H]`
    /// (Kaiming-uniform), `bias_ih_l0`, `bias_hh_l0` `[4H]` (zero), as `LSTMConfig::default()`.
    pub fn new(in_dim: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let kaiming = candle_nn::init::DEFAULT_KAIMING_UNIFORM;
        let w_ih = vb.get_with_hints((4 * hidden, in_dim), "weight_ih_l0", kaiming)?;
        let w_hh = vb.get_with_hints((4 * hidden, hidden), "weight_hh_l0", kaiming)?;
        let b_ih = vb.get_with_hints(4 * hidden, "bias_ih_l0", candle_nn::Init::Const(0.))?;
        let b_hh = vb.get_with_hints(4 * hidden, "bias_hh_l0", candle_nn::Init::Const(0.))?;
        Ok(Self { w_ih, w_hh, b_ih, b_hh })
    }
}

impl Module for LstmLayer {
    /// Hidden states `[B, T, H]` of inputs `[B, T, I]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // The summed bias is formed per call: the optimiser updates the two variables in place.
        let input = Affine::new(self.w_ih.clone(), Some((&self.b_ih + &self.b_hh)?));
        lstm_sequence(&input.forward(x)?, &self.w_hh)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::checkpoint;
    use crate::perception::ops::tests::grad_check;
    use crate::rng::Pcg32;
    use candle_core::{DType, Device, Var};
    use candle_nn::rnn::{LSTMConfig, RNN};

    fn random(shape: &[usize], scale: f64, rng: &mut Pcg32) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| scale * f64::from(rng.normal_f32())).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap()
    }

    #[test]
    fn fused_lstm_equals_candles_lstm_in_values_and_gradients() {
        // Two stacked layers (5 → 6 → 6) over 7 steps, batch 3, f64; candle_nn's LSTM reads the
        // same variables. Its biases start at zero: give them values so that they are tested.
        let (b, t, i, h) = (3, 7, 5, 6);
        let vm = candle_nn::VarMap::new();
        let vb = checkpoint::seeded_var_builder(&vm, 5, DType::F64, &Device::Cpu);
        let ours: Vec<LstmLayer> = (0..2)
            .map(|l| LstmLayer::new(if l == 0 { i } else { h }, h, vb.pp(alloc::format!("l{l}"))).unwrap())
            .collect();
        let theirs: Vec<candle_nn::rnn::LSTM> = (0..2)
            .map(|l| {
                candle_nn::rnn::lstm(
                    if l == 0 { i } else { h },
                    h,
                    LSTMConfig::default(),
                    vb.pp(alloc::format!("l{l}")),
                )
                .unwrap()
            })
            .collect();
        let mut rng = Pcg32::new(21, 0);
        let mut names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        names.sort();
        assert_eq!(names.len(), 8, "{names:?}");
        for (name, var) in vm.data().lock().unwrap().iter() {
            if name.contains("bias") {
                var.set(&random(var.dims(), 0.3, &mut rng)).unwrap();
            }
        }
        let x = Var::from_tensor(&random(&[b, t, i], 1.0, &mut rng)).unwrap();
        let w = random(&[b, t, h], 1.0, &mut rng);
        let run_ours = || {
            let mut y = x.as_tensor().clone();
            for l in &ours {
                y = l.forward(&y).unwrap();
            }
            y
        };
        let run_theirs = || {
            let mut y = x.as_tensor().clone();
            for l in &theirs {
                let st = l.seq(&y).unwrap();
                y = l.states_to_tensor(&st).unwrap();
            }
            y
        };
        let (yo, yt) = (run_ours(), run_theirs());
        assert!(max_diff(&yo, &yt) < 1e-12, "values differ by {}", max_diff(&yo, &yt));
        let go = (yo * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gt = (yt * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let data = vm.data().lock().unwrap();
        for name in &names {
            let v = data[name].as_tensor();
            let d = max_diff(go.get(v).unwrap(), gt.get(v).unwrap());
            assert!(d < 1e-12, "gradient of {name} differs by {d}");
        }
        let d = max_diff(go.get(x.as_tensor()).unwrap(), gt.get(x.as_tensor()).unwrap());
        assert!(d < 1e-12, "input gradient differs by {d}");
    }

    #[test]
    fn lstm_sequence_gradients_match_central_differences() {
        let (b, t, h) = (2, 5, 3);
        let mut rng = Pcg32::new(22, 0);
        let xp = random(&[b, t, 4 * h], 1.0, &mut rng);
        let whh = random(&[4 * h, h], 0.7, &mut rng);
        let w = random(&[b, t, h], 1.0, &mut rng);
        let f = |a: &Tensor, k: &Tensor| (lstm_sequence(a, k)? * &w)?.sum_all();
        let ex = grad_check(&xp, &|v| f(v, &whh)).unwrap();
        let ew = grad_check(&whh, &|v| f(&xp, v)).unwrap();
        assert!(ex < 1e-6 && ew < 1e-6, "gradient errors: input {ex}, W_hh {ew}");
        // f32 gives the f64 values to single precision.
        let y64 = lstm_sequence(&xp, &whh).unwrap();
        let y32 =
            lstm_sequence(&xp.to_dtype(DType::F32).unwrap(), &whh.to_dtype(DType::F32).unwrap()).unwrap();
        let d = max_diff(&y32.to_dtype(DType::F64).unwrap(), &y64);
        assert!(d < 1e-5, "f32 vs f64: {d}");
    }
}
