//! The networks' output grid and the smallest query, the constants every binding reads.

/// The networks' output grid is 1/8 of the image: cell `(i, j)` is the pixel centre
/// `(4 + 8j, 4 + 8i)`.
pub const GRID_STRIDE: usize = 8;
/// Each side of a query image must be at least this many pixels: up-sampling a thumbnail
/// to the working size invents the detail the networks read.
pub const MIN_QUERY_SIDE_PX: usize = 32;

/// `(n, C)` the cells of a `(C, n)` descriptor map as contiguous unit rows: what the match
/// stages, the sub-cell step and the feature-metric refinement's visibility test compare
/// bank rows with.
pub(crate) fn unit_cells(features_chw: &[f32], channels: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; n * channels];
    for (cell, row) in out.chunks_exact_mut(channels).enumerate() {
        for (ch, v) in row.iter_mut().enumerate() {
            *v = features_chw[ch * n + cell];
        }
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        row.iter_mut().for_each(|v| *v /= norm);
    }
    out
}
