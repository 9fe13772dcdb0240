//! The whole query path (`srcloc_native`): open an export of `srcloc export`, localize
//! images, free the localizer.

use std::ffi::{CStr, c_char};
use std::path::PathBuf;

use nalgebra::{Matrix3, Matrix4};
use srcloc_native::{
    LocalizeOptions, Localizer, NativeError, OpenOptions, ProjectedMatch, RgbImage,
};

use crate::ffi::{
    Failure, fill, free_handle, guard, handle_ref, input, new_handle, options_or, output, path_arg,
};
use crate::ransac::pose_from_rows;
use crate::{
    SRCLOC_ERR_BAD_FILE, SRCLOC_ERR_INVALID_INPUT, SRCLOC_ERR_IO, SRCLOC_ERR_RUNTIME, SrclocStatus,
};

impl From<NativeError> for Failure {
    fn from(e: NativeError) -> Self {
        let status = match e {
            NativeError::BadExport { .. } => SRCLOC_ERR_BAD_FILE,
            NativeError::Io { .. } => SRCLOC_ERR_IO,
            NativeError::Runtime(_) => SRCLOC_ERR_RUNTIME,
            NativeError::InvalidInput { .. } | NativeError::Query(_) => SRCLOC_ERR_INVALID_INPUT,
        };
        Self::new(status, e.to_string())
    }
}

/// Options of [`srcloc_localizer_open`]; fill with [`srcloc_localizer_options_default`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrclocLocalizerOptions {
    /// ONNX Runtime's threads per network; 0 for its default (one per core).
    pub num_threads: usize,
    /// Path of the ONNX Runtime shared library (NUL-terminated UTF-8), or null for the
    /// `ORT_DYLIB_PATH` environment variable, else `libonnxruntime.so` on the loader's
    /// path. The first localizer of a process loads it; later ones share it.
    pub onnxruntime_path: *const c_char,
}

impl SrclocLocalizerOptions {
    /// The defaults: ONNX Runtime's thread count, the library from `ORT_DYLIB_PATH` or the
    /// loader's path.
    fn defaults() -> Self {
        Self {
            num_threads: 0,
            onnxruntime_path: std::ptr::null(),
        }
    }
}

/// `SrclocLocalizeOptions.match_projected`: never run the projected match (Python's
/// `match_projected=False`).
pub const SRCLOC_PROJECTED_NEVER: i32 = 0;
/// `match_projected`: run it on every pose (Python's `True`).
pub const SRCLOC_PROJECTED_ALWAYS: i32 = 1;
/// `match_projected`: run it only to rescue a pose whose match-refinement confidence is
/// below `min_confidence` (Python's `None`, the default).
pub const SRCLOC_PROJECTED_RESCUE: i32 = 2;

/// Options of [`srcloc_localizer_localize`]; fill with [`srcloc_localize_options_default`].
/// The fields and defaults are those of `srcloc_native::LocalizeOptions`, i.e. of Python's
/// `srcloc.localize.LocalizeConfig` (documented there).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrclocLocalizeOptions {
    /// Minimal sets the RANSAC scores.
    pub hypotheses: usize,
    /// τ in pixels of the RANSAC.
    pub threshold_px: f64,
    /// Most refinement rounds, of the RANSAC winner and of the match refinement.
    pub refine_iters: usize,
    /// The RANSAC sees only this many most confident grid pixels; 0 for all.
    pub max_pixels: usize,
    /// 1: refine the RANSAC pose on descriptor matches; 0: do not.
    pub match_refine: i32,
    /// 1: move each matched pixel to its sub-cell similarity peak first; 0: do not.
    pub match_subcell: i32,
    /// τ in pixels of the match refinement.
    pub match_threshold_px: f64,
    /// Scale in pixels of the Cauchy loss both match refinements fit; 0: squared errors.
    pub match_cauchy_px: f64,
    /// When to match every grid pixel again to the bank cells the refined pose projects
    /// near it, and refine on those (the confidence is then the larger of the two
    /// stages'): [`SRCLOC_PROJECTED_NEVER`] (0), [`SRCLOC_PROJECTED_ALWAYS`] (1) or
    /// [`SRCLOC_PROJECTED_RESCUE`] (2, the default).
    pub match_projected: i32,
    /// Query cells searched around where a bank point lands: ±this many (0 to 4).
    pub projected_radius_cells: usize,
    /// τ in pixels of the projected refinement.
    pub projected_threshold_px: f64,
    /// 1: refine the final pose on the extractor's fine feature map (an export without
    /// fine descriptors skips it); 0: do not.
    pub featuremetric: i32,
    /// 1: fit the focal length and principal point to the final matches and lower the
    /// confidence of a pose whose fit disagrees with K; 0: do not.
    pub check_intrinsics: i32,
    /// A pose whose confidence is below this is rejected.
    pub min_confidence: f64,
    /// Seed of the RANSAC.
    pub seed: u64,
    /// Threads of the RANSAC and the refinement; 0 for the process-wide pool.
    pub num_threads: usize,
}

impl From<LocalizeOptions> for SrclocLocalizeOptions {
    fn from(o: LocalizeOptions) -> Self {
        Self {
            hypotheses: o.hypotheses,
            threshold_px: o.threshold_px,
            refine_iters: o.refine_iters,
            max_pixels: o.max_pixels.unwrap_or(0),
            match_refine: i32::from(o.match_refine),
            match_subcell: i32::from(o.match_subcell),
            match_threshold_px: o.match_threshold_px,
            match_cauchy_px: o.match_cauchy_px,
            match_projected: match o.match_projected {
                ProjectedMatch::Never => SRCLOC_PROJECTED_NEVER,
                ProjectedMatch::Always => SRCLOC_PROJECTED_ALWAYS,
                ProjectedMatch::Rescue => SRCLOC_PROJECTED_RESCUE,
            },
            projected_radius_cells: o.projected_radius_cells,
            projected_threshold_px: o.projected_threshold_px,
            featuremetric: i32::from(o.featuremetric),
            check_intrinsics: i32::from(o.check_intrinsics),
            min_confidence: o.min_confidence,
            seed: o.seed,
            num_threads: o.num_threads.unwrap_or(0),
        }
    }
}

impl SrclocLocalizeOptions {
    fn to_native(self) -> Result<LocalizeOptions, Failure> {
        let flag = |value: i32, arg: &str| match value {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(Failure::invalid(
                arg,
                format!("must be 0 or 1, got {value}"),
            )),
        };
        Ok(LocalizeOptions {
            hypotheses: self.hypotheses,
            threshold_px: self.threshold_px,
            refine_iters: self.refine_iters,
            max_pixels: (self.max_pixels != 0).then_some(self.max_pixels),
            match_refine: flag(self.match_refine, "match_refine")?,
            match_subcell: flag(self.match_subcell, "match_subcell")?,
            match_threshold_px: self.match_threshold_px,
            match_cauchy_px: self.match_cauchy_px,
            match_projected: match self.match_projected {
                SRCLOC_PROJECTED_NEVER => ProjectedMatch::Never,
                SRCLOC_PROJECTED_ALWAYS => ProjectedMatch::Always,
                SRCLOC_PROJECTED_RESCUE => ProjectedMatch::Rescue,
                other => {
                    return Err(Failure::invalid(
                        "match_projected",
                        format!("must be 0 (never), 1 (always) or 2 (rescue), got {other}"),
                    ));
                }
            },
            projected_radius_cells: self.projected_radius_cells,
            projected_threshold_px: self.projected_threshold_px,
            featuremetric: flag(self.featuremetric, "featuremetric")?,
            check_intrinsics: flag(self.check_intrinsics, "check_intrinsics")?,
            min_confidence: self.min_confidence,
            seed: self.seed,
            num_threads: (self.num_threads != 0).then_some(self.num_threads),
        })
    }
}

/// The pose of one query, filled by [`srcloc_localizer_localize`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrclocLocalization {
    /// 1 when a pose was found and accepted, else 0 ("no pose" is an outcome, not an
    /// error).
    pub found: i32,
    /// 1 when a pose was found but its confidence was below `min_confidence`.
    pub rejected: i32,
    /// camera → world (the inverse of `cam_from_world`), 4 × 4 row-major; all NaN unless
    /// `found`.
    pub cam_to_world: [f64; 16],
    /// The pose found, accepted or not, as `cam_to_world`; all NaN when none was found.
    pub estimated_cam_to_world: [f64; 16],
    /// Probability in [0, 1] that the pose is within 5 cm / 5° (0 without a pose).
    pub confidence: f64,
    /// Final inliers among the H/8 · W/8 grid pixels.
    pub n_inliers: usize,
    /// The evidence of the confidence (`srcloc_native::Evidence`, documented there).
    pub ransac_inliers: usize,
    /// See `ransac_inliers`.
    pub ransac_pixels: usize,
    /// See `ransac_inliers`.
    pub match_inliers: usize,
    /// See `ransac_inliers`.
    pub match_pixels: usize,
    /// See `ransac_inliers`.
    pub match_similarity: f64,
    /// See `ransac_inliers`.
    pub inlier_spread: f64,
    /// See `ransac_inliers`; this and the next three are 0 where the projected match did
    /// not run or found no pose.
    pub projected_inliers: usize,
    /// See `ransac_inliers`.
    pub projected_pixels: usize,
    /// See `ransac_inliers`.
    pub projected_similarity: f64,
    /// See `ransac_inliers`.
    pub projected_spread: f64,
    /// See `ransac_inliers`: the focal length the final matches fit over K's (0: not
    /// checked).
    pub focal_ratio: f64,
    /// See `ransac_inliers`: the fitted principal point's distance from K's over the
    /// image diagonal (0: not checked).
    pub principal_offset: f64,
    /// See `ransac_inliers`: how many standard errors more matches the fitted model
    /// explains than K (0: not checked).
    pub intrinsics_gain_z: f64,
    /// 1 when that fit disagrees with K (the confidence is then 0), else 0.
    pub intrinsics_suspect: i32,
    /// See `ransac_inliers`: the tracked step's evidence
    /// ([`srcloc_localizer_track`]), bank points inside the image at its pose; this and
    /// the next two are 0 where the frame was not tracked.
    pub track_points: usize,
    /// See `track_points`: their mean cosine with the fine map at their projections.
    pub track_similarity: f64,
    /// See `track_points`: the fraction of them that agree with it.
    pub track_agreement: f64,
    /// Milliseconds per stage (`srcloc_native::Timings`): resize and extractor.
    pub extractor_ms: f64,
    /// Classifier decoding.
    pub classifier_ms: f64,
    /// Pixel selection and RANSAC.
    pub ransac_ms: f64,
    /// Both match stages: descriptor matching, sub-cell steps and refinements.
    pub match_ms: f64,
    /// The whole query.
    pub total_ms: f64,
}

/// A localizer: an export with its networks loaded (opaque). Free it with
/// [`srcloc_localizer_free`]. Queries on one localizer from several threads are safe;
/// they take turns at each network.
pub struct SrclocLocalizer(Localizer);

/// Writes the default [`SrclocLocalizerOptions`] (0 threads, null library path).
///
/// # Safety
/// `options` must be null or point to a writable [`SrclocLocalizerOptions`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_localizer_options_default(
    options: *mut SrclocLocalizerOptions,
) -> SrclocStatus {
    // SAFETY: the caller's contract.
    unsafe {
        fill(
            options,
            "options",
            || Ok(SrclocLocalizerOptions::defaults()),
        )
    }
}

/// Writes `srcloc_native::LocalizeOptions::default()` to `options`.
///
/// # Safety
/// `options` must be null or point to a writable [`SrclocLocalizeOptions`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_localize_options_default(
    options: *mut SrclocLocalizeOptions,
) -> SrclocStatus {
    // SAFETY: the caller's contract.
    unsafe { fill(options, "options", || Ok(LocalizeOptions::default().into())) }
}

/// Opens the export folder `path` (written by `srcloc export`): verifies its manifest and
/// checksums, loads ONNX Runtime and both networks.
///
/// - `options`: null for the defaults.
/// - `out_localizer`: receives a new handle on success (set to null first).
///
/// A missing, foreign, newer, truncated or corrupt export gives [`SRCLOC_ERR_BAD_FILE`];
/// an ONNX Runtime that cannot be loaded [`SRCLOC_ERR_RUNTIME`].
///
/// # Safety
/// `path` must be a NUL-terminated string, `options` null or a readable
/// [`SrclocLocalizerOptions`] whose `onnxruntime_path` is null or NUL-terminated,
/// `out_localizer` a writable pointer.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_localizer_open(
    path: *const c_char,
    options: *const SrclocLocalizerOptions,
    out_localizer: *mut *mut SrclocLocalizer,
) -> SrclocStatus {
    let localizer = || {
        let path = path_arg(path)?;
        // SAFETY: the caller's contract.
        let o = unsafe { options_or(options, SrclocLocalizerOptions::defaults()) }?;
        let onnxruntime_path = if o.onnxruntime_path.is_null() {
            None
        } else {
            // SAFETY: NUL-terminated by the caller's contract.
            let s = unsafe { CStr::from_ptr(o.onnxruntime_path) };
            let s = s
                .to_str()
                .map_err(|_| Failure::invalid("onnxruntime_path", "is not UTF-8"))?;
            Some(PathBuf::from(s))
        };
        let open = OpenOptions {
            num_threads: (o.num_threads != 0).then_some(o.num_threads),
            onnxruntime_path,
        };
        Ok(SrclocLocalizer(Localizer::open_with(path, &open)?))
    };
    // SAFETY: the caller's contract.
    unsafe { new_handle(out_localizer, "out_localizer", localizer) }
}

fn row_major(m: Option<Matrix4<f64>>) -> [f64; 16] {
    m.map_or([f64::NAN; 16], |m| {
        std::array::from_fn(|i| m[(i / 4, i % 4)])
    })
}

/// The pose of one query image.
///
/// - `rgb_hw3`: `height × width × 3` bytes, RGB, row-major; `rgb_len = 3 · height ·
///   width`; each side at least 32 px. Another size than the export's working size is
///   resized (K scaled with it).
/// - `k_33`: 3 × 3 row-major intrinsics of this image, in its pixels.
/// - `options`: null for the defaults.
/// - `out`: filled on success.
///
/// # Safety
/// `localizer` must be a live handle, `rgb_hw3` point to `rgb_len` bytes, `k_33` to 9
/// `double`s, `options` be null or a readable [`SrclocLocalizeOptions`], `out` writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_localizer_localize(
    localizer: *const SrclocLocalizer,
    rgb_hw3: *const u8,
    rgb_len: usize,
    height: usize,
    width: usize,
    k_33: *const f64,
    options: *const SrclocLocalizeOptions,
    out: *mut SrclocLocalization,
) -> SrclocStatus {
    // SAFETY: the caller's contract.
    unsafe {
        query(
            localizer, rgb_hw3, rgb_len, height, width, k_33, None, options, out,
        )
    }
}

/// The pose of one frame of a video from a prior pose (the previous frame's, odometry's):
/// the feature-metric refinement from the prior, coarse to fine, on the extractor's fine
/// map in place of the classifier, the RANSAC and the grid match (`query_core::track`,
/// docs/design.md §1 step 8), judged by the tracked step's confidence (`track_*`). A
/// rejected pose (`found` 0) is the cue to [`srcloc_localizer_localize`] the frame
/// instead. The export must carry the fine map (`srcloc export` writes it, and from format 4
/// its `fine.onnx`, which a tracked frame runs alone).
///
/// - `prior_cam_to_world_44`: the prior, camera → world, 16 row-major `double`s, rigid.
/// - The other arguments as [`srcloc_localizer_localize`]'s.
///
/// # Safety
/// As [`srcloc_localizer_localize`]; `prior_cam_to_world_44` must point to 16 `double`s.
#[unsafe(no_mangle)]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn srcloc_localizer_track(
    localizer: *const SrclocLocalizer,
    rgb_hw3: *const u8,
    rgb_len: usize,
    height: usize,
    width: usize,
    k_33: *const f64,
    prior_cam_to_world_44: *const f64,
    options: *const SrclocLocalizeOptions,
    out: *mut SrclocLocalization,
) -> SrclocStatus {
    // SAFETY: the caller's contract.
    unsafe {
        let prior = Some(prior_cam_to_world_44);
        query(
            localizer, rgb_hw3, rgb_len, height, width, k_33, prior, options, out,
        )
    }
}

/// [`srcloc_localizer_localize`], or with a prior [`srcloc_localizer_track`].
///
/// # Safety
/// As theirs.
#[allow(clippy::too_many_arguments)]
unsafe fn query(
    localizer: *const SrclocLocalizer,
    rgb_hw3: *const u8,
    rgb_len: usize,
    height: usize,
    width: usize,
    k_33: *const f64,
    prior_cam_to_world_44: Option<*const f64>,
    options: *const SrclocLocalizeOptions,
    out: *mut SrclocLocalization,
) -> SrclocStatus {
    guard(|| {
        // SAFETY (all): the caller's contract.
        let localizer = unsafe { handle_ref(localizer, "localizer") }?;
        let out = unsafe { output(out, 1, "out") }?;
        let pixels = unsafe { input(rgb_hw3, rgb_len, "rgb_hw3") }?;
        let k = unsafe { input(k_33, 9, "K") }?;
        let prior = match prior_cam_to_world_44 {
            Some(rows) => {
                let rows = unsafe { input(rows, 16, "prior_cam_to_world_44") }?;
                Some(pose_from_rows(rows, "prior_cam_to_world_44")?)
            }
            None => None,
        };
        let default = LocalizeOptions::default().into();
        let options = unsafe { options_or(options, default) }?.to_native()?;
        let image = RgbImage::new(pixels, height, width)?;
        let k = Matrix3::from_row_slice(k);
        let found = match &prior {
            Some(prior) => localizer.0.track_with(&image, &k, prior, &options)?,
            None => localizer.0.localize_with(&image, &k, &options)?,
        };
        let (e, t) = (found.evidence, found.timings);
        out[0] = SrclocLocalization {
            found: i32::from(found.cam_to_world.is_some()),
            rejected: i32::from(found.rejected()),
            cam_to_world: row_major(found.cam_to_world),
            estimated_cam_to_world: row_major(found.estimated_cam_to_world),
            confidence: found.confidence,
            n_inliers: found.n_inliers,
            ransac_inliers: e.ransac_inliers,
            ransac_pixels: e.ransac_pixels,
            match_inliers: e.match_inliers,
            match_pixels: e.match_pixels,
            match_similarity: e.match_similarity,
            inlier_spread: e.inlier_spread,
            projected_inliers: e.projected_inliers,
            projected_pixels: e.projected_pixels,
            projected_similarity: e.projected_similarity,
            projected_spread: e.projected_spread,
            focal_ratio: e.focal_ratio,
            principal_offset: e.principal_offset,
            intrinsics_gain_z: e.intrinsics_gain_z,
            intrinsics_suspect: i32::from(found.intrinsics_suspect),
            track_points: e.track_points,
            track_similarity: e.track_similarity,
            track_agreement: e.track_agreement,
            extractor_ms: t.extractor_ms,
            classifier_ms: t.classifier_ms,
            ransac_ms: t.ransac_ms,
            match_ms: t.match_ms,
            total_ms: t.total_ms,
        };
        Ok(())
    })
}

/// Frees a localizer from [`srcloc_localizer_open`]; null is a no-op.
///
/// # Safety
/// `localizer` must be null or a live handle, not used afterwards.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_localizer_free(localizer: *mut SrclocLocalizer) {
    // SAFETY: the caller's contract.
    unsafe { free_handle(localizer) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn match_projected_round_trips_and_refuses_other_values() {
        for mode in [
            ProjectedMatch::Never,
            ProjectedMatch::Rescue,
            ProjectedMatch::Always,
        ] {
            let native = LocalizeOptions {
                match_projected: mode,
                ..LocalizeOptions::default()
            };
            assert_eq!(
                SrclocLocalizeOptions::from(native).to_native().ok(),
                Some(native)
            );
        }
        let bad = SrclocLocalizeOptions {
            match_projected: 3,
            ..LocalizeOptions::default().into()
        };
        let Err(failure) = bad.to_native() else {
            panic!("match_projected 3 was accepted");
        };
        assert_eq!(failure.status, SRCLOC_ERR_INVALID_INPUT);
        assert!(
            failure
                .message
                .starts_with("match_projected: must be 0 (never)"),
            "{}",
            failure.message
        );
    }
}
