//! `srcloc.pnp` glue: one-to-many PnP-RANSAC, refinement, the synthetic generator.

use nalgebra::Isometry3;
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use ransac_core::synthetic::{SyntheticOptions, synthetic_problem};
use ransac_core::{
    Correspondences, Estimate, Intrinsics, MAX_CANDIDATES, RansacOptions, RefineOptions,
};

use crate::arrays::{as_f64_array, isometry, matrix3, rows};
use crate::errors::{from_ransac, input_error};
use crate::options::Fields;

/// Candidates as `(N, 3)` (one per pixel) or `(N, q, 3)`: flat rows and q.
fn candidate_rows(
    py: Python<'_>,
    obj: &Bound<'_, PyAny>,
    n_pixels: usize,
) -> PyResult<(Vec<[f64; 3]>, usize)> {
    const ARG: &str = "candidates";
    let arr = as_f64_array(py, obj, ARG)?;
    let arr: PyReadonlyArrayDyn<f64> = arr
        .extract()
        .map_err(|_| input_error(ARG, "must be a float array of shape (N, 3) or (N, q, 3)"))?;
    let shape = arr.shape().to_vec();
    let q = match shape.as_slice() {
        [_, 3] => 1,
        [_, q, 3] => *q,
        _ => {
            return Err(input_error(
                ARG,
                format!("must have shape (N, 3) or (N, q, 3), got {shape:?}"),
            ));
        }
    };
    if shape[0] != n_pixels {
        return Err(input_error(
            ARG,
            format!("has {} rows but pixels has {n_pixels}", shape[0]),
        ));
    }
    if q == 0 || q > MAX_CANDIDATES {
        return Err(input_error(
            ARG,
            format!("must have 1..={MAX_CANDIDATES} candidates per pixel, got q = {q}"),
        ));
    }
    let flat = arr.as_slice().map_err(|e| input_error(ARG, e))?;
    let rows = flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    Ok((rows, q))
}

fn problem(
    py: Python<'_>,
    pixels_N2: &Bound<'_, PyAny>,
    candidates: &Bound<'_, PyAny>,
    K_33: &Bound<'_, PyAny>,
) -> PyResult<(Correspondences, Intrinsics)> {
    let pixels = rows::<2>(py, pixels_N2, "pixels")?;
    let (cands, q) = candidate_rows(py, candidates, pixels.len())?;
    let k = Intrinsics::new(matrix3(py, K_33, "K")?).map_err(from_ransac)?;
    let corr = py
        .detach(|| Correspondences::new(&pixels, &cands, q))
        .map_err(from_ransac)?;
    Ok((corr, k))
}

/// What a RANSAC option must be, before its bounds (`RansacOptions::validate` checks those).
fn ransac_expected(field: &str) -> String {
    match field {
        "threshold_px" | "soft_px" | "cauchy_px" => "must be a number",
        "num_threads" => "must be an integer >= 1 or None",
        _ => "must be an integer >= 0",
    }
    .into()
}

/// The refinement options of an options dict (keys of `srcloc.pnp.refine`).
fn refine_options(f: &Fields<'_, '_>) -> PyResult<RefineOptions> {
    Ok(RefineOptions {
        threshold_px: f.number("threshold_px")?,
        refine_iters: f.count("refine_iters")?,
        soft_px: f.number("soft_px")?,
        cauchy_px: f.number("cauchy_px")?,
    })
}

fn pose_array<'py>(py: Python<'py>, pose: &Isometry3<f64>) -> Bound<'py, PyAny> {
    let m = pose.to_homogeneous();
    Array2::from_shape_fn((4, 4), |(r, c)| m[(r, c)])
        .into_pyarray(py)
        .into_any()
}

fn estimate_dict<'py>(py: Python<'py>, est: Estimate) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    match &est.cam_from_world {
        Some(pose) => out.set_item("cam_from_world", pose_array(py, pose))?,
        None => out.set_item("cam_from_world", py.None())?,
    }
    out.set_item("inliers", Array1::from(est.inliers).into_pyarray(py))?;
    out.set_item("n_inliers", est.n_inliers)?;
    out.set_item("score", est.score)?;
    out.set_item(
        "best_candidate",
        Array1::from(est.best_candidate).into_pyarray(py),
    )?;
    let stats = PyDict::new(py);
    for (name, count) in est.stats.counts() {
        stats.set_item(name, count)?;
    }
    for (name, ms) in est.stats.times_ms() {
        stats.set_item(name, ms)?;
    }
    out.set_item("stats", stats)?;
    Ok(out)
}

/// `_core.ransac_defaults() -> dict`: `ransac_core::RansacOptions::default()` under the
/// keyword names of `srcloc.pnp.ransac` (`num_threads` None: all cores), the one source of
/// the defaults that `srcloc.pnp` and `LocalizeConfig` read.
#[pyfunction]
fn ransac_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
    Ok(pythonize::pythonize(py, &RansacOptions::default())?)
}

/// `_core.pnp_estimate(pixels_N2, candidates, K_33, options, cam_from_world=None) -> dict`:
/// the one-to-many RANSAC (`srcloc.pnp.ransac`), or with `cam_from_world` its refinement
/// alone (`srcloc.pnp.refine`); `options`: a dict of that function's keyword arguments,
/// every one.
#[pyfunction]
#[pyo3(signature = (pixels_N2, candidates, K_33, options, cam_from_world=None))]
fn pnp_estimate<'py>(
    py: Python<'py>,
    pixels_N2: &Bound<'py, PyAny>,
    candidates: &Bound<'py, PyAny>,
    K_33: &Bound<'py, PyAny>,
    options: &Bound<'py, PyAny>,
    cam_from_world: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let f = Fields::new(options, "", ransac_expected);
    let refine = refine_options(&f)?;
    let num_threads = f.optional_count("num_threads")?;
    let est = match cam_from_world {
        Some(pose) => {
            let init = isometry(py, pose, "cam_from_world")?;
            let (corr, k) = problem(py, pixels_N2, candidates, K_33)?;
            py.detach(|| ransac_core::refine(&corr, &k, &init, &refine, num_threads))
        }
        None => {
            let options = RansacOptions {
                hypotheses: f.count("hypotheses")?,
                seed: f.uint("seed")?,
                max_sample_tries: f.count("max_sample_tries")?,
                local_optimization: f.count("local_optimization")?,
                num_threads,
                refine,
            };
            let (corr, k) = problem(py, pixels_N2, candidates, K_33)?;
            py.detach(|| ransac_core::ransac(&corr, &k, &options))
        }
    }
    .map_err(from_ransac)?;
    estimate_dict(py, est)
}

/// `_core.pnp_synthetic_problem(options) -> dict` (`options`: the keyword arguments of
/// `srcloc.pnp.synthetic_problem`, every one).
#[pyfunction]
fn pnp_synthetic_problem<'py>(
    py: Python<'py>,
    options: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyDict>> {
    let f = Fields::new(options, "", |field| match field {
        "inlier_ratio" | "noise_px" => "must be a number".into(),
        _ => "must be an integer >= 0".into(),
    });
    let options = SyntheticOptions {
        seed: f.uint("seed")?,
        inlier_ratio: f.number("inlier_ratio")?,
        q: f.count("q")?,
        scene_seed: f.uint("scene_seed")?,
        noise_px: f.number("noise_px")?,
    };
    let p = py
        .detach(|| synthetic_problem(&options))
        .map_err(from_ransac)?;
    let n = p.pixels.len();
    let out = PyDict::new(py);
    let pixels = Array2::from_shape_fn((n, 2), |(i, c)| p.pixels[i][c]);
    let candidates = Array3::from_shape_fn((n, p.q, 3), |(i, s, c)| p.candidates[i * p.q + s][c]);
    let points = Array2::from_shape_fn((n, 3), |(i, c)| p.points_world[i][c]);
    let k = Array2::from_shape_fn((3, 3), |(r, c)| p.k[(r, c)]);
    out.set_item("pixels_N2", pixels.into_pyarray(py))?;
    out.set_item("candidates_NQ3", candidates.into_pyarray(py))?;
    out.set_item("K_33", k.into_pyarray(py))?;
    out.set_item("cam_from_world", pose_array(py, &p.cam_from_world))?;
    out.set_item("is_inlier", Array1::from(p.is_inlier).into_pyarray(py))?;
    out.set_item("points_N3", points.into_pyarray(py))?;
    Ok(out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("MAX_CANDIDATES", MAX_CANDIDATES)?;
    m.add_function(wrap_pyfunction!(ransac_defaults, m)?)?;
    m.add_function(wrap_pyfunction!(pnp_estimate, m)?)?;
    m.add_function(wrap_pyfunction!(pnp_synthetic_problem, m)?)
}
