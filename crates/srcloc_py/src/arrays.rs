//! numpy → Rust conversion with shape checks that name the argument.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::input_error;

/// `obj` as a contiguous numpy array of `dtype` (a numpy type name), converting any array
/// numpy can convert (another float width, non-contiguous).
pub fn as_contiguous<'py>(
    py: Python<'py>,
    obj: &Bound<'py, PyAny>,
    dtype: &str,
    arg: &str,
) -> PyResult<Bound<'py, PyAny>> {
    let np = py.import("numpy")?;
    np.call_method1("ascontiguousarray", (obj, np.getattr(dtype)?))
        .map_err(|e| input_error(arg, format!("cannot be read as a {dtype} array ({e})")))
}

/// `obj` as a read-only contiguous numpy array of `dtype` and of `T`'s rank (a
/// `PyReadonlyArray1<i64>`, …), or an error naming `arg`.
pub fn typed<'py, T>(
    py: Python<'py>,
    obj: &Bound<'py, PyAny>,
    dtype: &str,
    arg: &str,
) -> PyResult<T>
where
    T: for<'a> FromPyObject<'a, 'py>,
{
    as_contiguous(py, obj, dtype, arg)?
        .extract::<T>()
        .map_err(|_| input_error(arg, format!("must be a {dtype} array of its rank")))
}

/// Accepts any float array convertible to contiguous float64 (float32, non-contiguous).
pub fn as_f64_array<'py>(
    py: Python<'py>,
    obj: &Bound<'py, PyAny>,
    arg: &str,
) -> PyResult<Bound<'py, PyAny>> {
    as_contiguous(py, obj, "float64", arg)
}

/// An (N, C) float64 array as rows; `cols` is the required column count.
pub fn rows<const C: usize>(
    py: Python<'_>,
    obj: &Bound<'_, PyAny>,
    arg: &str,
) -> PyResult<Vec<[f64; C]>> {
    let arr = as_f64_array(py, obj, arg)?;
    let arr: PyReadonlyArray2<f64> = arr
        .extract()
        .map_err(|_| input_error(arg, format!("must be a 2-D array of shape (N, {C})")))?;
    let shape = arr.shape();
    if shape[1] != C {
        return Err(input_error(
            arg,
            format!("must have shape (N, {C}), got {shape:?}"),
        ));
    }
    let flat = arr.as_slice().map_err(|e| input_error(arg, e))?;
    Ok(flat
        .chunks_exact(C)
        .map(|chunk| chunk.try_into().expect("chunks_exact gives C values"))
        .collect())
}

fn fixed_matrix(py: Python<'_>, obj: &Bound<'_, PyAny>, arg: &str, n: usize) -> PyResult<Vec<f64>> {
    let arr = as_f64_array(py, obj, arg)?;
    let shape: Vec<usize> = arr
        .extract::<PyReadonlyArray2<f64>>()
        .map(|a| a.shape().to_vec())
        .or_else(|_| {
            arr.extract::<PyReadonlyArray1<f64>>()
                .map(|a| a.shape().to_vec())
        })
        .unwrap_or_default();
    let arr: PyReadonlyArray2<f64> = arr
        .extract()
        .ok()
        .filter(|_| shape == [n, n])
        .ok_or_else(|| input_error(arg, format!("must have shape ({n}, {n}), got {shape:?}")))?;
    Ok(arr.as_slice().map_err(|e| input_error(arg, e))?.to_vec())
}

/// A 3×3 matrix (row-major in numpy).
pub fn matrix3(py: Python<'_>, obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<Matrix3<f64>> {
    Ok(Matrix3::from_row_slice(&fixed_matrix(py, obj, arg, 3)?))
}

/// A 4×4 rigid transform; rejects a non-rotation block or a non-[0,0,0,1] last row.
pub fn isometry(py: Python<'_>, obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<Isometry3<f64>> {
    let m = Matrix4::from_row_slice(&fixed_matrix(py, obj, arg, 4)?);
    if m.iter().any(|v| !v.is_finite()) {
        return Err(input_error(arg, "contains NaN or inf"));
    }
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    let orthogonality = (r.transpose() * r - Matrix3::identity()).abs().max();
    let last_row_ok = m[(3, 0)] == 0.0 && m[(3, 1)] == 0.0 && m[(3, 2)] == 0.0 && m[(3, 3)] == 1.0;
    if orthogonality > 1e-6 || r.determinant() < 0.0 || !last_row_ok {
        return Err(input_error(arg, "is not a rigid transform [R t; 0 0 0 1]"));
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        rotation,
    ))
}
