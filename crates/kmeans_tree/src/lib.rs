//! Hierarchical K-Means scene partition tree (SRC §3.2–3.3): an `n`-level `m`-way tree of
//! K-Means centres over a scene's point cloud, and per leaf up to `q` candidate centres.
//!
//! Pure Rust (rayon, kiddo); Python sees it as `srcloc.partition.PartitionTree`.

mod error;
mod io;
mod kmeans;
mod tree;
mod voxel;

pub use error::KmeansError;
pub use io::FORMAT_VERSION;
pub use tree::{BuildOptions, PartitionTree};

/// A 3-D point (metres, world frame).
pub type Point = kmeans::Point;
