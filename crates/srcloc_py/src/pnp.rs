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

/// A Python integer as a `u64`, naming `arg` when it is not one: pyo3's own extraction
/// raises TypeError/OverflowError without the argument's name, and srcloc promises an
/// `InputError` that names it. Bounds are the cores' `validate()`'s job.
fn int_arg(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<u64> {
    obj.extract::<u64>().map_err(|_| {
        input_error(
            arg,
            format!("must be an integer in 0..={}, got {obj}", u64::MAX),
        )
    })
}

/// [`int_arg`] as a count: the cores bound counts far below `usize::MAX`, so saturating
/// leaves them to say so.
fn count_arg(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<usize> {
    Ok(usize::try_from(int_arg(obj, arg)?).unwrap_or(usize::MAX))
}

fn float_arg(obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<f64> {
    obj.extract()
        .map_err(|_| input_error(arg, format!("must be a number, got {obj}")))
}

fn threads(num_threads: Option<&Bound<'_, PyAny>>) -> PyResult<Option<usize>> {
    num_threads
        .filter(|n| !n.is_none())
        .map(|n| count_arg(n, "num_threads"))
        .transpose()
}

fn refine_options(
    threshold_px: &Bound<'_, PyAny>,
    refine_iters: &Bound<'_, PyAny>,
    soft_px: &Bound<'_, PyAny>,
    cauchy_px: &Bound<'_, PyAny>,
) -> PyResult<RefineOptions> {
    Ok(RefineOptions {
        threshold_px: float_arg(threshold_px, "threshold_px")?,
        refine_iters: count_arg(refine_iters, "refine_iters")?,
        soft_px: float_arg(soft_px, "soft_px")?,
        cauchy_px: float_arg(cauchy_px, "cauchy_px")?,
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
fn ransac_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let d = RansacOptions::default();
    let out = PyDict::new(py);
    out.set_item("hypotheses", d.hypotheses)?;
    out.set_item("threshold_px", d.refine.threshold_px)?;
    out.set_item("refine_iters", d.refine.refine_iters)?;
    out.set_item("seed", d.seed)?;
    out.set_item("num_threads", d.num_threads)?;
    out.set_item("soft_px", d.refine.soft_px)?;
    out.set_item("cauchy_px", d.refine.cauchy_px)?;
    out.set_item("max_sample_tries", d.max_sample_tries)?;
    out.set_item("local_optimization", d.local_optimization)?;
    Ok(out)
}

/// `_core.pnp_ransac(pixels_N2, candidates, K_33, ...) -> dict` (see `srcloc.pnp.ransac`).
#[pyfunction]
#[pyo3(signature = (pixels_N2, candidates, K_33, hypotheses, threshold_px, refine_iters,
                    seed, num_threads, soft_px, max_sample_tries, local_optimization,
                    cauchy_px))]
#[allow(clippy::too_many_arguments)] // mirrors the keyword arguments of srcloc.pnp.ransac
fn pnp_ransac<'py>(
    py: Python<'py>,
    pixels_N2: &Bound<'py, PyAny>,
    candidates: &Bound<'py, PyAny>,
    K_33: &Bound<'py, PyAny>,
    hypotheses: &Bound<'py, PyAny>,
    threshold_px: &Bound<'py, PyAny>,
    refine_iters: &Bound<'py, PyAny>,
    seed: &Bound<'py, PyAny>,
    num_threads: Option<&Bound<'py, PyAny>>,
    soft_px: &Bound<'py, PyAny>,
    max_sample_tries: &Bound<'py, PyAny>,
    local_optimization: &Bound<'py, PyAny>,
    cauchy_px: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyDict>> {
    let options = RansacOptions {
        hypotheses: count_arg(hypotheses, "hypotheses")?,
        seed: int_arg(seed, "seed")?,
        max_sample_tries: count_arg(max_sample_tries, "max_sample_tries")?,
        local_optimization: count_arg(local_optimization, "local_optimization")?,
        num_threads: threads(num_threads)?,
        refine: refine_options(threshold_px, refine_iters, soft_px, cauchy_px)?,
    };
    let (corr, k) = problem(py, pixels_N2, candidates, K_33)?;
    let est = py
        .detach(|| ransac_core::ransac(&corr, &k, &options))
        .map_err(from_ransac)?;
    estimate_dict(py, est)
}

/// `_core.pnp_refine(pixels_N2, candidates, K_33, cam_from_world, ...) -> dict`.
#[pyfunction]
#[pyo3(signature = (pixels_N2, candidates, K_33, cam_from_world, threshold_px, refine_iters,
                    soft_px, num_threads, cauchy_px))]
#[allow(clippy::too_many_arguments)] // mirrors the keyword arguments of srcloc.pnp.refine
fn pnp_refine<'py>(
    py: Python<'py>,
    pixels_N2: &Bound<'py, PyAny>,
    candidates: &Bound<'py, PyAny>,
    K_33: &Bound<'py, PyAny>,
    cam_from_world: &Bound<'py, PyAny>,
    threshold_px: &Bound<'py, PyAny>,
    refine_iters: &Bound<'py, PyAny>,
    soft_px: &Bound<'py, PyAny>,
    num_threads: Option<&Bound<'py, PyAny>>,
    cauchy_px: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyDict>> {
    let options = refine_options(threshold_px, refine_iters, soft_px, cauchy_px)?;
    let num_threads = threads(num_threads)?;
    let init = isometry(py, cam_from_world, "cam_from_world")?;
    let (corr, k) = problem(py, pixels_N2, candidates, K_33)?;
    let est = py
        .detach(|| ransac_core::refine(&corr, &k, &init, &options, num_threads))
        .map_err(from_ransac)?;
    estimate_dict(py, est)
}

/// `_core.pnp_synthetic_problem(seed, inlier_ratio, q, scene_seed, noise_px) -> dict`.
#[pyfunction]
#[pyo3(signature = (seed, inlier_ratio, q, scene_seed, noise_px))]
fn pnp_synthetic_problem<'py>(
    py: Python<'py>,
    seed: &Bound<'py, PyAny>,
    inlier_ratio: &Bound<'py, PyAny>,
    q: &Bound<'py, PyAny>,
    scene_seed: &Bound<'py, PyAny>,
    noise_px: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyDict>> {
    let options = SyntheticOptions {
        seed: int_arg(seed, "seed")?,
        inlier_ratio: float_arg(inlier_ratio, "inlier_ratio")?,
        q: count_arg(q, "q")?,
        scene_seed: int_arg(scene_seed, "scene_seed")?,
        noise_px: float_arg(noise_px, "noise_px")?,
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
    m.add_function(wrap_pyfunction!(ransac_defaults, m)?)?;
    m.add_function(wrap_pyfunction!(pnp_ransac, m)?)?;
    m.add_function(wrap_pyfunction!(pnp_refine, m)?)?;
    m.add_function(wrap_pyfunction!(pnp_synthetic_problem, m)?)
}
