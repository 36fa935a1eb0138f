//! `dexdeform._core`: the dexdeform-rs core from Python (PyO3, abi3). The tasks as environments
//! ([`env::PyEnv`]), the Sinkhorn score, and the trajectory and PLY formats; the Gymnasium
//! environments are written in Python on top of these (`dexdeform/envs.py`).

mod convert;
mod env;

use std::path::PathBuf;

use dexdeform_core::hand::NUM_JOINTS;
use dexdeform_core::io::{ply, trajectory::Trajectory};
use dexdeform_core::metric::sinkhorn::{score_against, SinkhornParams};
use dexdeform_core::task::TaskKind;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use convert::{matrix_out, points_arg, points_out, tensor3_out, value_error, vector_out};

/// The debiased Sinkhorn divergence between two point clouds (metres), geomloss's
/// ``SamplesLoss("sinkhorn", p=1, blur=blur, scaling=scaling)`` as DexDeform calls it: the task's
/// score. ``points`` > 0 scores seeded subsamples of that many points per cloud (the reward's
/// recipe), 0 the full clouds. Releases the GIL.
#[pyfunction]
#[pyo3(signature = (a, b, points=0, blur=1e-4, scaling=0.5))]
fn sinkhorn(
    py: Python<'_>,
    a: &Bound<'_, PyAny>,
    b: &Bound<'_, PyAny>,
    points: usize,
    blur: f64,
    scaling: f64,
) -> PyResult<f64> {
    let a = points_arg(a, "a")?;
    let b = points_arg(b, "b")?;
    let params = SinkhornParams { blur, scaling, ..SinkhornParams::default() };
    params.validate().map_err(value_error)?;
    py.detach(|| score_against(&a, &b, points, &params)).map_err(value_error)
}

/// Every task and its variants, in the paper's table order: ``[("folding", ["front", …]), …]``.
#[pyfunction]
fn tasks() -> Vec<(&'static str, Vec<&'static str>)> {
    TaskKind::ALL.iter().map(|k| (k.name(), k.variants().to_vec())).collect()
}

/// Facts of a task without building its scene: ``{"action_dim", "horizon", "hands", "objects",
/// "particles", "variants"}`` (``particles``: the task's default count per object).
#[pyfunction]
fn task_info<'py>(py: Python<'py>, task: &str) -> PyResult<Bound<'py, PyDict>> {
    let kind = env::task_kind(task)?;
    let spec = kind.spec();
    let d = PyDict::new(py);
    d.set_item("action_dim", spec.action_dim())?;
    d.set_item("horizon", spec.horizon)?;
    d.set_item("hands", spec.hand_count())?;
    d.set_item("objects", spec.objects.len())?;
    d.set_item("particles", spec.objects.iter().map(|o| o.particles).collect::<Vec<_>>())?;
    d.set_item("variants", kind.variants().to_vec())?;
    Ok(d)
}

fn read_bytes(path: &PathBuf) -> PyResult<Vec<u8>> {
    std::fs::read(path).map_err(PyErr::from)
}

/// Read and validate a trajectory ``.npz`` (as ``dexdeform demos`` / ``eval`` / ``trajopt`` write
/// them). Returns a dict of arrays — ``actions (T, A)``, ``qpos (T+1, H, 24)``, ``base (T+1, H, 7)``,
/// ``collider_poses (T+1, K, 7)``, ``frame_steps (F,)``, ``particles (F, N, 3)``, ``objects (N,)``,
/// ``final_x``/``final_v (N, 3)``, ``final_F``/``final_C (N, 3, 3)`` — and ``meta``, the metadata as
/// a JSON string (``dexdeform.load_trajectory`` parses it). A malformed file raises ``ValueError``
/// naming the field.
#[pyfunction]
fn read_trajectory<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let bytes = read_bytes(&path)?;
    let t = py
        .detach(|| Trajectory::from_npz(&bytes))
        .map_err(|e| PyValueError::new_err(format!("reading trajectory {}: {e}", path.display())))?;
    let steps = t.steps();
    let hands = t.hands.first().map_or(0, Vec::len);
    let colliders = t.collider_poses.first().map_or(0, Vec::len);
    let n = t.objects.len();
    let d = PyDict::new(py);
    d.set_item("actions", matrix_out(py, steps, t.action_dim, t.actions.clone()))?;
    let qpos: Vec<f32> = t.hands.iter().flat_map(|s| s.iter().flat_map(|h| h.qpos)).collect();
    d.set_item("qpos", tensor3_out(py, (t.hands.len(), hands, NUM_JOINTS), qpos))?;
    let base: Vec<f32> = t
        .hands
        .iter()
        .flat_map(|s| {
            s.iter().flat_map(|h| {
                let (p, q) = (h.base.position, h.base.rotation);
                [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
            })
        })
        .collect();
    d.set_item("base", tensor3_out(py, (t.hands.len(), hands, 7), base))?;
    let poses: Vec<f32> = t.collider_poses.iter().flatten().flatten().copied().collect();
    d.set_item("collider_poses", tensor3_out(py, (t.collider_poses.len(), colliders, 7), poses))?;
    d.set_item("frame_steps", vector_out(py, t.frame_steps.iter().map(|&s| s as i64).collect()))?;
    let frames: Vec<f32> = t.frames.iter().flat_map(|f| f.as_flattened().iter().copied()).collect();
    d.set_item("particles", tensor3_out(py, (t.frames.len(), n, 3), frames))?;
    d.set_item("objects", vector_out(py, t.objects.clone()))?;
    d.set_item("final_x", points_out(py, &t.final_state.x))?;
    d.set_item("final_v", points_out(py, &t.final_state.v))?;
    d.set_item("final_F", tensor3_out(py, (n, 3, 3), t.final_state.f.as_flattened().to_vec()))?;
    d.set_item("final_C", tensor3_out(py, (n, 3, 3), t.final_state.c.as_flattened().to_vec()))?;
    let meta = serde_json::to_string(&t.meta).map_err(value_error)?;
    d.set_item("meta", meta)?;
    Ok(d)
}

/// Read a ``.ply`` point cloud (ASCII or binary; float or double ``x, y, z``, optional ``label``):
/// ``(points (n, 3) float32, labels (n,) uint8 or None)``.
#[pyfunction]
#[allow(clippy::type_complexity)]
fn read_ply<'py>(
    py: Python<'py>,
    path: PathBuf,
) -> PyResult<(Bound<'py, numpy::PyArray2<f32>>, Option<Bound<'py, numpy::PyArray1<u8>>>)> {
    let bytes = read_bytes(&path)?;
    let c =
        ply::read(&bytes).map_err(|e| PyValueError::new_err(format!("reading {}: {e}", path.display())))?;
    let labels = (!c.labels.is_empty()).then(|| vector_out(py, c.labels));
    Ok((points_out(py, &c.points), labels))
}

/// Write a point cloud as binary little-endian ``.ply`` (``float x, y, z`` and, given ``labels``,
/// ``uchar label``), atomically (a temporary file in the same folder, then a rename).
#[pyfunction]
#[pyo3(signature = (path, points, labels=None))]
fn write_ply(path: PathBuf, points: &Bound<'_, PyAny>, labels: Option<Vec<u8>>) -> PyResult<()> {
    let points = points_arg(points, "points")?;
    let labels = labels.unwrap_or_default();
    if !labels.is_empty() && labels.len() != points.len() {
        return Err(PyValueError::new_err(format!(
            "labels: {} labels for {} points",
            labels.len(),
            points.len()
        )));
    }
    let bytes = ply::write(&ply::PointCloud { points, labels });
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp{}", std::process::id()));
    std::fs::write(&tmp, &bytes)?;
    std::fs::rename(&tmp, &path)?;
    Ok(())
}

/// Use ``n`` worker threads for the simulator's parallel kernels (results do not depend on it).
/// Call it once, before the first environment is built; later calls raise ``ValueError``. Without
/// it: ``RAYON_NUM_THREADS``, else one per core.
#[pyfunction]
fn set_num_threads(n: usize) -> PyResult<()> {
    if n == 0 {
        return Err(PyValueError::new_err("set_num_threads: n must be at least 1"));
    }
    rayon::ThreadPoolBuilder::new().num_threads(n).build_global().map_err(value_error)
}

/// The core from Python: the DexDeform tasks as environments, the Sinkhorn score, the file formats.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("HAND_LABEL", dexdeform_core::task::HAND_LABEL)?;
    m.add_class::<env::PyEnv>()?;
    m.add_class::<env::PyEnvState>()?;
    m.add_function(wrap_pyfunction!(sinkhorn, m)?)?;
    m.add_function(wrap_pyfunction!(tasks, m)?)?;
    m.add_function(wrap_pyfunction!(task_info, m)?)?;
    m.add_function(wrap_pyfunction!(read_trajectory, m)?)?;
    m.add_function(wrap_pyfunction!(read_ply, m)?)?;
    m.add_function(wrap_pyfunction!(write_ply, m)?)?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    Ok(())
}
