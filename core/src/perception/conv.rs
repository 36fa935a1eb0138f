//! 2D convolution as im2col + GEMM in one candle custom operation, with its own backward (candle
//! 0.11's CPU conv2d is ~8× slower than PyTorch, and its kernel gradient far slower still).
//!
//! `x` `[B, C, H, W]`, kernel `w` `[O, C, k, k]` (k odd), "same" padding k/2, stride 1 or 2, and
//! `dilate` 1 or 2: with 2 the input is read as if a zero had been inserted after every row and
//! column, which makes a stride-1 convolution the stride-2 transposed convolution (output 2H × 2W).
//! Per image: the columns `[C·k², Ho·Wo]` are gathered through a tap table, multiplied by the kernel
//! `[O, C·k²]` with the `gemm` crate (no threads: the same bits on every machine and in wasm);
//! backward: `dX` = col2im(`Wᵀ·dY`), `dW` = Σ_images `dY·colsᵀ` in image order.

use alloc::vec::Vec;

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

/// Sizes of one convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Geometry {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    k: usize,
    stride: usize,
    dilate: usize,
}

impl Geometry {
    fn ho(&self) -> usize {
        self.h * self.dilate / self.stride
    }
    fn wo(&self) -> usize {
        self.w * self.dilate / self.stride
    }
    /// Output pixels per image.
    fn p(&self) -> usize {
        self.ho() * self.wo()
    }
    /// Rows of the column matrix, `C·k²`.
    fn kk(&self) -> usize {
        self.c * self.k * self.k
    }
    /// For tap t and output pixel p, the flat source pixel in the `H × W` image, or `u32::MAX` for
    /// padding and inserted zeros; ordered (tap, pixel). Empty for dilate 1 (ranges are computed).
    fn taps(&self) -> Vec<u32> {
        if self.dilate == 1 {
            return Vec::new();
        }
        let (ho, wo, k, s, d) = (self.ho(), self.wo(), self.k, self.stride, self.dilate);
        let (hh, ww) = ((self.h * d) as i64, (self.w * d) as i64);
        let pad = (k / 2) as i64;
        let mut out = Vec::with_capacity(k * k * ho * wo);
        for dy in 0..k as i64 {
            for dx in 0..k as i64 {
                for y in 0..ho as i64 {
                    for x in 0..wo as i64 {
                        let sy = y * s as i64 + dy - pad;
                        let sx = x * s as i64 + dx - pad;
                        let d = d as i64;
                        let inside = sy >= 0 && sx >= 0 && sy < hh && sx < ww && sy % d == 0 && sx % d == 0;
                        out.push(if inside { ((sy / d) * self.w as i64 + sx / d) as u32 } else { u32::MAX });
                    }
                }
            }
        }
        out
    }
}

/// The element types the operation runs on.
pub(crate) trait Element: Copy + Default + core::ops::AddAssign + 'static {
    const ONE: Self;
    /// [`gemm`] by this crate's AVX-512 kernel where the type and the CPU have one (f32 on x86_64);
    /// false when the caller must take the `gemm` crate.
    fn gemm_avx512(_call: &mut GemmCall<'_, Self>) -> bool {
        false
    }
}
impl Element for f32 {
    const ONE: Self = 1.0;
    #[cfg(target_arch = "x86_64")]
    fn gemm_avx512(c: &mut GemmCall<'_, Self>) -> bool {
        if !super::sgemm::available() {
            return false;
        }
        // SAFETY: AVX-512F is available (checked above); `gemm` checked the strides against the
        // slices' lengths.
        unsafe {
            super::sgemm::sgemm(
                c.m,
                c.n,
                c.k,
                c.dst,
                c.accumulate,
                c.lhs,
                c.lhs_strides,
                c.rhs,
                c.rhs_strides,
            )
        };
        true
    }
}
impl Element for f64 {
    const ONE: Self = 1.0;
}

/// The operands of one [`gemm`] call, as [`Element::gemm_avx512`] takes them.
pub(crate) struct GemmCall<'a, T> {
    m: usize,
    n: usize,
    k: usize,
    dst: &'a mut [T],
    accumulate: bool,
    lhs: &'a [T],
    lhs_strides: (usize, usize),
    rhs: &'a [T],
    rhs_strides: (usize, usize),
}

/// `dst[m×n] (+)= lhs[m×k]·rhs[k×n]`, each given by (row stride, column stride); one thread.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm<T: Element>(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [T],
    accumulate: bool,
    lhs: &[T],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[T],
    (rhs_rs, rhs_cs): (usize, usize),
) {
    let last = |rs: usize, cs: usize, r: usize, c: usize| (r.max(1) - 1) * rs + (c.max(1) - 1) * cs;
    assert!(
        dst.len() >= m * n
            && lhs.len() > last(lhs_rs, lhs_cs, m, k)
            && rhs.len() > last(rhs_rs, rhs_cs, k, n)
    );
    if m == 0 || n == 0 {
        return;
    }
    let mut call = GemmCall {
        m,
        n,
        k,
        dst,
        accumulate,
        lhs,
        lhs_strides: (lhs_rs, lhs_cs),
        rhs,
        rhs_strides: (rhs_rs, rhs_cs),
    };
    if T::gemm_avx512(&mut call) {
        return;
    }
    let dst = call.dst;
    // SAFETY: the asserts above keep every index the strides reach inside the three slices; `dst`
    // is row-major m × n and does not alias the inputs (it is a distinct `&mut`).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// For tap offset `d` (0..k) along an axis of `n_in` source pixels read with `stride`, padding
/// `pad`: the output range `[lo, hi)` whose source `o·stride + d − pad` lies inside.
fn valid(n_out: usize, n_in: usize, stride: usize, d: usize, pad: usize) -> (usize, usize) {
    let lo = pad.saturating_sub(d).div_ceil(stride);
    // o·stride + d − pad ≤ n_in − 1  ⇔  o ≤ (n_in − 1 + pad − d) / stride
    let hi = if n_in + pad > d { ((n_in - 1 + pad - d) / stride + 1).min(n_out) } else { 0 };
    (lo.min(hi), hi)
}

/// im2col of image `img` `[C, H·W]` into `cols` `[C·k², P]` with row stride `ld` (≥ P: the
/// columns of several images side by side). With dilate 1 the rows are gathered by their valid
/// ranges (contiguous copies for stride 1); dilate 2 goes through the tap table.
fn im2col<T: Element>(g: &Geometry, taps: &[u32], img: &[T], cols: &mut [T], ld: usize) {
    let (p, t, hw) = (g.p(), g.k * g.k, g.h * g.w);
    let (ho, wo, s, pad) = (g.ho(), g.wo(), g.stride, g.k / 2);
    if s == 2 && g.dilate == 1 {
        return im2col_stride2(g, img, cols, ld);
    }
    for c in 0..g.c {
        let src = &img[c * hw..(c + 1) * hw];
        for tap in 0..t {
            let row = &mut cols[(c * t + tap) * ld..][..p];
            if g.dilate != 1 {
                for (dst, &i) in row.iter_mut().zip(&taps[tap * p..(tap + 1) * p]) {
                    *dst = if i == u32::MAX { T::default() } else { src[i as usize] };
                }
                continue;
            }
            let (dy, dx) = (tap / g.k, tap % g.k);
            let (y0, y1) = valid(ho, g.h, s, dy, pad);
            let (x0, x1) = valid(wo, g.w, s, dx, pad);
            zero_padding(row, wo, (y0, y1), (x0, x1));
            for y in y0..y1 {
                let sy = y * s + dy - pad;
                let out = &mut row[y * wo + x0..y * wo + x1];
                let first = sy * g.w + x0 * s + dx - pad;
                if s == 1 {
                    out.copy_from_slice(&src[first..first + (x1 - x0)]);
                } else {
                    for (j, v) in out.iter_mut().enumerate() {
                        *v = src[first + j * s];
                    }
                }
            }
        }
    }
}

/// Zero the entries of one im2col row (`Ho × Wo` output pixels, row width `wo`) outside the valid
/// rows `y0..y1` and columns `x0..x1`; the valid block is overwritten by the caller.
fn zero_padding<T: Element>(row: &mut [T], wo: usize, (y0, y1): (usize, usize), (x0, x1): (usize, usize)) {
    row[..y0 * wo].fill(T::default());
    row[y1 * wo..].fill(T::default());
    for y in y0..y1 {
        row[y * wo..y * wo + x0].fill(T::default());
        row[y * wo + x1..(y + 1) * wo].fill(T::default());
    }
}

/// [`im2col`] for stride 2 (dilate 1): each image row is first split into its even and odd
/// columns, so that every tap's row is a contiguous copy instead of a stride-2 gather.
fn im2col_stride2<T: Element>(g: &Geometry, img: &[T], cols: &mut [T], ld: usize) {
    let (p, t, hw) = (g.p(), g.k * g.k, g.h * g.w);
    let (ho, wo, pad) = (g.ho(), g.wo(), g.k / 2);
    let half = g.w.div_ceil(2);
    // split[(c·H + y)·2 + parity][i] = img[c][y][2i + parity].
    let mut split = alloc::vec![T::default(); g.c * g.h * 2 * half];
    for (row, out) in img[..g.c * hw].chunks_exact(g.w).zip(split.chunks_exact_mut(2 * half)) {
        let (even, odd) = out.split_at_mut(half);
        for (i, pair) in row.chunks(2).enumerate() {
            even[i] = pair[0];
            if let Some(&v) = pair.get(1) {
                odd[i] = v;
            }
        }
    }
    for c in 0..g.c {
        for tap in 0..t {
            let row = &mut cols[(c * t + tap) * ld..][..p];
            let (dy, dx) = (tap / g.k, tap % g.k);
            let (y0, y1) = valid(ho, g.h, 2, dy, pad);
            let (x0, x1) = valid(wo, g.w, 2, dx, pad);
            zero_padding(row, wo, (y0, y1), (x0, x1));
            if x1 <= x0 {
                continue;
            }
            for y in y0..y1 {
                let sy = 2 * y + dy - pad;
                // Source column 2x + dx − pad: parity (dx − pad) mod 2, index (column − parity) / 2.
                let col0 = 2 * x0 + dx - pad;
                let parity = col0 % 2;
                let first = ((c * g.h + sy) * 2 + parity) * half + (col0 - parity) / 2;
                row[y * wo + x0..y * wo + x1].copy_from_slice(&split[first..first + (x1 - x0)]);
            }
        }
    }
}

/// col2im: add `cols` `[C·k², P]` (row stride `ld`) into image gradient `img` `[C, H·W]` (fixed
/// order).
fn col2im<T: Element>(g: &Geometry, taps: &[u32], cols: &[T], ld: usize, img: &mut [T]) {
    let (p, t, hw) = (g.p(), g.k * g.k, g.h * g.w);
    let (ho, wo, s, pad) = (g.ho(), g.wo(), g.stride, g.k / 2);
    for c in 0..g.c {
        let dst = &mut img[c * hw..(c + 1) * hw];
        for tap in 0..t {
            let row = &cols[(c * t + tap) * ld..][..p];
            if g.dilate != 1 {
                for (&v, &i) in row.iter().zip(&taps[tap * p..(tap + 1) * p]) {
                    if i != u32::MAX {
                        dst[i as usize] += v;
                    }
                }
                continue;
            }
            let (dy, dx) = (tap / g.k, tap % g.k);
            let (y0, y1) = valid(ho, g.h, s, dy, pad);
            let (x0, x1) = valid(wo, g.w, s, dx, pad);
            for y in y0..y1 {
                let sy = y * s + dy - pad;
                let first = sy * g.w + x0 * s + dx - pad;
                let src = &row[y * wo + x0..y * wo + x1];
                if s == 1 {
                    for (d, &v) in dst[first..first + src.len()].iter_mut().zip(src) {
                        *d += v;
                    }
                } else {
                    for (j, &v) in src.iter().enumerate() {
                        dst[first + j * s] += v;
                    }
                }
            }
        }
    }
}

/// Pixels one product should span at least: images with fewer output pixels (the 16² … 2² maps)
/// are multiplied in groups, their columns side by side, instead of one small product each.
const GROUP_PIXELS: usize = 1024;

/// Images per product: `⌈GROUP_PIXELS / P⌉`, at most B.
fn group_size(g: &Geometry) -> usize {
    GROUP_PIXELS.div_ceil(g.p().max(1)).clamp(1, g.b.max(1))
}

/// Images `n0..n0 + gs` of `t` `[B, O, P]` as `[O, gs·P]` (a borrowed slice when gs is 1).
fn grouped<'a, T: Element>(t: &'a [T], g: &Geometry, n0: usize, gs: usize, buf: &'a mut Vec<T>) -> &'a [T] {
    let (o, p) = (g.o, g.p());
    if gs == 1 {
        return &t[n0 * o * p..(n0 + 1) * o * p];
    }
    buf.clear();
    for ch in 0..o {
        for i in n0..n0 + gs {
            buf.extend_from_slice(&t[(i * o + ch) * p..][..p]);
        }
    }
    buf
}

/// Write `[O, gs·P]` back as images `n0..n0 + gs` of `t` `[B, O, P]`.
fn ungroup<T: Element>(src: &[T], g: &Geometry, n0: usize, gs: usize, t: &mut [T]) {
    let (o, p) = (g.o, g.p());
    for ch in 0..o {
        for gi in 0..gs {
            t[((n0 + gi) * o + ch) * p..][..p].copy_from_slice(&src[(ch * gs + gi) * p..][..p]);
        }
    }
}

/// The images in groups: `(first image, images)`.
fn groups(g: &Geometry) -> impl Iterator<Item = (usize, usize)> {
    let (b, gs) = (g.b, group_size(g));
    (0..b).step_by(gs).map(move |n0| (n0, gs.min(b - n0)))
}

/// The columns of images `n0..n0 + gs` of `x`, side by side: `[C·k², gs·P]`.
fn group_columns<T: Element>(g: &Geometry, taps: &[u32], x: &[T], n0: usize, gs: usize, cols: &mut Vec<T>) {
    let (p, kk, chw) = (g.p(), g.kk(), g.c * g.h * g.w);
    cols.resize(kk * gs * p, T::default());
    for gi in 0..gs {
        im2col(g, taps, &x[(n0 + gi) * chw..][..chw], &mut cols[gi * p..], gs * p);
    }
}

/// `W·cols` for images `n0..n0 + gs` (their columns side by side), written into `out` `[B, O, P]`:
/// directly for one image, through `buf` and [`ungroup`] for several.
fn forward_group<T: Element>(
    g: &Geometry,
    w: &[T],
    cols: &[T],
    n0: usize,
    gs: usize,
    buf: &mut Vec<T>,
    out: &mut [T],
) {
    let (p, kk) = (g.p(), g.kk());
    if gs == 1 {
        gemm(g.o, p, kk, &mut out[n0 * g.o * p..][..g.o * p], false, w, (kk, 1), cols, (p, 1));
    } else {
        buf.resize(g.o * gs * p, T::default());
        gemm(g.o, gs * p, kk, buf, false, w, (kk, 1), cols, (gs * p, 1));
        ungroup(buf, g, n0, gs, out);
    }
}

fn forward<T: Element>(g: &Geometry, x: &[T], w: &[T]) -> Vec<T> {
    let taps = g.taps();
    let mut out = alloc::vec![T::default(); g.b * g.o * g.p()];
    let (mut cols, mut y) = (Vec::new(), Vec::new());
    for (n0, gs) in groups(g) {
        group_columns(g, &taps, x, n0, gs, &mut cols);
        forward_group(g, w, &cols, n0, gs, &mut y, &mut out);
    }
    out
}

/// [`forward`] of `x` and [`backward_kernel`] at input `x` and output gradient `dy`, sharing each
/// group's columns: `[y (B·O·P), dw (O·C·k²)]` in one vector, the same bits as the two passes.
fn forward_and_kernel<T: Element>(g: &Geometry, x: &[T], w: &[T], dy: &[T]) -> Vec<T> {
    let (p, kk, taps) = (g.p(), g.kk(), g.taps());
    let mut out = alloc::vec![T::default(); g.b * g.o * p + g.o * kk];
    let (y, dw) = out.split_at_mut(g.b * g.o * p);
    let (mut cols, mut yb, mut db) = (Vec::new(), Vec::new(), Vec::new());
    for (n0, gs) in groups(g) {
        group_columns(g, &taps, x, n0, gs, &mut cols);
        let n = gs * p;
        forward_group(g, w, &cols, n0, gs, &mut yb, y);
        let dyg = grouped(dy, g, n0, gs, &mut db);
        gemm(g.o, kk, n, dw, n0 > 0, dyg, (n, 1), &cols, (1, n));
    }
    out
}

fn backward_input<T: Element>(g: &Geometry, w: &[T], dy: &[T]) -> Vec<T> {
    let (p, kk, taps, chw) = (g.p(), g.kk(), g.taps(), g.c * g.h * g.w);
    let mut dx = alloc::vec![T::default(); g.b * chw];
    let (mut cols, mut db) = (Vec::new(), Vec::new());
    for (n0, gs) in groups(g) {
        let n = gs * p;
        cols.resize(kk * n, T::default());
        // Wᵀ [C·k², O] (element (r, o) at w[o·kk + r]) times dY [O, gs·P].
        gemm(kk, n, g.o, &mut cols, false, w, (1, kk), grouped(dy, g, n0, gs, &mut db), (n, 1));
        for gi in 0..gs {
            col2im(g, &taps, &cols[gi * p..], n, &mut dx[(n0 + gi) * chw..][..chw]);
        }
    }
    dx
}

fn backward_kernel<T: Element>(g: &Geometry, x: &[T], dy: &[T]) -> Vec<T> {
    let (p, kk, taps) = (g.p(), g.kk(), g.taps());
    let mut dw = alloc::vec![T::default(); g.o * kk];
    let (mut cols, mut db) = (Vec::new(), Vec::new());
    for (n0, gs) in groups(g) {
        let n = gs * p;
        group_columns(g, &taps, x, n0, gs, &mut cols);
        // dY [O, gs·P] times colsᵀ [gs·P, C·k²] (element (q, r) at cols[r·n + q]), summed over groups.
        gemm(g.o, kk, n, &mut dw, n0 > 0, grouped(dy, g, n0, gs, &mut db), (n, 1), &cols, (1, n));
    }
    dw
}

fn slice<'a, T: candle_core::WithDType>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [T]> {
    contiguous("conv2d-gemm", s, l, what)
}

/// The values of a custom operation's contiguous input `what` of operation `op`, or an error naming
/// both.
pub(crate) fn contiguous<'a, T: candle_core::WithDType>(
    op: &str,
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> Result<&'a [T]> {
    let v = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{op}: {what} must be contiguous"),
    }
}

/// Which product an operation computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Pass {
    /// `(x, w) → y`.
    Forward,
    /// `(w, dy) → dx`.
    Input,
    /// `(x, dy) → dw`.
    Kernel,
    /// `(x, w) → y` of the transposed convolution: the adjoint of the convolution with kernel `w`
    /// whose output `x` is (`y` has the convolution's input shape).
    Transposed,
}

/// The convolution (and, with `pass`, its two gradients) as a candle operation.
#[derive(Clone, Copy, Debug)]
struct Conv2dGemm {
    geometry: Geometry,
    pass: Pass,
}

impl Conv2dGemm {
    fn run<T: Element + candle_core::WithDType>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<Vec<T>> {
        let g = &self.geometry;
        let (a, b) = (slice::<T>(s1, l1, "first input")?, slice::<T>(s2, l2, "second input")?);
        Ok(match self.pass {
            Pass::Forward => forward(g, a, b),
            Pass::Input => backward_input(g, a, b),
            Pass::Kernel => backward_kernel(g, a, b),
            Pass::Transposed => backward_input(g, b, a),
        })
    }
}

impl CustomOp2 for Conv2dGemm {
    fn name(&self) -> &'static str {
        "conv2d-gemm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = &self.geometry;
        let shape: Shape = match self.pass {
            Pass::Forward => (g.b, g.o, g.ho(), g.wo()).into(),
            Pass::Input | Pass::Transposed => (g.b, g.c, g.h, g.w).into(),
            Pass::Kernel => (g.o, g.c, g.k, g.k).into(),
        };
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(self.run::<f32>(s1, l1, s2, l2)?),
            CpuStorage::F64(_) => CpuStorage::F64(self.run::<f64>(s1, l1, s2, l2)?),
            _ => candle_core::bail!("conv2d-gemm: f32 or f64 only"),
        };
        Ok((out, shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        // A gradient nobody asks for (a detached input such as the VAE's planes) is not computed.
        let (want_x, want_w) = (x.track_op(), w.track_op());
        if self.pass == Pass::Transposed {
            // y = Aᵀx: dx = A·dy (the convolution of dy), dw = the kernel gradient of A at input dy
            // and output gradient x; both read the columns of dy, built once when both are wanted.
            if want_x && want_w {
                let both = dy.apply_op3_no_bwd(w, x, &ForwardAndKernel(self.geometry))?;
                let dx = both.narrow(0, 0, x.elem_count())?.reshape(x.shape())?;
                let dw = both.narrow(0, x.elem_count(), w.elem_count())?.reshape(w.shape())?;
                return Ok((Some(dx), Some(dw)));
            }
            let dx =
                want_x.then(|| dy.apply_op2_no_bwd(w, &Self { pass: Pass::Forward, ..*self })).transpose()?;
            let dw =
                want_w.then(|| dy.apply_op2_no_bwd(x, &Self { pass: Pass::Kernel, ..*self })).transpose()?;
            return Ok((dx, dw));
        }
        let dx = want_x.then(|| w.apply_op2_no_bwd(&dy, &Self { pass: Pass::Input, ..*self })).transpose()?;
        let dw =
            want_w.then(|| x.apply_op2_no_bwd(&dy, &Self { pass: Pass::Kernel, ..*self })).transpose()?;
        Ok((dx, dw))
    }
}

/// `(x, w, dy) → [y, dw]` flattened: [`forward_and_kernel`] as a candle operation (no gradient).
#[derive(Clone, Copy, Debug)]
struct ForwardAndKernel(Geometry);

impl CustomOp3 for ForwardAndKernel {
    fn name(&self) -> &'static str {
        "conv2d-gemm-forward-and-kernel"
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
        let g = &self.0;
        let n = g.b * g.o * g.p() + g.o * g.kk();
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(forward_and_kernel::<f32>(
                g,
                slice(s1, l1, "input")?,
                slice(s2, l2, "kernel")?,
                slice(s3, l3, "output gradient")?,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(forward_and_kernel::<f64>(
                g,
                slice(s1, l1, "input")?,
                slice(s2, l2, "kernel")?,
                slice(s3, l3, "output gradient")?,
            )),
            _ => candle_core::bail!("conv2d-gemm: f32 or f64 only"),
        };
        Ok((out, n.into()))
    }
}

/// The convolution with a bias, as one operation: the bias is added in place and its gradient is
/// a contiguous row sum (candle's backward of a broadcast add reduces over strided axes, slowly).
/// With `slope`, the rectifier with that negative slope (0: ReLU) is applied in place too, and its
/// gradient taken from the output (one graph node instead of two).
#[derive(Clone, Copy, Debug)]
struct Conv2dGemmBias(Conv2dGemm, Option<f64>);

fn add_rectify<T: Element + candle_core::WithDType>(y: &mut [T], bias: &[T], p: usize, slope: Option<f64>) {
    for (row, &b) in y.chunks_exact_mut(p).zip(bias.iter().cycle()) {
        for v in row.iter_mut() {
            *v += b;
        }
        if let Some(s) = slope {
            super::activation::rectify_in_place(row, s);
        }
    }
}

impl CustomOp3 for Conv2dGemmBias {
    fn name(&self) -> &'static str {
        "conv2d-gemm-bias"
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
        let (out, shape) = self.0.cpu_fwd(s1, l1, s2, l2)?;
        let p = shape.dims()[2..].iter().product();
        let out = match out {
            CpuStorage::F32(mut y) => {
                add_rectify(&mut y, slice::<f32>(s3, l3, "bias")?, p, self.1);
                CpuStorage::F32(y)
            }
            CpuStorage::F64(mut y) => {
                add_rectify(&mut y, slice::<f64>(s3, l3, "bias")?, p, self.1);
                CpuStorage::F64(y)
            }
            _ => candle_core::bail!("conv2d-gemm: f32 or f64 only"),
        };
        Ok((out, shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = match self.1 {
            Some(slope) => super::activation::grad_from_output(dy, res, slope)?,
            None => dy.contiguous()?,
        };
        let (dx, dw) = self.0.bwd(x, w, res, &dy)?;
        let (b, ch) = (dy.dim(0)?, dy.dim(1)?);
        let db = bias.track_op().then(|| dy.reshape((b, ch, ()))?.sum(2)?.sum(0)).transpose()?;
        Ok((dx, dw, db))
    }
}

/// [`conv2d`] plus a bias `[O]` per output channel, in one differentiable operation.
pub fn conv2d_bias(x: &Tensor, w: &Tensor, bias: &Tensor, stride: usize, dilate: usize) -> Result<Tensor> {
    conv2d_bias_rectified(x, w, bias, stride, dilate, None)
}

/// [`conv2d_bias`] followed, when `slope` is given, by the rectifier `z > 0 ? z : slope·z` (0: ReLU;
/// gradient `slope` at exactly 0, PyTorch's convention), in one differentiable operation.
pub fn conv2d_bias_rectified(
    x: &Tensor,
    w: &Tensor,
    bias: &Tensor,
    stride: usize,
    dilate: usize,
    slope: Option<f64>,
) -> Result<Tensor> {
    let geometry = geometry(x, w, stride, dilate)?;
    if bias.dims() != [geometry.o] || bias.dtype() != x.dtype() {
        candle_core::bail!(
            "conv2d-gemm: bias {:?} {:?} for {} output channels",
            bias.dims(),
            bias.dtype(),
            geometry.o
        );
    }
    let op = Conv2dGemmBias(Conv2dGemm { geometry, pass: Pass::Forward }, slope);
    x.contiguous()?.apply_op3(&w.contiguous()?, &bias.contiguous()?, op)
}

fn geometry(x: &Tensor, w: &Tensor, stride: usize, dilate: usize) -> Result<Geometry> {
    let (b, c, h, wd) = x.dims4()?;
    let (o, c2, k, k2) = w.dims4()?;
    if c != c2 || k != k2 || k % 2 == 0 || !matches!(stride, 1 | 2) || !matches!(dilate, 1 | 2) {
        candle_core::bail!(
            "conv2d-gemm: input {:?}, kernel {:?}, stride {stride}, dilate {dilate}",
            x.dims(),
            w.dims()
        );
    }
    if x.dtype() != w.dtype() {
        candle_core::bail!("conv2d-gemm: input is {:?}, kernel {:?}", x.dtype(), w.dtype());
    }
    if stride == 2 && (h % 2 == 1 || wd % 2 == 1) {
        candle_core::bail!("conv2d-gemm: stride 2 needs an even input size, got {h} × {wd}");
    }
    Ok(Geometry { b, c, h, w: wd, o, k, stride, dilate })
}

/// The stride-2 transposed convolution of `x` `[B, C, H, W]` with kernel `w` `[C, O, k, k]`
/// (PyTorch's `ConvTranspose2d` layout; padding k/2, output padding 1) plus a bias `[O]`:
/// `[B, O, 2H, 2W]`, the adjoint of the stride-2 convolution with the same kernel. Computed as
/// GEMM + col2im on the input pixels (no inserted zeros); differentiable in all three.
pub fn conv_transpose2d_bias(x: &Tensor, w: &Tensor, bias: &Tensor) -> Result<Tensor> {
    conv_transpose2d_bias_rectified(x, w, bias, None)
}

/// [`conv_transpose2d_bias`] followed, when `slope` is given, by the rectifier (see
/// [`conv2d_bias_rectified`]), in one differentiable operation.
pub fn conv_transpose2d_bias_rectified(
    x: &Tensor,
    w: &Tensor,
    bias: &Tensor,
    slope: Option<f64>,
) -> Result<Tensor> {
    let (b, c, h, wd) = x.dims4()?;
    let (c2, o, k, k2) = w.dims4()?;
    if c != c2 || k != k2 || k % 2 == 0 || x.dtype() != w.dtype() || bias.dims() != [o] {
        candle_core::bail!(
            "conv-transpose2d-gemm: input {:?}, kernel {:?}, bias {:?}",
            x.dims(),
            w.dims(),
            bias.dims()
        );
    }
    // The convolution it is the adjoint of: input [B, O, 2H, 2W] → output [B, C, H, W].
    let geometry = Geometry { b, c: o, h: 2 * h, w: 2 * wd, o: c, k, stride: 2, dilate: 1 };
    let op = Conv2dGemmBias(Conv2dGemm { geometry, pass: Pass::Transposed }, slope);
    x.contiguous()?.apply_op3(&w.contiguous()?, &bias.contiguous()?, op)
}

/// The convolution of `x` `[B, C, H, W]` with kernel `w` `[O, C, k, k]` (no bias): k odd, padding
/// k/2, `stride` 1 or 2, `dilate` 1 or 2 (see the module documentation). Differentiable in both.
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, dilate: usize) -> Result<Tensor> {
    let geometry = geometry(x, w, stride, dilate)?;
    x.contiguous()?.apply_op2(&w.contiguous()?, Conv2dGemm { geometry, pass: Pass::Forward })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::ops::tests::{grad_check, random};
    use crate::rng::Pcg32;
    use candle_core::DType;

    #[test]
    fn gemm_convolution_equals_candles_and_both_gradients_match_central_differences() {
        let mut rng = Pcg32::new(11, 0);
        let (x4, x10) = (random(&[2, 3, 6, 4], &mut rng), random(&[2, 3, 6, 10], &mut rng));
        for (k, stride, x) in [(3, 1, &x4), (3, 2, &x4), (1, 1, &x4), (5, 1, &x4), (3, 2, &x10), (5, 2, &x10)]
        {
            let x = x.clone();
            let w = random(&[4, 3, k, k], &mut rng);
            let want = x.conv2d(&w, k / 2, stride, 1, 1).unwrap();
            let got = conv2d(&x, &w, stride, 1).unwrap();
            assert_eq!(got.dims(), want.dims());
            let diff: f64 = (&got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
            assert!(diff < 1e-12, "k {k} stride {stride}: {diff}");
            let m = random(want.dims(), &mut rng);
            let f = |xx: &Tensor, ww: &Tensor| (conv2d(xx, ww, stride, 1)? * &m)?.sum_all();
            let ex = grad_check(&x, &|t| f(t, &w)).unwrap();
            let ew = grad_check(&w, &|t| f(&x, t)).unwrap();
            assert!(ex < 1e-6 && ew < 1e-6, "k {k} stride {stride}: gradient errors {ex}, {ew}");
            let bias = random(&[4], &mut rng);
            let with = conv2d_bias(&x, &w, &bias, stride, 1).unwrap();
            let want_b = want.broadcast_add(&bias.reshape((1, 4, 1, 1)).unwrap()).unwrap();
            let diff: f64 = (&with - &want_b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
            assert!(diff < 1e-12, "k {k} stride {stride} with bias: {diff}");
            let fb =
                |xx: &Tensor, ww: &Tensor, bb: &Tensor| (conv2d_bias(xx, ww, bb, stride, 1)? * &m)?.sum_all();
            let ex = grad_check(&x, &|t| fb(t, &w, &bias)).unwrap();
            let ew = grad_check(&w, &|t| fb(&x, t, &bias)).unwrap();
            let eb = grad_check(&bias, &|t| fb(&x, &w, t)).unwrap();
            assert!(ex < 1e-6 && ew < 1e-6 && eb < 1e-6, "with bias: gradient errors {ex}, {ew}, {eb}");
        }
    }

    #[test]
    fn a_detached_input_gets_no_gradient_and_the_kernel_gradient_is_unchanged() {
        let mut rng = Pcg32::new(13, 0);
        let x = random(&[2, 3, 6, 4], &mut rng);
        let (w, bias) = (
            candle_core::Var::from_tensor(&random(&[4, 3, 3, 3], &mut rng)).unwrap(),
            random(&[4], &mut rng),
        );
        let xv = candle_core::Var::from_tensor(&x).unwrap();
        let m = random(&[2, 4, 3, 2], &mut rng);
        let loss = |xx: &Tensor| {
            (conv2d_bias(xx, w.as_tensor(), &bias, 2, 1).unwrap() * &m).unwrap().sum_all().unwrap()
        };
        let (tracked, detached) = (loss(xv.as_tensor()).backward().unwrap(), loss(&x).backward().unwrap());
        assert!(tracked.get(xv.as_tensor()).is_some() && detached.get(&x).is_none());
        assert!(detached.get(&bias).is_none(), "a constant bias gets no gradient");
        let (a, b) = (tracked.get(w.as_tensor()).unwrap(), detached.get(w.as_tensor()).unwrap());
        let diff: f64 = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert_eq!(diff, 0.0);
    }

    #[test]
    fn rectified_convolutions_equal_convolution_then_rectifier_and_match_central_differences() {
        use crate::perception::activation::leaky_relu;
        let mut rng = Pcg32::new(14, 0);
        let x = random(&[2, 3, 4, 4], &mut rng);
        let w = random(&[5, 3, 3, 3], &mut rng);
        let wt = random(&[3, 5, 3, 3], &mut rng);
        let bias = random(&[5], &mut rng);
        for slope in [0.0, 0.2] {
            let want = leaky_relu(&conv2d_bias(&x, &w, &bias, 2, 1).unwrap(), slope).unwrap();
            let got = conv2d_bias_rectified(&x, &w, &bias, 2, 1, Some(slope)).unwrap();
            let diff: f64 = (&got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
            assert_eq!(diff, 0.0, "slope {slope}");
            let want_t = leaky_relu(&conv_transpose2d_bias(&x, &wt, &bias).unwrap(), slope).unwrap();
            let got_t = conv_transpose2d_bias_rectified(&x, &wt, &bias, Some(slope)).unwrap();
            let diff: f64 =
                (&got_t - &want_t).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
            assert_eq!(diff, 0.0, "transposed, slope {slope}");
            let m = random(got.dims(), &mut rng);
            let f = |xx: &Tensor, ww: &Tensor, bb: &Tensor| {
                (conv2d_bias_rectified(xx, ww, bb, 2, 1, Some(slope))? * &m)?.sum_all()
            };
            let ex = grad_check(&x, &|t| f(t, &w, &bias)).unwrap();
            let ew = grad_check(&w, &|t| f(&x, t, &bias)).unwrap();
            let eb = grad_check(&bias, &|t| f(&x, &w, t)).unwrap();
            assert!(ex < 1e-6 && ew < 1e-6 && eb < 1e-6, "slope {slope}: gradient errors {ex}, {ew}, {eb}");
            let mt = random(got_t.dims(), &mut rng);
            let ft = |xx: &Tensor, ww: &Tensor| {
                (conv_transpose2d_bias_rectified(xx, ww, &bias, Some(slope))? * &mt)?.sum_all()
            };
            let ex = grad_check(&x, &|t| ft(t, &wt)).unwrap();
            let ew = grad_check(&wt, &|t| ft(&x, t)).unwrap();
            assert!(ex < 1e-6 && ew < 1e-6, "transposed, slope {slope}: gradient errors {ex}, {ew}");
        }
    }

    #[test]
    fn dilated_gemm_convolution_is_candles_transposed_convolution() {
        // Stride-2 transposed 3×3 convolution, padding 1, output padding 1 (PyTorch's
        // ConvTranspose2d): the direct kernel is the transposed one flipped, with in/out swapped.
        let mut rng = Pcg32::new(12, 0);
        let x = random(&[2, 3, 3, 4], &mut rng);
        let wt = random(&[3, 5, 3, 3], &mut rng); // [C_in, C_out, k, k]
        let want = x.conv_transpose2d(&wt, 1, 1, 2, 1).unwrap();
        let direct = wt.flip(&[2, 3]).unwrap().transpose(0, 1).unwrap().contiguous().unwrap();
        let got = conv2d(&x, &direct, 1, 2).unwrap();
        assert_eq!(got.dims(), [2, 5, 6, 8]);
        assert_eq!(got.dims(), want.dims());
        let diff: f64 = (&got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert!(diff < 1e-12, "{diff}");
        let m = random(want.dims(), &mut rng);
        let ex = grad_check(&x, &|t| (conv2d(t, &direct, 1, 2)? * &m)?.sum_all()).unwrap();
        let ew = grad_check(&direct, &|t| (conv2d(&x, t, 1, 2)? * &m)?.sum_all()).unwrap();
        assert!(ex < 1e-6 && ew < 1e-6, "gradient errors {ex}, {ew}");
        // The transposed operation (GEMM + col2im, no zeros) gives the same, with its gradients.
        let bias = random(&[5], &mut rng);
        let t = conv_transpose2d_bias(&x, &wt, &bias).unwrap();
        let want_b = want.broadcast_add(&bias.reshape((1, 5, 1, 1)).unwrap()).unwrap();
        let diff: f64 = (&t - &want_b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert!(diff < 1e-12, "transposed: {diff}");
        let ft = |xx: &Tensor, ww: &Tensor, bb: &Tensor| (conv_transpose2d_bias(xx, ww, bb)? * &m)?.sum_all();
        let ex = grad_check(&x, &|v| ft(v, &wt, &bias)).unwrap();
        let ew = grad_check(&wt, &|v| ft(&x, v, &bias)).unwrap();
        let eb = grad_check(&bias, &|v| ft(&x, &wt, v)).unwrap();
        assert!(ex < 1e-6 && ew < 1e-6 && eb < 1e-6, "transposed gradient errors {ex}, {ew}, {eb}");
        // f32 gives the same values to single precision.
        let (x32, w32) = (x.to_dtype(DType::F32).unwrap(), direct.to_dtype(DType::F32).unwrap());
        let g32 = conv2d(&x32, &w32, 1, 2).unwrap().to_dtype(DType::F64).unwrap();
        let d32: f64 = (&g32 - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert!(d32 < 1e-4, "{d32}");
    }
}
