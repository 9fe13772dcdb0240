//! One-to-many PnP-RANSAC for scene-region-classification localization.
//!
//! Poses are `cam_from_world` (world → camera, OpenCV convention): a pixel is
//! `x ≃ K (R X + t)`. Every public entry validates its input and returns a
//! [`RansacError`] instead of panicking; "no pose found" is an outcome
//! (`Estimate::cam_from_world == None`), not an error.
//!
//! - [`p3p`]: Lambda Twist P3P.
//! - [`Correspondences`]: pixels with 1..=64 candidate world points each (NaN padding).
//! - [`ransac()`]: hypotheses, soft inlier scoring ([`score`]), refinement ([`refine`]).
//! - [`synthetic`]: a realistic problem generator for tests, benchmarks and examples.

pub mod camera;
pub mod correspondences;
pub mod error;
pub mod p3p;
pub mod ransac;
pub mod refine;
pub mod score;
pub mod synthetic;

pub use camera::{Intrinsics, project_points};
pub use correspondences::{Correspondences, MAX_CANDIDATES};
pub use error::RansacError;
pub use ransac::{Estimate, RansacOptions, Stats, ransac, refine};
pub use refine::RefineOptions;
