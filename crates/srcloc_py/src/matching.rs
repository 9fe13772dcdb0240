//! `srcloc.matching` glue: the most similar bank cell of each pixel's leaf.

use descriptor_bank::{LeafBank, PosedCamera, ProjectedOptions, QueryGrid};
use numpy::ndarray::Array1;
use numpy::{
    IntoPyArray, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::arrays::{isometry, matrix3, rows, typed};
use crate::errors::{from_bank, input_error};

/// `_core.match_in_leaves(query_NC, leaf_N, bank_MC, leaf_starts) -> (N,) int64`: the bank
/// row of the largest dot product within each pixel's leaf, −1 for a negative or empty leaf.
#[pyfunction]
#[pyo3(signature = (query_NC, leaf_N, bank_MC, leaf_starts))]
fn match_in_leaves<'py>(
    py: Python<'py>,
    query_NC: &Bound<'py, PyAny>,
    leaf_N: &Bound<'py, PyAny>,
    bank_MC: &Bound<'py, PyAny>,
    leaf_starts: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let query = typed::<PyReadonlyArray2<f32>>(py, query_NC, "float32", "query_NC")?;
    let leaf = typed::<PyReadonlyArray1<i64>>(py, leaf_N, "int64", "leaf_N")?;
    let bank = typed::<PyReadonlyArray2<f32>>(py, bank_MC, "float32", "bank_MC")?;
    let starts = typed::<PyReadonlyArray1<i64>>(py, leaf_starts, "int64", "leaf_starts")?;
    let (c, m) = (bank.shape()[1], bank.shape()[0]);
    if query.shape()[1] != c || query.shape()[0] != leaf.shape()[0] {
        return Err(input_error(
            "query_NC",
            format!(
                "must have shape ({}, {c}) to match leaf_N and bank_MC, got {:?}",
                leaf.shape()[0],
                query.shape()
            ),
        ));
    }
    let starts: Vec<usize> = starts
        .as_slice()?
        .iter()
        .map(|&s| usize::try_from(s).unwrap_or(usize::MAX).min(m + 1))
        .collect();
    let (q, l, b) = (query.as_slice()?, leaf.as_slice()?, bank.as_slice()?);
    let best = py
        .detach(|| LeafBank::new(b, &starts, c).and_then(|bank| bank.best_cells(q, l)))
        .map_err(from_bank)?;
    let out: Array1<i64> = best.iter().map(|b| b.map_or(-1, |i| i as i64)).collect();
    Ok(out.into_pyarray(py).into_any())
}

/// `_core.match_projected(query_HWC, bank_MC, points_M3, K_33, cam_from_world, stride_px,
/// radius_cells) -> (H · W,) int64`: for each query grid cell (row-major), the bank row of
/// the largest dot product among those whose point the pose projects within `radius_cells`
/// cells of it and that pass the depth test of `descriptor_bank::ProjectedOptions`'
/// defaults; −1 for none (`descriptor_bank::best_projected_cells`).
#[pyfunction]
#[pyo3(signature = (query_HWC, bank_MC, points_M3, K_33, cam_from_world, stride_px, radius_cells))]
#[allow(clippy::too_many_arguments)]
fn match_projected<'py>(
    py: Python<'py>,
    query_HWC: &Bound<'py, PyAny>,
    bank_MC: &Bound<'py, PyAny>,
    points_M3: &Bound<'py, PyAny>,
    K_33: &Bound<'py, PyAny>,
    cam_from_world: &Bound<'py, PyAny>,
    stride_px: f64,
    radius_cells: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let query = typed::<PyReadonlyArray3<f32>>(py, query_HWC, "float32", "query_HWC")?;
    let bank = typed::<PyReadonlyArray2<f32>>(py, bank_MC, "float32", "bank_MC")?;
    let points = rows::<3>(py, points_M3, "points_M3")?;
    let (m, c) = (bank.shape()[0], bank.shape()[1]);
    if points.len() != m {
        return Err(input_error(
            "points_M3",
            format!("must have {m} rows to match bank_MC, got {}", points.len()),
        ));
    }
    let [gh, gw, qc] = [query.shape()[0], query.shape()[1], query.shape()[2]];
    if qc != c {
        return Err(input_error(
            "query_HWC",
            format!(
                "must have {c} channels to match bank_MC, got {:?}",
                query.shape()
            ),
        ));
    }
    let k = matrix3(py, K_33, "K")?;
    let pose = isometry(py, cam_from_world, "cam_from_world")?.to_homogeneous();
    let camera = PosedCamera {
        k_33: std::array::from_fn(|i| k[(i / 3, i % 3)]),
        cam_from_world_34: std::array::from_fn(|i| pose[(i / 4, i % 4)]),
    };
    let options = ProjectedOptions {
        radius_cells,
        ..ProjectedOptions::default()
    };
    let (q, b) = (query.as_slice()?, bank.as_slice()?);
    let best = py
        .detach(|| {
            let query = QueryGrid {
                descriptors: q,
                grid_hw: [gh, gw],
                stride_px,
            };
            descriptor_bank::best_projected_cells(b, &points, c, &query, &camera, &options)
        })
        .map_err(from_bank)?;
    let out: Array1<i64> = best.iter().map(|b| b.map_or(-1, |i| i as i64)).collect();
    Ok(out.into_pyarray(py).into_any())
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(match_in_leaves, m)?)?;
    m.add_function(wrap_pyfunction!(match_projected, m)?)
}
