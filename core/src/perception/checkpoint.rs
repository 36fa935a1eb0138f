//! `.safetensors` checkpoints of a model's [`VarMap`] (plus optimiser state), written atomically and
//! read back with every tensor's name, shape and dtype checked against the model being loaded.
//! Also the Adam optimiser, here rather than candle's `AdamW` so that its moments are checkpointed
//! and a resumed run continues exactly where it stopped. And [`seeded_var_builder`]: candle's own
//! initialisers draw from the OS-seeded thread RNG, ours from [`Pcg32`] keyed by (seed, tensor name),
//! so the same seed gives the same initial weights everywhere.

use alloc::string::{String, ToString};
use alloc::vec::Vec;
use std::collections::HashMap;
use std::path::Path;

use candle_core::Shape;
use candle_core::{backprop::GradStore, DType, Device, Result as CResult, Tensor, Var};
use candle_core::{CpuStorage, InplaceOp2, InplaceOp3, Layout, WithDType};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};

use crate::rng::Pcg32;

/// Prefix of optimiser tensors inside a checkpoint.
pub const OPTIMIZER_PREFIX: &str = "__adam.";

/// What went wrong reading or writing a checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A tensor exists in both but with different shapes.
    #[error("checkpoint {path}: tensor `{name}` has shape {found:?} but the model expects {expected:?}")]
    ShapeMismatch {
        /// The file.
        path: String,
        /// The tensor's name.
        name: String,
        /// Shape the model's configuration gives.
        expected: Vec<usize>,
        /// Shape stored in the file.
        found: Vec<usize>,
    },
    /// A tensor exists in both but with different element types.
    #[error("checkpoint {path}: tensor `{name}` is {found:?} but the model expects {expected:?}")]
    DTypeMismatch {
        /// The file.
        path: String,
        /// The tensor's name.
        name: String,
        /// The model's dtype.
        expected: DType,
        /// The file's dtype.
        found: DType,
    },
    /// The model has a tensor the file lacks.
    #[error("checkpoint {path}: tensor `{name}` (shape {expected:?}) is missing")]
    Missing {
        /// The file.
        path: String,
        /// The tensor's name.
        name: String,
        /// Shape the model expects.
        expected: Vec<usize>,
    },
    /// The file has a tensor the model does not.
    #[error("checkpoint {path}: tensor `{name}` (shape {found:?}) is not part of the model")]
    Unexpected {
        /// The file.
        path: String,
        /// The tensor's name.
        name: String,
        /// Its shape in the file.
        found: Vec<usize>,
    },
    /// Reading, parsing or writing failed.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        source: candle_core::Error,
    },
}

fn io(path: &str) -> impl Fn(candle_core::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_string(), source }
}

/// The model's variables and `extra` tensors (e.g. [`Adam::state`]) as the bytes of a
/// `.safetensors` file (no file system: this is what the browser keeps or sends); `what` names the
/// destination in errors. [`load_bytes`] reads them back.
pub fn to_bytes(
    vars: &VarMap,
    extra: &HashMap<String, Tensor>,
    what: &str,
) -> Result<Vec<u8>, CheckpointError> {
    let mut all: HashMap<String, Tensor> = extra.clone();
    for (name, var) in vars.data().lock().expect("varmap lock").iter() {
        all.insert(name.clone(), var.as_tensor().clone());
    }
    safetensors::tensor::serialize(&all, None)
        .map_err(|e| CheckpointError::Io { path: what.to_string(), source: e.into() })
}

/// Save the model's variables and `extra` tensors (e.g. [`Adam::state`]) to `path` atomically: a
/// temporary file in the same folder, then a rename.
pub fn save(path: &Path, vars: &VarMap, extra: &HashMap<String, Tensor>) -> Result<(), CheckpointError> {
    use std::io::Write;
    let p = path.display().to_string();
    let bytes = to_bytes(vars, extra, &p)?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let tmp = dir.join(alloc::format!(".{name}.tmp{}", std::process::id()));
    let fs = |e: std::io::Error| CheckpointError::Io { path: p.clone(), source: e.into() };
    {
        let mut f = std::fs::File::create(&tmp).map_err(fs)?;
        f.write_all(&bytes).map_err(fs)?;
        f.sync_all().map_err(fs)?;
    }
    std::fs::rename(&tmp, path).map_err(fs)?;
    Ok(())
}

/// Load the tensors of `path` into `vars`, refusing any mismatch of names, shapes or dtypes (nothing
/// is changed unless everything matches). Returns the tensors under [`OPTIMIZER_PREFIX`].
pub fn load(path: &Path, vars: &VarMap) -> Result<HashMap<String, Tensor>, CheckpointError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| CheckpointError::Io { path: p.clone(), source: e.into() })?;
    load_bytes(&bytes, &p, vars)
}

/// [`load`] from bytes in memory (e.g. fetched in the browser); `what` names the source in errors.
pub fn load_bytes(
    bytes: &[u8],
    what: &str,
    vars: &VarMap,
) -> Result<HashMap<String, Tensor>, CheckpointError> {
    let mut file = candle_core::safetensors::load_buffer(bytes, &Device::Cpu).map_err(io(what))?;
    let extra: HashMap<String, Tensor> = file
        .iter()
        .filter(|(k, _)| k.starts_with(OPTIMIZER_PREFIX))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    file.retain(|k, _| !k.starts_with(OPTIMIZER_PREFIX));
    let data = vars.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in &names {
        let var = &data[*name];
        let expected = var.dims().to_vec();
        let Some(t) = file.get(*name) else {
            return Err(CheckpointError::Missing {
                path: what.to_string(),
                name: name.to_string(),
                expected,
            });
        };
        if t.dims() != expected.as_slice() {
            return Err(CheckpointError::ShapeMismatch {
                path: what.to_string(),
                name: name.to_string(),
                expected,
                found: t.dims().to_vec(),
            });
        }
        if t.dtype() != var.dtype() {
            return Err(CheckpointError::DTypeMismatch {
                path: what.to_string(),
                name: name.to_string(),
                expected: var.dtype(),
                found: t.dtype(),
            });
        }
    }
    let mut extra_names: Vec<&String> = file.keys().filter(|k| !data.contains_key(*k)).collect();
    extra_names.sort();
    if let Some(name) = extra_names.first() {
        return Err(CheckpointError::Unexpected {
            path: what.to_string(),
            name: name.to_string(),
            found: file[*name].dims().to_vec(),
        });
    }
    for name in names {
        data[name].set(&file[name]).map_err(io(what))?;
    }
    Ok(extra)
}

/// 64-bit FNV-1a of a tensor name (the RNG stream of its initial values).
fn name_stream(name: &str) -> u64 {
    name.bytes().fold(0xcbf29ce484222325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100000001b3))
}

/// Initial values of `shape` for candle's `init` hint, drawn from `Pcg32::new(seed, fnv(name))`:
/// the same distributions as `Init::var` (uniform, normal, Kaiming with its fan and gain, constants).
pub fn init_tensor(
    shape: &Shape,
    init: Init,
    seed: u64,
    name: &str,
    dtype: DType,
    dev: &Device,
) -> CResult<Tensor> {
    let n = shape.elem_count();
    let mut rng = Pcg32::new(seed, name_stream(name));
    let v: Vec<f32> = match init {
        Init::Const(c) => alloc::vec![c as f32; n],
        Init::Uniform { lo, up } => (0..n).map(|_| (lo + (up - lo) * rng.uniform_f64()) as f32).collect(),
        Init::Randn { mean, stdev } => {
            (0..n).map(|_| (mean + stdev * f64::from(rng.normal_f32())) as f32).collect()
        }
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    (0..n).map(|_| (-b + 2.0 * b * rng.uniform_f64()) as f32).collect()
                }
                candle_nn::init::NormalOrUniform::Normal => {
                    (0..n).map(|_| (std * f64::from(rng.normal_f32())) as f32).collect()
                }
            }
        }
    };
    Tensor::from_vec(v, shape, dev)?.to_dtype(dtype)
}

struct SeededBackend {
    vars: VarMap,
    seed: u64,
}

impl SimpleBackend for SeededBackend {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> CResult<Tensor> {
        let mut data = self.vars.data().lock().expect("varmap lock");
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let var = Var::from_tensor(&init_tensor(&s, h, self.seed, name, dtype, dev)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> CResult<Tensor> {
        let data = self.vars.data().lock().expect("varmap lock");
        match data.get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("no variable `{name}`"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars.data().lock().expect("varmap lock").contains_key(name)
    }
}

/// A `VarBuilder` that creates missing variables in `vars` with seeded initial values.
pub fn seeded_var_builder(vars: &VarMap, seed: u64, dtype: DType, dev: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(SeededBackend { vars: vars.clone(), seed }), dtype, dev.clone())
}

/// Adam (Kingma & Ba 2015) without weight decay, over a model's variables in name order.
#[derive(Debug)]
pub struct Adam {
    params: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay (0.9).
    pub beta1: f64,
    /// Second-moment decay (0.999).
    pub beta2: f64,
    /// Denominator guard (1e-8).
    pub eps: f64,
}

impl Adam {
    /// Adam over every variable of `vars` with learning rate `lr`.
    pub fn new(vars: &VarMap, lr: f64) -> CResult<Self> {
        let mut params: Vec<(String, Var)> =
            vars.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        Self::from_vars(params, lr)
    }

    /// Adam over named variables.
    pub fn from_vars(params: Vec<(String, Var)>, lr: f64) -> CResult<Self> {
        // Separate zero buffers: the moments are updated in place.
        let zeros = || params.iter().map(|(_, v)| v.as_tensor().zeros_like()).collect::<CResult<Vec<_>>>();
        let (m, v) = (zeros()?, zeros()?);
        Ok(Self { params, m, v, step: 0, lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 })
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// One update from `grads`; variables without a gradient are left alone. Moments and weights
    /// are updated in place (three passes per tensor, no temporaries), with the arithmetic of the
    /// composed candle form `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
    /// `w ← w − lr·(m/c₁)/(√(v/c₂) + ε)` operation for operation, so the results are the same bits.
    pub fn step(&mut self, grads: &GradStore) -> CResult<()> {
        self.step += 1;
        let t = self.step as i32;
        let c1 = 1.0 - self.beta1.powi(t);
        let c2 = 1.0 - self.beta2.powi(t);
        for (i, (name, var)) in self.params.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            if g.dims() != var.dims() {
                candle_core::bail!(
                    "Adam: gradient of `{name}` is {:?}, the variable {:?}",
                    g.dims(),
                    var.dims()
                );
            }
            let g = g.contiguous()?;
            self.m[i].inplace_op2(&g, &Moment { decay: self.beta1, square: false })?;
            self.v[i].inplace_op2(&g, &Moment { decay: self.beta2, square: true })?;
            let apply = AdamApply { inv_c1: 1.0 / c1, inv_c2: 1.0 / c2, eps: self.eps, lr: self.lr };
            var.as_tensor().inplace_op3(&self.m[i], &self.v[i], &apply)?;
        }
        Ok(())
    }

    /// The moments and the step count as tensors named under [`OPTIMIZER_PREFIX`].
    pub fn state(&self) -> CResult<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.params.iter().enumerate() {
            // Copies: the live moments change in place at the next step.
            out.insert(alloc::format!("{OPTIMIZER_PREFIX}m.{name}"), self.m[i].copy()?);
            out.insert(alloc::format!("{OPTIMIZER_PREFIX}v.{name}"), self.v[i].copy()?);
        }
        // The step count as f64 (exact below 2^53).
        out.insert(alloc::format!("{OPTIMIZER_PREFIX}step"), Tensor::new(&[self.step as f64], &Device::Cpu)?);
        Ok(out)
    }

    /// Restore moments and step count saved by [`Adam::state`]; missing entries leave a fresh state.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) -> CResult<()> {
        for (i, (name, var)) in self.params.iter().enumerate() {
            if let Some(m) = state.get(&alloc::format!("{OPTIMIZER_PREFIX}m.{name}")) {
                self.m[i] = Self::moment(name, var, m)?;
            }
            if let Some(v) = state.get(&alloc::format!("{OPTIMIZER_PREFIX}v.{name}")) {
                self.v[i] = Self::moment(name, var, v)?;
            }
        }
        if let Some(s) = state.get(&alloc::format!("{OPTIMIZER_PREFIX}step")) {
            self.step = s.to_vec1::<f64>()?[0] as u64;
        }
        Ok(())
    }

    /// A saved moment as a private contiguous buffer of the variable's shape and dtype.
    fn moment(name: &str, var: &Var, saved: &Tensor) -> CResult<Tensor> {
        if saved.dims() != var.dims() {
            candle_core::bail!(
                "Adam state: moment of `{name}` is {:?}, the variable {:?}",
                saved.dims(),
                var.dims()
            );
        }
        saved.to_dtype(var.dtype())?.copy()
    }
}

/// `a·mul + add` in the element type: candle's affine, which the composed Adam used for every
/// scalar product (kept so that the in-place update gives the same bits).
#[inline]
fn affine<T: WithDType>(a: T, mul: T, add: T) -> T {
    a * mul + add
}

/// The element types Adam updates in place.
trait AdamFloat: WithDType {
    fn sqrt(self) -> Self;
    fn storage_mut(s: &mut CpuStorage) -> Option<&mut [Self]>;
}

impl AdamFloat for f32 {
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    fn storage_mut(s: &mut CpuStorage) -> Option<&mut [Self]> {
        match s {
            CpuStorage::F32(v) => Some(v),
            _ => None,
        }
    }
}

impl AdamFloat for f64 {
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn storage_mut(s: &mut CpuStorage) -> Option<&mut [Self]> {
        match s {
            CpuStorage::F64(v) => Some(v),
            _ => None,
        }
    }
}

fn contiguous_mut<'a, T: AdamFloat>(s: &'a mut CpuStorage, l: &Layout) -> CResult<&'a mut [T]> {
    let Some((a, b)) = l.contiguous_offsets() else { candle_core::bail!("Adam: state must be contiguous") };
    match T::storage_mut(s) {
        Some(v) => Ok(&mut v[a..b]),
        None => candle_core::bail!("Adam: weight and gradient dtypes differ"),
    }
}

fn contiguous_ref<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> CResult<&'a [T]> {
    let Some((a, b)) = l.contiguous_offsets() else { candle_core::bail!("Adam: input must be contiguous") };
    Ok(&s.as_slice::<T>()?[a..b])
}

/// In place on a moment: `m ← m·decay + g·(1 − decay)`, or with `g²` when `square`.
struct Moment {
    decay: f64,
    square: bool,
}

impl Moment {
    fn run<T: WithDType>(&self, m: &mut [T], g: &[T]) -> CResult<()> {
        if m.len() != g.len() {
            candle_core::bail!("Adam: moment of {} for a gradient of {}", m.len(), g.len());
        }
        let (d, e, zero) = (T::from_f64(self.decay), T::from_f64(1.0 - self.decay), T::from_f64(0.0));
        for (m, &g) in m.iter_mut().zip(g) {
            let g = if self.square { g * g } else { g };
            *m = affine(*m, d, zero) + affine(g, e, zero);
        }
        Ok(())
    }
}

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "adam-moment"
    }

    fn cpu_fwd(&self, dst: &mut CpuStorage, dst_l: &Layout, g: &CpuStorage, gl: &Layout) -> CResult<()> {
        match g {
            CpuStorage::F32(_) => self.run(contiguous_mut::<f32>(dst, dst_l)?, contiguous_ref::<f32>(g, gl)?),
            CpuStorage::F64(_) => self.run(contiguous_mut::<f64>(dst, dst_l)?, contiguous_ref::<f64>(g, gl)?),
            _ => candle_core::bail!("Adam: f32 or f64 only"),
        }
    }
}

/// In place on a weight: `w ← w − lr·(m·inv_c1)/(√(v·inv_c2) + ε)`.
struct AdamApply {
    inv_c1: f64,
    inv_c2: f64,
    eps: f64,
    lr: f64,
}

impl AdamApply {
    fn run<T: AdamFloat>(&self, w: &mut [T], m: &[T], v: &[T]) -> CResult<()> {
        if w.len() != m.len() || w.len() != v.len() {
            candle_core::bail!("Adam: weight of {} with moments of {} and {}", w.len(), m.len(), v.len());
        }
        let (c1, c2, eps, lr) =
            (T::from_f64(self.inv_c1), T::from_f64(self.inv_c2), T::from_f64(self.eps), T::from_f64(self.lr));
        let (zero, one) = (T::from_f64(0.0), T::from_f64(1.0));
        for ((w, &m), &v) in w.iter_mut().zip(m).zip(v) {
            let den = affine(AdamFloat::sqrt(affine(v, c2, zero)), one, eps);
            let upd = affine(m, c1, zero) / den;
            *w -= affine(upd, lr, zero);
        }
        Ok(())
    }
}

impl InplaceOp3 for AdamApply {
    fn name(&self) -> &'static str {
        "adam-apply"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        m: &CpuStorage,
        ml: &Layout,
        v: &CpuStorage,
        vl: &Layout,
    ) -> CResult<()> {
        match m {
            CpuStorage::F32(_) => self.run(
                contiguous_mut::<f32>(dst, dst_l)?,
                contiguous_ref::<f32>(m, ml)?,
                contiguous_ref::<f32>(v, vl)?,
            ),
            CpuStorage::F64(_) => self.run(
                contiguous_mut::<f64>(dst, dst_l)?,
                contiguous_ref::<f64>(m, ml)?,
                contiguous_ref::<f64>(v, vl)?,
            ),
            _ => candle_core::bail!("Adam: f32 or f64 only"),
        }
    }
}
