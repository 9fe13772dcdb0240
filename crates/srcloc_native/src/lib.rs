//! The whole srcloc query path in Rust: an export of `srcloc export` (ONNX networks and
//! arrays, `python/srcloc/export.py`) and a query image with its K give a pose, as
//! `srcloc.localize.Localizer.localize` does with `LocalizeConfig(bf16=False)`.
//!
//! ```no_run
//! use nalgebra::Matrix3;
//! use srcloc_native::{Localizer, RgbImage};
//!
//! let localizer = Localizer::open("scene.srcnative".as_ref())?;
//! let pixels = vec![0u8; 480 * 640 * 3];
//! let k = Matrix3::new(585.0, 0.0, 320.0, 0.0, 585.0, 240.0, 0.0, 0.0, 1.0);
//! let found = localizer.localize(&RgbImage::new(&pixels, 480, 640)?, &k)?;
//! if let Some(cam_to_world) = found.cam_to_world {
//!     println!("{cam_to_world}");
//! }
//! # Ok::<(), srcloc_native::NativeError>(())
//! ```
//!
//! Steps, each that of `localize.py`: the image resized to the working size with K scaled
//! ([`resize`]), the extractor and the level-by-level classifier decoding (ONNX Runtime),
//! the `max_pixels` most confident grid pixels, `ransac_core`'s one-to-many RANSAC, the
//! descriptor match of each pixel in its leaf (`descriptor_bank`) with the sub-cell step
//! ([`subcell`]) and the refinement on those matches, its calibrated confidence
//! ([`confidence`]), the match of every pixel to the bank cells the pose projects near it and
//! the refinement on those ([`ProjectedMatch`]: by default only to rescue a pose below
//! `min_confidence`) with that stage's confidence, the larger of the two kept, and the
//! `min_confidence` rejection. Poses: `cam_from_world` maps world
//! to camera (`x ≃ K (R X + t)`); a [`Localization`] reports `cam_to_world`, its inverse,
//! as Python does.
//!
//! ONNX Runtime is loaded at run time from [`OpenOptions::onnxruntime_path`], else the
//! `ORT_DYLIB_PATH` environment variable, else `libonnxruntime.so` on the loader's path
//! (the PyPI `onnxruntime` wheel ships one in `onnxruntime/capi/`).
#![warn(missing_docs)]

pub mod confidence;
mod error;
pub mod export;
pub mod resize;
pub mod subcell;

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use descriptor_bank::{LeafBank, PosedCamera, ProjectedOptions, QueryGrid, best_projected_cells};
use nalgebra::{Isometry3, Matrix3, Matrix4};
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::Tensor;
use ransac_core::{Correspondences, Intrinsics, RansacOptions, RefineOptions};

pub use confidence::Evidence;
pub use error::NativeError;
pub use export::Export;

/// The 1/8 grid: cell `(i, j)` is the pixel centre `(4 + 8j, 4 + 8i)`.
pub const GRID_STRIDE: usize = 8;
/// Each side of a query must be at least this many pixels (`localize.MIN_QUERY_SIDE_PX`).
pub const MIN_QUERY_SIDE_PX: usize = 32;

/// How a [`Localizer`] runs its networks.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OpenOptions {
    /// ONNX Runtime's threads per network; `None`: its default (one per core).
    pub num_threads: Option<usize>,
    /// The ONNX Runtime shared library; `None`: `ORT_DYLIB_PATH`, else `libonnxruntime.so`.
    /// The first localizer of a process loads it; later ones share it.
    pub onnxruntime_path: Option<PathBuf>,
}

/// When the projected match runs (`LocalizeConfig.match_projected`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ProjectedMatch {
    /// Never (Python's `False`).
    Never,
    /// Only to rescue a pose whose match-refinement confidence is below
    /// [`LocalizeOptions::min_confidence`] (Python's `None`, the default). An export
    /// without a projected calibration (format 1) can rescue none, so it never runs there.
    #[default]
    Rescue,
    /// On every pose (Python's `True`).
    Always,
}

/// Options of one query: those of `srcloc.localize.LocalizeConfig`, with its defaults
/// (`bf16` has no counterpart: the exported classifier is float32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalizeOptions {
    /// Minimal sets the RANSAC scores.
    pub hypotheses: usize,
    /// τ in pixels of the RANSAC.
    pub threshold_px: f64,
    /// Most refinement rounds, of the RANSAC winner and of the match refinement.
    pub refine_iters: usize,
    /// The RANSAC sees only this many most confident grid pixels (`None`: all).
    pub max_pixels: Option<usize>,
    /// Refine the RANSAC pose on descriptor matches (models without a bank skip it).
    pub match_refine: bool,
    /// τ in pixels of the match refinement.
    pub match_threshold_px: f64,
    /// Move each matched pixel to the sub-cell peak of its similarity first.
    pub match_subcell: bool,
    /// Scale in pixels of the Cauchy loss both match refinements fit; 0: squared errors.
    pub match_cauchy_px: f64,
    /// When to match every grid pixel again to the bank cells the refined pose projects
    /// near it, whatever its leaf, and refine on those matches; the confidence is then the
    /// larger of the two stages'.
    pub match_projected: ProjectedMatch,
    /// Query cells searched around where a bank point lands: ±this many (0..=4).
    pub projected_radius_cells: usize,
    /// τ in pixels of the projected refinement.
    pub projected_threshold_px: f64,
    /// A pose whose confidence is below this is rejected.
    pub min_confidence: f64,
    /// Seed of the RANSAC.
    pub seed: u64,
    /// Threads of the RANSAC and the refinement; `None`: rayon's global pool.
    pub num_threads: Option<usize>,
}

impl Default for LocalizeOptions {
    fn default() -> Self {
        let ransac = RansacOptions::default();
        Self {
            hypotheses: ransac.hypotheses,
            threshold_px: ransac.refine.threshold_px,
            refine_iters: ransac.refine.refine_iters,
            max_pixels: Some(2000),
            match_refine: true,
            match_threshold_px: 4.0,
            match_subcell: true,
            match_cauchy_px: 2.0,
            match_projected: ProjectedMatch::Rescue,
            projected_radius_cells: 1,
            projected_threshold_px: 2.0,
            min_confidence: 0.5,
            seed: ransac.seed,
            num_threads: None,
        }
    }
}

impl LocalizeOptions {
    /// Checks every option; the error names the first bad one.
    pub fn validate(&self) -> Result<(), NativeError> {
        if self.max_pixels.is_some_and(|n| n < 4) {
            return Err(NativeError::invalid("max_pixels", "must be >= 4 or None"));
        }
        if !(self.match_threshold_px.is_finite() && self.match_threshold_px > 0.0) {
            return Err(NativeError::invalid("match_threshold_px", "must be > 0"));
        }
        if !(self.match_cauchy_px.is_finite() && self.match_cauchy_px >= 0.0) {
            return Err(NativeError::invalid("match_cauchy_px", "must be >= 0"));
        }
        if !(self.projected_threshold_px.is_finite() && self.projected_threshold_px > 0.0) {
            return Err(NativeError::invalid(
                "projected_threshold_px",
                "must be > 0",
            ));
        }
        if self.projected_radius_cells > 4 {
            return Err(NativeError::invalid(
                "projected_radius_cells",
                "must be in [0, 4]",
            ));
        }
        if !(0.0..=1.0).contains(&self.min_confidence) {
            return Err(NativeError::invalid("min_confidence", "must be in [0, 1]"));
        }
        self.ransac().validate()?;
        Ok(())
    }

    fn ransac(&self) -> RansacOptions {
        RansacOptions {
            hypotheses: self.hypotheses,
            seed: self.seed,
            num_threads: self.num_threads,
            refine: RefineOptions {
                threshold_px: self.threshold_px,
                refine_iters: self.refine_iters,
                ..RefineOptions::default()
            },
            ..RansacOptions::default()
        }
    }
}

/// An `(H, W, 3)` RGB image, row-major, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct RgbImage<'a> {
    data_hw3: &'a [u8],
    height: usize,
    width: usize,
}

impl<'a> RgbImage<'a> {
    /// `data_hw3` must hold `height · width · 3` bytes; each side at least
    /// [`MIN_QUERY_SIDE_PX`].
    pub fn new(data_hw3: &'a [u8], height: usize, width: usize) -> Result<Self, NativeError> {
        if height.checked_mul(width).and_then(|n| n.checked_mul(3)) != Some(data_hw3.len()) {
            return Err(NativeError::invalid(
                "image",
                format!(
                    "{} bytes are not a {height}x{width} RGB image",
                    data_hw3.len()
                ),
            ));
        }
        if height.min(width) < MIN_QUERY_SIDE_PX {
            return Err(NativeError::invalid(
                "image",
                format!(
                    "{height}x{width} px is too small to localize (each side must be at \
                     least {MIN_QUERY_SIDE_PX} px)"
                ),
            ));
        }
        Ok(Self {
            data_hw3,
            height,
            width,
        })
    }
}

/// Milliseconds of each stage of one query (`Localization.timings_ms`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Timings {
    /// Resize and extractor.
    pub extractor_ms: f64,
    /// Classifier decoding.
    pub classifier_ms: f64,
    /// Pixel selection and RANSAC.
    pub ransac_ms: f64,
    /// Both match stages: descriptor matching, sub-cell steps and refinements.
    pub match_ms: f64,
    /// Evidence and confidence of both stages, and the rejection.
    pub confidence_ms: f64,
    /// The whole query.
    pub total_ms: f64,
}

/// The pose of one query (`srcloc.localize.Localization`).
#[derive(Debug, Clone, PartialEq)]
pub struct Localization {
    /// camera → world, 4 × 4; `None` when no pose was found or it was rejected.
    pub cam_to_world: Option<Matrix4<f64>>,
    /// The pose found, accepted or not.
    pub estimated_cam_to_world: Option<Matrix4<f64>>,
    /// `(H/8 · W/8)` final inliers over the grid pixels, row-major.
    pub inliers: Vec<bool>,
    /// Number of final inliers.
    pub n_inliers: usize,
    /// The RANSAC's soft outlier score at its pose (NaN without one).
    pub score: f64,
    /// Probability in [0, 1] that the pose is within 5 cm / 5° (0 without a pose).
    pub confidence: f64,
    /// What the confidence was computed from.
    pub evidence: Evidence,
    /// Time per stage.
    pub timings: Timings,
}

impl Localization {
    /// A pose was found but its confidence was below `min_confidence`.
    pub fn rejected(&self) -> bool {
        self.estimated_cam_to_world.is_some() && self.cam_to_world.is_none()
    }
}

/// An export loaded with its two networks, reused for every query.
pub struct Localizer {
    export: Export,
    extractor: Mutex<Session>,
    classifier: Mutex<Session>,
}

impl std::fmt::Debug for Localizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Localizer")
            .field("export", &self.export.path)
            .finish_non_exhaustive()
    }
}

static RUNTIME: OnceLock<Result<(), String>> = OnceLock::new();

/// Loads ONNX Runtime once per process, checking first what `ort` would panic on.
fn load_runtime(path: Option<&Path>) -> Result<(), NativeError> {
    let result = RUNTIME.get_or_init(|| {
        let path = path
            .map(|p| p.display().to_string())
            .or_else(|| {
                std::env::var("ORT_DYLIB_PATH")
                    .ok()
                    .filter(|s| !s.is_empty())
            })
            .unwrap_or_else(|| "libonnxruntime.so".into());
        let hint = "install the onnxruntime wheel or a system package and point \
                    ORT_DYLIB_PATH at its libonnxruntime.so";
        // SAFETY: loading ONNX Runtime runs its initialisers, as `ort` would.
        let lib = unsafe { libloading::Library::new(&path) }
            .map_err(|e| format!("cannot load {path} ({e}); {hint}"))?;
        // SAFETY: the symbol's type is that of the C API; the string is static in the lib.
        let version = unsafe {
            let get: libloading::Symbol<unsafe extern "C" fn() -> *const ort::sys::OrtApiBase> =
                lib.get(b"OrtGetApiBase")
                    .map_err(|e| format!("{path} is not ONNX Runtime ({e})"))?;
            let base = get();
            if base.is_null() {
                return Err(format!("{path} is not ONNX Runtime (no API base)"));
            }
            let v = ((*base).GetVersionString)();
            std::ffi::CStr::from_ptr(v).to_string_lossy().into_owned()
        };
        let minor = version
            .split('.')
            .nth(1)
            .and_then(|m| m.parse::<u32>().ok());
        if minor.is_none_or(|m| m < ort::MINOR_VERSION) {
            return Err(format!(
                "{path} is ONNX Runtime {version}; srcloc needs 1.{} or newer",
                ort::MINOR_VERSION
            ));
        }
        ort::init_from(path)
            .with_name("srcloc")
            .commit()
            .map_err(|e| e.to_string())?;
        Ok(())
    });
    result.clone().map_err(NativeError::Runtime)
}

fn session(export: &Export, name: &str, options: &OpenOptions) -> Result<Session, NativeError> {
    Session::builder()?
        .with_optimization_level(GraphOptimizationLevel::Level3)?
        .with_intra_threads(options.num_threads.unwrap_or(0))?
        .with_inter_threads(1)?
        // Spinning workers compete with the RANSAC's threads (and anyone else's) for cores.
        .with_intra_op_spinning(false)?
        .commit_from_memory(export.network(name))
        .map_err(|e| NativeError::bad_export(&export.path, format!("{name}: {e}")))
}

/// The pixel centre of row-major cell `cell` of a grid `gw` cells wide.
fn grid_pixel(cell: usize, gw: usize) -> [f64; 2] {
    let (i, j) = (cell / gw, cell % gw);
    [
        (GRID_STRIDE * j) as f64 + 4.0,
        (GRID_STRIDE * i) as f64 + 4.0,
    ]
}

/// A pose refined on matches and its inlier mask over them.
type Refined = (Isometry3<f64>, Vec<bool>);

/// A query's `(C, H/8, W/8)` features and its camera, for refining on matches.
struct Grid<'a> {
    features: &'a [f32],
    dims: [usize; 3],
    k: &'a Intrinsics,
}

impl Grid<'_> {
    /// `pose` refined on one-to-one matches of grid `cells` to bank `rows` (each pixel moved
    /// to its sub-cell peak first with `match_subcell`), with its inlier mask over the
    /// matches; `None` with fewer than 4 matches or inliers (`localize._refine_on_matches`).
    fn refine_on_matches(
        &self,
        bank: &export::Bank,
        pose: &Isometry3<f64>,
        cells: &[usize],
        rows: &[usize],
        threshold_px: f64,
        options: &LocalizeOptions,
    ) -> Result<Option<Refined>, NativeError> {
        if cells.len() < 4 {
            return Ok(None);
        }
        let [c, _, gw] = self.dims;
        let mut pixels: Vec<[f64; 2]> = cells.iter().map(|&i| grid_pixel(i, gw)).collect();
        if options.match_subcell {
            let bank_nc: Vec<f32> = rows
                .iter()
                .flat_map(|&row| bank.rows_mc[row * c..(row + 1) * c].iter().copied())
                .collect();
            let shift = subcell::subcell_shift_cells(self.features, self.dims, cells, &bank_nc);
            for (p, s) in pixels.iter_mut().zip(&shift) {
                p[0] += GRID_STRIDE as f64 * s[0];
                p[1] += GRID_STRIDE as f64 * s[1];
            }
        }
        let points: Vec<[f64; 3]> = rows.iter().map(|&row| bank.points_m3[row]).collect();
        let refine = RefineOptions {
            threshold_px,
            refine_iters: options.refine_iters,
            cauchy_px: options.match_cauchy_px,
            ..RefineOptions::default()
        };
        let corr = Correspondences::new(&pixels, &points, 1)?;
        let refined = ransac_core::refine(&corr, self.k, pose, &refine, options.num_threads)?;
        Ok(refined.cam_from_world.map(|p| (p, refined.inliers)))
    }
}

/// The `(cells.len(), C)` descriptors of grid `cells`, row-major, from the `(C, H/8 · W/8)`
/// `features`.
fn cell_descriptors(features: &[f32], c: usize, cells: &[usize]) -> Vec<f32> {
    let hw = features.len() / c;
    let mut out = vec![0f32; cells.len() * c];
    for (row, &cell) in out.chunks_exact_mut(c).zip(cells) {
        for (ch, v) in row.iter_mut().enumerate() {
            *v = features[ch * hw + cell];
        }
    }
    out
}

/// The grid's inliers are the refinement's: `cells[j]` is one where match `j` is.
fn mark_inliers(inliers: &mut [bool], cells: &[usize], refined_inliers: &[bool]) {
    inliers.iter_mut().for_each(|v| *v = false);
    for (&cell, &inlier) in cells.iter().zip(refined_inliers) {
        inliers[cell] = inlier;
    }
}

fn inverse(pose: &Isometry3<f64>) -> Matrix4<f64> {
    pose.inverse().to_homogeneous()
}

impl Localizer {
    /// Opens the export folder at `path` with the default [`OpenOptions`].
    pub fn open(path: &Path) -> Result<Self, NativeError> {
        Self::open_with(path, &OpenOptions::default())
    }

    /// Opens the export folder at `path`: reads and verifies it ([`Export::open`]), loads
    /// ONNX Runtime and both networks.
    pub fn open_with(path: &Path, options: &OpenOptions) -> Result<Self, NativeError> {
        if options.num_threads == Some(0) {
            return Err(NativeError::invalid("num_threads", "must be >= 1 or None"));
        }
        let mut export = Export::open(path)?;
        load_runtime(options.onnxruntime_path.as_deref())?;
        let extractor = session(&export, "extractor.onnx", options)?;
        let classifier = session(&export, "classifier.onnx", options)?;
        export.release_files();
        Ok(Self {
            export,
            extractor: Mutex::new(extractor),
            classifier: Mutex::new(classifier),
        })
    }

    /// The verified export.
    pub fn export(&self) -> &Export {
        &self.export
    }

    /// [`Self::localize_with`] the default [`LocalizeOptions`].
    pub fn localize(
        &self,
        image: &RgbImage,
        k_33: &Matrix3<f64>,
    ) -> Result<Localization, NativeError> {
        self.localize_with(image, k_33, &LocalizeOptions::default())
    }

    /// The pose of one query image of intrinsics `k_33` (pixels of this image).
    pub fn localize_with(
        &self,
        image: &RgbImage,
        k_33: &Matrix3<f64>,
        options: &LocalizeOptions,
    ) -> Result<Localization, NativeError> {
        options.validate()?;
        if k_33.iter().any(|v| !v.is_finite()) {
            return Err(NativeError::invalid("K", "must be finite"));
        }
        let t0 = Instant::now();
        let [h, w] = self.export.image_size;
        let (pixels_hw3, k) = if [image.height, image.width] == [h, w] {
            (image.data_hw3.to_vec(), *k_33)
        } else {
            resize::to_working_size(image.data_hw3, [image.height, image.width], k_33, [h, w])
        };
        let k_matrix = k;
        let k = Intrinsics::new(k)?;
        let (gh, gw, c) = (h / GRID_STRIDE, w / GRID_STRIDE, self.export.channels);
        let features = self.run_extractor(pixels_hw3, [h, w], [c, gh, gw])?;
        let t1 = Instant::now();
        let (leaf, prob) = self.run_classifier(&features, [c, gh, gw])?;
        let t2 = Instant::now();

        let grid_pixel = |cell: usize| grid_pixel(cell, gw);
        let valid: Vec<usize> = (0..gh * gw).filter(|&i| leaf[i] >= 0).collect();
        let mut keep = valid.clone();
        if let Some(max_pixels) = options.max_pixels.filter(|&m| keep.len() > m) {
            // As numpy's stable argsort of −prob: ties keep their order.
            keep.sort_by(|&a, &b| {
                prob[b]
                    .partial_cmp(&prob[a])
                    .unwrap_or(std::cmp::Ordering::Equal)
            });
            keep.truncate(max_pixels);
            keep.sort_unstable();
        }
        let candidates = &self.export.leaf_candidates;
        let q = candidates.shape[1];
        let keep_pixels: Vec<[f64; 2]> = keep.iter().map(|&i| grid_pixel(i)).collect();
        let mut keep_candidates = Vec::with_capacity(keep.len() * q);
        for &i in &keep {
            let l = leaf[i] as usize;
            keep_candidates.extend(
                candidates.data[l * q * 3..(l + 1) * q * 3]
                    .chunks_exact(3)
                    .map(|p| [p[0], p[1], p[2]]),
            );
        }
        let corr = Correspondences::new(&keep_pixels, &keep_candidates, q)?;
        let estimate = ransac_core::ransac(&corr, &k, &options.ransac())?;
        let t3 = Instant::now();

        let mut cam_from_world = estimate.cam_from_world;
        let mut inliers = vec![false; gh * gw];
        for (&i, &inlier) in keep.iter().zip(&estimate.inliers) {
            inliers[i] = inlier;
        }
        let hw = gh * gw;
        let grid = Grid {
            features: &features,
            dims: [c, gh, gw],
            k: &k,
        };
        let calibration = &self.export.calibration;
        // Time spent on the evidence and the confidence within and between the match stages,
        // reported as `confidence_ms` rather than `match_ms`.
        let mut evidence_time = Duration::ZERO;
        let (mut match_pixels, mut match_inliers, mut match_similarity) = (0, 0, 0.0);
        if let (true, Some(bank), Some(pose)) =
            (options.match_refine, &self.export.bank, cam_from_world)
        {
            // Every pixel with a leaf: a wrong leaf gives a far match, which the gate drops.
            let query = cell_descriptors(&features, c, &valid);
            let leaves: Vec<i64> = valid.iter().map(|&i| leaf[i]).collect();
            let best =
                LeafBank::new(&bank.rows_mc, &bank.leaf_starts, c)?.best_cells(&query, &leaves)?;
            let matched: Vec<(usize, usize)> = best
                .iter()
                .enumerate()
                .filter_map(|(j, b)| b.map(|row| (j, row)))
                .collect();
            let cells: Vec<usize> = matched.iter().map(|&(j, _)| valid[j]).collect();
            let rows: Vec<usize> = matched.iter().map(|&(_, row)| row).collect();
            let threshold = options.match_threshold_px;
            if let Some((refined_pose, refined_inliers)) =
                grid.refine_on_matches(bank, &pose, &cells, &rows, threshold, options)?
            {
                cam_from_world = Some(refined_pose);
                mark_inliers(&mut inliers, &cells, &refined_inliers);
                match_pixels = cells.len();
                match_inliers = refined_inliers.iter().filter(|v| **v).count();
                let started = Instant::now();
                let inlier_of = |j: &usize| refined_inliers[*j];
                match_similarity = mean_similarity(
                    &query,
                    &bank.rows_mc,
                    c,
                    (0..matched.len()).filter(inlier_of).map(|j| matched[j].0),
                    (0..matched.len()).filter(inlier_of).map(|j| rows[j]),
                );
                evidence_time += started.elapsed();
            }
        }
        // The match refinement's confidence is calibrated on the evidence up to here
        // (docs/design.md §1 step 6); the projected match, if it runs, adds its own.
        let started = Instant::now();
        let found = cam_from_world.is_some();
        let mut evidence = Evidence {
            ransac_inliers: if found { estimate.n_inliers } else { 0 },
            ransac_pixels: keep.len(),
            match_inliers,
            match_pixels,
            match_similarity,
            inlier_spread: confidence::spread(&inliers, gh, gw, calibration.spread_blocks),
            ..Evidence::default()
        };
        let mut confidence = if found {
            confidence::confidence(calibration, &evidence)
        } else {
            0.0
        };
        evidence_time += started.elapsed();
        let projected_calibration = self.export.projected_calibration.as_ref();
        let run_projected = match options.match_projected {
            ProjectedMatch::Never => false,
            ProjectedMatch::Rescue => {
                projected_calibration.is_some() && confidence < options.min_confidence
            }
            ProjectedMatch::Always => true,
        };
        if let (true, Some(bank), Some(pose)) = (run_projected, &self.export.bank, cam_from_world) {
            // Each cell's descriptor in the bank's basis (`DescriptorBank._rows_MK`).
            let kb = bank.basis_ck.len() / c;
            let mut query_hwk = vec![0f32; hw * kb];
            for ch in 0..c {
                let basis_row = &bank.basis_ck[ch * kb..(ch + 1) * kb];
                for (cell, out) in query_hwk.chunks_exact_mut(kb).enumerate() {
                    let v = features[ch * hw + cell];
                    for (o, &b) in out.iter_mut().zip(basis_row) {
                        *o += v * b;
                    }
                }
            }
            let pose_44 = pose.to_homogeneous();
            let camera = PosedCamera {
                k_33: std::array::from_fn(|i| k_matrix[(i / 3, i % 3)]),
                cam_from_world_34: std::array::from_fn(|i| pose_44[(i / 4, i % 4)]),
            };
            let projected = ProjectedOptions {
                radius_cells: options.projected_radius_cells,
                ..ProjectedOptions::default()
            };
            let query = QueryGrid {
                descriptors: &query_hwk,
                grid_hw: [gh, gw],
                stride_px: GRID_STRIDE as f64,
            };
            let best = best_projected_cells(
                &bank.rows_mk,
                &bank.points_m3,
                kb,
                &query,
                &camera,
                &projected,
            )?;
            let (cells, rows): (Vec<usize>, Vec<usize>) = best
                .iter()
                .enumerate()
                .filter_map(|(cell, b)| b.map(|row| (cell, row)))
                .unzip();
            let threshold = options.projected_threshold_px;
            if let Some((refined_pose, refined_inliers)) =
                grid.refine_on_matches(bank, &pose, &cells, &rows, threshold, options)?
            {
                cam_from_world = Some(refined_pose);
                mark_inliers(&mut inliers, &cells, &refined_inliers);
                let started = Instant::now();
                let (inlier_cells, inlier_rows): (Vec<usize>, Vec<usize>) = (0..cells.len())
                    .filter(|&j| refined_inliers[j])
                    .map(|j| (cells[j], rows[j]))
                    .unzip();
                evidence.projected_inliers = inlier_cells.len();
                evidence.projected_pixels = cells.len();
                evidence.projected_similarity = mean_similarity(
                    &cell_descriptors(&features, c, &inlier_cells),
                    &bank.rows_mc,
                    c,
                    0..inlier_cells.len(),
                    inlier_rows.into_iter(),
                );
                evidence.projected_spread =
                    confidence::spread(&inliers, gh, gw, calibration.spread_blocks);
                if let Some(calibration) = projected_calibration {
                    let projected_confidence =
                        confidence::projected_confidence(calibration, &evidence);
                    confidence = confidence.max(projected_confidence);
                }
                evidence_time += started.elapsed();
            }
        }
        let t4 = Instant::now();
        let estimated = cam_from_world.as_ref().map(inverse);
        let accepted = found && confidence >= options.min_confidence;
        let t5 = Instant::now();
        let ms = |a: Instant, b: Instant| 1e3 * (b - a).as_secs_f64();
        let evidence_ms = 1e3 * evidence_time.as_secs_f64();
        Ok(Localization {
            cam_to_world: if accepted { estimated } else { None },
            estimated_cam_to_world: estimated,
            n_inliers: inliers.iter().filter(|v| **v).count(),
            inliers,
            score: estimate.score,
            confidence,
            evidence,
            timings: Timings {
                extractor_ms: ms(t0, t1),
                classifier_ms: ms(t1, t2),
                ransac_ms: ms(t2, t3),
                match_ms: ms(t3, t4) - evidence_ms,
                confidence_ms: ms(t4, t5) + evidence_ms,
                total_ms: ms(t0, t5),
            },
        })
    }

    fn run_extractor(
        &self,
        pixels_hw3: Vec<u8>,
        [h, w]: [usize; 2],
        chw: [usize; 3],
    ) -> Result<Vec<f32>, NativeError> {
        let input = Tensor::from_array(([h, w, 3], pixels_hw3))?;
        let mut session = self.extractor.lock().unwrap_or_else(|e| e.into_inner());
        let outputs = session.run(ort::inputs!["image_HW3" => input])?;
        let (shape, data) = outputs["features_CHW"].try_extract_tensor::<f32>()?;
        check_shape("features_CHW", shape, &chw)?;
        Ok(data.to_vec())
    }

    fn run_classifier(
        &self,
        features: &[f32],
        chw: [usize; 3],
    ) -> Result<(Vec<i64>, Vec<f32>), NativeError> {
        let input = Tensor::from_array((chw, features.to_vec()))?;
        let mut session = self.classifier.lock().unwrap_or_else(|e| e.into_inner());
        let outputs = session.run(ort::inputs!["features_CHW" => input])?;
        let n = chw[1] * chw[2];
        let (shape, leaf) = outputs["leaf_N"].try_extract_tensor::<i64>()?;
        check_shape("leaf_N", shape, &[n])?;
        let (shape, prob) = outputs["prob_N"].try_extract_tensor::<f32>()?;
        check_shape("prob_N", shape, &[n])?;
        let n_leaves = self.export.n_leaves() as i64;
        if let Some(bad) = leaf.iter().find(|&&l| l >= n_leaves) {
            return Err(NativeError::Runtime(format!(
                "classifier: leaf {bad} is not below the export's {n_leaves} leaves"
            )));
        }
        Ok((leaf.to_vec(), prob.to_vec()))
    }
}

fn check_shape(name: &str, shape: &[i64], want: &[usize]) -> Result<(), NativeError> {
    if shape.len() != want.len() || shape.iter().zip(want).any(|(&s, &w)| s as usize != w) {
        return Err(NativeError::Runtime(format!(
            "{name} has shape {shape:?}, expected {want:?}"
        )));
    }
    Ok(())
}

/// Mean cosine similarity of the query rows `query_rows` (of `query_nc`, any scale) to the
/// unit bank rows `bank_rows` (of `bank_nc`), pairwise (`localize._mean_similarity`).
fn mean_similarity(
    query_nc: &[f32],
    bank_nc: &[f32],
    c: usize,
    query_rows: impl Iterator<Item = usize>,
    bank_rows: impl Iterator<Item = usize>,
) -> f64 {
    let (mut sum, mut n) = (0f64, 0usize);
    for (qi, bi) in query_rows.zip(bank_rows) {
        let q = &query_nc[qi * c..(qi + 1) * c];
        let b = &bank_nc[bi * c..(bi + 1) * c];
        let norm = q.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        sum += f64::from(q.iter().zip(b).map(|(x, y)| x * y).sum::<f32>() / norm);
        n += 1;
    }
    if n == 0 { 0.0 } else { sum / n as f64 }
}
