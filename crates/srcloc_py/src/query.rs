//! `srcloc.localize` glue: everything after the networks (`query_core`), once per query.
//! A `QueryScene` holds a model's arrays, converted once; `localize_grid` takes one query's
//! network outputs as they are (contiguous arrays, read in place) and its options as one
//! `LocalizeConfig`.

use numpy::ndarray::{Array1, Array2};
use numpy::{
    IntoPyArray, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use query_core::confidence::{self, FEATURES, PROJECTED_FEATURES, TRACK_FEATURES};
use query_core::{
    Bank, Calibration, Evidence, FineMap, Localization, NetworkOutputs, ProjectedCalibration,
    QueryError, Scene,
};

use crate::arrays::{isometry, matrix3, rows, typed};
use crate::errors::{from_bank, from_ransac, input_error};
use crate::options::localize_options;

pub fn from_query(e: QueryError) -> PyErr {
    match e {
        QueryError::Option(e) => input_error(
            e.field,
            format!("must be {}", query_core::options::expected(e.field)),
        ),
        QueryError::InvalidInput { arg, reason } => input_error(arg, reason),
        QueryError::Ransac(e) => from_ransac(e),
        QueryError::Bank(e) => from_bank(e),
    }
}

/// `_core.QueryScene(leaf_candidates_LQ3, bank_codes_MK=None, bank_basis_CK=None,
/// bank_points_M3=None, bank_leaf_starts=None, bank_fine_MC=None, fine_stride_px=0)`: what
/// a model's queries are localized against — the leaves' candidates (NaN-padded), the
/// descriptor bank (all four arrays, or none), its rows' int8 fine descriptors on the
/// extractor's map of `fine_stride_px` (optional, for the feature-metric refinement) and
/// the fitted confidence calibrations.
#[pyclass(frozen, module = "srcloc._core")]
pub struct QueryScene {
    scene: Scene,
}

#[pymethods]
impl QueryScene {
    #[new]
    #[pyo3(signature = (leaf_candidates_LQ3, bank_codes_MK=None, bank_basis_CK=None,
                        bank_points_M3=None, bank_leaf_starts=None, bank_fine_MC=None,
                        fine_stride_px=0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        leaf_candidates_LQ3: &Bound<'_, PyAny>,
        bank_codes_MK: Option<&Bound<'_, PyAny>>,
        bank_basis_CK: Option<&Bound<'_, PyAny>>,
        bank_points_M3: Option<&Bound<'_, PyAny>>,
        bank_leaf_starts: Option<&Bound<'_, PyAny>>,
        bank_fine_MC: Option<&Bound<'_, PyAny>>,
        fine_stride_px: usize,
    ) -> PyResult<Self> {
        let candidates =
            typed::<PyReadonlyArray3<f64>>(py, leaf_candidates_LQ3, "float64", "leaf_candidates")?;
        let [_, q, three] = [
            candidates.shape()[0],
            candidates.shape()[1],
            candidates.shape()[2],
        ];
        if three != 3 {
            let shape = candidates.shape().to_vec();
            return Err(input_error(
                "leaf_candidates",
                format!("must have shape (L, q, 3), got {shape:?}"),
            ));
        }
        let points = candidates
            .as_slice()?
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]])
            .collect();
        let bank = match (
            bank_codes_MK,
            bank_basis_CK,
            bank_points_M3,
            bank_leaf_starts,
        ) {
            (Some(codes), Some(basis), Some(points), Some(starts)) => {
                Some(bank(py, codes, basis, points, starts)?)
            }
            (None, None, None, None) => None,
            _ => return Err(input_error("bank", "needs all four arrays or none")),
        };
        let bank = match (bank, bank_fine_MC) {
            (Some(bank), Some(fine)) => {
                let fine = typed::<PyReadonlyArray2<i8>>(py, fine, "int8", "bank_fine")?;
                let channels = fine.shape()[1];
                Some(
                    bank.with_fine(fine.as_slice()?, channels, fine_stride_px)
                        .map_err(from_query)?,
                )
            }
            (None, Some(_)) => return Err(input_error("bank_fine", "needs a bank")),
            (bank, None) => bank,
        };
        let projected = Some(ProjectedCalibration::default());
        let scene =
            Scene::new(points, q, bank, Calibration::default(), projected).map_err(from_query)?;
        Ok(Self { scene })
    }

    /// Number of leaves.
    #[getter]
    fn n_leaves(&self) -> usize {
        self.scene.n_leaves()
    }
}

fn bank(
    py: Python<'_>,
    codes: &Bound<'_, PyAny>,
    basis: &Bound<'_, PyAny>,
    points: &Bound<'_, PyAny>,
    starts: &Bound<'_, PyAny>,
) -> PyResult<Bank> {
    let codes = typed::<PyReadonlyArray2<i8>>(py, codes, "int8", "bank_codes")?;
    let basis = typed::<PyReadonlyArray2<f32>>(py, basis, "float32", "bank_basis")?;
    let starts = typed::<PyReadonlyArray1<i64>>(py, starts, "int64", "bank_leaf_starts")?;
    let points = rows::<3>(py, points, "bank_points")?;
    let channels = basis.shape()[0];
    if codes.shape()[1] != basis.shape()[1] {
        return Err(input_error(
            "bank_codes",
            format!(
                "has {} columns, the basis {}",
                codes.shape()[1],
                basis.shape()[1]
            ),
        ));
    }
    let starts = starts
        .as_slice()?
        .iter()
        .map(|&s| usize::try_from(s).unwrap_or(usize::MAX))
        .collect();
    Bank::decode(
        codes.as_slice()?,
        basis.as_slice()?.to_vec(),
        channels,
        points,
        starts,
    )
    .map_err(from_query)
}

/// `_core.decode_bank_rows(codes_MK, basis_CK) -> (M, C) float32`: the unit descriptors
/// of a bank's int8 codes in its orthonormal basis (`query_core::scene::decode_rows`, the
/// decoding every query uses).
#[pyfunction]
#[pyo3(signature = (codes_MK, basis_CK))]
fn decode_bank_rows<'py>(
    py: Python<'py>,
    codes_MK: &Bound<'py, PyAny>,
    basis_CK: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let codes = typed::<PyReadonlyArray2<i8>>(py, codes_MK, "int8", "codes_MK")?;
    let basis = typed::<PyReadonlyArray2<f32>>(py, basis_CK, "float32", "basis_CK")?;
    let (m, k, c) = (codes.shape()[0], codes.shape()[1], basis.shape()[0]);
    if basis.shape()[1] != k || k == 0 || c == 0 {
        return Err(input_error(
            "basis_CK",
            format!("must have shape (C, {k}), got {:?}", basis.shape()),
        ));
    }
    let (codes, basis) = (codes.as_slice()?, basis.as_slice()?);
    let rows = py.detach(|| query_core::scene::decode_rows(codes, basis, c));
    let out = Array2::from_shape_vec((m, c), rows).expect("M rows of C");
    Ok(out.into_pyarray(py).into_any())
}

/// `_core.sample_fine_map(fine_HWC, stride_px, pixels_N2) -> (N, C) float32`: a fine map's
/// unit vectors bilinearly sampled at image pixels (u, v), as the feature-metric refinement
/// samples the query's (`query_core::featuremetric::sample_map`).
#[pyfunction]
#[pyo3(signature = (fine_HWC, stride_px, pixels_N2))]
fn sample_fine_map<'py>(
    py: Python<'py>,
    fine_HWC: &Bound<'py, PyAny>,
    stride_px: usize,
    pixels_N2: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let fine = typed::<PyReadonlyArray3<f32>>(py, fine_HWC, "float32", "fine_HWC")?;
    let pixels = rows::<2>(py, pixels_N2, "pixels_N2")?;
    let map = FineMap {
        data_hwc: fine.as_slice()?,
        hwc: [fine.shape()[0], fine.shape()[1], fine.shape()[2]],
        stride_px,
    };
    if let Some(problem) = map.shape_problem() {
        return Err(input_error("fine_HWC", problem));
    }
    let out = query_core::featuremetric::sample_map(&map, &pixels);
    let out = Array2::from_shape_vec((pixels.len(), map.hwc[2]), out).expect("N rows of C");
    Ok(out.into_pyarray(py).into_any())
}

/// `_core.localize_grid(scene, features_CHW, leaf_N, prob_N, K_33, config, fine_HWC=None,
/// fine_stride_px=0) -> dict`: the pose of one query from its network outputs at the
/// working size (float32 features, int64 leaves, float32 probabilities, and optionally the
/// extractor's fine map of `fine_stride_px`, `(H/s, W/s, c)` float32 unit vectors; read in
/// place when contiguous) and K scaled to it, with the options of `config` (a
/// `LocalizeConfig`). The keys are those of `srcloc.localize.Localization`; `timings_ms`
/// holds the stages after the networks.
#[pyfunction]
#[pyo3(signature = (scene, features_CHW, leaf_N, prob_N, K_33, config, fine_HWC=None,
                    fine_stride_px=0))]
#[allow(clippy::too_many_arguments)]
fn localize_grid<'py>(
    py: Python<'py>,
    scene: &QueryScene,
    features_CHW: &Bound<'py, PyAny>,
    leaf_N: &Bound<'py, PyAny>,
    prob_N: &Bound<'py, PyAny>,
    K_33: &Bound<'py, PyAny>,
    config: &Bound<'py, PyAny>,
    fine_HWC: Option<&Bound<'py, PyAny>>,
    fine_stride_px: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let options = localize_options(config)?;
    let features = typed::<PyReadonlyArray3<f32>>(py, features_CHW, "float32", "features")?;
    let leaf = typed::<PyReadonlyArray1<i64>>(py, leaf_N, "int64", "leaf")?;
    let prob = typed::<PyReadonlyArray1<f32>>(py, prob_N, "float32", "prob")?;
    let fine = fine_HWC
        .map(|f| typed::<PyReadonlyArray3<f32>>(py, f, "float32", "fine"))
        .transpose()?;
    let k = matrix3(py, K_33, "K")?;
    let shape = features.shape();
    let outputs = NetworkOutputs {
        features_chw: features.as_slice()?,
        grid_chw: [shape[0], shape[1], shape[2]],
        leaf: leaf.as_slice()?,
        prob: prob.as_slice()?,
        fine: fine
            .as_ref()
            .map(|f| fine_map(f, fine_stride_px))
            .transpose()?,
    };
    let found = py
        .detach(|| query_core::localize(&scene.scene, &outputs, &k, &options))
        .map_err(from_query)?;
    localization_dict(py, found)
}

/// `_core.track_fine(scene, fine_HWC, fine_stride_px, K_33, config, prior_cam_to_world)
/// -> dict`: one video frame's pose from `prior_cam_to_world` (4 × 4, rigid) and the
/// extractor's fine map alone (`query_core::track`), K at the working size, the options of
/// `config`; the keys are those of `srcloc.localize.Localization`.
#[pyfunction]
#[pyo3(signature = (scene, fine_HWC, fine_stride_px, K_33, config, prior_cam_to_world))]
fn track_fine<'py>(
    py: Python<'py>,
    scene: &QueryScene,
    fine_HWC: &Bound<'py, PyAny>,
    fine_stride_px: usize,
    K_33: &Bound<'py, PyAny>,
    config: &Bound<'py, PyAny>,
    prior_cam_to_world: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyDict>> {
    let options = localize_options(config)?;
    let fine = typed::<PyReadonlyArray3<f32>>(py, fine_HWC, "float32", "fine")?;
    let map = fine_map(&fine, fine_stride_px)?;
    let k = matrix3(py, K_33, "K")?;
    let prior = isometry(py, prior_cam_to_world, "prior_cam_to_world")?;
    let found = py
        .detach(|| query_core::track(&scene.scene, &map, &k, &prior, &options))
        .map_err(from_query)?;
    localization_dict(py, found)
}

/// The fine map a contiguous `(H, W, C)` float32 array is, at `stride_px`.
fn fine_map<'a>(fine: &'a PyReadonlyArray3<'_, f32>, stride_px: usize) -> PyResult<FineMap<'a>> {
    Ok(FineMap {
        data_hwc: fine.as_slice()?,
        hwc: [fine.shape()[0], fine.shape()[1], fine.shape()[2]],
        stride_px,
    })
}

fn pose<'py>(py: Python<'py>, m: Option<nalgebra::Matrix4<f64>>) -> Py<PyAny> {
    m.map_or_else(
        || py.None(),
        |m| {
            Array2::from_shape_fn((4, 4), |(r, c)| m[(r, c)])
                .into_pyarray(py)
                .into_any()
                .unbind()
        },
    )
}

fn localization_dict(py: Python<'_>, found: Localization) -> PyResult<Bound<'_, PyDict>> {
    let out = PyDict::new(py);
    out.set_item("cam_to_world", pose(py, found.cam_to_world))?;
    out.set_item(
        "estimated_cam_to_world",
        pose(py, found.estimated_cam_to_world),
    )?;
    out.set_item("n_inliers", found.n_inliers)?;
    out.set_item("inliers", Array1::from(found.inliers).into_pyarray(py))?;
    out.set_item("score", found.score)?;
    out.set_item("confidence", found.confidence)?;
    out.set_item("evidence", pythonize::pythonize(py, &found.evidence)?)?;
    out.set_item("intrinsics_suspect", found.intrinsics_suspect)?;
    let t = found.timings;
    let timings = PyDict::new(py);
    timings.set_item("ransac", t.ransac_ms)?;
    timings.set_item("match", t.match_ms)?;
    timings.set_item("confidence", t.confidence_ms)?;
    timings.set_item("total", t.total_ms)?;
    out.set_item("timings_ms", timings)?;
    Ok(out)
}

/// An evidence dict (`Localization.evidence`: every key, nothing else) as [`Evidence`].
fn evidence_of(evidence: &Bound<'_, PyAny>) -> PyResult<Evidence> {
    pythonize::depythonize(evidence).map_err(|e| input_error("evidence", e))
}

/// `_core.confidence_calibration() -> dict`: the fitted calibrations
/// (`query_core::confidence`): `features`, `coefficients`, `projected_features`,
/// `projected_coefficients`, `track_features`, `track_coefficients`, `spread_blocks`.
#[pyfunction]
fn confidence_calibration(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let out = PyDict::new(py);
    out.set_item("features", FEATURES.to_vec())?;
    out.set_item(
        "coefficients",
        PyDict::from_sequence(&confidence::FITTED.to_vec().into_pyobject(py)?)?,
    )?;
    out.set_item("projected_features", PROJECTED_FEATURES.to_vec())?;
    let projected = confidence::PROJECTED_FITTED.to_vec().into_pyobject(py)?;
    out.set_item("projected_coefficients", PyDict::from_sequence(&projected)?)?;
    out.set_item("track_features", TRACK_FEATURES.to_vec())?;
    let track = confidence::TRACK_FITTED.to_vec().into_pyobject(py)?;
    out.set_item("track_coefficients", PyDict::from_sequence(&track)?)?;
    out.set_item("spread_blocks", confidence::SPREAD_BLOCKS.to_vec())?;
    Ok(out)
}

/// `_core.confidence_features(evidence) -> (list, list, list)`: the values of `FEATURES`,
/// `PROJECTED_FEATURES` and `TRACK_FEATURES` of an evidence dict (`Localization.evidence`),
/// in order.
#[pyfunction]
fn confidence_features(evidence: &Bound<'_, PyAny>) -> PyResult<(Vec<f64>, Vec<f64>, Vec<f64>)> {
    let ev = evidence_of(evidence)?;
    let values = |names: &[&str]| {
        names
            .iter()
            .map(|n| confidence::feature(&ev, n).expect("a known feature"))
            .collect()
    };
    Ok((
        values(&FEATURES),
        values(&PROJECTED_FEATURES),
        values(&TRACK_FEATURES),
    ))
}

/// `_core.confidence_of(evidence) -> (float, float, float)`: the fitted calibrations'
/// probabilities of an evidence dict, the match refinement's, the projected match's and the
/// tracked step's.
#[pyfunction]
fn confidence_of(evidence: &Bound<'_, PyAny>) -> PyResult<(f64, f64, f64)> {
    let ev = evidence_of(evidence)?;
    Ok((
        confidence::confidence(&Calibration::default(), &ev),
        confidence::projected_confidence(&ProjectedCalibration::default(), &ev),
        confidence::track_confidence(&ev),
    ))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<QueryScene>()?;
    m.add("GRID_STRIDE", query_core::GRID_STRIDE)?;
    m.add("MIN_QUERY_SIDE_PX", query_core::MIN_QUERY_SIDE_PX)?;
    m.add_function(wrap_pyfunction!(decode_bank_rows, m)?)?;
    m.add_function(wrap_pyfunction!(localize_grid, m)?)?;
    m.add_function(wrap_pyfunction!(track_fine, m)?)?;
    m.add_function(wrap_pyfunction!(sample_fine_map, m)?)?;
    m.add_function(wrap_pyfunction!(confidence_calibration, m)?)?;
    m.add_function(wrap_pyfunction!(confidence_features, m)?)?;
    m.add_function(wrap_pyfunction!(confidence_of, m)?)
}
