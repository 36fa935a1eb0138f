//! Arrays across the boundary: numpy in (any array-like, converted to contiguous `float32` without a
//! copy when it already is one) and numpy out (a fresh array that owns its buffer, no second copy),
//! and the core's errors as Python `ValueError`s carrying the core's message.

use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// A core error (or any displayable one) as a `ValueError` with the same message.
pub fn value_error(e: impl core::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// `obj` as a C-contiguous `float32` numpy array (`numpy.ascontiguousarray(obj, dtype=float32)`:
/// no copy when it already is one).
fn contiguous_f32<'py>(obj: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    let np = obj.py().import("numpy")?;
    np.call_method1("ascontiguousarray", (obj, "float32"))
}

/// A 1-D array-like of floats (an action) as a vector; `what` names the argument in errors.
pub fn vector_arg(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<f32>> {
    let a = contiguous_f32(obj)?;
    let a = a.cast::<PyArray1<f32>>().map_err(|_| {
        let ndim = a.getattr("ndim").and_then(|n| n.extract::<usize>()).unwrap_or(0);
        PyValueError::new_err(format!("{what}: expected a 1-D array of floats, got {ndim} dimensions"))
    })?;
    let ro = a.readonly();
    Ok(ro.as_slice().map_err(value_error)?.to_vec())
}

/// An `(n, 3)` array-like of floats (a point cloud, metres) as points; `what` names the argument.
pub fn points_arg(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[f32; 3]>> {
    let a = contiguous_f32(obj)?;
    let a = a.cast::<PyArray2<f32>>().map_err(|_| {
        let ndim = a.getattr("ndim").and_then(|n| n.extract::<usize>()).unwrap_or(0);
        PyValueError::new_err(format!("{what}: expected an (n, 3) array of points, got {ndim} dimensions"))
    })?;
    let shape = a.shape();
    if shape[1] != 3 {
        return Err(PyValueError::new_err(format!(
            "{what}: expected an (n, 3) array of points, got shape ({}, {})",
            shape[0], shape[1]
        )));
    }
    let ro = a.readonly();
    let flat = ro.as_slice().map_err(value_error)?;
    Ok(flat.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
}

/// Points as a new `(n, 3)` `float32` array (one copy out of the simulator's buffer, which the next
/// step replaces).
pub fn points_out<'py>(py: Python<'py>, points: &[[f32; 3]]) -> Bound<'py, PyArray2<f32>> {
    let flat = points.as_flattened().to_vec();
    Array2::from_shape_vec((points.len(), 3), flat).expect("n × 3 values").into_pyarray(py)
}

/// `n × k` values as a new `(n, k)` array.
pub fn matrix_out<'py, T: numpy::Element>(
    py: Python<'py>,
    rows: usize,
    cols: usize,
    flat: Vec<T>,
) -> Bound<'py, PyArray2<T>> {
    Array2::from_shape_vec((rows, cols), flat).expect("rows × cols values").into_pyarray(py)
}

/// `a × b × c` values as a new `(a, b, c)` array.
pub fn tensor3_out<'py, T: numpy::Element>(
    py: Python<'py>,
    shape: (usize, usize, usize),
    flat: Vec<T>,
) -> Bound<'py, PyArray3<T>> {
    Array3::from_shape_vec(shape, flat).expect("a × b × c values").into_pyarray(py)
}

/// Values as a new 1-D array (the vector moves into numpy, no copy).
pub fn vector_out<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>) -> Bound<'py, PyArray1<T>> {
    Array1::from_vec(v).into_pyarray(py)
}
