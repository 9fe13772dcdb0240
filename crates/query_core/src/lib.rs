//! The srcloc query after the networks, written once for Python (`srcloc._core`), Rust
//! (`srcloc_native`) and C (`srcloc_capi`): the networks' dense features and per-pixel leaf
//! predictions, the scene's leaf candidates and descriptor bank, K at the working size and
//! one [`LocalizeOptions`] give a [`Localization`] — the pose, its inliers, its evidence and
//! its calibrated confidence.
//!
//! ```no_run
//! # use nalgebra::Matrix3;
//! # use query_core::{LocalizeOptions, NetworkOutputs, Scene, localize};
//! # fn run(scene: &Scene, features: &[f32], leaf: &[i64], prob: &[f32]) -> Result<(), query_core::QueryError> {
//! let k = Matrix3::new(585.0, 0.0, 320.0, 0.0, 585.0, 240.0, 0.0, 0.0, 1.0);
//! let outputs = NetworkOutputs { features_chw: features, grid_chw: [128, 60, 80], leaf, prob, fine: None };
//! let found = localize(scene, &outputs, &k, &LocalizeOptions::default())?;
//! if let Some(cam_to_world) = found.cam_to_world {
//!     println!("{cam_to_world}");
//! }
//! # Ok(()) }
//! ```
//!
//! Modules: [`options`] (the defaults and bounds every binding reads), [`grid`] (the
//! output grid's constants), [`scene`] (the
//! arrays a query reads, checked once), [`pipeline`] (the stages), [`confidence`] (the
//! evidence and its fitted calibrations), [`subcell`] (the sub-cell step), [`intrinsics`]
//! (the camera-model check), [`featuremetric`] (the last stage: the pose on the fine feature
//! map), [`tracking`] (a video frame's pose from a prior on the fine map alone). No Python, no
//! ONNX Runtime: the bindings run the networks and hand their outputs over.
#![warn(missing_docs)]

pub mod confidence;
mod error;
pub mod featuremetric;
pub mod grid;
pub mod intrinsics;
pub mod options;
pub mod pipeline;
pub mod scene;
pub mod subcell;
pub mod tracking;

pub use confidence::{Calibration, Evidence, ProjectedCalibration};
pub use error::QueryError;
pub use featuremetric::FineMap;
pub use grid::{GRID_STRIDE, MIN_QUERY_SIDE_PX};
pub use options::{LocalizeOptions, OptionError, ProjectedMatch};
pub use pipeline::{Localization, NetworkOutputs, Timings, check_request, localize, track};
pub use scene::{Bank, FineRows, Scene};
