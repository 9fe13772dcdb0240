//! Point primitives shared by the flat K-Means (`kmeans.rs`) and its k-means++ seeding
//! (`seeding.rs`): the point type, squared distances, point weights, the fixed blocks of
//! [`BLOCK`] points with their bounding boxes, and how their loops over points split.
//!
//! They live in their own module, which imports no other module of the crate, so that
//! `kmeans` and `seeding` both import it and not each other: the crate's modules import
//! one way (points → seeding → kmeans → tree → io), with no cycle.

/// A 3-D point: x, y, z.
pub type Point = [f64; 3];

/// Points per block of the candidate filter: with spatially sorted points (see
/// `tree::spatial_order`) a block is compact and only a few centres can be nearest to it.
pub(crate) const BLOCK: usize = 64;

#[inline]
pub(crate) fn dist2(a: &Point, b: &Point) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

#[inline]
pub(crate) fn weight(weights: Option<&[f64]>, i: usize) -> f64 {
    weights.map_or(1.0, |w| w[i])
}

/// Bounding box of a block of points.
pub(crate) fn bounding_box(block: &[Point]) -> (Point, Point) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in block {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// Squared distance from `p` to the box (0 inside).
#[inline]
pub(crate) fn box_dist2(p: &Point, (lo, hi): &(Point, Point)) -> f64 {
    (0..3)
        .map(|a| {
            let gap = (lo[a] - p[a]).max(p[a] - hi[a]).max(0.0);
            gap * gap
        })
        .sum()
}

/// The `with_min_len` of a rayon iterator over blocks or chunks of points: `min_len` items
/// per task when `parallel`, else all of them in one task, which then runs on the calling
/// thread. Either way the items are visited and collected in index order.
#[inline]
pub(crate) fn min_len(parallel: bool, min_len: usize) -> usize {
    if parallel { min_len } else { usize::MAX }
}
