//! The whole srcloc query path in Rust: an export of `srcloc export` (ONNX networks and
//! arrays, `python/srcloc/export.py`) and a query image with its K give a pose, as
//! `srcloc.localize.Localizer.localize` does with `LocalizeConfig(bf16=False)`.
//!
//! ```no_run
//! use nalgebra::{Isometry3, Matrix3};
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
//! Steps: the image resized to the working size with K scaled ([`resize`]), the extractor
//! and the level-by-level classifier decoding (ONNX Runtime), then everything after the
//! networks in `query_core` — the same code that `srcloc.localize` calls, so that a pose
//! here equals Python's for the same network outputs. Poses: `cam_from_world` maps world
//! to camera (`x ≃ K (R X + t)`); a [`Localization`] reports `cam_to_world`, its inverse,
//! as Python does.
//!
//! ONNX Runtime is loaded at run time from [`OpenOptions::onnxruntime_path`], else the
//! `ORT_DYLIB_PATH` environment variable, else `libonnxruntime.so` on the loader's path
//! (the PyPI `onnxruntime` wheel ships one in `onnxruntime/capi/`).
#![warn(missing_docs)]

mod error;
pub mod export;
pub mod resize;

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

use nalgebra::{Isometry3, Matrix3};
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::Tensor;
pub use query_core::{
    Evidence, FineMap, GRID_STRIDE, Localization, LocalizeOptions, MIN_QUERY_SIDE_PX,
    NetworkOutputs, ProjectedMatch, Timings,
};

pub use error::NativeError;
pub use export::Export;

/// How a [`Localizer`] runs its networks.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OpenOptions {
    /// ONNX Runtime's threads per network; `None`: its default (one per core).
    pub num_threads: Option<usize>,
    /// The ONNX Runtime shared library; `None`: `ORT_DYLIB_PATH`, else `libonnxruntime.so`.
    /// The first localizer of a process loads it; later ones share it.
    pub onnxruntime_path: Option<PathBuf>,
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

/// An export loaded with its networks, reused for every query.
pub struct Localizer {
    export: Export,
    extractor: Mutex<Session>,
    /// The fine map alone (`fine.onnx`, export format 4), for the tracked step.
    fine: Option<Mutex<Session>>,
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

impl Localizer {
    /// Opens the export folder at `path` with the default [`OpenOptions`].
    pub fn open(path: &Path) -> Result<Self, NativeError> {
        Self::open_with(path, &OpenOptions::default())
    }

    /// Opens the export folder at `path`: reads and verifies it ([`Export::open`]), loads
    /// ONNX Runtime and the networks.
    pub fn open_with(path: &Path, options: &OpenOptions) -> Result<Self, NativeError> {
        if options.num_threads == Some(0) {
            return Err(NativeError::invalid("num_threads", "must be >= 1 or None"));
        }
        let mut export = Export::open(path)?;
        load_runtime(options.onnxruntime_path.as_deref())?;
        let extractor = session(&export, "extractor.onnx", options)?;
        let fine = export
            .has_network("fine.onnx")
            .then(|| session(&export, "fine.onnx", options))
            .transpose()?;
        let classifier = session(&export, "classifier.onnx", options)?;
        export.release_files();
        Ok(Self {
            export,
            extractor: Mutex::new(extractor),
            fine: fine.map(Mutex::new),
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
        self.query(image, k_33, None, options)
    }

    /// The pose of one frame of a video from `prior_cam_to_world` (camera → world: the
    /// previous frame's pose, a motion model's prediction, odometry), `query_core::track`:
    /// the fine map alone (`fine.onnx`; an export of format 3 runs the whole extractor for
    /// it), then the feature-metric refinement from the prior on it in place of the
    /// classifier, the RANSAC and the match stages. A rejected pose
    /// (`cam_to_world` `None`) is the caller's cue to [`Self::localize_with`] the frame
    /// instead; Python's `Localizer.track` predicts the prior at constant velocity and does
    /// so. The export needs a fine map.
    pub fn track_with(
        &self,
        image: &RgbImage,
        k_33: &Matrix3<f64>,
        prior_cam_to_world: &Isometry3<f64>,
        options: &LocalizeOptions,
    ) -> Result<Localization, NativeError> {
        self.query(image, k_33, Some(prior_cam_to_world), options)
    }

    /// [`Self::localize_with`], or with a prior [`Self::track_with`].
    fn query(
        &self,
        image: &RgbImage,
        k_33: &Matrix3<f64>,
        prior_cam_to_world: Option<&Isometry3<f64>>,
        options: &LocalizeOptions,
    ) -> Result<Localization, NativeError> {
        // Before the networks, so that a bad option costs no inference.
        query_core::check_request(k_33, options)?;
        let t0 = Instant::now();
        let [h, w] = self.export.image_size;
        let (pixels_hw3, k) = if [image.height, image.width] == [h, w] {
            (image.data_hw3.to_vec(), *k_33)
        } else {
            resize::to_working_size(image.data_hw3, [image.height, image.width], k_33, [h, w])
        };
        let grid_chw = [self.export.channels, h / GRID_STRIDE, w / GRID_STRIDE];
        let stride_px = self.export.fine_stride_px;
        fn fine_map((data, hwc): &(Vec<f32>, [usize; 3]), stride_px: usize) -> FineMap<'_> {
            FineMap {
                data_hwc: data,
                hwc: *hwc,
                stride_px,
            }
        }
        // Tracking runs no classifier: its time is 0, not the instant between two clocks.
        let (mut found, t1, t2) = match prior_cam_to_world {
            Some(prior) => {
                let fine = match &self.fine {
                    Some(session) => Some(self.run_fine(session, pixels_hw3, [h, w])?),
                    None => self.run_extractor(pixels_hw3, [h, w], grid_chw)?.1,
                };
                let t1 = Instant::now();
                let Some(fine) = fine.as_ref() else {
                    return Err(NativeError::invalid(
                        "prior_cam_to_world",
                        "this export has no fine map to track with: localize each frame",
                    ));
                };
                (
                    self.track_outputs(&fine_map(fine, stride_px), &k, prior, options)?,
                    t1,
                    t1,
                )
            }
            None => {
                let (features, fine) = self.run_extractor(pixels_hw3, [h, w], grid_chw)?;
                let t1 = Instant::now();
                let (leaf, prob) = self.run_classifier(&features, grid_chw)?;
                let t2 = Instant::now();
                let outputs = NetworkOutputs {
                    features_chw: &features,
                    grid_chw,
                    leaf: &leaf,
                    prob: &prob,
                    fine: fine.as_ref().map(|f| fine_map(f, stride_px)),
                };
                (self.localize_outputs(&outputs, &k, options)?, t1, t2)
            }
        };
        let ms = |a: Instant, b: Instant| 1e3 * (b - a).as_secs_f64();
        found.timings.extractor_ms = ms(t0, t1);
        found.timings.classifier_ms = ms(t1, t2);
        found.timings.total_ms += ms(t0, t2);
        Ok(found)
    }

    /// The pose from network outputs computed elsewhere (another runtime, a GPU) for a
    /// query at the export's working size, `k_33` scaled to it: what [`Self::localize_with`]
    /// does after its networks, with the extractor and classifier times 0.
    pub fn localize_outputs(
        &self,
        outputs: &NetworkOutputs<'_>,
        k_33: &Matrix3<f64>,
        options: &LocalizeOptions,
    ) -> Result<Localization, NativeError> {
        Ok(query_core::localize(
            &self.export.scene,
            outputs,
            k_33,
            options,
        )?)
    }

    /// What [`Self::track_with`] does after the extractor, on a fine map computed
    /// elsewhere.
    pub fn track_outputs(
        &self,
        fine: &FineMap<'_>,
        k_33: &Matrix3<f64>,
        prior_cam_to_world: &Isometry3<f64>,
        options: &LocalizeOptions,
    ) -> Result<Localization, NativeError> {
        Ok(query_core::track(
            &self.export.scene,
            fine,
            k_33,
            prior_cam_to_world,
            options,
        )?)
    }

    /// The extractor's `features_CHW` and, in an export with a fine map, `fine_HWC` with its
    /// shape.
    #[allow(clippy::type_complexity)]
    fn run_extractor(
        &self,
        pixels_hw3: Vec<u8>,
        [h, w]: [usize; 2],
        chw: [usize; 3],
    ) -> Result<(Vec<f32>, Option<(Vec<f32>, [usize; 3])>), NativeError> {
        let input = Tensor::from_array(([h, w, 3], pixels_hw3))?;
        let mut session = self.extractor.lock().unwrap_or_else(|e| e.into_inner());
        let outputs = session.run(ort::inputs!["image_HW3" => input])?;
        let (shape, data) = outputs["features_CHW"].try_extract_tensor::<f32>()?;
        check_shape("features_CHW", shape, &chw)?;
        let fine = match outputs.get("fine_HWC") {
            Some(value) if self.export.fine_stride_px > 0 => Some(self.fine_output(value, [h, w])?),
            _ => None,
        };
        Ok((data.to_vec(), fine))
    }

    /// `fine.onnx`'s `fine_HWC` with its shape: the fine map alone, the tracked step's input.
    fn run_fine(
        &self,
        session: &Mutex<Session>,
        pixels_hw3: Vec<u8>,
        [h, w]: [usize; 2],
    ) -> Result<(Vec<f32>, [usize; 3]), NativeError> {
        let input = Tensor::from_array(([h, w, 3], pixels_hw3))?;
        let mut session = session.lock().unwrap_or_else(|e| e.into_inner());
        let outputs = session.run(ort::inputs!["image_HW3" => input])?;
        self.fine_output(&outputs["fine_HWC"], [h, w])
    }

    /// A network's `fine_HWC` output, checked to be the fine map of an `(h, w)` image.
    fn fine_output(
        &self,
        value: &ort::value::DynValue,
        [h, w]: [usize; 2],
    ) -> Result<(Vec<f32>, [usize; 3]), NativeError> {
        let stride = self.export.fine_stride_px.max(1);
        let (shape, fine) = value.try_extract_tensor::<f32>()?;
        let c = usize::try_from(shape.last().copied().unwrap_or(0)).unwrap_or(0);
        let fine_hwc = [h / stride, w / stride, c];
        check_shape("fine_HWC", shape, &fine_hwc)?;
        Ok((fine.to_vec(), fine_hwc))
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
