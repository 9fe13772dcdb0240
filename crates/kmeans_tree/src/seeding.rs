//! Greedy k-means++ seeding of one node's K-Means, deterministic for an RNG state.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::points::{BLOCK, Point, bounding_box, box_dist2, dist2, weight};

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

/// Fills `out` (one row of `width` values per block) with `f(block, row)`, in parallel for
/// many blocks when `parallel`.
fn per_block(out: &mut [f64], width: usize, parallel: bool, f: impl Fn(usize, &mut [f64]) + Sync) {
    if !parallel || out.len() <= 64 * width {
        out.chunks_mut(width)
            .enumerate()
            .for_each(|(b, row)| f(b, row));
    } else {
        out.par_chunks_mut(width)
            .with_min_len(64)
            .enumerate()
            .for_each(|(b, row)| f(b, row));
    }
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
    let n_blocks = n.div_ceil(BLOCK);
    let range = |b: usize| b * BLOCK..((b + 1) * BLOCK).min(n);
    let boxes: Vec<(Point, Point)> = (0..n_blocks)
        .map(|b| bounding_box(&points[range(b)]))
        .collect();
    let trials = 2 + (k as f64).ln().floor() as usize;
    let weight_sums: Vec<f64> = (0..n_blocks)
        .map(|b| range(b).map(|i| weight(weights, i)).sum())
        .collect();
    let total_weight: f64 = weight_sums.iter().sum();
    let first = sample(|i| weight(weights, i), &weight_sums, total_weight, n, rng);
    let mut centres = vec![points[first]];
    let mut closest: Vec<f64> = points.iter().map(|p| dist2(p, &points[first])).collect();
    // Per block: potential (sum of weight × closest) and the largest `closest`.
    let mut block_pot = vec![0.0; n_blocks];
    let mut block_max = vec![0.0; n_blocks];
    for b in 0..n_blocks {
        block_pot[b] = range(b).map(|i| weight(weights, i) * closest[i]).sum();
        block_max[b] = range(b).map(|i| closest[i]).fold(0.0, f64::max);
    }
    let mut trial_pot = vec![0.0; n_blocks * trials];
    while centres.len() < k {
        let pot: f64 = block_pot.iter().sum();
        if pot <= 0.0 {
            break;
        }
        let candidates: Vec<Point> = (0..trials)
            .map(|_| points[sample(|i| weight(weights, i) * closest[i], &block_pot, pot, n, rng)])
            .collect();
        per_block(&mut trial_pot, trials, parallel, |b, row| {
            for (t, cand) in candidates.iter().enumerate() {
                row[t] = if box_dist2(cand, &boxes[b]) >= block_max[b] {
                    block_pot[b]
                } else {
                    range(b)
                        .map(|i| weight(weights, i) * closest[i].min(dist2(&points[i], cand)))
                        .sum()
                };
            }
        });
        let totals: Vec<f64> = (0..trials)
            .map(|t| trial_pot.chunks(trials).map(|row| row[t]).sum())
            .collect();
        let best = (0..trials).fold(0, |b, t| if totals[t] < totals[b] { t } else { b });
        let chosen = candidates[best];
        for b in 0..n_blocks {
            block_pot[b] = trial_pot[b * trials + best];
        }
        let update = |(b, (closest, max)): (usize, (&mut [f64], &mut f64))| {
            if box_dist2(&chosen, &boxes[b]) < *max {
                let start = b * BLOCK;
                for (o, d) in closest.iter_mut().enumerate() {
                    *d = d.min(dist2(&points[start + o], &chosen));
                }
                *max = closest.iter().copied().fold(0.0, f64::max);
            }
        };
        if parallel {
            closest
                .par_chunks_mut(BLOCK)
                .zip(block_max.par_iter_mut())
                .enumerate()
                .with_min_len(64)
                .for_each(update);
        } else {
            closest
                .chunks_mut(BLOCK)
                .zip(block_max.iter_mut())
                .enumerate()
                .for_each(update);
        }
        centres.push(chosen);
    }
    centres
}
