//! The scalar type of the simulator and the small fixed-size vector, matrix and quaternion algebra the
//! kernels use. The simulator runs in `f32` (the original's precision); the same kernels instantiate
//! with `f64` so that gradient checks can use tight central differences.
//!
//! Every transcendental goes through `libm`, and no operation is fused, so that native and wasm
//! builds give the same bits.

use core::fmt::Debug;
use core::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

/// `s` as a slice of `B`, which must be `A` itself (checked): for the SIMD paths of generic
/// kernels, which run only where `T` is `f32` and see their slices as `f32` ones.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[inline(always)]
pub(crate) fn same_type<A: 'static, B: 'static>(s: &[A]) -> &[B] {
    assert!(core::any::TypeId::of::<A>() == core::any::TypeId::of::<B>(), "slice of another element type");
    // SAFETY: `A` and `B` are the same type (asserted just above).
    unsafe { core::slice::from_raw_parts(s.as_ptr().cast::<B>(), s.len()) }
}

/// [`same_type`] for a mutable slice.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[inline(always)]
pub(crate) fn same_type_mut<A: 'static, B: 'static>(s: &mut [A]) -> &mut [B] {
    assert!(core::any::TypeId::of::<A>() == core::any::TypeId::of::<B>(), "slice of another element type");
    // SAFETY: `A` and `B` are the same type (asserted just above).
    unsafe { core::slice::from_raw_parts_mut(s.as_mut_ptr().cast::<B>(), s.len()) }
}

/// A floating-point scalar the kernels can run in (`f32` or `f64`).
pub trait Real:
    Copy
    + Send
    + Sync
    + Default
    + Debug
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + 'static
{
    /// 0.
    const ZERO: Self;
    /// 1.
    const ONE: Self;
    /// Conversion from `f64` (rounding to nearest).
    fn from_f64(v: f64) -> Self;
    /// Conversion to `f64` (exact).
    fn to_f64(self) -> f64;
    /// Square root (correctly rounded).
    fn sqrt(self) -> Self;
    /// Natural exponential (libm).
    fn exp(self) -> Self;
    /// Natural logarithm (libm).
    fn ln(self) -> Self;
    /// [`Real::ln`] of every lane in place, the same bits per lane, in a form the compiler can
    /// turn into SIMD instructions where the type has one ([`ln_lanes_f32`]).
    #[inline(always)]
    fn ln_lanes<const W: usize>(x: &mut [Self; W]) {
        for e in x.iter_mut() {
            *e = e.ln();
        }
    }
    /// [`Real::exp`] of every lane in place, the same bits per lane ([`exp_lanes_f32`]).
    #[inline(always)]
    fn exp_lanes<const W: usize>(x: &mut [Self; W]) {
        for e in x.iter_mut() {
            *e = e.exp();
        }
    }
    /// Largest integer not above `self`.
    fn floor(self) -> Self;
    /// Absolute value.
    fn abs(self) -> Self;
    /// Neither NaN nor infinite.
    fn is_finite(self) -> bool;
    /// Conversion to `i32` (truncating; callers pass already-floored values).
    fn to_i32(self) -> i32;
    /// Conversion from `i32`.
    fn from_i32(v: i32) -> Self;
    /// `floor(self)` as an `i32`: exact for `|self| ≤ 2²²`, some value in `[−2²², 2²²]` beyond
    /// (NaN included). No saturating conversion and no libm call, so loops of it vectorise (the
    /// saturating `as i32` went one lane at a time).
    fn floor_i32(self) -> i32;
    /// The larger of two values (`self` when they compare equal or either is NaN).
    #[inline(always)]
    fn max(self, o: Self) -> Self {
        if o > self {
            o
        } else {
            self
        }
    }
    /// The smaller of two values (`self` when they compare equal or either is NaN).
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        if o < self {
            o
        } else {
            self
        }
    }
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        // Correctly rounded either way; std's form is visible to the optimiser (libm's is asm).
        #[cfg(feature = "std")]
        {
            f32::sqrt(self)
        }
        #[cfg(not(feature = "std"))]
        {
            libm::sqrtf(self)
        }
    }
    #[inline(always)]
    fn exp(self) -> Self {
        libm::expf(self)
    }
    #[inline(always)]
    fn ln(self) -> Self {
        libm::logf(self)
    }
    #[inline(always)]
    fn ln_lanes<const W: usize>(x: &mut [Self; W]) {
        ln_lanes_f32(x)
    }
    #[inline(always)]
    fn exp_lanes<const W: usize>(x: &mut [Self; W]) {
        exp_lanes_f32(x)
    }
    #[inline(always)]
    fn floor(self) -> Self {
        libm::floorf(self)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        libm::fabsf(self)
    }
    #[inline(always)]
    fn is_finite(self) -> bool {
        f32::is_finite(self)
    }
    #[inline(always)]
    fn to_i32(self) -> i32 {
        self as i32
    }
    #[inline(always)]
    fn from_i32(v: i32) -> Self {
        v as f32
    }
    #[inline(always)]
    fn floor_i32(self) -> i32 {
        // `f32::max` / `min` return the other operand for NaN: `t` is finite and in range
        // (`clamp` would keep the NaN).
        #[allow(clippy::manual_clamp)]
        let t = f32::min(f32::max(self, -4_194_304.0), 4_194_304.0);
        // SAFETY: `t` is finite and inside `i32`'s range.
        let i = unsafe { t.to_int_unchecked::<i32>() };
        if Self::from_i32(i) > t {
            i - 1
        } else {
            i
        }
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        #[cfg(feature = "std")]
        {
            f64::sqrt(self)
        }
        #[cfg(not(feature = "std"))]
        {
            libm::sqrt(self)
        }
    }
    #[inline(always)]
    fn exp(self) -> Self {
        libm::exp(self)
    }
    #[inline(always)]
    fn ln(self) -> Self {
        libm::log(self)
    }
    #[inline(always)]
    fn floor(self) -> Self {
        libm::floor(self)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        libm::fabs(self)
    }
    #[inline(always)]
    fn is_finite(self) -> bool {
        f64::is_finite(self)
    }
    #[inline(always)]
    fn to_i32(self) -> i32 {
        self as i32
    }
    #[inline(always)]
    fn from_i32(v: i32) -> Self {
        f64::from(v)
    }
    #[inline(always)]
    fn floor_i32(self) -> i32 {
        // `f64::max` / `min` return the other operand for NaN: `t` is finite and in range
        // (`clamp` would keep the NaN).
        #[allow(clippy::manual_clamp)]
        let t = f64::min(f64::max(self, -4_194_304.0), 4_194_304.0);
        // SAFETY: `t` is finite and inside `i32`'s range.
        let i = unsafe { t.to_int_unchecked::<i32>() };
        if Self::from_i32(i) > t {
            i - 1
        } else {
            i
        }
    }
}

/// `libm::logf` of every lane, bit for bit: its path for positive normal inputs (reduction to
/// `[√2/2, √2]`, the same polynomial, the same operations in the same order) without branches, so
/// that it vectorises; lanes outside that path (zero, subnormal, negative, infinite, NaN) and 1
/// (which `logf` returns early) take `logf` itself.
#[inline(always)]
pub fn ln_lanes_f32<const W: usize>(x: &mut [f32; W]) {
    // libm's constants, by their bits.
    const LN2_HI: f32 = f32::from_bits(0x3f31_7180);
    const LN2_LO: f32 = f32::from_bits(0x3717_f7d1);
    const LG1: f32 = f32::from_bits(0x3f2a_aaaa);
    const LG2: f32 = f32::from_bits(0x3ecc_ce13);
    const LG3: f32 = f32::from_bits(0x3e91_e9ee);
    const LG4: f32 = f32::from_bits(0x3e78_9e26);
    let mut out = [0f32; W];
    let mut special = false;
    for l in 0..W {
        let ix = x[l].to_bits();
        special |= !(0x0080_0000..0x7f80_0000).contains(&ix) || ix == 0x3f80_0000;
        let ix = ix.wrapping_add(0x3f80_0000 - 0x3f35_04f3);
        let k = ((ix >> 23) as i32) - 0x7f;
        let xr = f32::from_bits((ix & 0x007f_ffff) + 0x3f35_04f3);
        let f = xr - 1.;
        let s = f / (2. + f);
        let z = s * s;
        let w = z * z;
        let t1 = w * (LG2 + w * LG4);
        let t2 = z * (LG1 + w * LG3);
        let r = t2 + t1;
        let hfsq = 0.5 * f * f;
        let dk = k as f32;
        out[l] = s * (hfsq + r) + dk * LN2_LO - hfsq + f + dk * LN2_HI;
    }
    if special {
        for l in 0..W {
            let ix = x[l].to_bits();
            if !(0x0080_0000..0x7f80_0000).contains(&ix) || ix == 0x3f80_0000 {
                out[l] = libm::logf(x[l]);
            }
        }
    }
    *x = out;
}

/// `libm::expf` of every lane, bit for bit: its path for `2⁻¹⁴ < |x| < 87.34` without branches
/// (the reduction `k = 0` of `|x| ≤ ln2/2` is the general reduction with `k = 0`, which changes no
/// bits; `scalbnf` of a result in `[1/2, 2]` by `|k| ≤ 126` is one exact product by `2ᵏ`), so that it
/// vectorises; other lanes take `expf` itself.
#[inline(always)]
pub fn exp_lanes_f32<const W: usize>(x: &mut [f32; W]) {
    // libm's constants, by their bits.
    const LN2_HI: f32 = f32::from_bits(0x3f31_7200);
    const LN2_LO: f32 = f32::from_bits(0x35bf_be8e);
    const INV_LN2: f32 = f32::from_bits(0x3fb8_aa3b);
    const P1: f32 = f32::from_bits(0x3e2a_aa8f);
    const P2: f32 = f32::from_bits(0xbb35_5215);
    let mut out = [0f32; W];
    let mut special = false;
    for l in 0..W {
        let xl = x[l];
        let bits = xl.to_bits();
        let sign = (bits >> 31) as i32;
        let hx = bits & 0x7fff_ffff;
        special |= hx >= 0x42ae_ac50 || hx <= 0x3900_0000;
        let half = if sign != 0 { -0.5f32 } else { 0.5 };
        let k = if hx > 0x3f85_1592 {
            // `as i32` (truncation) on the fast path's |k| ≤ 127, without its one-lane-at-a-time
            // saturating conversion; the clamp keeps other lanes (any value, NaN included, all
            // replaced below) defined. `max` / `min` return the other operand for NaN.
            #[allow(clippy::manual_clamp)]
            let t = f32::min(f32::max(INV_LN2 * xl + half, -4_194_304.0), 4_194_304.0);
            // SAFETY: `t` is finite and inside `i32`'s range.
            unsafe { t.to_int_unchecked::<i32>() }
        } else if hx > 0x3eb1_7218 {
            1 - sign - sign
        } else {
            0
        };
        let kf = k as f32;
        let hi = xl - kf * LN2_HI;
        let lo = kf * LN2_LO;
        let xr = hi - lo;
        let xx = xr * xr;
        let c = xr - xx * (P1 + xx * P2);
        let y = 1. + (xr * c / (2. - c) - lo + hi);
        // Wrapping: lanes on the special path can carry any k (their result is replaced below).
        out[l] = y * f32::from_bits((0x7f_i32.wrapping_add(k) as u32) << 23);
    }
    if special {
        for l in 0..W {
            let hx = x[l].to_bits() & 0x7fff_ffff;
            if hx >= 0x42ae_ac50 || hx <= 0x3900_0000 {
                out[l] = libm::expf(x[l]);
            }
        }
    }
    *x = out;
}

/// A 3-vector.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct V3<T>(pub [T; 3]);

/// A 3×3 matrix, row-major: `m.0[r][c]` (laid out as its nine entries, so a slice of them can be
/// read as row-major `[T; 9]` arrays: the SoA transpositions rely on it).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(transparent)]
pub struct M3<T>(pub [[T; 3]; 3]);

/// A quaternion `(x, y, z, w)` (glam's component order); rotations use unit ones.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Qt<T>(pub [T; 4]);

impl<T: Real> V3<T> {
    /// The zero vector.
    #[inline(always)]
    pub fn zero() -> Self {
        V3([T::ZERO; 3])
    }
    /// From components.
    #[inline(always)]
    pub fn new(x: T, y: T, z: T) -> Self {
        V3([x, y, z])
    }
    /// All components `s`.
    #[inline(always)]
    pub fn splat(s: T) -> Self {
        V3([s; 3])
    }
    /// Dot product.
    #[inline(always)]
    pub fn dot(self, o: Self) -> T {
        self.0[0] * o.0[0] + self.0[1] * o.0[1] + self.0[2] * o.0[2]
    }
    /// Cross product.
    #[inline(always)]
    pub fn cross(self, o: Self) -> Self {
        let (a, b) = (self.0, o.0);
        V3([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
    }
    /// Squared length.
    #[inline(always)]
    pub fn norm2(self) -> T {
        self.dot(self)
    }
    /// Length.
    #[inline(always)]
    pub fn norm(self) -> T {
        self.norm2().sqrt()
    }
    /// Componentwise product.
    #[inline(always)]
    pub fn cmul(self, o: Self) -> Self {
        V3([self.0[0] * o.0[0], self.0[1] * o.0[1], self.0[2] * o.0[2]])
    }
    /// Scale by `s`.
    #[inline(always)]
    pub fn scale(self, s: T) -> Self {
        V3([self.0[0] * s, self.0[1] * s, self.0[2] * s])
    }
    /// Outer product `self ⊗ o` (`self oᵀ`).
    #[inline(always)]
    pub fn outer(self, o: Self) -> M3<T> {
        let (a, b) = (self.0, o.0);
        M3([
            [a[0] * b[0], a[0] * b[1], a[0] * b[2]],
            [a[1] * b[0], a[1] * b[1], a[1] * b[2]],
            [a[2] * b[0], a[2] * b[1], a[2] * b[2]],
        ])
    }
    /// All components finite.
    #[inline(always)]
    pub fn is_finite(self) -> bool {
        self.0[0].is_finite() && self.0[1].is_finite() && self.0[2].is_finite()
    }
}

impl<T: Real> Add for V3<T> {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        V3([self.0[0] + o.0[0], self.0[1] + o.0[1], self.0[2] + o.0[2]])
    }
}
impl<T: Real> Sub for V3<T> {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        V3([self.0[0] - o.0[0], self.0[1] - o.0[1], self.0[2] - o.0[2]])
    }
}
impl<T: Real> Neg for V3<T> {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        V3([-self.0[0], -self.0[1], -self.0[2]])
    }
}
impl<T: Real> AddAssign for V3<T> {
    #[inline(always)]
    fn add_assign(&mut self, o: Self) {
        *self = *self + o;
    }
}
impl<T: Real> SubAssign for V3<T> {
    #[inline(always)]
    fn sub_assign(&mut self, o: Self) {
        *self = *self - o;
    }
}

impl<T: Real> M3<T> {
    /// The zero matrix.
    #[inline(always)]
    pub fn zero() -> Self {
        M3([[T::ZERO; 3]; 3])
    }
    /// The identity.
    #[inline(always)]
    pub fn identity() -> Self {
        Self::diag(V3::splat(T::ONE))
    }
    /// Diagonal matrix.
    #[inline(always)]
    pub fn diag(d: V3<T>) -> Self {
        let z = T::ZERO;
        M3([[d.0[0], z, z], [z, d.0[1], z], [z, z, d.0[2]]])
    }
    /// From a row-major array of 9.
    #[inline(always)]
    pub fn from_array(a: [T; 9]) -> Self {
        M3([[a[0], a[1], a[2]], [a[3], a[4], a[5]], [a[6], a[7], a[8]]])
    }
    /// To a row-major array of 9.
    #[inline(always)]
    pub fn to_array(self) -> [T; 9] {
        let m = self.0;
        [m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2]]
    }
    /// Transpose.
    #[inline(always)]
    pub fn t(self) -> Self {
        let m = self.0;
        M3([[m[0][0], m[1][0], m[2][0]], [m[0][1], m[1][1], m[2][1]], [m[0][2], m[1][2], m[2][2]]])
    }
    /// Matrix product.
    #[inline(always)]
    #[allow(clippy::should_implement_trait)]
    pub fn mul(self, o: Self) -> Self {
        let (a, b) = (self.0, o.0);
        let mut r = [[T::ZERO; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                r[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
            }
        }
        M3(r)
    }
    /// `self · diag(d)`: column `j` scaled by `d[j]` (9 products instead of a full 27-product
    /// matrix product).
    #[inline(always)]
    pub fn mul_diag(self, d: V3<T>) -> Self {
        let mut r = self.0;
        for row in r.iter_mut() {
            for (e, s) in row.iter_mut().zip(d.0) {
                *e *= s;
            }
        }
        M3(r)
    }
    /// `diag(selfᵀ o)`: column-wise dot products (9 products instead of a full matrix product).
    #[inline(always)]
    pub fn tmul_diagonal(self, o: Self) -> V3<T> {
        let (a, b) = (self.0, o.0);
        V3([
            a[0][0] * b[0][0] + a[1][0] * b[1][0] + a[2][0] * b[2][0],
            a[0][1] * b[0][1] + a[1][1] * b[1][1] + a[2][1] * b[2][1],
            a[0][2] * b[0][2] + a[1][2] * b[1][2] + a[2][2] * b[2][2],
        ])
    }
    /// Matrix–vector product.
    #[inline(always)]
    pub fn mulv(self, v: V3<T>) -> V3<T> {
        let (a, x) = (self.0, v.0);
        V3([
            a[0][0] * x[0] + a[0][1] * x[1] + a[0][2] * x[2],
            a[1][0] * x[0] + a[1][1] * x[1] + a[1][2] * x[2],
            a[2][0] * x[0] + a[2][1] * x[1] + a[2][2] * x[2],
        ])
    }
    /// Transposed matrix–vector product `selfᵀ v`.
    #[inline(always)]
    pub fn tmulv(self, v: V3<T>) -> V3<T> {
        let (a, x) = (self.0, v.0);
        V3([
            a[0][0] * x[0] + a[1][0] * x[1] + a[2][0] * x[2],
            a[0][1] * x[0] + a[1][1] * x[1] + a[2][1] * x[2],
            a[0][2] * x[0] + a[1][2] * x[1] + a[2][2] * x[2],
        ])
    }
    /// Scale every entry.
    #[inline(always)]
    pub fn scale(self, s: T) -> Self {
        let mut r = self.0;
        for row in r.iter_mut() {
            for e in row.iter_mut() {
                *e *= s;
            }
        }
        M3(r)
    }
    /// Diagonal as a vector.
    #[inline(always)]
    pub fn diagonal(self) -> V3<T> {
        V3([self.0[0][0], self.0[1][1], self.0[2][2]])
    }
    /// Trace.
    #[inline(always)]
    pub fn trace(self) -> T {
        self.0[0][0] + self.0[1][1] + self.0[2][2]
    }
    /// Column `j`.
    #[inline(always)]
    pub fn col(self, j: usize) -> V3<T> {
        V3([self.0[0][j], self.0[1][j], self.0[2][j]])
    }
    /// Determinant.
    #[inline(always)]
    pub fn det(self) -> T {
        let m = self.0;
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    }
    /// All entries finite.
    #[inline(always)]
    pub fn is_finite(self) -> bool {
        self.0.iter().all(|r| r.iter().all(|e| e.is_finite()))
    }
    /// Frobenius inner product `Σ aᵢⱼ bᵢⱼ`.
    #[inline(always)]
    pub fn ddot(self, o: Self) -> T {
        let mut s = T::ZERO;
        for i in 0..3 {
            for j in 0..3 {
                s += self.0[i][j] * o.0[i][j];
            }
        }
        s
    }
    /// Convert the scalar type.
    #[inline(always)]
    pub fn cast<U: Real>(self) -> M3<U> {
        let m = self.0;
        let c =
            |r: [T; 3]| [U::from_f64(r[0].to_f64()), U::from_f64(r[1].to_f64()), U::from_f64(r[2].to_f64())];
        M3([c(m[0]), c(m[1]), c(m[2])])
    }
}

impl<T: Real> Add for M3<T> {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        let mut r = self.0;
        for i in 0..3 {
            for j in 0..3 {
                r[i][j] += o.0[i][j];
            }
        }
        M3(r)
    }
}
impl<T: Real> Sub for M3<T> {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        let mut r = self.0;
        for i in 0..3 {
            for j in 0..3 {
                r[i][j] -= o.0[i][j];
            }
        }
        M3(r)
    }
}
impl<T: Real> AddAssign for M3<T> {
    #[inline(always)]
    fn add_assign(&mut self, o: Self) {
        *self = *self + o;
    }
}

impl<T: Real> Qt<T> {
    /// Vector part.
    #[inline(always)]
    pub fn vec(self) -> V3<T> {
        V3([self.0[0], self.0[1], self.0[2]])
    }
    /// Scalar part.
    #[inline(always)]
    pub fn w(self) -> T {
        self.0[3]
    }
    /// Dot product of the four components.
    #[inline(always)]
    pub fn dot4(self, o: Self) -> T {
        self.0[0] * o.0[0] + self.0[1] * o.0[1] + self.0[2] * o.0[2] + self.0[3] * o.0[3]
    }
    /// Rotate `v` (valid for unit quaternions): `v + 2w(u×v) + 2u×(u×v)`.
    #[inline(always)]
    pub fn rotate(self, v: V3<T>) -> V3<T> {
        let u = self.vec();
        let two = T::from_f64(2.0);
        let t = u.cross(v);
        v + t.scale(two * self.w()) + u.cross(t).scale(two)
    }
    /// Rotate by the inverse (conjugate) rotation.
    #[inline(always)]
    pub fn rotate_inv(self, v: V3<T>) -> V3<T> {
        self.conj().rotate(v)
    }
    /// Conjugate.
    #[inline(always)]
    pub fn conj(self) -> Self {
        Qt([-self.0[0], -self.0[1], -self.0[2], self.0[3]])
    }
    /// Adjoint of [`Qt::rotate`]: given `g = dL/d(rotate(q, v))`, returns `(dL/dq, dL/dv)`.
    #[inline(always)]
    pub fn rotate_backward(self, v: V3<T>, g: V3<T>) -> (Qt<T>, V3<T>) {
        let u = self.vec();
        let w = self.w();
        let two = T::from_f64(2.0);
        let t = u.cross(v);
        let gxu = g.cross(u);
        let g_w = two * g.dot(t);
        // d/du [2w g·(u×v)] = 2w (v×g); d/du [2 g·(u×(u×v))] = 2 (t×g + v×(g×u)).
        let g_u = v.cross(g).scale(two * w) + (t.cross(g) + v.cross(gxu)).scale(two);
        let g_v = g + gxu.scale(two * w) + gxu.cross(u).scale(two);
        (Qt([g_u.0[0], g_u.0[1], g_u.0[2], g_w]), g_v)
    }
    /// Adjoint of [`Qt::rotate_inv`].
    #[inline(always)]
    pub fn rotate_inv_backward(self, v: V3<T>, g: V3<T>) -> (Qt<T>, V3<T>) {
        let (gq, gv) = self.conj().rotate_backward(v, g);
        (gq.conj(), gv)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `floor_i32` is `libm`'s floor wherever it promises to be (`|x| ≤ 2²²`: integers, their
    /// neighbours one ulp away on both sides, negative non-integers, signed zeros), and some value
    /// in `[−2²², 2²²]` beyond (NaN and the infinities included), for `f32` and `f64`.
    #[test]
    fn floor_i32_is_floor_in_range_and_bounded_beyond() {
        const R: f64 = 4_194_304.0;
        let mut xs: alloc::vec::Vec<f64> = alloc::vec![0.0, -0.0, 0.5, -0.5, 1e-30, -1e-30, R, -R];
        for k in [-R as i64, -70, -3, -1, 0, 1, 2, 63, 64, 1000, R as i64 - 1] {
            let k = k as f64;
            xs.extend([k, k + 0.25, k - 0.25, k + 0.999]);
        }
        let mut rng = crate::rng::Pcg32::new(3, 0);
        xs.extend((0..2000).map(|_| rng.range_f32(-70.0, 70.0) as f64));
        for &x in &xs {
            let x32 = x as f32;
            for y in [x32, f32::from_bits(x32.to_bits() + 1), f32::from_bits(x32.to_bits().wrapping_sub(1))] {
                if y.is_finite() && y.abs() <= R as f32 {
                    assert_eq!(y.floor_i32(), libm::floorf(y) as i32, "f32 {y:e}");
                }
            }
            for y in [x, f64::from_bits(x.to_bits() + 1), f64::from_bits(x.to_bits().wrapping_sub(1))] {
                if y.is_finite() && y.abs() <= R {
                    assert_eq!(y.floor_i32(), libm::floor(y) as i32, "f64 {y:e}");
                }
            }
        }
        for y in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 4_194_305.0, -5e6] {
            assert!((y.floor_i32() as f64).abs() <= R, "f32 {y:e} gave {}", y.floor_i32());
            assert!((f64::from(y).floor_i32() as f64).abs() <= R, "f64 {y:e}");
        }
    }

    /// The lane logarithm and exponential give `libm`'s bits on a stride through every `f32` bit
    /// pattern (both signs, zeros, subnormals, infinities, NaNs) and on the special values.
    #[test]
    fn lane_ln_and_exp_match_libm_bits() {
        const W: usize = 16;
        let mut xs: alloc::vec::Vec<f32> = (0..=u32::MAX).step_by(251).map(f32::from_bits).collect();
        xs.extend([0.0, -0.0, 1.0, -1.0, 0.05, 2f32.powi(-14), f32::MIN_POSITIVE, f32::INFINITY, f32::NAN]);
        xs.extend([88.7, 88.73, -87.3, -103.98, 0.3465, 0.3466, 1.0397, 1.0398]);
        for chunk in xs.chunks(W) {
            let mut a = [1.5f32; W];
            a[..chunk.len()].copy_from_slice(chunk);
            let (mut l, mut e) = (a, a);
            ln_lanes_f32(&mut l);
            exp_lanes_f32(&mut e);
            for i in 0..W {
                assert_eq!(
                    l[i].to_bits(),
                    libm::logf(a[i]).to_bits(),
                    "ln({:e}) [{:#x}]",
                    a[i],
                    a[i].to_bits()
                );
                assert_eq!(
                    e[i].to_bits(),
                    libm::expf(a[i]).to_bits(),
                    "exp({:e}) [{:#x}]",
                    a[i],
                    a[i].to_bits()
                );
            }
        }
    }
}
