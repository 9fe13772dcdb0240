//! Greedy k-means++ seeding of one node's K-Means, deterministic for an RNG state.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::points::{BLOCK, Point, bounding_box, box_dist2, dist2, min_len, weight};

/// Draws an index with probability proportional to `contrib(i)`, given the per-block sums
/// of `contrib` and their total. Only an index with a positive contribution is returned.
fn sample(
    contrib: impl Fn(usize) -> f64,
    block_sums: &[f64],
    total: f64,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> usize {
    let mut r = rng.random::<f64>() * total;
    for (b, &s) in block_sums.iter().enumerate() {
        if r < s {
            let mut acc = 0.0;
            for i in b * BLOCK..((b + 1) * BLOCK).min(n) {
                acc += contrib(i);
                if acc > r && contrib(i) > 0.0 {
                    return i;
                }
            }
        }
        r -= s;
    }
    // Rounding left `r` past the end: take the last index that can be drawn at all.
    (0..n).rev().find(|&i| contrib(i) > 0.0).unwrap_or(0)
}

/// Greedy k-means++ (as scikit-learn: 2 + ⌊ln k⌋ candidates per centre, the one that lowers
/// the potential most wins). Stops early when every point sits on a centre, so duplicate
/// points give fewer, always distinct, centres. A block of points whose bounding box is
/// farther from a candidate than all its points are from their closest centre keeps its
/// potential without a distance computation.
pub(crate) fn kmeans_pp(
    points: &[Point],
    weights: Option<&[f64]>,
    k: usize,
    parallel: bool,
    rng: &mut ChaCha8Rng,
) -> Vec<Point> {
    let n = points.len();
    let blocks = Blocks::new(points, weights);
    let trials = 2 + (k as f64).ln().floor() as usize;
    let weight_sums: Vec<f64> = (0..blocks.len())
        .map(|b| blocks.range(b).map(|i| weight(weights, i)).sum())
        .collect();
    let total_weight: f64 = weight_sums.iter().sum();
    let first = sample(|i| weight(weights, i), &weight_sums, total_weight, n, rng);
    let mut centres = vec![points[first]];
    let mut potential = Potential::new(&blocks, &points[first]);
    let mut trial_pot = vec![0.0; blocks.len() * trials];
    while centres.len() < k {
        let pot: f64 = potential.block_pot.iter().sum();
        if pot <= 0.0 {
            break;
        }
        let closest = &potential.closest;
        let candidates: Vec<Point> = (0..trials)
            .map(|_| {
                let contrib = |i| weight(weights, i) * closest[i];
                points[sample(contrib, &potential.block_pot, pot, n, rng)]
            })
            .collect();
        potential.trial_potentials(&blocks, &candidates, parallel, &mut trial_pot);
        let best = lowest_total(&trial_pot, trials);
        let chosen = candidates[best];
        for (b, pot) in potential.block_pot.iter_mut().enumerate() {
            *pot = trial_pot[b * trials + best];
        }
        potential.add_centre(&blocks, &chosen, parallel);
        centres.push(chosen);
    }
    centres
}

/// The points in blocks of [`BLOCK`], with their weights and each block's bounding box.
struct Blocks<'a> {
    points: &'a [Point],
    weights: Option<&'a [f64]>,
    boxes: Vec<(Point, Point)>,
}

impl<'a> Blocks<'a> {
    fn new(points: &'a [Point], weights: Option<&'a [f64]>) -> Self {
        let mut blocks = Self {
            points,
            weights,
            boxes: Vec::new(),
        };
        blocks.boxes = (0..points.len().div_ceil(BLOCK))
            .map(|b| bounding_box(&points[blocks.range(b)]))
            .collect();
        blocks
    }

    fn len(&self) -> usize {
        self.boxes.len()
    }

    /// The indices of the points of block `b`.
    fn range(&self, b: usize) -> std::ops::Range<usize> {
        b * BLOCK..((b + 1) * BLOCK).min(self.points.len())
    }
}

/// The seeding's state: each point's squared distance to its closest centre, and per
/// block the potential (sum of weight × closest) and the largest `closest`.
struct Potential {
    closest: Vec<f64>,
    block_pot: Vec<f64>,
    block_max: Vec<f64>,
}

impl Potential {
    /// The state with the single centre `first`.
    fn new(blocks: &Blocks<'_>, first: &Point) -> Self {
        let closest: Vec<f64> = blocks.points.iter().map(|p| dist2(p, first)).collect();
        let mut block_pot = vec![0.0; blocks.len()];
        let mut block_max = vec![0.0; blocks.len()];
        for b in 0..blocks.len() {
            block_pot[b] = blocks
                .range(b)
                .map(|i| weight(blocks.weights, i) * closest[i])
                .sum();
            block_max[b] = blocks.range(b).map(|i| closest[i]).fold(0.0, f64::max);
        }
        Self {
            closest,
            block_pot,
            block_max,
        }
    }

    /// Fills `trial_pot` (one row of `candidates.len()` values per block) with each block's
    /// potential were each candidate added, in parallel for many blocks when `parallel`.
    fn trial_potentials(
        &self,
        blocks: &Blocks<'_>,
        candidates: &[Point],
        parallel: bool,
        trial_pot: &mut [f64],
    ) {
        let trials = candidates.len();
        let weights = blocks.weights;
        trial_pot
            .par_chunks_mut(trials)
            .with_min_len(min_len(parallel, 64))
            .enumerate()
            .for_each(|(b, row)| {
                for (t, cand) in candidates.iter().enumerate() {
                    row[t] = if box_dist2(cand, &blocks.boxes[b]) >= self.block_max[b] {
                        self.block_pot[b]
                    } else {
                        blocks
                            .range(b)
                            .map(|i| {
                                weight(weights, i)
                                    * self.closest[i].min(dist2(&blocks.points[i], cand))
                            })
                            .sum()
                    };
                }
            });
    }

    /// Updates `closest` and `block_max` for the new centre `chosen` (the caller sets
    /// `block_pot` from the trial potentials).
    fn add_centre(&mut self, blocks: &Blocks<'_>, chosen: &Point, parallel: bool) {
        self.closest
            .par_chunks_mut(BLOCK)
            .zip(self.block_max.par_iter_mut())
            .enumerate()
            .with_min_len(min_len(parallel, 64))
            .for_each(|(b, (closest, max))| {
                if box_dist2(chosen, &blocks.boxes[b]) < *max {
                    let start = b * BLOCK;
                    for (o, d) in closest.iter_mut().enumerate() {
                        *d = d.min(dist2(&blocks.points[start + o], chosen));
                    }
                    *max = closest.iter().copied().fold(0.0, f64::max);
                }
            });
    }
}

/// The trial whose total over the blocks' rows of `trial_pot` is lowest (the first on ties).
fn lowest_total(trial_pot: &[f64], trials: usize) -> usize {
    let totals: Vec<f64> = (0..trials)
        .map(|t| trial_pot.chunks(trials).map(|row| row[t]).sum())
        .collect();
    (0..trials).fold(0, |b, t| if totals[t] < totals[b] { t } else { b })
}
