//! One-to-many PnP-RANSAC for scene-region-classification localization.
//!
//! Poses are `cam_from_world` (world → camera, OpenCV convention): a pixel is
//! `x ≃ K (R X + t)`. Every public entry validates its input and returns a
//! [`RansacError`] instead of panicking; "no pose found" is an outcome
//! (`Estimate::cam_from_world == None`), not an error.
//!
//! The modules depend one way, each on those above it:
//!
//! - [`camera`], [`correspondences`], [`options`] (every option, default and bound),
//!   [`error`]: the inputs.
//! - [`p3p`]: Lambda Twist P3P, the minimal solver; [`P3pPose`] is the rotation-matrix pose
//!   of the inner loops.
//! - [`score`]: soft inlier scoring of a pose against all candidates.
//! - [`estimate`]: the [`Estimate`] at a pose and the run's [`Stats`].
//! - [`lm`]: Levenberg–Marquardt on the reprojection error; [`mod@refine`]: rounds of
//!   {select targets, LM}, and [`refine()`].
//! - [`mod@ransac`]: hypotheses, scoring, local optimisation, refinement of the winner.
//! - [`synthetic`]: a realistic problem generator for tests, benchmarks and examples.
//!
//! # Example
//!
//! Sixty pixels with two candidates each, 2 cm apart as in a compact leaf; every third
//! pixel is misclassified (both candidates elsewhere in the scene):
//!
//! ```
//! use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
//! use ransac_core::{Correspondences, Intrinsics, RansacOptions, ransac};
//!
//! let k = Intrinsics::new(Matrix3::new(525.0, 0.0, 320.0, 0.0, 525.0, 240.0, 0.0, 0.0, 1.0))?;
//! let truth = Isometry3::from_parts(
//!     Translation3::new(0.1, -0.05, 0.2),
//!     UnitQuaternion::from_scaled_axis(Vector3::new(0.05, -0.1, 0.02)),
//! );
//! let (mut pixels_n2, mut candidates) = (Vec::new(), Vec::new());
//! for i in 0..60 {
//!     let f = i as f64;
//!     let x = [(f * 0.37).sin(), 0.7 * (f * 0.91).cos(), 3.0 + (f * 0.13).sin()];
//!     let uv = k.project(&(truth * Point3::from(x))).expect("in front of the camera");
//!     pixels_n2.push([uv.x, uv.y]);
//!     let c = if i % 3 == 0 { [-x[0], x[1] + 0.8, 5.0 - x[2]] } else { x };
//!     candidates.extend([c, [c[0] + 0.02, c[1] - 0.01, c[2]]]); // row i: q = 2 candidates
//! }
//! let corr = Correspondences::new(&pixels_n2, &candidates, 2)?;
//! let estimate = ransac(&corr, &k, &RansacOptions::default())?;
//! let cam_from_world = estimate.cam_from_world.expect("a pose");
//! // Refinement matches each inlier to a soft average of its candidates: ~1 cm here.
//! assert!((cam_from_world.translation.vector - truth.translation.vector).norm() < 0.02);
//! assert!(cam_from_world.rotation.angle_to(&truth.rotation).to_degrees() < 0.1);
//! assert_eq!(estimate.n_inliers, 40);
//! assert!((0..60).all(|i| estimate.inliers[i] == (i % 3 != 0)));
//! # Ok::<(), ransac_core::RansacError>(())
//! ```
//!
//! `cargo run --release -p ransac_core --example localize_synthetic` runs it on a
//! [`synthetic`] room with 70 % wrong classifications.
#![warn(missing_docs)]

pub mod camera;
pub mod correspondences;
pub mod error;
pub mod estimate;
pub mod lm;
pub mod options;
pub mod p3p;
pub mod ransac;
pub mod refine;
pub mod score;
pub mod synthetic;
#[cfg(test)]
mod test_support;

pub use camera::{Intrinsics, project_points};
pub use correspondences::{Correspondences, MAX_CANDIDATES};
pub use error::RansacError;
pub use estimate::{Estimate, Stats, in_pool};
pub use options::{RansacOptions, RefineOptions};
pub use p3p::P3pPose;
pub use ransac::ransac;
pub use refine::refine;
