//! ReLU and LeakyReLU as single candle operations with their own backward: one pass forward, one
//! pass backward. candle 0.11 builds `leaky_relu` from `maximum`/`minimum`/`mul`/`add` over a zeros
//! tensor, whose backward is two comparisons, two dtype casts, two divisions and several products
//! (most of the scene VAE's training step); its ReLU backward is a comparison, a cast and a product.
//!
//! Same values as candle's composed forms (`x > 0 ? x : x·slope` with the slope rounded to the
//! element type, as candle's affine does). Gradients: ReLU keeps candle's convention (1 at x = 0, so
//! results stay what they were); LeakyReLU takes PyTorch's (`slope` at x = 0, where candle's
//! composed form gives the mean of both sides).

use alloc::vec::Vec;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType};

/// Which rectifier: slope for negative inputs (0 for ReLU) and the gradient at exactly 0.
#[derive(Clone, Copy, Debug)]
struct Rectifier {
    /// Slope for x < 0.
    slope: f64,
    /// Whether the gradient at x = 0 is 1 (ReLU, candle's convention) or `slope` (LeakyReLU).
    one_at_zero: bool,
}

fn contiguous<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [T]> {
    super::conv::contiguous(what, s, l, "input")
}

impl Rectifier {
    fn forward<T: WithDType>(&self, x: &[T]) -> Vec<T> {
        let (zero, slope) = (T::zero(), T::from_f64(self.slope));
        if self.slope == 0.0 {
            return x.iter().map(|&v| if v > zero { v } else { zero }).collect();
        }
        x.iter().map(|&v| if v > zero { v } else { v * slope }).collect()
    }

    /// `dy · f'(x)`.
    fn backward<T: WithDType>(&self, dy: &[T], x: &[T]) -> Vec<T> {
        let (zero, slope) = (T::zero(), T::from_f64(self.slope));
        let pass = |v: T| if self.one_at_zero { v >= zero } else { v > zero };
        if self.slope == 0.0 {
            return dy.iter().zip(x).map(|(&g, &v)| if pass(v) { g } else { zero }).collect();
        }
        dy.iter().zip(x).map(|(&g, &v)| if pass(v) { g } else { g * slope }).collect()
    }
}

impl CustomOp1 for Rectifier {
    fn name(&self) -> &'static str {
        "rectifier"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match s {
            CpuStorage::F32(_) => CpuStorage::F32(self.forward(contiguous::<f32>(s, l, "rectifier")?)),
            CpuStorage::F64(_) => CpuStorage::F64(self.forward(contiguous::<f64>(s, l, "rectifier")?)),
            _ => candle_core::bail!("rectifier: f32 or f64 only"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(dy.contiguous()?.apply_op2_no_bwd(x, &RectifierGrad(*self))?))
    }
}

/// `(dy, x) → dy · f'(x)`.
struct RectifierGrad(Rectifier);

impl CustomOp2 for RectifierGrad {
    fn name(&self) -> &'static str {
        "rectifier-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            candle_core::bail!("rectifier-grad: gradient {:?} for input {:?}", l1.dims(), l2.dims());
        }
        let w = "rectifier-grad";
        let out = match (s1, s2) {
            (CpuStorage::F32(_), CpuStorage::F32(_)) => {
                CpuStorage::F32(self.0.backward(contiguous::<f32>(s1, l1, w)?, contiguous::<f32>(s2, l2, w)?))
            }
            (CpuStorage::F64(_), CpuStorage::F64(_)) => {
                CpuStorage::F64(self.0.backward(contiguous::<f64>(s1, l1, w)?, contiguous::<f64>(s2, l2, w)?))
            }
            _ => candle_core::bail!("rectifier-grad: f32 or f64, both the same"),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// `dy · f'(z)` of the rectifier with `slope`, read from its output `y = f(z)` (same sign as z), with
/// PyTorch's convention at 0 (gradient `slope`): for operations that apply the rectifier in their
/// epilogue and keep only their output.
pub(crate) fn grad_from_output(dy: &Tensor, y: &Tensor, slope: f64) -> Result<Tensor> {
    dy.contiguous()?
        .apply_op2_no_bwd(&y.contiguous()?, &RectifierGrad(Rectifier { slope, one_at_zero: false }))
}

/// In place: `v ← f(v)` for the rectifier with `slope` (the same values as [`leaky_relu`]).
pub(crate) fn rectify_in_place<T: WithDType>(v: &mut [T], slope: f64) {
    let (zero, s) = (T::zero(), T::from_f64(slope));
    for x in v {
        if *x > zero {
            continue;
        }
        *x = if slope == 0.0 { zero } else { *x * s };
    }
}

/// `max(x, 0)`, differentiable (gradient 1 at 0, as candle's `relu`).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Rectifier { slope: 0.0, one_at_zero: true })
}

/// `x` for x > 0, `slope·x` otherwise (PyTorch's `LeakyReLU`), differentiable.
pub fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Rectifier { slope, one_at_zero: false })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::ops::tests::grad_check;
    use crate::rng::Pcg32;
    use candle_core::{DType, Device};

    fn random(n: usize, rng: &mut Pcg32) -> Tensor {
        let v: Vec<f64> = (0..n).map(|_| f64::from(rng.normal_f32())).collect();
        Tensor::from_vec(v, (n / 6, 6), &Device::Cpu).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_dtype(DType::F64).unwrap().to_scalar().unwrap()
    }

    #[test]
    fn fused_rectifiers_equal_candles_composed_forms_and_match_central_differences() {
        let mut rng = Pcg32::new(21, 0);
        let x = random(60, &mut rng);
        let m = random(60, &mut rng);
        for dtype in [DType::F64, DType::F32] {
            let (xx, mm) = (x.to_dtype(dtype).unwrap(), m.to_dtype(dtype).unwrap());
            assert_eq!(max_diff(&relu(&xx).unwrap(), &xx.relu().unwrap()), 0.0);
            let want = candle_nn::ops::leaky_relu(&xx, 0.01).unwrap();
            assert_eq!(max_diff(&leaky_relu(&xx, 0.01).unwrap(), &want), 0.0);
            // Gradients equal the composed forms' (no input is exactly 0 here).
            type F = fn(&Tensor) -> Result<Tensor>;
            let pairs: [(F, F); 2] =
                [(relu, |t| t.relu()), (|t| leaky_relu(t, 0.01), |t| candle_nn::ops::leaky_relu(t, 0.01))];
            let v = candle_core::Var::from_tensor(&xx).unwrap();
            for (f, g) in pairs {
                let a = (f(v.as_tensor()).unwrap() * &mm).unwrap().sum_all().unwrap().backward().unwrap();
                let b = (g(v.as_tensor()).unwrap() * &mm).unwrap().sum_all().unwrap().backward().unwrap();
                let (ga, gb) = (a.get(v.as_tensor()).unwrap(), b.get(v.as_tensor()).unwrap());
                assert_eq!(max_diff(ga, gb), 0.0);
            }
        }
        let er = grad_check(&x, &|t| (relu(t)? * &m)?.sum_all()).unwrap();
        let el = grad_check(&x, &|t| (leaky_relu(t, 0.2)? * &m)?.sum_all()).unwrap();
        assert!(er < 1e-6 && el < 1e-6, "gradient errors {er}, {el}");
        // A non-contiguous input is read in its logical order.
        let t = x.t().unwrap();
        assert_eq!(
            max_diff(&leaky_relu(&t, 0.01).unwrap(), &candle_nn::ops::leaky_relu(&t, 0.01).unwrap()),
            0.0
        );
    }
}
