//! One-to-many PnP-RANSAC and refinement (`ransac_core`): options, calls, and the
//! estimate handle's getters.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use ransac_core::{Correspondences, Estimate, Intrinsics, RansacOptions, RefineOptions};

use crate::SrclocStatus;
use crate::ffi::{
    Failure, check_len, fill, free_handle, guard, handle_ref, input, new_handle, options_or,
    output_exact, rows_of,
};

/// Options of [`srcloc_ransac`]; fill with [`srcloc_ransac_options_default`]. The fields
/// are those of `ransac_core::RansacOptions` (its `refine` flattened); their defaults are
/// that struct's `Default` (crates/ransac_core/src/options.rs), documented there.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrclocRansacOptions {
    /// h: minimal sets that pass the 4-point check and get scored.
    pub hypotheses: usize,
    /// τ in pixels for the 4-point check, the score and the inlier set.
    pub threshold_px: f64,
    /// Most refinement rounds of the winner, 0 for none.
    pub refine_iters: usize,
    /// σ in pixels of the soft candidate average refinement matches to.
    pub soft_px: f64,
    /// Scale in pixels of the Cauchy loss of the refinement's Levenberg–Marquardt fits; 0:
    /// squared errors.
    pub cauchy_px: f64,
    /// Seed: the result is identical for a seed whatever the thread count.
    pub seed: u64,
    /// Minimal sets drawn per hypothesis before it is given up.
    pub max_sample_tries: usize,
    /// Leading hypotheses polished before the winner is refined.
    pub local_optimization: usize,
    /// Worker threads; 0 uses the process-wide pool (one thread per core).
    pub num_threads: usize,
}

impl From<RansacOptions> for SrclocRansacOptions {
    fn from(o: RansacOptions) -> Self {
        Self {
            hypotheses: o.hypotheses,
            threshold_px: o.refine.threshold_px,
            refine_iters: o.refine.refine_iters,
            soft_px: o.refine.soft_px,
            cauchy_px: o.refine.cauchy_px,
            seed: o.seed,
            max_sample_tries: o.max_sample_tries,
            local_optimization: o.local_optimization,
            num_threads: o.num_threads.unwrap_or(0),
        }
    }
}

impl From<SrclocRansacOptions> for RansacOptions {
    fn from(o: SrclocRansacOptions) -> Self {
        Self {
            hypotheses: o.hypotheses,
            seed: o.seed,
            max_sample_tries: o.max_sample_tries,
            local_optimization: o.local_optimization,
            num_threads: (o.num_threads != 0).then_some(o.num_threads),
            refine: RefineOptions {
                threshold_px: o.threshold_px,
                refine_iters: o.refine_iters,
                soft_px: o.soft_px,
                cauchy_px: o.cauchy_px,
            },
        }
    }
}

/// Options of [`srcloc_refine`]; fill with [`srcloc_refine_options_default`]. The fields
/// are those of `ransac_core::RefineOptions` plus the thread count; their defaults are
/// that struct's `Default`, documented there.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrclocRefineOptions {
    /// τ in pixels: a pixel is an inlier when its best candidate reprojects closer.
    pub threshold_px: f64,
    /// Most rounds of {select inliers, Levenberg–Marquardt}.
    pub refine_iters: usize,
    /// σ in pixels of the soft candidate average; 0 matches the best candidate.
    pub soft_px: f64,
    /// Scale in pixels of the Cauchy loss of the Levenberg–Marquardt fits; 0: squared
    /// errors.
    pub cauchy_px: f64,
    /// Worker threads; 0 uses the process-wide pool.
    pub num_threads: usize,
}

impl SrclocRefineOptions {
    /// These options with the default thread count (0: the process-wide pool).
    fn new(o: RefineOptions) -> Self {
        Self {
            threshold_px: o.threshold_px,
            refine_iters: o.refine_iters,
            soft_px: o.soft_px,
            cauchy_px: o.cauchy_px,
            num_threads: 0,
        }
    }

    /// The core options and the thread count (`None`: the process-wide pool).
    fn to_core(self) -> (RefineOptions, Option<usize>) {
        let refine = RefineOptions {
            threshold_px: self.threshold_px,
            refine_iters: self.refine_iters,
            soft_px: self.soft_px,
            cauchy_px: self.cauchy_px,
        };
        (refine, (self.num_threads != 0).then_some(self.num_threads))
    }
}

/// A pose estimate (opaque). Read it with the `srcloc_estimate_*` functions, free it with
/// [`srcloc_estimate_free`].
pub struct SrclocEstimate(Estimate);

/// The fixed-size part of an estimate, filled by [`srcloc_estimate_summary`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrclocEstimateSummary {
    /// 1 when a pose with at least four inliers was found, else 0 ("no pose" is an
    /// outcome, not an error).
    pub found: i32,
    /// world → camera, 4 × 4 row-major; all NaN when `found == 0`.
    pub cam_from_world: [f64; 16],
    /// Pixels whose best candidate reprojects within τ.
    pub n_inliers: usize,
    /// Σ sigmoid(0.5 (e_j − τ)) at the pose (lower is better); NaN without a pose.
    pub score: f64,
    /// Pixel rows given (the length of [`srcloc_estimate_inliers`]' output).
    pub n_rows: usize,
    /// The counters of `ransac_core::Stats` (crates/ransac_core/src/estimate.rs), where
    /// each is defined, and its `time_ms` (milliseconds).
    pub hypotheses_scored: usize,
    /// See `hypotheses_scored`.
    pub hypotheses_failed: usize,
    /// See `hypotheses_scored`.
    pub samples_drawn: usize,
    /// See `hypotheses_scored`.
    pub samples_rejected: usize,
    /// See `hypotheses_scored`.
    pub refine_iterations: usize,
    /// See `hypotheses_scored`.
    pub time_ms: f64,
}

/// Where an estimate's time went, filled by [`srcloc_estimate_stage_times`]. A struct of
/// its own, so that [`SrclocEstimateSummary`]'s layout stays as version 1 defined it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrclocStageTimes {
    /// The wall times in milliseconds of `ransac_core::Stats`, where each is defined
    /// (the stages other than `refine_ms` are 0 for [`srcloc_refine`]).
    pub time_ms: f64,
    /// See `time_ms`.
    pub sample_ms: f64,
    /// See `time_ms`.
    pub score_ms: f64,
    /// See `time_ms`.
    pub polish_ms: f64,
    /// See `time_ms`.
    pub refine_ms: f64,
}

/// Writes `ransac_core::RansacOptions::default()` to `options` (`num_threads` 0).
///
/// # Safety
/// `options` must be null or point to a writable [`SrclocRansacOptions`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_ransac_options_default(
    options: *mut SrclocRansacOptions,
) -> SrclocStatus {
    // SAFETY: the caller's contract.
    unsafe { fill(options, "options", || Ok(RansacOptions::default().into())) }
}

/// Writes `ransac_core::RefineOptions::default()` to `options` (`num_threads` 0).
///
/// # Safety
/// `options` must be null or point to a writable [`SrclocRefineOptions`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_refine_options_default(
    options: *mut SrclocRefineOptions,
) -> SrclocStatus {
    // SAFETY: the caller's contract.
    unsafe {
        fill(options, "options", || {
            Ok(SrclocRefineOptions::new(RefineOptions::default()))
        })
    }
}

/// The validated problem of a RANSAC or refine call.
///
/// # Safety
/// As [`srcloc_ransac`].
unsafe fn problem(
    pixels: *const f64,
    pixels_len: usize,
    candidates: *const f64,
    candidates_len: usize,
    q: usize,
    k_33: *const f64,
) -> Result<(Correspondences, Intrinsics), Failure> {
    // SAFETY (all three): the caller's contract.
    let pixels = unsafe { input(pixels, pixels_len, "pixels") }?;
    let candidates = unsafe { input(candidates, candidates_len, "candidates") }?;
    let k = unsafe { input(k_33, 9, "K") }?;
    let pixels_n2 = rows_of::<2>(pixels, "pixels_len", "pixels are N x 2")?;
    if q == 0 {
        return Err(Failure::invalid("q", "must be >= 1"));
    }
    let n = pixels_n2.len();
    let want = n.checked_mul(q).and_then(|v| v.checked_mul(3));
    check_len(
        "candidates_len",
        candidates_len,
        want.ok_or_else(|| Failure::invalid("q", "N x q x 3 overflows"))?,
        &format!("N x q x 3 with N = {n}, q = {q}"),
    )?;
    let candidates_nq3 = rows_of::<3>(candidates, "candidates_len", "candidates are N x q x 3")?;
    let corr = Correspondences::new(&pixels_n2, &candidates_nq3, q)?;
    let k = Intrinsics::new(Matrix3::from_row_slice(k))?;
    Ok((corr, k))
}

/// One-to-many PnP-RANSAC (the paper's §3.4): `N` pixels, each with `q` candidate world
/// points.
///
/// - `pixels`: `N × 2` observed pixels, `pixels_len = 2 N`; all finite.
/// - `candidates`: `N × q × 3` world points, `candidates_len = 3 N q`; a candidate with a
///   NaN coordinate is padding; at least four pixels need a finite candidate.
/// - `k_33`: 3 × 3 row-major intrinsics (upper-triangular, `K[2][2] = 1`).
/// - `options`: null for the defaults.
/// - `out_estimate`: receives a new handle on success (set to null first).
///
/// # Safety
/// Non-null pointers must point to at least the given numbers of `double`s (9 for `k_33`),
/// `options` to a [`SrclocRansacOptions`], `out_estimate` to a writable pointer.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_ransac(
    pixels: *const f64,
    pixels_len: usize,
    candidates: *const f64,
    candidates_len: usize,
    q: usize,
    k_33: *const f64,
    options: *const SrclocRansacOptions,
    out_estimate: *mut *mut SrclocEstimate,
) -> SrclocStatus {
    let estimate = || {
        let default = RansacOptions::default().into();
        // SAFETY: the caller's contract.
        let options = RansacOptions::from(unsafe { options_or(options, default) }?);
        // SAFETY: the caller's contract.
        let (corr, k) =
            unsafe { problem(pixels, pixels_len, candidates, candidates_len, q, k_33) }?;
        Ok(SrclocEstimate(ransac_core::ransac(&corr, &k, &options)?))
    };
    // SAFETY: the caller's contract.
    unsafe { new_handle(out_estimate, "out_estimate", estimate) }
}

/// A rigid 4 × 4 pose from its 16 row-major values; `arg` names it in the error.
pub(crate) fn pose_from_rows(m: &[f64], arg: &str) -> Result<Isometry3<f64>, Failure> {
    let m = Matrix4::from_row_slice(m);
    if m.iter().any(|v| !v.is_finite()) {
        return Err(Failure::invalid(arg, "contains NaN or inf"));
    }
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    let orthogonality = (r.transpose() * r - Matrix3::identity()).abs().max();
    let last_row_ok = m[(3, 0)] == 0.0 && m[(3, 1)] == 0.0 && m[(3, 2)] == 0.0 && m[(3, 3)] == 1.0;
    if orthogonality > 1e-6 || r.determinant() < 0.0 || !last_row_ok {
        return Err(Failure::invalid(
            arg,
            "is not a rigid transform [R t; 0 0 0 1]",
        ));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    ))
}

/// Refines an initial pose on the same kind of correspondences as [`srcloc_ransac`]
/// (rounds of inlier selection + Levenberg–Marquardt).
///
/// `cam_from_world_44` is the initial world → camera pose, 16 row-major doubles, rigid.
/// `options` null for the defaults. The estimate has no pose when fewer than four inliers
/// remain.
///
/// # Safety
/// As [`srcloc_ransac`]; `cam_from_world_44` must point to 16 doubles.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_refine(
    pixels: *const f64,
    pixels_len: usize,
    candidates: *const f64,
    candidates_len: usize,
    q: usize,
    k_33: *const f64,
    cam_from_world_44: *const f64,
    options: *const SrclocRefineOptions,
    out_estimate: *mut *mut SrclocEstimate,
) -> SrclocStatus {
    let estimate = || {
        let default = SrclocRefineOptions::new(RefineOptions::default());
        // SAFETY: the caller's contract.
        let (refine_options, num_threads) = unsafe { options_or(options, default) }?.to_core();
        // SAFETY: the caller's contract.
        let rows = unsafe { input(cam_from_world_44, 16, "cam_from_world_44") }?;
        let pose = pose_from_rows(rows, "cam_from_world_44")?;
        // SAFETY: the caller's contract.
        let (corr, k) =
            unsafe { problem(pixels, pixels_len, candidates, candidates_len, q, k_33) }?;
        let estimate = ransac_core::refine(&corr, &k, &pose, &refine_options, num_threads)?;
        Ok(SrclocEstimate(estimate))
    };
    // SAFETY: the caller's contract.
    unsafe { new_handle(out_estimate, "out_estimate", estimate) }
}

/// The handle's estimate.
///
/// # Safety
/// `estimate` must be null or a live handle from this library.
unsafe fn estimate_ref<'a>(estimate: *const SrclocEstimate) -> Result<&'a Estimate, Failure> {
    // SAFETY: the caller's contract.
    Ok(&unsafe { handle_ref(estimate, "estimate") }?.0)
}

/// 16 row-major values of a pose.
pub fn pose_rows(pose: &Isometry3<f64>) -> [f64; 16] {
    let m = pose.to_homogeneous();
    std::array::from_fn(|i| m[(i / 4, i % 4)])
}

/// Fills `out` with the pose, counters and sizes of `estimate`.
///
/// # Safety
/// `estimate` must be a live handle, `out` writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_estimate_summary(
    estimate: *const SrclocEstimate,
    out: *mut SrclocEstimateSummary,
) -> SrclocStatus {
    let summary = || {
        // SAFETY: the caller's contract.
        let e = unsafe { estimate_ref(estimate) }?;
        Ok(SrclocEstimateSummary {
            found: i32::from(e.cam_from_world.is_some()),
            cam_from_world: e.cam_from_world.as_ref().map_or([f64::NAN; 16], pose_rows),
            n_inliers: e.n_inliers,
            score: e.score,
            n_rows: e.inliers.len(),
            hypotheses_scored: e.stats.hypotheses_scored,
            hypotheses_failed: e.stats.hypotheses_failed,
            samples_drawn: e.stats.samples_drawn,
            samples_rejected: e.stats.samples_rejected,
            refine_iterations: e.stats.refine_iterations,
            time_ms: e.stats.time_ms,
        })
    };
    // SAFETY: the caller's contract.
    unsafe { fill(out, "out", summary) }
}

/// Fills `out` with the per-stage wall times of `estimate`.
///
/// # Safety
/// `estimate` must be a live handle, `out` writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_estimate_stage_times(
    estimate: *const SrclocEstimate,
    out: *mut SrclocStageTimes,
) -> SrclocStatus {
    let times = || {
        // SAFETY: the caller's contract.
        let e = unsafe { estimate_ref(estimate) }?;
        Ok(SrclocStageTimes {
            time_ms: e.stats.time_ms,
            sample_ms: e.stats.sample_ms,
            score_ms: e.stats.score_ms,
            polish_ms: e.stats.polish_ms,
            refine_ms: e.stats.refine_ms,
        })
    };
    // SAFETY: the caller's contract.
    unsafe { fill(out, "out", times) }
}

/// Per input pixel row, 1 when its best candidate reprojects within τ, else 0.
/// `inliers_len` must be `N` (the summary's `n_rows`).
///
/// # Safety
/// `estimate` must be a live handle, `inliers` point to `inliers_len` writable bytes.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_estimate_inliers(
    estimate: *const SrclocEstimate,
    inliers: *mut u8,
    inliers_len: usize,
) -> SrclocStatus {
    guard(|| {
        // SAFETY: the caller's contract (both).
        let e = unsafe { estimate_ref(estimate) }?;
        let want = e.inliers.len();
        let out = unsafe { output_exact(inliers, inliers_len, "inliers", want, "one per pixel") }?;
        for (o, &b) in out.iter_mut().zip(&e.inliers) {
            *o = u8::from(b);
        }
        Ok(())
    })
}

/// Per input pixel row, the slot (0..q) of its best candidate at the pose, or −1 (no pose,
/// or a pixel without a finite candidate). `best_len` must be `N`.
///
/// # Safety
/// `estimate` must be a live handle, `best` point to `best_len` writable `int64_t`s.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_estimate_best_candidates(
    estimate: *const SrclocEstimate,
    best: *mut i64,
    best_len: usize,
) -> SrclocStatus {
    guard(|| {
        // SAFETY: the caller's contract (both).
        let e = unsafe { estimate_ref(estimate) }?;
        let want = e.best_candidate.len();
        let out = unsafe { output_exact(best, best_len, "best", want, "one per pixel") }?;
        out.copy_from_slice(&e.best_candidate);
        Ok(())
    })
}

/// Frees an estimate handle; null is a no-op.
///
/// # Safety
/// `estimate` must be null or a live handle, not used afterwards.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_estimate_free(estimate: *mut SrclocEstimate) {
    // SAFETY: the caller's contract.
    unsafe { free_handle(estimate) }
}
