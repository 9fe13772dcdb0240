//! A realistic one-to-many PnP problem generator, for tests, benchmarks and examples.
//!
//! A 4 × 3 × 3 m room (walls, floor, ceiling and three pieces of furniture) is sampled
//! into surface points and split like srcloc's scene partition: a 64 × 64 hierarchical
//! K-Means gives 4096 compact leaves, each split again into `q` K-Means centres, its
//! candidate points. A 640 × 480 camera (f = 525) somewhere in the room sees the
//! 60 × 80 grid of pixel centres 4 + 8i; each grid ray hits the room at a true point.
//! An inlier pixel gets the candidates of its true point's leaf, an outlier those of a
//! random other leaf; observed pixels carry Gaussian noise.
//!
//! This is a small stand-alone Lloyd K-Means on purpose: `ransac_core` must not depend on
//! the `kmeans_tree` crate. The partition is cached per `(scene_seed, q)`.

use std::collections::HashMap;
use std::f64::consts::PI;
use std::sync::{Arc, Mutex, OnceLock};

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::{Correspondences, Intrinsics, MAX_CANDIDATES, RansacError};

const ROOM: [f64; 3] = [4.0, 3.0, 3.0];
/// Axis-aligned furniture boxes (min, max), world z up.
const FURNITURE: [([f64; 3], [f64; 3]); 3] = [
    ([0.5, 0.4, 0.0], [1.7, 1.2, 0.75]),
    ([3.2, 1.5, 0.0], [3.9, 2.9, 1.8]),
    ([2.0, 2.2, 0.0], [2.6, 2.9, 0.5]),
];
const SURFACE_POINTS: usize = 150_000;
const BRANCHING: usize = 64;
const LLOYD_ITERATIONS: usize = 10;

/// Options of [`synthetic_problem`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyntheticOptions {
    /// Camera pose, inlier choice, outlier leaves and noise.
    pub seed: u64,
    /// Fraction of pixels that get their true leaf's candidates.
    pub inlier_ratio: f64,
    /// K-Means centres per leaf (candidates per pixel).
    pub q: usize,
    /// Surface sampling and K-Means of the room.
    pub scene_seed: u64,
    /// Standard deviation of the pixel noise.
    pub noise_px: f64,
}

impl Default for SyntheticOptions {
    fn default() -> Self {
        Self {
            seed: 0,
            inlier_ratio: 0.3,
            q: 10,
            scene_seed: 0,
            noise_px: 1.0,
        }
    }
}

impl SyntheticOptions {
    /// Checks every option; the error names the first bad one.
    pub fn validate(&self) -> Result<(), RansacError> {
        if !(0.0..=1.0).contains(&self.inlier_ratio) {
            return Err(RansacError::invalid(
                "inlier_ratio",
                format!("must be in [0, 1], got {}", self.inlier_ratio),
            ));
        }
        if self.q == 0 || self.q > MAX_CANDIDATES {
            return Err(RansacError::invalid(
                "q",
                format!("must be in 1..={MAX_CANDIDATES}, got {}", self.q),
            ));
        }
        if !(self.noise_px.is_finite() && self.noise_px >= 0.0) {
            return Err(RansacError::invalid(
                "noise_px",
                format!("must be finite and >= 0, got {}", self.noise_px),
            ));
        }
        Ok(())
    }
}

/// One generated problem. `candidates` is `N × q`, NaN-padded (leaves with fewer than `q`
/// surface points have fewer centres).
#[derive(Debug, Clone)]
pub struct SyntheticProblem {
    /// Observed pixels (grid centres plus noise), `N = 4800` rows of the 60 × 80 grid.
    pub pixels: Vec<[f64; 2]>,
    /// Candidate world points, `N × q` row-major, NaN-padded.
    pub candidates: Vec<[f64; 3]>,
    /// Candidates per pixel (the width of `candidates`).
    pub q: usize,
    /// Intrinsics: f = 525, principal point (320, 240).
    pub k: Matrix3<f64>,
    /// The true world → camera pose.
    pub cam_from_world: Isometry3<f64>,
    /// Whether each pixel got its true leaf's candidates.
    pub is_inlier: Vec<bool>,
    /// Where each pixel's grid ray hits the room.
    pub points_world: Vec<[f64; 3]>,
}

impl SyntheticProblem {
    /// The problem as validated [`Correspondences`].
    pub fn correspondences(&self) -> Result<Correspondences, RansacError> {
        Correspondences::new(&self.pixels, &self.candidates, self.q)
    }

    /// The problem's intrinsics, validated.
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics::new(self.k).expect("the generator's K is valid")
    }
}

struct Partition {
    level1: Vec<[f64; 3]>,
    level2: Vec<Vec<[f64; 3]>>,
    /// Leaf id of (level-1 child, level-2 child).
    leaf_ids: Vec<Vec<usize>>,
    /// Candidate centres of each leaf (1..=q).
    leaves: Vec<Vec<[f64; 3]>>,
}

impl Partition {
    fn leaf_of(&self, x: &[f64; 3]) -> usize {
        let a = nearest(&self.level1, x);
        self.leaf_ids[a][nearest(&self.level2[a], x)]
    }
}

fn partition(scene_seed: u64, q: usize) -> Arc<Partition> {
    type Cache = Mutex<HashMap<(u64, usize), Arc<Partition>>>;
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Some(p) = cache
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .get(&(scene_seed, q))
    {
        return p.clone();
    }
    let built = Arc::new(build_partition(scene_seed, q));
    cache
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .entry((scene_seed, q))
        .or_insert(built)
        .clone()
}

fn build_partition(scene_seed: u64, q: usize) -> Partition {
    let mut rng = ChaCha8Rng::seed_from_u64(scene_seed);
    let points = sample_surfaces(&mut rng, SURFACE_POINTS);
    let (level1, assign1) = kmeans(&points, BRANCHING, scene_seed ^ 0x5eed);
    let mut groups = vec![Vec::new(); level1.len()];
    for (p, &a) in points.iter().zip(&assign1) {
        groups[a].push(*p);
    }
    // Each level-1 cell: 64 children, then q centres per child, in parallel.
    type Cell = (Vec<[f64; 3]>, Vec<Vec<[f64; 3]>>);
    let per_cell: Vec<Cell> = groups
        .par_iter()
        .enumerate()
        .map(|(a, group)| {
            let (centres, assign) = kmeans(group, BRANCHING, scene_seed ^ (a as u64 + 1) << 8);
            let mut members = vec![Vec::new(); centres.len()];
            for (p, &b) in group.iter().zip(&assign) {
                members[b].push(*p);
            }
            let leaves = members
                .iter()
                .enumerate()
                .map(|(b, m)| kmeans(m, q, scene_seed ^ ((a * BRANCHING + b) as u64 + 1) << 20).0)
                .collect();
            (centres, leaves)
        })
        .collect();
    let mut out = Partition {
        level1,
        level2: Vec::new(),
        leaf_ids: Vec::new(),
        leaves: Vec::new(),
    };
    for (centres, leaves) in per_cell {
        let mut ids = Vec::with_capacity(leaves.len());
        for leaf in leaves {
            ids.push(out.leaves.len());
            out.leaves.push(leaf);
        }
        out.level2.push(centres);
        out.leaf_ids.push(ids);
    }
    out
}

fn nearest(centres: &[[f64; 3]], x: &[f64; 3]) -> usize {
    let mut best = (f64::INFINITY, 0);
    for (i, c) in centres.iter().enumerate() {
        let d = (c[0] - x[0]).powi(2) + (c[1] - x[1]).powi(2) + (c[2] - x[2]).powi(2);
        if d < best.0 {
            best = (d, i);
        }
    }
    best.1
}

/// Lloyd's K-Means from `k` distinct random points; empty clusters are dropped. Returns
/// the centres and each point's cluster.
fn kmeans(points: &[[f64; 3]], k: usize, seed: u64) -> (Vec<[f64; 3]>, Vec<usize>) {
    if points.is_empty() {
        return (Vec::new(), Vec::new());
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let k = k.min(points.len());
    let mut centres: Vec<[f64; 3]> = rand::seq::index::sample(&mut rng, points.len(), k)
        .iter()
        .map(|i| points[i])
        .collect();
    let mut assign = vec![0; points.len()];
    for _ in 0..LLOYD_ITERATIONS {
        for (a, p) in assign.iter_mut().zip(points) {
            *a = nearest(&centres, p);
        }
        let mut sums = vec![[0.0; 4]; centres.len()];
        for (p, &a) in points.iter().zip(&assign) {
            for d in 0..3 {
                sums[a][d] += p[d];
            }
            sums[a][3] += 1.0;
        }
        for (c, s) in centres.iter_mut().zip(&sums) {
            if s[3] > 0.0 {
                *c = [s[0] / s[3], s[1] / s[3], s[2] / s[3]];
            }
        }
    }
    for (a, p) in assign.iter_mut().zip(points) {
        *a = nearest(&centres, p);
    }
    // Drop empty clusters and renumber.
    let mut counts = vec![0usize; centres.len()];
    for &a in &assign {
        counts[a] += 1;
    }
    let mut renumber = vec![usize::MAX; centres.len()];
    let mut kept = Vec::new();
    for (i, c) in centres.iter().enumerate() {
        if counts[i] > 0 {
            renumber[i] = kept.len();
            kept.push(*c);
        }
    }
    for a in &mut assign {
        *a = renumber[*a];
    }
    (kept, assign)
}

/// Faces of the room and of the furniture as (origin, edge u, edge v).
fn faces() -> Vec<([f64; 3], [f64; 3], [f64; 3])> {
    let mut out = Vec::new();
    let mut boxed = |lo: [f64; 3], hi: [f64; 3], skip_bottom: bool| {
        let e = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
        for axis in 0..3 {
            let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
            for side in [lo[axis], hi[axis]] {
                if skip_bottom && axis == 2 && side == lo[2] {
                    continue;
                }
                let mut origin = lo;
                origin[axis] = side;
                let mut du = [0.0; 3];
                du[a] = e[a];
                let mut dv = [0.0; 3];
                dv[b] = e[b];
                out.push((origin, du, dv));
            }
        }
    };
    boxed([0.0; 3], ROOM, false);
    for (lo, hi) in FURNITURE {
        boxed(lo, hi, true);
    }
    out
}

fn sample_surfaces(rng: &mut ChaCha8Rng, n: usize) -> Vec<[f64; 3]> {
    let faces = faces();
    let area =
        |f: &([f64; 3], [f64; 3], [f64; 3])| (Vector3::from(f.1).cross(&Vector3::from(f.2))).norm();
    let total: f64 = faces.iter().map(area).sum();
    let mut out = Vec::with_capacity(n);
    for f in &faces {
        let count = (n as f64 * area(f) / total).round() as usize;
        for _ in 0..count {
            let (s, t) = (rng.random::<f64>(), rng.random::<f64>());
            out.push([0, 1, 2].map(|d| f.0[d] + s * f.1[d] + t * f.2[d]));
        }
    }
    out
}

/// Nearest hit of a ray from inside the room: the room's walls or a furniture box.
fn cast(origin: &Vector3<f64>, dir: &Vector3<f64>) -> Vector3<f64> {
    let mut t_hit = f64::INFINITY;
    for d in 0..3 {
        if dir[d] > 0.0 {
            t_hit = t_hit.min((ROOM[d] - origin[d]) / dir[d]);
        } else if dir[d] < 0.0 {
            t_hit = t_hit.min(-origin[d] / dir[d]);
        }
    }
    for (lo, hi) in FURNITURE {
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for d in 0..3 {
            let inv = 1.0 / dir[d];
            let (a, b) = ((lo[d] - origin[d]) * inv, (hi[d] - origin[d]) * inv);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        if t0 <= t1 && t0 > 0.0 {
            t_hit = t_hit.min(t0);
        }
    }
    origin + dir * t_hit
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller; 1 − u keeps the logarithm finite.
    let (u, v): (f64, f64) = (rng.random(), rng.random());
    (-2.0 * (1.0 - u).ln()).sqrt() * (2.0 * PI * v).cos()
}

/// Generates one problem (see the module documentation).
pub fn synthetic_problem(options: &SyntheticOptions) -> Result<SyntheticProblem, RansacError> {
    options.validate()?;
    let part = partition(options.scene_seed, options.q);
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let k = Matrix3::new(525.0, 0.0, 320.0, 0.0, 525.0, 240.0, 0.0, 0.0, 1.0);
    let centre = Vector3::new(
        rng.random_range(1.0..3.0),
        rng.random_range(0.8..2.2),
        rng.random_range(1.2..1.8),
    );
    let yaw = rng.random_range(0.0..2.0 * PI);
    let pitch = rng.random_range(-25f64..15.0).to_radians();
    let roll = rng.random_range(-10f64..10.0).to_radians();
    let forward = Vector3::new(
        pitch.cos() * yaw.cos(),
        pitch.cos() * yaw.sin(),
        pitch.sin(),
    );
    let right = forward.cross(&Vector3::z()).normalize();
    let down = forward.cross(&right);
    let world_from_cam_r =
        Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]))
            * Rotation3::from_axis_angle(&Vector3::z_axis(), roll);
    let cam_from_world_r = world_from_cam_r.inverse();
    let cam_from_world = Isometry3::from_parts(
        Translation3::from(-(cam_from_world_r * centre)),
        UnitQuaternion::from_rotation_matrix(&cam_from_world_r),
    );

    let (rows, cols) = (60, 80);
    let n = rows * cols;
    let k_inv = k.try_inverse().expect("K is invertible");
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    let n_in = (options.inlier_ratio * n as f64).round() as usize;
    let mut is_inlier = vec![false; n];
    for &i in &order[..n_in] {
        is_inlier[i] = true;
    }
    let q = options.q;
    let mut pixels = Vec::with_capacity(n);
    let mut points_world = Vec::with_capacity(n);
    let mut candidates = vec![[f64::NAN; 3]; n * q];
    for i in 0..n {
        let (r, c) = (i / cols, i % cols);
        let grid = Vector3::new(4.0 + 8.0 * c as f64, 4.0 + 8.0 * r as f64, 1.0);
        let dir = world_from_cam_r * (k_inv * grid);
        let hit = cast(&centre, &dir);
        let hit = [hit.x, hit.y, hit.z];
        let true_leaf = part.leaf_of(&hit);
        let leaf = if is_inlier[i] {
            true_leaf
        } else {
            // Any other leaf: a uniformly wrong classification.
            let other = rng.random_range(0..part.leaves.len() - 1);
            if other >= true_leaf { other + 1 } else { other }
        };
        for (s, x) in part.leaves[leaf].iter().enumerate() {
            candidates[i * q + s] = *x;
        }
        let seen = cam_from_world * Point3::from(hit);
        debug_assert!(seen.z > 0.0);
        pixels.push([
            grid.x + options.noise_px * gaussian(&mut rng),
            grid.y + options.noise_px * gaussian(&mut rng),
        ]);
        points_world.push(hit);
    }
    Ok(SyntheticProblem {
        pixels,
        candidates,
        q,
        k,
        cam_from_world,
        is_inlier,
        points_world,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ground_truth_is_consistent() {
        let p = synthetic_problem(&SyntheticOptions {
            seed: 4,
            noise_px: 0.0,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(p.pixels.len(), 4800);
        assert_eq!(p.is_inlier.iter().filter(|&&b| b).count(), 1440);
        let k = p.intrinsics();
        for (i, x) in p.points_world.iter().enumerate() {
            let uv = k.project(&(p.cam_from_world * Point3::from(*x))).unwrap();
            assert!((uv.x - p.pixels[i][0]).abs() < 1e-6 && (uv.y - p.pixels[i][1]).abs() < 1e-6);
            let cands = &p.candidates[i * p.q..(i + 1) * p.q];
            let nearest = cands
                .iter()
                .filter(|c| c[0].is_finite())
                .map(|c| (Vector3::from(*c) - Vector3::from(*x)).norm())
                .fold(f64::INFINITY, f64::min);
            // Leaves are compact: an inlier has a candidate within a few centimetres.
            if p.is_inlier[i] {
                assert!(
                    nearest < 0.15,
                    "pixel {i}: nearest candidate {nearest} m away"
                );
            }
        }
        let leaves = &partition(0, 10).leaves;
        assert!(leaves.len() > 4000 && leaves.iter().all(|l| !l.is_empty() && l.len() <= 10));
    }

    #[test]
    fn same_seed_same_problem() {
        let a = synthetic_problem(&SyntheticOptions::default()).unwrap();
        let b = synthetic_problem(&SyntheticOptions::default()).unwrap();
        assert_eq!(a.pixels, b.pixels);
        assert_eq!(a.cam_from_world, b.cam_from_world);
        let c = synthetic_problem(&SyntheticOptions {
            seed: 1,
            ..Default::default()
        })
        .unwrap();
        assert_ne!(a.pixels, c.pixels);
    }

    #[test]
    fn rejects_bad_options_by_name() {
        let d = SyntheticOptions::default();
        for (o, name) in [
            (
                SyntheticOptions {
                    inlier_ratio: 1.5,
                    ..d
                },
                "inlier_ratio",
            ),
            (SyntheticOptions { q: 0, ..d }, "q"),
            (
                SyntheticOptions {
                    noise_px: -1.0,
                    ..d
                },
                "noise_px",
            ),
        ] {
            let RansacError::InvalidInput { arg, .. } = synthetic_problem(&o).unwrap_err();
            assert_eq!(arg, name);
        }
    }
}
