//! Hierarchical K-Means scene partition tree (SRC §3.2–3.3): an `n`-level `m`-way tree of
//! K-Means centres over a scene's point cloud, and per leaf up to `q` candidate centres.
//!
//! Pure Rust (rayon, kiddo); Python sees it as `srcloc.partition.PartitionTree`.
//!
//! # Example
//!
//! ```
//! use kmeans_tree::{BuildOptions, PartitionTree};
//!
//! let points: Vec<[f64; 3]> = (0..2000)
//!     .map(|i| {
//!         let f = i as f64;
//!         [2.0 * (f * 0.11).sin(), (f * 0.7).cos(), (f * 0.3).sin()]
//!     })
//!     .collect();
//! let options = BuildOptions {
//!     branching: vec![8, 8],
//!     leaf_centers: 4,
//!     ..Default::default()
//! };
//! let tree = PartitionTree::build(&points, None, &options)?;
//! let leaves = tree.leaf_of(&points[..5], false)?;
//! let path = tree.path_of(&points[..5])?; // child index at each level, row-major P × 2
//! for (i, &leaf) in leaves.iter().enumerate() {
//!     let slot = path[2 * i] as usize * 8 + path[2 * i + 1] as usize;
//!     assert_eq!(tree.leaf_id_table()[slot], i64::from(leaf));
//! }
//! // Each leaf's row of q candidate centres, NaN-padded: the RANSAC's candidates.
//! let q = tree.leaf_centers_per_leaf();
//! let row = &tree.candidates()[leaves[0] as usize * q..][..q];
//! let finite = tree.candidate_counts()[leaves[0] as usize] as usize;
//! assert!(row[..finite].iter().flatten().all(|v| v.is_finite()));
//! assert!(row[finite..].iter().flatten().all(|v| v.is_nan()));
//! # Ok::<(), kmeans_tree::KmeansError>(())
//! ```
//!
//! [`PartitionTree::save`] / [`PartitionTree::load`] keep a tree in a versioned file
//! ([`FORMAT_VERSION`]); `cargo run --release -p kmeans_tree --example partition` builds,
//! saves and reloads one.
#![warn(missing_docs)]

mod error;
mod io;
mod kmeans;
mod points;
mod seeding;
mod tree;
mod voxel;

pub use error::KmeansError;
pub use io::FORMAT_VERSION;
pub use tree::{BuildOptions, PartitionTree};

/// A 3-D point (metres, world frame).
pub type Point = points::Point;
