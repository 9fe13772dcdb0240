use numpy::{IntoPyArray, PyArray2, ndarray::Array2};
use pyo3::prelude::*;

use crate::arrays::{isometry, matrix3, rows};
use crate::errors::from_ransac;

/// `_core.project_points(points_N3, K_33, cam_from_world_44) -> (N, 2)` pixels, NaN behind.
#[pyfunction]
#[pyo3(name = "project_points")]
fn project_points_py<'py>(
    py: Python<'py>,
    points_N3: &Bound<'py, PyAny>,
    K_33: &Bound<'py, PyAny>,
    cam_from_world: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let points = rows::<3>(py, points_N3, "points")?;
    let k = ransac_core::Intrinsics::new(matrix3(py, K_33, "K")?).map_err(from_ransac)?;
    let pose = isometry(py, cam_from_world, "cam_from_world")?;
    let pixels = py
        .detach(|| ransac_core::project_points(&points, &k, &pose))
        .map_err(from_ransac)?;
    let flat: Vec<f64> = pixels.into_iter().flatten().collect();
    let out = Array2::from_shape_vec((flat.len() / 2, 2), flat).expect("two values per row");
    Ok(out.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(project_points_py, m)?)
}
