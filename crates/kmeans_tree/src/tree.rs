//! The hierarchical partition tree: build, queries.
//!
//! Layout: level `l` has `branching[0] * .. * branching[l]` child *slots*; the children of
//! the node in slot `s` of level `l - 1` are the slots `s * branching[l] + c`. A node with
//! fewer points (or distinct points) than `branching[l]` gets fewer children; they are
//! always the first slots `c = 0..count`, so child indices stay dense. Absent slots have
//! NaN centres. Leaves (slots of the last level that exist) get dense ids in slot order.

use std::sync::OnceLock;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::KmeansError;
use crate::kmeans::{CHUNK, Soa, StopRule, kmeans};
use crate::points::{Point, bounding_box};
use crate::voxel::voxel_downsample;

/// Options of [`PartitionTree::build`].
#[derive(Debug, Clone, PartialEq)]
pub struct BuildOptions {
    /// Children per node at each level (paper: `[64, 64]` indoor, `[100, 100]` outdoor).
    pub branching: Vec<usize>,
    /// Candidate centres per leaf (`q`, paper: 10).
    pub leaf_centers: usize,
    /// Seed of the K-Means++ seeding; the tree is identical for a seed whatever the
    /// thread count.
    pub seed: u64,
    /// Voxel edge in metres for a down-sampling step before clustering (`None`: off).
    pub voxel_m: Option<f64>,
    /// Lloyd iterations stop after this many updates…
    pub max_iter: usize,
    /// …or when the inertia changes by less than this fraction.
    pub tol: f64,
    /// Worker threads (`None`: rayon's global pool). Results do not depend on it.
    pub num_threads: Option<usize>,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            branching: vec![64, 64],
            leaf_centers: 10,
            seed: 0,
            voxel_m: None,
            max_iter: 100,
            tol: 1e-4,
            num_threads: None,
        }
    }
}

/// Slot ids are stored as `u32` in queries and leaf ids as `i64` in Python.
const MAX_SLOTS: usize = 1 << 31;

impl BuildOptions {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), KmeansError> {
        if self.branching.is_empty() {
            return Err(KmeansError::invalid(
                "branching",
                "needs at least one level",
            ));
        }
        if let Some(m) = self.branching.iter().find(|&&m| m == 0) {
            return Err(KmeansError::invalid(
                "branching",
                format!("every level needs >= 1 children, got {m}"),
            ));
        }
        slot_counts(&self.branching).ok_or_else(|| {
            KmeansError::invalid("branching", format!("more than {MAX_SLOTS} leaves"))
        })?;
        if self.leaf_centers == 0 {
            return Err(KmeansError::invalid("leaf_centers", "must be >= 1"));
        }
        if let Some(v) = self.voxel_m
            && !(v.is_finite() && v > 0.0)
        {
            return Err(KmeansError::invalid(
                "voxel_m",
                format!("must be a positive finite length, got {v}"),
            ));
        }
        if self.max_iter == 0 {
            return Err(KmeansError::invalid("max_iter", "must be >= 1"));
        }
        if !(self.tol.is_finite() && self.tol >= 0.0) {
            return Err(KmeansError::invalid("tol", "must be finite and >= 0"));
        }
        if self.num_threads == Some(0) {
            return Err(KmeansError::invalid("num_threads", "must be >= 1"));
        }
        Ok(())
    }
}

/// Slots per level (`None` when they overflow [`MAX_SLOTS`]).
pub(crate) fn slot_counts(branching: &[usize]) -> Option<Vec<usize>> {
    let mut counts = Vec::with_capacity(branching.len());
    let mut n = 1usize;
    for &m in branching {
        n = n.checked_mul(m).filter(|&n| n <= MAX_SLOTS)?;
        counts.push(n);
    }
    Some(counts)
}

/// What a tree file holds (see `io`); [`PartitionTree::from_parts`] derives the rest.
#[derive(Debug)]
pub(crate) struct Parts {
    pub(crate) branching: Vec<usize>,
    /// `q`: the width of the candidate table.
    pub(crate) leaf_centers: usize,
    pub(crate) seed: u64,
    /// Per level, the centre of every slot (NaN where absent).
    pub(crate) level_centres: Vec<Vec<Point>>,
    /// Per level, the summed weighted squared distance of the build points to their node.
    pub(crate) level_inertia: Vec<f64>,
    /// `leaf_count × q` candidates, NaN after the first `candidate_counts[leaf]`.
    pub(crate) candidates: Vec<Point>,
    pub(crate) candidate_counts: Vec<u32>,
    /// Build points (after voxel down-sampling) in each leaf.
    pub(crate) leaf_point_counts: Vec<u64>,
}

/// Equal to the bit where points are compared: NaN padding equals NaN padding.
impl PartialEq for Parts {
    fn eq(&self, other: &Self) -> bool {
        let bits = |v: &[Point]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
        self.branching == other.branching
            && self.leaf_centers == other.leaf_centers
            && self.seed == other.seed
            && self.level_centres.len() == other.level_centres.len()
            && self
                .level_centres
                .iter()
                .zip(&other.level_centres)
                .all(|(a, b)| bits(a) == bits(b))
            && self.level_inertia == other.level_inertia
            && bits(&self.candidates) == bits(&other.candidates)
            && self.candidate_counts == other.candidate_counts
            && self.leaf_point_counts == other.leaf_point_counts
    }
}

impl Parts {
    /// Per level, the child count of every slot of the level above, and which slots of the
    /// last level exist; checks that each level has its slots and each node dense, finite
    /// children (none under an absent slot), naming the first node that has not.
    fn child_counts(&self, slots: &[usize]) -> Result<(Vec<Vec<u32>>, Vec<bool>), String> {
        let mut child_counts = Vec::with_capacity(self.branching.len());
        let mut parent_present = vec![true];
        for (level, &m) in self.branching.iter().enumerate() {
            let centres = &self.level_centres[level];
            if centres.len() != slots[level] {
                return Err(format!("level {level} has {} slots", centres.len()));
            }
            let counts = parent_present
                .iter()
                .enumerate()
                .map(|(parent, &present)| {
                    dense_children(&centres[parent * m..(parent + 1) * m], present)
                        .map_err(|e| format!("level {level} node {parent}: {e}"))
                })
                .collect::<Result<Vec<u32>, String>>()?;
            child_counts.push(counts);
            parent_present = centres.iter().map(|c| c[0].is_finite()).collect();
        }
        Ok((child_counts, parent_present))
    }

    /// Checks that the leaf tables have `n_leaves` rows and every candidate row its
    /// `1..=q` finite centres, then NaN.
    fn check_leaf_tables(&self, n_leaves: usize) -> Result<(), String> {
        let q = self.leaf_centers;
        if self.candidates.len() != n_leaves * q
            || self.candidate_counts.len() != n_leaves
            || self.leaf_point_counts.len() != n_leaves
            || self.level_inertia.len() != self.branching.len()
        {
            return Err("leaf table sizes do not match the tree".into());
        }
        for (leaf, &count) in self.candidate_counts.iter().enumerate() {
            let row = &self.candidates[leaf * q..(leaf + 1) * q];
            let count = count as usize;
            if count == 0
                || count > q
                || row[..count].iter().flatten().any(|v| !v.is_finite())
                || row[count..].iter().flatten().any(|v| !v.is_nan())
            {
                return Err(format!("leaf {leaf}: bad candidate block"));
            }
        }
        Ok(())
    }
}

/// The number of children in `kids` (the child slots of one node): finite centres first,
/// then NaN; a `present` node has some, an absent one none.
fn dense_children(kids: &[Point], present: bool) -> Result<u32, &'static str> {
    let count = kids.iter().take_while(|c| c[0].is_finite()).count();
    if kids[count..].iter().any(|c| !c[0].is_nan()) || (present && count == 0) {
        return Err("children not dense");
    }
    if !present && count > 0 {
        return Err("orphan children");
    }
    if kids[..count]
        .iter()
        .any(|c| c.iter().any(|v| !v.is_finite()))
    {
        return Err("non-finite centre");
    }
    Ok(count as u32)
}

/// A hierarchical K-Means partition of a point cloud with `q` candidate centres per leaf.
#[derive(Debug)]
pub struct PartitionTree {
    pub(crate) parts: Parts,
    // Derived from `parts` by `from_parts`.
    soa: Vec<Soa>,
    child_counts: Vec<Vec<u32>>,
    leaf_ids: Vec<i64>,
    leaf_slots: Vec<usize>,
    leaf_kdtree: OnceLock<ImmutableKdTree<f64, 3>>,
}

impl PartialEq for PartitionTree {
    fn eq(&self, other: &Self) -> bool {
        self.parts == other.parts
    }
}

pub(crate) fn check_finite(points: &[Point], arg: &str) -> Result<(), KmeansError> {
    match points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        Some(row) => Err(KmeansError::invalid(
            arg,
            format!("row {row} is not finite: {:?}", points[row]),
        )),
        None => Ok(()),
    }
}

fn node_rng(seed: u64, level: usize, slot: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(((level as u64) << 40) | slot as u64);
    rng
}

/// Runs `f` on a pool of `threads` workers, or on the current pool.
fn with_threads<R: Send>(
    threads: Option<usize>,
    f: impl FnOnce() -> R + Send,
) -> Result<R, KmeansError> {
    match threads {
        None => Ok(f()),
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .map(|pool| pool.install(f))
            .map_err(|e| KmeansError::invalid("num_threads", e.to_string())),
    }
}

/// A Morton (Z-order) permutation of `points`, ties by index: consecutive points are close.
pub(crate) fn spatial_order(points: &[Point]) -> Vec<u32> {
    let (lo, hi) = bounding_box(points);
    let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
    let scale = if extent > 0.0 {
        2_097_151.0 / extent
    } else {
        0.0
    };
    // Spreads the low 21 bits of `v` to every third bit.
    let spread = |v: u64| {
        let mut x = v & 0x1f_ffff;
        x = (x | (x << 32)) & 0x001f_0000_0000_ffff;
        x = (x | (x << 16)) & 0x001f_0000_ff00_00ff;
        x = (x | (x << 8)) & 0x100f_00f0_0f00_f00f;
        x = (x | (x << 4)) & 0x10c3_0c30_c30c_30c3;
        (x | (x << 2)) & 0x1249_2492_4924_9249
    };
    let code = |p: &Point| {
        let q = |a: usize| ((p[a] - lo[a]) * scale) as u64;
        spread(q(0)) | (spread(q(1)) << 1) | (spread(q(2)) << 2)
    };
    let mut keyed: Vec<(u64, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| (code(p), i as u32))
        .collect();
    keyed.par_sort_unstable();
    keyed.into_iter().map(|(_, i)| i).collect()
}

/// Points (by index) of one node under construction.
struct Node {
    slot: usize,
    members: Vec<u32>,
}

/// The build points with voxel down-sampling (`voxel_m`) applied, in [`spatial_order`]:
/// clustering works on spatially sorted points (`points::BLOCK` filtering relies on it).
fn spatially_sorted(
    points: &[Point],
    weights: Option<&[f64]>,
    voxel_m: Option<f64>,
) -> (Vec<Point>, Option<Vec<f64>>) {
    let (points, weights) = match voxel_m {
        Some(v) => voxel_downsample(points, weights, v),
        None => (points.to_vec(), weights.map(<[f64]>::to_vec)),
    };
    let order = spatial_order(&points);
    let sorted = order.iter().map(|&i| points[i as usize]).collect();
    let weights = weights.map(|w| order.iter().map(|&i| w[i as usize]).collect::<Vec<_>>());
    (sorted, weights)
}

/// The (sorted) build points and what every node's K-Means runs with.
struct Builder<'a> {
    points: &'a [Point],
    weights: Option<&'a [f64]>,
    opts: &'a BuildOptions,
    stop: StopRule,
}

impl Builder<'_> {
    /// The points and weights of `members`.
    fn gather(&self, members: &[u32]) -> (Vec<Point>, Option<Vec<f64>>) {
        let pts = members.iter().map(|&i| self.points[i as usize]).collect();
        let ws = self
            .weights
            .map(|w| members.iter().map(|&i| w[i as usize]).collect());
        (pts, ws)
    }

    /// Clusters each of `nodes` (the nodes of `level`) into at most `m` children: the
    /// level's `n_slots` slot centres (NaN where absent), its inertia, and the children in
    /// slot order.
    fn split_level(
        &self,
        nodes: &[Node],
        level: usize,
        m: usize,
        n_slots: usize,
    ) -> (Vec<Point>, f64, Vec<Node>) {
        // Few nodes: parallel inside each; many: one node per task (less synchronisation).
        let inner = nodes.len() < 2 * rayon::current_num_threads();
        let clusterings: Vec<_> = nodes
            .par_iter()
            .map(|node| {
                let mut rng = node_rng(self.opts.seed, level, node.slot);
                if node.members.len() == self.points.len() {
                    kmeans(self.points, self.weights, m, self.stop, inner, &mut rng)
                } else {
                    let (pts, ws) = self.gather(&node.members);
                    kmeans(&pts, ws.as_deref(), m, self.stop, inner, &mut rng)
                }
            })
            .collect();
        let mut centres = vec![[f64::NAN; 3]; n_slots];
        let mut children = Vec::new();
        for (node, clustering) in nodes.iter().zip(&clusterings) {
            let base = node.slot * m;
            centres[base..base + clustering.centres.len()].copy_from_slice(&clustering.centres);
            let mut members = vec![Vec::new(); clustering.centres.len()];
            for (&i, &l) in node.members.iter().zip(&clustering.labels) {
                members[l as usize].push(i);
            }
            children.extend(members.into_iter().enumerate().map(|(c, members)| Node {
                slot: base + c,
                members,
            }));
        }
        let inertia = clusterings.iter().map(|c| c.inertia).sum();
        (centres, inertia, children)
    }

    /// The `leaves × q` candidate table (NaN-padded) and the candidates of each leaf.
    fn leaf_candidates(&self, leaves: &[Node]) -> (Vec<Point>, Vec<u32>) {
        let q = self.opts.leaf_centers;
        let leaf_clusterings: Vec<_> = leaves
            .par_iter()
            .map(|node| {
                let mut rng = node_rng(self.opts.seed, self.opts.branching.len(), node.slot);
                let (pts, ws) = self.gather(&node.members);
                kmeans(&pts, ws.as_deref(), q, self.stop, false, &mut rng)
            })
            .collect();
        let mut candidates = vec![[f64::NAN; 3]; leaves.len() * q];
        for (leaf, c) in leaf_clusterings.iter().enumerate() {
            candidates[leaf * q..leaf * q + c.centres.len()].copy_from_slice(&c.centres);
        }
        let counts = leaf_clusterings
            .iter()
            .map(|c| c.centres.len() as u32)
            .collect();
        (candidates, counts)
    }
}

impl PartitionTree {
    /// Builds the tree over `points` (optionally weighted, optionally voxel down-sampled).
    pub fn build(
        points: &[Point],
        weights: Option<&[f64]>,
        opts: &BuildOptions,
    ) -> Result<Self, KmeansError> {
        opts.validate()?;
        if points.is_empty() {
            return Err(KmeansError::invalid("points", "is empty"));
        }
        if points.len() > u32::MAX as usize {
            return Err(KmeansError::invalid("points", "more than 2^32 - 1 rows"));
        }
        check_finite(points, "points")?;
        if let Some(w) = weights {
            if w.len() != points.len() {
                return Err(KmeansError::invalid(
                    "weights",
                    format!("has {} values for {} points", w.len(), points.len()),
                ));
            }
            if let Some(row) = w.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
                return Err(KmeansError::invalid(
                    "weights",
                    format!("row {row} is not a positive finite weight: {}", w[row]),
                ));
            }
        }
        with_threads(opts.num_threads, || {
            Self::build_checked(points, weights, opts)
        })
    }

    fn build_checked(points: &[Point], weights: Option<&[f64]>, opts: &BuildOptions) -> Self {
        let (points, weights) = spatially_sorted(points, weights, opts.voxel_m);
        let builder = Builder {
            points: &points,
            weights: weights.as_deref(),
            opts,
            stop: StopRule {
                max_iter: opts.max_iter,
                tol: opts.tol,
            },
        };
        let slots = slot_counts(&opts.branching).expect("validated");
        let mut nodes = vec![Node {
            slot: 0,
            members: (0..points.len() as u32).collect(),
        }];
        let mut level_centres = Vec::with_capacity(opts.branching.len());
        let mut level_inertia = Vec::with_capacity(opts.branching.len());
        for (level, &m) in opts.branching.iter().enumerate() {
            let (centres, inertia, children) = builder.split_level(&nodes, level, m, slots[level]);
            level_inertia.push(inertia);
            level_centres.push(centres);
            nodes = children;
        }
        // `nodes` are the leaves in slot order: their index is the dense leaf id.
        let (candidates, candidate_counts) = builder.leaf_candidates(&nodes);
        Self::from_parts(Parts {
            branching: opts.branching.clone(),
            leaf_centers: opts.leaf_centers,
            seed: opts.seed,
            level_centres,
            level_inertia,
            candidates,
            candidate_counts,
            leaf_point_counts: nodes.iter().map(|n| n.members.len() as u64).collect(),
        })
        .expect("a built tree is consistent")
    }

    /// Assembles a tree and derives its lookup tables; checks the structure (a file may
    /// hold anything), naming the first inconsistency.
    pub(crate) fn from_parts(parts: Parts) -> Result<Self, String> {
        let slots = slot_counts(&parts.branching).ok_or("too many slots")?;
        if parts.branching.is_empty()
            || parts.leaf_centers == 0
            || parts.level_centres.len() != parts.branching.len()
        {
            return Err("inconsistent level count".into());
        }
        let (child_counts, leaf_present) = parts.child_counts(&slots)?;
        let mut leaf_ids = vec![-1i64; leaf_present.len()];
        let mut leaf_slots = Vec::new();
        for (slot, _) in leaf_present.iter().enumerate().filter(|(_, p)| **p) {
            leaf_ids[slot] = leaf_slots.len() as i64;
            leaf_slots.push(slot);
        }
        parts.check_leaf_tables(leaf_slots.len())?;
        let soa = parts.level_centres.iter().map(|c| Soa::new(c)).collect();
        Ok(Self {
            parts,
            soa,
            child_counts,
            leaf_ids,
            leaf_slots,
            leaf_kdtree: OnceLock::new(),
        })
    }

    /// Children per node at each level, as built.
    pub fn branching(&self) -> &[usize] {
        &self.parts.branching
    }
    /// Levels of the tree (the length of [`branching`](Self::branching)).
    pub fn n_levels(&self) -> usize {
        self.parts.branching.len()
    }
    /// Leaves that exist; leaf ids are dense, `0..n_leaves`.
    pub fn n_leaves(&self) -> usize {
        self.leaf_slots.len()
    }
    /// `q`: the width of the candidate table.
    pub fn leaf_centers_per_leaf(&self) -> usize {
        self.parts.leaf_centers
    }
    /// The seed the tree was built with.
    pub fn seed(&self) -> u64 {
        self.parts.seed
    }
    /// Slot centres of `level` (NaN where absent), `branching[0] * .. * branching[level]`.
    pub fn level_centres(&self, level: usize) -> Option<&[Point]> {
        self.parts.level_centres.get(level).map(Vec::as_slice)
    }
    /// Weighted K-Means inertia summed over the nodes of each level.
    pub fn level_inertia(&self) -> &[f64] {
        &self.parts.level_inertia
    }
    /// Dense leaf id of every slot of the last level, -1 where absent.
    pub fn leaf_id_table(&self) -> &[i64] {
        &self.leaf_ids
    }
    /// Centres of the leaves, by dense leaf id.
    pub fn leaf_centres(&self) -> Vec<Point> {
        let last = &self.parts.level_centres[self.parts.branching.len() - 1];
        self.leaf_slots.iter().map(|&s| last[s]).collect()
    }
    /// `n_leaves × q` candidate centres, NaN-padded.
    pub fn candidates(&self) -> &[Point] {
        &self.parts.candidates
    }
    /// Finite candidates of each leaf (`1..=q`; the rest of its row is NaN).
    pub fn candidate_counts(&self) -> &[u32] {
        &self.parts.candidate_counts
    }
    /// Points (after voxel down-sampling) assigned to each leaf while building.
    pub fn leaf_point_counts(&self) -> &[u64] {
        &self.parts.leaf_point_counts
    }

    /// Slot of `p` at every level, descending to the nearest child at each level.
    ///
    /// A plain scan of the (SoA) children: for the few tens of children of a node a kiddo
    /// `ImmutableKdTree` is no faster, and a scan keeps numpy's first-index tie-break; over
    /// all leaf centres kiddo wins by far, so `leaf_of(exact)` uses it (the crossover:
    /// docs/measurements-rust.md).
    #[inline]
    fn descend(&self, p: &Point, mut visit: impl FnMut(usize, u32)) -> usize {
        let mut slot = 0usize;
        for (level, &m) in self.parts.branching.iter().enumerate() {
            let count = self.child_counts[level][slot] as usize;
            let base = slot * m;
            let (child, _) = self.soa[level].nearest_in(p, base..base + count);
            visit(level, child);
            slot = base + child as usize;
        }
        slot
    }

    /// Per point, the child index taken at each level (row-major `P × n_levels`).
    pub fn path_of(&self, points: &[Point]) -> Result<Vec<u32>, KmeansError> {
        check_finite(points, "points")?;
        let n_levels = self.n_levels();
        let mut out = vec![0u32; points.len() * n_levels];
        out.par_chunks_mut(CHUNK * n_levels)
            .zip(points.par_chunks(CHUNK))
            .for_each(|(out, pts)| {
                for (row, p) in out.chunks_exact_mut(n_levels).zip(pts) {
                    self.descend(p, |level, child| row[level] = child);
                }
            });
        Ok(out)
    }

    /// Per point, its dense leaf id: by descending the tree, or (`exact`) the nearest leaf
    /// centre over all leaves.
    pub fn leaf_of(&self, points: &[Point], exact: bool) -> Result<Vec<u32>, KmeansError> {
        check_finite(points, "points")?;
        let mut out = vec![0u32; points.len()];
        if exact {
            let kdtree = self.leaf_kdtree.get_or_init(|| {
                ImmutableKdTree::new_from_slice(&self.leaf_centres())
                    .expect("fewer than 2^31 leaves fit u32 items")
            });
            out.par_chunks_mut(CHUNK)
                .zip(points.par_chunks(CHUNK))
                .for_each(|(out, pts)| {
                    for (o, p) in out.iter_mut().zip(pts) {
                        *o = kdtree
                            .query(p)
                            .nearest_one::<SquaredEuclidean<f64>>()
                            .execute()
                            .item;
                    }
                });
        } else {
            out.par_chunks_mut(CHUNK)
                .zip(points.par_chunks(CHUNK))
                .for_each(|(out, pts)| {
                    for (o, p) in out.iter_mut().zip(pts) {
                        *o = self.leaf_ids[self.descend(p, |_, _| {})] as u32;
                    }
                });
        }
        Ok(out)
    }
}
