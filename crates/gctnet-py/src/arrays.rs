//! NumPy in and out. Inputs are read in place (any strides, float32 or float64) into the
//! library's own rows; anything that is not an array yet goes through `numpy.asarray`
//! first. Outputs are new float64, int64 or bool arrays.

use gctnet::geometry::{Correspondence, Intrinsics};
use gctnet::nalgebra::{Matrix3, Vector3};
use numpy::ndarray::{Array2, ArrayViewD, Ix2, Ix3};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArrayDyn, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::errors::{raise, Kind};

/// `obj` as a NumPy array (itself when it already is one).
fn as_ndarray<'py>(obj: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyUntypedArray>> {
    if let Ok(a) = obj.cast::<PyUntypedArray>() {
        return Ok(a.clone());
    }
    let py = obj.py();
    let a = py.import("numpy")?.call_method1("asarray", (obj,))?;
    a.cast_into::<PyUntypedArray>().map_err(|_| {
        raise(
            Kind::Input,
            format!("`{}`: not convertible to an array", obj),
        )
    })
}

/// Reads `obj` (float32 or float64, any strides) as f64 values in its own shape, passed
/// to `read` as a view. `what` names the argument in errors.
fn with_f64_view<T>(
    obj: &Bound<'_, PyAny>,
    what: &str,
    read: impl FnOnce(ArrayViewD<'_, f64>) -> PyResult<T>,
) -> PyResult<T> {
    let array = as_ndarray(obj)?;
    if let Ok(a) = array.cast::<PyArrayDyn<f64>>() {
        let ro = a.readonly();
        return read(ro.as_array());
    }
    if let Ok(a) = array.cast::<PyArrayDyn<f32>>() {
        let ro = a.readonly();
        let widened = ro.as_array().mapv(f64::from);
        return read(widened.view());
    }
    Err(raise(
        Kind::Input,
        format!(
            "{what}: expected a float32 or float64 array, got dtype {}",
            array.dtype()
        ),
    ))
}

fn shape_error(what: &str, expected: &str, shape: &[usize]) -> PyErr {
    raise(
        Kind::Input,
        format!("{what}: expected an array of shape {expected}, got shape {shape:?}"),
    )
}

/// One pair of correspondences, `[N, 4]` rows `(x1, y1, x2, y2)`.
pub fn correspondences(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<Correspondence>> {
    with_f64_view(obj, what, |v| {
        let v = v
            .into_dimensionality::<Ix2>()
            .ok()
            .filter(|v| v.ncols() == 4)
            .ok_or_else(|| shape_error(what, "[N, 4]", obj_shape(obj).as_slice()))?;
        Ok(v.rows()
            .into_iter()
            .map(|r| [r[0], r[1], r[2], r[3]])
            .collect())
    })
}

/// A batch `[B, N, 4]`, or a sequence of `[N_i, 4]` arrays (sizes may differ).
pub fn batch(obj: &Bound<'_, PyAny>) -> PyResult<Vec<Vec<Correspondence>>> {
    let is_array = obj.cast::<PyUntypedArray>().is_ok();
    if is_array {
        return with_f64_view(obj, "pairs", |v| {
            let v = v
                .into_dimensionality::<Ix3>()
                .ok()
                .filter(|v| v.shape()[2] == 4)
                .ok_or_else(|| shape_error("pairs", "[B, N, 4]", obj_shape(obj).as_slice()))?;
            Ok(v.outer_iter()
                .map(|pair| {
                    pair.rows()
                        .into_iter()
                        .map(|r| [r[0], r[1], r[2], r[3]])
                        .collect()
                })
                .collect())
        });
    }
    let mut pairs = Vec::new();
    for (i, item) in obj.try_iter()?.enumerate() {
        pairs.push(correspondences(&item?, &format!("pairs[{i}]"))?);
    }
    Ok(pairs)
}

/// A 1-D float array `[N]` of any length.
pub fn floats(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<f64>> {
    with_f64_view(obj, what, |v| {
        if v.ndim() != 1 {
            return Err(shape_error(what, "[N]", v.shape()));
        }
        Ok(v.iter().copied().collect())
    })
}

/// Side channels `[N, S]` of `n` correspondences, row-major.
pub fn side_channels(obj: &Bound<'_, PyAny>, n: usize) -> PyResult<Vec<f64>> {
    with_f64_view(obj, "sides", |v| {
        if v.ndim() != 2 || v.shape()[0] != n {
            return Err(shape_error("sides", &format!("[{n}, S]"), v.shape()));
        }
        Ok(v.iter().copied().collect())
    })
}

/// Per-correspondence scores `[N]`.
pub fn scores(obj: &Bound<'_, PyAny>, n: usize) -> PyResult<Vec<f64>> {
    per_correspondence(obj, "scores", n)
}

/// One float per correspondence, `what` naming the array in errors.
pub fn per_correspondence(obj: &Bound<'_, PyAny>, what: &str, n: usize) -> PyResult<Vec<f64>> {
    let values = floats(obj, what)?;
    if values.len() != n {
        return Err(raise(
            Kind::Input,
            format!(
                "{what}: {} values for {n} correspondences (one per correspondence)",
                values.len()
            ),
        ));
    }
    Ok(values)
}

/// Intrinsics from a 3x3 `K` or `(fx, fy, cx, cy)`.
pub fn intrinsics(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Intrinsics> {
    let k = with_f64_view(obj, what, |v| match v.shape() {
        [3, 3] => Ok(Matrix3::from_fn(|i, j| v[[i, j]])),
        [4] => Ok(Matrix3::new(
            v[[0]],
            0.0,
            v[[2]],
            0.0,
            v[[1]],
            v[[3]],
            0.0,
            0.0,
            1.0,
        )),
        shape => Err(shape_error(what, "[3, 3] or [4] (fx, fy, cx, cy)", shape)),
    })?;
    Intrinsics::from_matrix(&k).map_err(|e| raise(Kind::Input, format!("{what}: {e}")))
}

/// A rotation `[3, 3]`.
pub fn matrix3(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Matrix3<f64>> {
    with_f64_view(obj, what, |v| match v.shape() {
        [3, 3] => Ok(Matrix3::from_fn(|i, j| v[[i, j]])),
        shape => Err(shape_error(what, "[3, 3]", shape)),
    })
}

/// A 3-vector, `[3]` or `[3, 1]`.
pub fn vector3(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vector3<f64>> {
    with_f64_view(obj, what, |v| match v.shape() {
        [3] | [3, 1] => Ok(Vector3::from_iterator(v.iter().copied())),
        shape => Err(shape_error(what, "[3]", shape)),
    })
}

/// Booleans `[N]` (a bool array, or anything `numpy.asarray(..., bool)` accepts).
pub fn mask(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<bool>> {
    let py = obj.py();
    let a = py
        .import("numpy")?
        .call_method1("asarray", (obj, "bool"))?
        .cast_into::<PyArrayDyn<bool>>()
        .map_err(|_| raise(Kind::Input, format!("{what}: not a boolean array")))?;
    let ro = a.readonly();
    let v = ro.as_array();
    if v.ndim() != 1 {
        return Err(shape_error(what, "[N]", v.shape()));
    }
    Ok(v.iter().copied().collect())
}

fn obj_shape(obj: &Bound<'_, PyAny>) -> Vec<usize> {
    as_ndarray(obj)
        .map(|a| a.shape().to_vec())
        .unwrap_or_default()
}

/// `m` as a `[3, 3]` float64 array.
pub fn from_matrix3<'py>(py: Python<'py>, m: &Matrix3<f64>) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((3, 3), |(i, j)| m[(i, j)]).into_pyarray(py)
}

/// `v` as a `[3]` float64 array.
pub fn from_vector3<'py>(py: Python<'py>, v: &Vector3<f64>) -> Bound<'py, PyArray1<f64>> {
    PyArray1::from_slice(py, v.as_slice())
}

/// Indices as an int64 array.
pub fn from_indices<'py>(py: Python<'py>, idx: &[usize]) -> Bound<'py, PyArray1<i64>> {
    idx.iter()
        .map(|&i| i as i64)
        .collect::<Vec<_>>()
        .into_pyarray(py)
}

/// `[N, 4]` rows as a float64 array.
pub fn from_rows<'py>(py: Python<'py>, rows: &[[f64; 4]]) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((rows.len(), 4), |(i, j)| rows[i][j]).into_pyarray(py)
}
