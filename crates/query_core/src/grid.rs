//! The networks' output grid and the smallest query, the constants every binding reads.

/// The networks' output grid is 1/8 of the image: cell `(i, j)` is the pixel centre
/// `(4 + 8j, 4 + 8i)`.
pub const GRID_STRIDE: usize = 8;
/// Each side of a query image must be at least this many pixels: up-sampling a thumbnail
/// to the working size invents the detail the networks read.
pub const MIN_QUERY_SIDE_PX: usize = 32;
