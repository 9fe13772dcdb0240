//! Weighted flat K-Means of one tree node: greedy k-means++ seeding ([`crate::seeding`]),
//! then Lloyd iterations.
//!
//! Every reduction over points is formed per fixed chunk of [`CHUNK`] points and the chunk
//! results are added in chunk order, so a clustering does not depend on how rayon spreads
//! the chunks over threads.

use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::points::{BLOCK, Point, bounding_box, dist2, min_len, weight};
use crate::seeding::kmeans_pp;

/// Points per unit of parallel work (and of deterministic partial sums).
pub(crate) const CHUNK: usize = 4096;

/// When to stop Lloyd's iterations.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StopRule {
    pub max_iter: usize,
    /// Relative inertia change below which the iterations stop.
    pub tol: f64,
}

/// Centres, the label of every point (nearest centre, lowest index on ties) and the
/// weighted inertia of that assignment. Centre ids are dense: no centre is empty.
#[derive(Debug, Clone)]
pub(crate) struct Clustering {
    pub centres: Vec<Point>,
    pub labels: Vec<u32>,
    pub inertia: f64,
}

/// Centres in structure-of-arrays layout: the distance loop over centres vectorises.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Soa {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub z: Vec<f64>,
}

impl Soa {
    pub fn new(centres: &[Point]) -> Self {
        Self {
            x: centres.iter().map(|c| c[0]).collect(),
            y: centres.iter().map(|c| c[1]).collect(),
            z: centres.iter().map(|c| c[2]).collect(),
        }
    }

    /// Nearest centre among `range` (index relative to its start) and its squared distance.
    #[inline]
    pub fn nearest_in(&self, p: &Point, range: std::ops::Range<usize>) -> (u32, f64) {
        nearest(
            p,
            &self.x[range.clone()],
            &self.y[range.clone()],
            &self.z[range],
        )
    }
}

/// Arg-min of the squared distance, the first index on ties (as `numpy.argmin`). Blocks of
/// 8 distances are computed branch-free and only a block that beats the best is scanned.
#[inline]
pub(crate) fn nearest(p: &Point, xs: &[f64], ys: &[f64], zs: &[f64]) -> (u32, f64) {
    const B: usize = 8;
    let n = xs.len().min(ys.len()).min(zs.len());
    let (xs, ys, zs) = (&xs[..n], &ys[..n], &zs[..n]);
    let mut best = f64::INFINITY;
    let mut best_j = 0usize;
    let full = n - n % B;
    let mut j0 = 0;
    while j0 < full {
        let mut d = [0.0f64; B];
        for t in 0..B {
            let dx = xs[j0 + t] - p[0];
            let dy = ys[j0 + t] - p[1];
            let dz = zs[j0 + t] - p[2];
            d[t] = dx * dx + dy * dy + dz * dz;
        }
        let block_min = d.iter().fold(f64::INFINITY, |a, &b| a.min(b));
        if block_min < best {
            for (t, &dt) in d.iter().enumerate() {
                if dt < best {
                    best = dt;
                    best_j = j0 + t;
                }
            }
        }
        j0 += B;
    }
    for j in full..n {
        let dx = xs[j] - p[0];
        let dy = ys[j] - p[1];
        let dz = zs[j] - p[2];
        let dj = dx * dx + dy * dy + dz * dz;
        if dj < best {
            best = dj;
            best_j = j;
        }
    }
    (best_j as u32, best)
}

/// The centres that can be the nearest or second-nearest of some point of `block`: those
/// whose distance to the block's bounding box is at most the second-smallest farthest
/// distance of a centre from the box (with a margin for rounding), in index order.
fn block_candidates(block: &[Point], soa: &Soa, near: &mut Vec<f64>, out: &mut Vec<u32>) {
    let (lo, hi) = bounding_box(block);
    let k = soa.x.len();
    near.clear();
    near.resize(k, 0.0);
    let (mut far1, mut far2) = (f64::INFINITY, f64::INFINITY);
    for (j, near_j) in near.iter_mut().enumerate() {
        let c = [soa.x[j], soa.y[j], soa.z[j]];
        let (mut dn, mut df) = (0.0, 0.0);
        for a in 0..3 {
            let gap = (lo[a] - c[a]).max(c[a] - hi[a]).max(0.0);
            let span = (c[a] - lo[a]).abs().max((c[a] - hi[a]).abs());
            dn += gap * gap;
            df += span * span;
        }
        *near_j = dn;
        if df < far2 {
            if df < far1 {
                (far2, far1) = (far1, df);
            } else {
                far2 = df;
            }
        }
    }
    let limit = far2 * (1.0 + 1e-9);
    out.clear();
    out.extend((0..k as u32).filter(|&j| near[j as usize] <= limit));
}

/// Nearest of the `candidates` (index order), its squared distance and the squared distance
/// of the second nearest (infinite with one); the first index on ties, as [`nearest`].
#[inline]
fn nearest2_among(p: &Point, soa: &Soa, candidates: &[u32]) -> (u32, f64, f64) {
    let (mut best, mut second, mut best_j) = (f64::INFINITY, f64::INFINITY, 0u32);
    for &j in candidates {
        let jj = j as usize;
        let dx = soa.x[jj] - p[0];
        let dy = soa.y[jj] - p[1];
        let dz = soa.z[jj] - p[2];
        let dj = dx * dx + dy * dy + dz * dz;
        if dj < second {
            if dj < best {
                (second, best, best_j) = (best, dj, j);
            } else {
                second = dj;
            }
        }
    }
    (best_j, best, second)
}

/// Per-chunk result of an assignment step: weighted coordinate sums and weight per centre.
struct Partial {
    sums: Vec<[f64; 4]>,
    inertia: f64,
}

/// Hamerly's test keeps a centre only with this relative margin, far above the rounding
/// of the bounds, so that its labels are exactly those of a brute-force scan.
const SAFE: f64 = 1.0 - 1e-9;

/// How an assignment step finds each point's nearest centre.
enum Step<'a> {
    /// Scan all centres (and record the second-nearest distance in `lower`).
    Full,
    /// Hamerly's test: a point keeps its centre when its exact distance to it is at most
    /// max(half the distance from that centre to its nearest other centre, a lower bound
    /// on the distance to any other centre); the bound shrinks by the centres' movement.
    Bounded {
        half_gap: &'a [f64],
        moved: &'a [f64],
    },
}

/// Per point: its label, squared distance to its centre, and a lower bound on its distance
/// to every other centre.
struct PointState {
    labels: Vec<u32>,
    d2: Vec<f64>,
    lower: Vec<f64>,
}

/// Labels every point with its nearest centre, writes the squared distances, and returns
/// the new weighted sums per centre and the inertia.
fn assign(
    points: &[Point],
    weights: Option<&[f64]>,
    centres: &[Point],
    step: &Step<'_>,
    parallel: bool,
    state: &mut PointState,
) -> (Vec<[f64; 4]>, f64) {
    let PointState { labels, d2, lower } = state;
    let assignment = Assignment {
        points,
        weights,
        centres,
        soa: Soa::new(centres),
        step,
        movement: Movement::of(step),
    };
    let parts: Vec<Partial> = labels
        .par_chunks_mut(CHUNK)
        .zip(d2.par_chunks_mut(CHUNK))
        .zip(lower.par_chunks_mut(CHUNK))
        .enumerate()
        .with_min_len(min_len(parallel, 1))
        .map(|(c, ((labels, d2), lower))| assignment.chunk(c, labels, d2, lower))
        .collect();
    let mut sums = vec![[0.0; 4]; centres.len()];
    let mut inertia = 0.0;
    for part in &parts {
        for (s, p) in sums.iter_mut().zip(&part.sums) {
            for a in 0..4 {
                s[a] += p[a];
            }
        }
        inertia += part.inertia;
    }
    (sums, inertia)
}

/// The largest and second-largest centre movement of a [`Step::Bounded`] (0 for
/// [`Step::Full`]), and the centre that moved most.
#[derive(Debug, Clone, Copy)]
struct Movement {
    max1: f64,
    max2: f64,
    max_j: usize,
}

impl Movement {
    fn of(step: &Step<'_>) -> Self {
        let (mut max1, mut max2, mut max_j) = (0.0f64, 0.0f64, usize::MAX);
        if let Step::Bounded { moved, .. } = step {
            for (j, &m) in moved.iter().enumerate() {
                if m > max1 {
                    (max2, max1, max_j) = (max1, m, j);
                } else if m > max2 {
                    max2 = m;
                }
            }
        }
        Self { max1, max2, max_j }
    }

    /// The largest movement of a centre other than `own`: what the lower bound of a point
    /// of centre `own` on its distance to every other centre shrinks by.
    #[inline]
    fn of_others(&self, own: usize) -> f64 {
        if own == self.max_j {
            self.max2
        } else {
            self.max1
        }
    }
}

/// One assignment step's inputs, shared by its chunks.
struct Assignment<'a> {
    points: &'a [Point],
    weights: Option<&'a [f64]>,
    centres: &'a [Point],
    soa: Soa,
    step: &'a Step<'a>,
    movement: Movement,
}

impl Assignment<'_> {
    /// Assigns the points of chunk `c` (the chunk's slices of the [`PointState`]) and
    /// returns the chunk's sums.
    fn chunk(&self, c: usize, labels: &mut [u32], d2: &mut [f64], lower: &mut [f64]) -> Partial {
        let mut part = Partial {
            sums: vec![[0.0; 4]; self.centres.len()],
            inertia: 0.0,
        };
        let start = c * CHUNK;
        let mut scan = BlockScan::new(self.points, &self.soa);
        for (o, ((label, dist), low)) in labels
            .iter_mut()
            .zip(d2.iter_mut())
            .zip(lower.iter_mut())
            .enumerate()
        {
            let i = start + o;
            let p = &self.points[i];
            let (j, dj) = self.nearest(i, *label, low, &mut scan);
            let w = weight(self.weights, i);
            *label = j;
            *dist = dj;
            let s = &mut part.sums[j as usize];
            s[0] += w * p[0];
            s[1] += w * p[1];
            s[2] += w * p[2];
            s[3] += w;
            part.inertia += w * dj;
        }
        part
    }

    /// The nearest centre of point `i` (labelled `label` by the previous step) and its
    /// squared distance; updates `low`, the point's lower bound on its distance to every
    /// other centre.
    #[inline]
    fn nearest(&self, i: usize, label: u32, low: &mut f64, scan: &mut BlockScan<'_>) -> (u32, f64) {
        match self.step {
            Step::Full => {
                let (j, d1, d2nd) = scan.nearest2(i);
                *low = d2nd.sqrt();
                (j, d1)
            }
            Step::Bounded { half_gap, .. } => {
                let a = label as usize;
                *low -= self.movement.of_others(a);
                let da = dist2(&self.points[i], &self.centres[a]);
                if da.sqrt() <= half_gap[a].max(*low) * SAFE {
                    (a as u32, da)
                } else {
                    let (j, d1, d2nd) = scan.nearest2(i);
                    *low = d2nd.sqrt();
                    (j, d1)
                }
            }
        }
    }
}

/// Nearest and second-nearest centres among the [`block_candidates`] of a point's block;
/// the candidates are kept while consecutive points share a block.
struct BlockScan<'a> {
    points: &'a [Point],
    soa: &'a Soa,
    near: Vec<f64>,
    candidates: Vec<u32>,
    /// The block `candidates` belong to (`usize::MAX`: none yet).
    block: usize,
}

impl<'a> BlockScan<'a> {
    fn new(points: &'a [Point], soa: &'a Soa) -> Self {
        let k = soa.x.len();
        Self {
            points,
            soa,
            near: Vec::with_capacity(k),
            candidates: Vec::with_capacity(k),
            block: usize::MAX,
        }
    }

    /// [`nearest2_among`] the candidates of point `i`'s block.
    #[inline]
    fn nearest2(&mut self, i: usize) -> (u32, f64, f64) {
        let block = i / BLOCK;
        if block != self.block {
            let end = ((block + 1) * BLOCK).min(self.points.len());
            block_candidates(
                &self.points[block * BLOCK..end],
                self.soa,
                &mut self.near,
                &mut self.candidates,
            );
            self.block = block;
        }
        nearest2_among(&self.points[i], self.soa, &self.candidates)
    }
}

/// Half the distance from each centre to its nearest other centre (infinite for one).
fn half_gaps(centres: &[Point]) -> Vec<f64> {
    let mut gap = vec![f64::INFINITY; centres.len()];
    for a in 0..centres.len() {
        for b in a + 1..centres.len() {
            let d = dist2(&centres[a], &centres[b]);
            gap[a] = gap[a].min(d);
            gap[b] = gap[b].min(d);
        }
    }
    gap.iter().map(|g| 0.5 * g.sqrt()).collect()
}

/// Clusters `points` into at most `k` centres (fewer when there are fewer distinct points).
/// `points` must be non-empty and finite, `weights` (if any) positive and finite. With
/// `parallel` the work on points is spread over the rayon pool; the result is the same.
///
/// Lloyd's iterations with Hamerly's bounds: the same labels as a brute-force scan (and the
/// queries) at every step, with far fewer distance computations once centres settle.
pub(crate) fn kmeans(
    points: &[Point],
    weights: Option<&[f64]>,
    k: usize,
    stop: StopRule,
    parallel: bool,
    rng: &mut ChaCha8Rng,
) -> Clustering {
    let n = points.len();
    let mut centres = kmeans_pp(points, weights, k.min(n), parallel, rng);
    let mut state = PointState {
        labels: vec![0; n],
        d2: vec![0.0; n],
        lower: vec![0.0; n],
    };
    let mut previous = f64::INFINITY;
    let mut moved = Vec::new();
    let mut iteration = 0;
    let inertia = loop {
        let gaps;
        let step = if iteration == 0 {
            Step::Full
        } else {
            gaps = half_gaps(&centres);
            Step::Bounded {
                half_gap: &gaps,
                moved: &moved,
            }
        };
        let (sums, inertia) = assign(points, weights, &centres, &step, parallel, &mut state);
        let converged = inertia <= 0.0 || (previous - inertia).abs() < stop.tol * previous;
        if converged || iteration == stop.max_iter {
            break inertia;
        }
        previous = inertia;
        iteration += 1;
        let old = centres.clone();
        let mut empty = Vec::new();
        for (j, (c, s)) in centres.iter_mut().zip(&sums).enumerate() {
            if s[3] > 0.0 {
                *c = [s[0] / s[3], s[1] / s[3], s[2] / s[3]];
            } else {
                empty.push(j);
            }
        }
        if !empty.is_empty() {
            reseed_from_farthest(points, &state.d2, &mut centres, &empty);
        }
        moved = old
            .iter()
            .zip(&centres)
            .map(|(a, b)| dist2(a, b).sqrt())
            .collect();
    };
    compact(centres, state.labels, inertia)
}

/// Moves each empty centre onto one of the points farthest from their centres (distinct
/// positions, ties by index), as scikit-learn does.
fn reseed_from_farthest(points: &[Point], d2: &[f64], centres: &mut [Point], empty: &[usize]) {
    let mut order: Vec<usize> = (0..points.len()).filter(|&i| d2[i] > 0.0).collect();
    order.sort_unstable_by(|&a, &b| d2[b].total_cmp(&d2[a]).then(a.cmp(&b)));
    let mut taken: Vec<Point> = Vec::with_capacity(empty.len());
    let mut far = order.into_iter();
    for &j in empty {
        let Some(i) = far.by_ref().find(|&i| !taken.contains(&points[i])) else {
            // Fewer distinct far points than empty centres: those stay empty and are
            // dropped by `compact`.
            return;
        };
        taken.push(points[i]);
        centres[j] = points[i];
    }
}

/// Drops centres that no point chose and renumbers the labels densely in centre order.
fn compact(centres: Vec<Point>, mut labels: Vec<u32>, inertia: f64) -> Clustering {
    let mut used = vec![false; centres.len()];
    for &l in &labels {
        used[l as usize] = true;
    }
    if used.iter().all(|&u| u) {
        return Clustering {
            centres,
            labels,
            inertia,
        };
    }
    let mut new_id = vec![u32::MAX; centres.len()];
    let mut kept = Vec::new();
    for (j, c) in centres.into_iter().enumerate() {
        if used[j] {
            new_id[j] = kept.len() as u32;
            kept.push(c);
        }
    }
    for l in &mut labels {
        *l = new_id[*l as usize];
    }
    Clustering {
        centres: kept,
        labels,
        inertia,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    const STOP: StopRule = StopRule {
        max_iter: 100,
        tol: 1e-4,
    };

    /// [`kmeans`] with [`STOP`] and the RNG seeded with `seed`.
    fn cluster(
        points: &[Point],
        weights: Option<&[f64]>,
        k: usize,
        parallel: bool,
        seed: u64,
    ) -> Clustering {
        kmeans(
            points,
            weights,
            k,
            STOP,
            parallel,
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
    }

    fn brute_nearest(p: &Point, centres: &[Point]) -> (u32, f64) {
        let mut best = (0, f64::INFINITY);
        for (j, c) in centres.iter().enumerate() {
            let d = dist2(p, c);
            if d < best.1 {
                best = (j as u32, d);
            }
        }
        best
    }

    #[test]
    fn blocked_nearest_equals_plain_scan() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for k in [1usize, 7, 8, 9, 64, 70] {
            let centres: Vec<Point> = (0..k).map(|_| rng.random()).collect();
            let soa = Soa::new(&centres);
            for _ in 0..200 {
                let p: Point = rng.random();
                assert_eq!(soa.nearest_in(&p, 0..k), brute_nearest(&p, &centres));
            }
        }
    }

    #[test]
    fn block_filter_keeps_the_two_nearest_centres() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for k in [1usize, 2, 9, 64] {
            let centres: Vec<Point> = (0..k).map(|_| rng.random()).collect();
            let soa = Soa::new(&centres);
            for size in [0.01, 0.1, 1.0] {
                let corner: Point = rng.random();
                let block: Vec<Point> = (0..BLOCK)
                    .map(|_| [0, 1, 2].map(|a| corner[a] + size * rng.random::<f64>()))
                    .collect();
                let mut cands = Vec::new();
                block_candidates(&block, &soa, &mut Vec::new(), &mut cands);
                for p in &block {
                    let (j, d1, d2nd) = nearest2_among(p, &soa, &cands);
                    assert_eq!((j, d1), brute_nearest(p, &centres));
                    let mut all: Vec<f64> = centres.iter().map(|c| dist2(p, c)).collect();
                    all.sort_by(f64::total_cmp);
                    assert_eq!(d2nd, all.get(1).copied().unwrap_or(f64::INFINITY));
                }
            }
        }
    }

    #[test]
    fn nearest_breaks_ties_by_lowest_index() {
        let centres = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let soa = Soa::new(&centres);
        assert_eq!(soa.nearest_in(&[0.0; 3], 0..3).0, 0);
        assert_eq!(soa.nearest_in(&[0.0; 3], 1..3).0, 0);
    }

    #[test]
    fn labels_are_nearest_centres_and_inertia_matches() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let points: Vec<Point> = (0..10_000).map(|_| rng.random()).collect();
        let c = cluster(&points, None, 16, true, 5);
        assert_eq!(c.centres.len(), 16);
        let mut inertia = 0.0;
        for (p, &l) in points.iter().zip(&c.labels) {
            let (j, d) = brute_nearest(p, &c.centres);
            assert_eq!(j, l);
            inertia += d;
        }
        assert!((inertia - c.inertia).abs() <= 1e-9 * inertia);
    }

    #[test]
    fn parallel_and_sequential_agree_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let points: Vec<Point> = (0..20_000).map(|_| rng.random()).collect();
        let weights: Vec<f64> = (0..points.len()).map(|i| 1.0 + (i % 5) as f64).collect();
        let run = |parallel| cluster(&points, Some(&weights), 24, parallel, 2);
        let (a, b) = (run(true), run(false));
        assert_eq!(a.centres, b.centres);
        assert_eq!(a.labels, b.labels);
        assert_eq!(a.inertia.to_bits(), b.inertia.to_bits());
    }

    #[test]
    fn duplicates_give_fewer_distinct_centres() {
        let points = vec![[1.0, 2.0, 3.0]; 50]
            .into_iter()
            .chain(vec![[4.0, 5.0, 6.0]; 30])
            .collect::<Vec<_>>();
        let c = cluster(&points, None, 10, false, 0);
        assert_eq!(c.centres.len(), 2);
        assert_eq!(c.inertia, 0.0);
    }

    #[test]
    fn weights_pull_the_centre() {
        let points = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let c = cluster(&points, Some(&[3.0, 1.0]), 1, false, 0);
        assert_eq!(c.centres, vec![[0.25, 0.0, 0.0]]);
        assert!((c.inertia - (3.0 * 0.0625 + 0.5625)).abs() < 1e-12);
    }

    #[test]
    fn reseeding_fills_an_empty_centre_with_the_farthest_point() {
        let points = vec![[0.0; 3], [1.0, 0.0, 0.0], [10.0, 0.0, 0.0]];
        let d2 = vec![0.0, 1.0, 4.0];
        let mut centres = vec![[0.5, 0.0, 0.0], [99.0, 0.0, 0.0]];
        reseed_from_farthest(&points, &d2, &mut centres, &[1]);
        assert_eq!(centres[1], [10.0, 0.0, 0.0]);
    }
}
