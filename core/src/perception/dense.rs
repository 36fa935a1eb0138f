//! The affine map `y = x·Wᵀ (+ b)` of [`super::ops::Affine`] as one candle operation over the
//! convolution's GEMM ([`super::conv::gemm`]: AVX-512 for f32 where the CPU has it), with its own
//! backward: `dx = dy·W`, `dW = dyᵀ·x`, `db` = the column sums of `dy` in row order. candle's
//! `matmul` goes through the `gemm` crate's AVX2 kernels, and a bias through a second, rank-1
//! product; both were a quarter of the skill models' training steps.

use alloc::vec::Vec;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::conv::{gemm, Element};

/// Sizes: `x` `[m, i]`, `W` `[o, i]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Sizes {
    m: usize,
    i: usize,
    o: usize,
}

/// Which product an operation computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Pass {
    /// `(x, W) → x·Wᵀ` `[m, o]`.
    Forward,
    /// `(dy, W) → dy·W` `[m, i]`.
    Input,
    /// `(dy, x) → dyᵀ·x` `[o, i]`.
    Weight,
}

#[derive(Clone, Copy, Debug)]
struct AffineGemm {
    sizes: Sizes,
    pass: Pass,
}

fn slice<'a, T: candle_core::WithDType>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [T]> {
    super::conv::contiguous("affine", s, l, what)
}

fn product<T: Element>(z: Sizes, pass: Pass, a: &[T], b: &[T]) -> Vec<T> {
    let Sizes { m, i, o } = z;
    match pass {
        Pass::Forward => {
            let mut y = alloc::vec![T::default(); m * o];
            // Wᵀ [i, o]: element (p, j) at w[j·i + p].
            gemm(m, o, i, &mut y, false, a, (i, 1), b, (1, i));
            y
        }
        Pass::Input => {
            let mut dx = alloc::vec![T::default(); m * i];
            gemm(m, i, o, &mut dx, false, a, (o, 1), b, (i, 1));
            dx
        }
        Pass::Weight => {
            let mut dw = alloc::vec![T::default(); o * i];
            // dyᵀ [o, m]: element (j, r) at dy[r·o + j].
            gemm(o, i, m, &mut dw, false, a, (1, o), b, (i, 1));
            dw
        }
    }
}

impl AffineGemm {
    fn shape(&self) -> Shape {
        let Sizes { m, i, o } = self.sizes;
        match self.pass {
            Pass::Forward => (m, o).into(),
            Pass::Input => (m, i).into(),
            Pass::Weight => (o, i).into(),
        }
    }

    fn run(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<CpuStorage> {
        let (z, p) = (self.sizes, self.pass);
        Ok(match s1 {
            CpuStorage::F32(_) => {
                CpuStorage::F32(product(z, p, slice(s1, l1, "first input")?, slice(s2, l2, "second input")?))
            }
            CpuStorage::F64(_) => {
                CpuStorage::F64(product(z, p, slice(s1, l1, "first input")?, slice(s2, l2, "second input")?))
            }
            _ => candle_core::bail!("affine: f32 or f64 only"),
        })
    }

    /// `(dx, dW)` for output gradient `dy`, each only when its input is tracked.
    fn grads(&self, x: &Tensor, w: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let dx =
            x.track_op().then(|| dy.apply_op2_no_bwd(w, &Self { pass: Pass::Input, ..*self })).transpose()?;
        let dw = w
            .track_op()
            .then(|| dy.apply_op2_no_bwd(x, &Self { pass: Pass::Weight, ..*self }))
            .transpose()?;
        Ok((dx, dw))
    }
}

impl CustomOp2 for AffineGemm {
    fn name(&self) -> &'static str {
        "affine-gemm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        Ok((self.run(s1, l1, s2, l2)?, self.shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        self.grads(x, w, dy)
    }
}

/// The product with a bias `[o]` added to every row, as one operation.
#[derive(Clone, Copy, Debug)]
struct AffineBias(AffineGemm);

fn add_rows<T: Element>(y: &mut [T], bias: &[T]) {
    for row in y.chunks_exact_mut(bias.len().max(1)) {
        for (v, &b) in row.iter_mut().zip(bias) {
            *v += b;
        }
    }
}

impl CustomOp3 for AffineBias {
    fn name(&self) -> &'static str {
        "affine-gemm-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = match self.0.run(s1, l1, s2, l2)? {
            CpuStorage::F32(mut y) => {
                add_rows(&mut y, slice::<f32>(s3, l3, "bias")?);
                CpuStorage::F32(y)
            }
            CpuStorage::F64(mut y) => {
                add_rows(&mut y, slice::<f64>(s3, l3, "bias")?);
                CpuStorage::F64(y)
            }
            _ => candle_core::bail!("affine: f32 or f64 only"),
        };
        Ok((y, self.0.shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw) = self.0.grads(x, w, dy)?;
        let db = bias.track_op().then(|| dy.contiguous()?.apply_op1_no_bwd(&ColumnSum)).transpose()?;
        Ok((dx, dw, db))
    }
}

/// Column sums of a contiguous `[m, o]` tensor, rows added in order: `[o]`.
#[derive(Clone, Copy, Debug)]
struct ColumnSum;

fn column_sum<T: Element>(v: &[T], o: usize) -> Vec<T> {
    let mut s = alloc::vec![T::default(); o];
    for row in v.chunks_exact(o.max(1)) {
        for (a, &b) in s.iter_mut().zip(row) {
            *a += b;
        }
    }
    s
}

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "column-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let o = *l.dims().last().unwrap_or(&0);
        let out = match s {
            CpuStorage::F32(_) => CpuStorage::F32(column_sum(slice::<f32>(s, l, "gradient")?, o)),
            CpuStorage::F64(_) => CpuStorage::F64(column_sum(slice::<f64>(s, l, "gradient")?, o)),
            _ => candle_core::bail!("column-sum: f32 or f64 only"),
        };
        Ok((out, o.into()))
    }
}

/// `x·Wᵀ (+ b)` for `x` `[m, i]`, `W` `[o, i]`, `b` `[o]`: `[m, o]`, differentiable in all three.
pub fn affine(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let (m, i) = x.dims2()?;
    let (o, i2) = w.dims2()?;
    if i != i2 || x.dtype() != w.dtype() || b.is_some_and(|b| b.dims() != [o] || b.dtype() != x.dtype()) {
        candle_core::bail!(
            "affine: input {:?} {:?}, weight {:?} {:?}, bias {:?}",
            x.dims(),
            x.dtype(),
            w.dims(),
            w.dtype(),
            b.map(|b| b.dims().to_vec())
        );
    }
    let op = AffineGemm { sizes: Sizes { m, i, o }, pass: Pass::Forward };
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, AffineBias(op)),
        None => x.apply_op2(&w, op),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::ops::tests::{grad_check, random};
    use crate::rng::Pcg32;

    #[test]
    fn affine_equals_matmul_plus_bias_and_its_gradients_match_central_differences() {
        let mut rng = Pcg32::new(21, 0);
        let (x, w, b) = (random(&[5, 7], &mut rng), random(&[3, 7], &mut rng), random(&[3], &mut rng));
        let want = x.matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap();
        let got = affine(&x, &w, Some(&b)).unwrap();
        let diff: f64 = (&got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert!(diff < 1e-12, "{diff}");
        let m = random(&[5, 3], &mut rng);
        let f = |xx: &Tensor, ww: &Tensor, bb: &Tensor| (affine(xx, ww, Some(bb))? * &m)?.sum_all();
        let ex = grad_check(&x, &|t| f(t, &w, &b)).unwrap();
        let ew = grad_check(&w, &|t| f(&x, t, &b)).unwrap();
        let eb = grad_check(&b, &|t| f(&x, &w, t)).unwrap();
        assert!(ex < 1e-6 && ew < 1e-6 && eb < 1e-6, "gradient errors {ex}, {ew}, {eb}");
        let g = |xx: &Tensor, ww: &Tensor| (affine(xx, ww, None)? * &m)?.sum_all();
        let ex = grad_check(&x, &|t| g(t, &w)).unwrap();
        let ew = grad_check(&w, &|t| g(&x, t)).unwrap();
        assert!(ex < 1e-6 && ew < 1e-6, "without bias: gradient errors {ex}, {ew}");
    }

    #[test]
    fn f32_affine_matches_f64_on_the_skill_models_shapes() {
        // The f32 path goes through the AVX-512 kernel where the CPU has it: compare with f64.
        let mut rng = Pcg32::new(22, 0);
        for &(m, i, o) in
            &[(512, 128, 512), (33, 70, 9), (1, 128, 40), (300, 130, 3), (64, 256, 16), (40, 32, 3)]
        {
            let (x, w, b) = (random(&[m, i], &mut rng), random(&[o, i], &mut rng), random(&[o], &mut rng));
            let want = affine(&x, &w, Some(&b)).unwrap();
            let f = |t: &Tensor| t.to_dtype(candle_core::DType::F32).unwrap();
            let got =
                affine(&f(&x), &f(&w), Some(&f(&b))).unwrap().to_dtype(candle_core::DType::F64).unwrap();
            let diff: f64 = (&got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
            // Each output is a sum of i products of unit normals: f32 rounding ~ √i·1e-7·|terms|.
            assert!(diff < 1e-4 * (i as f64).sqrt(), "m {m} i {i} o {o}: {diff}");
            // The gradients too (a weighted sum of the outputs), each against f64.
            let wts = random(&[m, o], &mut rng);
            let vars = |d: candle_core::DType| {
                [&x, &w, &b].map(|t| candle_core::Var::from_tensor(&t.to_dtype(d).unwrap()).unwrap())
            };
            let grads = |v: &[candle_core::Var; 3]| {
                let y = affine(v[0].as_tensor(), v[1].as_tensor(), Some(v[2].as_tensor())).unwrap();
                let l = (y * wts.to_dtype(v[0].dtype()).unwrap()).unwrap().sum_all().unwrap();
                let g = l.backward().unwrap();
                v.each_ref().map(|t| g.get(t.as_tensor()).unwrap().to_dtype(candle_core::DType::F64).unwrap())
            };
            let (g64, g32) = (grads(&vars(candle_core::DType::F64)), grads(&vars(candle_core::DType::F32)));
            for (name, a, c, terms) in
                [("dx", &g64[0], &g32[0], o), ("dW", &g64[1], &g32[1], m), ("db", &g64[2], &g32[2], m)]
            {
                let diff: f64 = (a - c).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
                assert!(diff < 1e-4 * (terms as f64).sqrt(), "m {m} i {i} o {o} {name}: {diff}");
            }
        }
    }
}
