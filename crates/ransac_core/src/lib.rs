//! One-to-many PnP-RANSAC for scene-region-classification localization.
//!
//! Poses are `cam_from_world` (world → camera, OpenCV convention): a pixel is
//! `x ≃ K (R X + t)`. Every public entry validates its input and returns a
//! [`RansacError`] instead of panicking.

pub mod camera;
pub mod error;

pub use camera::{Intrinsics, project_points};
pub use error::RansacError;
