//! The hierarchical K-Means partition tree (`kmeans_tree`): options, build/load/save, and
//! the tree handle's getters.

use std::ffi::c_char;

use kmeans_tree::{BuildOptions, KmeansError, PartitionTree, Point};

use crate::ffi::{
    Failure, fill, free_handle, guard, handle_ref, input, new_handle, options_or, output,
    output_exact, path_arg, rows_of,
};
use crate::{SRCLOC_MAX_LEVELS, SrclocStatus};

/// Options of [`srcloc_partition_build`]; fill with [`srcloc_build_options_default`]. The
/// fields mirror `kmeans_tree::BuildOptions`; their defaults are that struct's `Default`
/// (crates/kmeans_tree), documented there.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrclocBuildOptions {
    /// Children per node at each of the first `n_levels` levels.
    pub branching: [usize; SRCLOC_MAX_LEVELS],
    /// Levels of the tree, 1..=[`SRCLOC_MAX_LEVELS`].
    pub n_levels: usize,
    /// q: candidate centres per leaf.
    pub leaf_centers: usize,
    /// Seed: the tree is identical for a seed whatever the thread count.
    pub seed: u64,
    /// Voxel edge in metres of a down-sampling step before clustering; 0 for none.
    pub voxel_m: f64,
    /// Most Lloyd iterations per node.
    pub max_iter: usize,
    /// Lloyd stops when the inertia changes by less than this fraction.
    pub tol: f64,
    /// Worker threads; 0 uses the process-wide pool.
    pub num_threads: usize,
}

/// A hierarchical K-Means partition tree (opaque); free it with
/// [`srcloc_partition_free`].
pub struct SrclocPartitionTree(PartitionTree);

/// Sizes of a tree, filled by [`srcloc_partition_info`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrclocPartitionInfo {
    /// Levels of the tree.
    pub n_levels: usize,
    /// Children per node at each level (the first `n_levels` entries; 0 after).
    pub branching: [usize; SRCLOC_MAX_LEVELS],
    /// Leaves that exist (dense ids `0..n_leaves`).
    pub n_leaves: usize,
    /// q: the width of the candidate table.
    pub leaf_centers: usize,
}

/// Writes `kmeans_tree::BuildOptions::default()` to `options` (`num_threads` 0).
///
/// # Safety
/// `options` must be null or point to a writable [`SrclocBuildOptions`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_build_options_default(
    options: *mut SrclocBuildOptions,
) -> SrclocStatus {
    // SAFETY: the caller's contract.
    unsafe { fill(options, "options", || Ok(BuildOptions::default().into())) }
}

impl From<BuildOptions> for SrclocBuildOptions {
    /// Keeps at most [`SRCLOC_MAX_LEVELS`] levels: used for the defaults, which have two.
    fn from(d: BuildOptions) -> Self {
        let mut branching = [0; SRCLOC_MAX_LEVELS];
        let n_levels = d.branching.len().min(SRCLOC_MAX_LEVELS);
        branching[..n_levels].copy_from_slice(&d.branching[..n_levels]);
        Self {
            branching,
            n_levels,
            leaf_centers: d.leaf_centers,
            seed: d.seed,
            voxel_m: d.voxel_m.unwrap_or(0.0),
            max_iter: d.max_iter,
            tol: d.tol,
            num_threads: d.num_threads.unwrap_or(0),
        }
    }
}

/// `points_len / 3` world points at `points`.
///
/// # Safety
/// `points` must be null or point to `points_len` readable doubles.
unsafe fn points_arg(points: *const f64, points_len: usize) -> Result<Vec<[f64; 3]>, Failure> {
    // SAFETY: the caller's contract.
    let flat = unsafe { input(points, points_len, "points") }?;
    rows_of::<3>(flat, "points_len", "points are P x 3")
}

/// The core options of `o` (`n_levels` bounds the branching array).
fn build_options(o: SrclocBuildOptions) -> Result<BuildOptions, Failure> {
    if !(1..=SRCLOC_MAX_LEVELS).contains(&o.n_levels) {
        return Err(Failure::invalid(
            "n_levels",
            format!("must be in 1..={SRCLOC_MAX_LEVELS}, got {}", o.n_levels),
        ));
    }
    Ok(BuildOptions {
        branching: o.branching[..o.n_levels].to_vec(),
        leaf_centers: o.leaf_centers,
        seed: o.seed,
        // 0 is "off"; a NaN or negative length still reaches validate() and fails there.
        voxel_m: (o.voxel_m != 0.0).then_some(o.voxel_m),
        max_iter: o.max_iter,
        tol: o.tol,
        num_threads: (o.num_threads != 0).then_some(o.num_threads),
    })
}

/// Builds a partition tree over `P` world points (`points_len = 3 P`, finite), optionally
/// weighted (`weights` null, or `P` positive finite values). `options` null for the
/// defaults. `out_tree` receives a new handle on success (set to null first).
///
/// # Safety
/// Non-null pointers must point to the given numbers of elements; `out_tree` writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_partition_build(
    points: *const f64,
    points_len: usize,
    weights: *const f64,
    weights_len: usize,
    options: *const SrclocBuildOptions,
    out_tree: *mut *mut SrclocPartitionTree,
) -> SrclocStatus {
    let tree = || {
        let default = BuildOptions::default().into();
        // SAFETY: the caller's contract.
        let options = build_options(unsafe { options_or(options, default) }?)?;
        // SAFETY: the caller's contract.
        let points = unsafe { points_arg(points, points_len) }?;
        let weights = if weights.is_null() {
            None
        } else {
            // SAFETY: the caller's contract.
            Some(unsafe { input(weights, weights_len, "weights") }?)
        };
        let tree = PartitionTree::build(&points, weights, &options)?;
        Ok(SrclocPartitionTree(tree))
    };
    // SAFETY: the caller's contract.
    unsafe { new_handle(out_tree, "out_tree", tree) }
}

/// Loads a tree file written by [`srcloc_partition_save`] (or by Python's
/// `PartitionTree.save`): [`SRCLOC_ERR_BAD_FILE`](crate::SRCLOC_ERR_BAD_FILE) for a corrupt or newer file,
/// [`SRCLOC_ERR_IO`](crate::SRCLOC_ERR_IO) when it cannot be read.
///
/// # Safety
/// `path` must be a NUL-terminated UTF-8 string, `out_tree` writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_partition_load(
    path: *const c_char,
    out_tree: *mut *mut SrclocPartitionTree,
) -> SrclocStatus {
    let tree = || Ok(SrclocPartitionTree(PartitionTree::load(path_arg(path)?)?));
    // SAFETY: the caller's contract.
    unsafe { new_handle(out_tree, "out_tree", tree) }
}

/// The handle's tree.
///
/// # Safety
/// `tree` must be null or a live handle from this library.
unsafe fn tree_ref<'a>(tree: *const SrclocPartitionTree) -> Result<&'a PartitionTree, Failure> {
    // SAFETY: the caller's contract.
    Ok(&unsafe { handle_ref(tree, "tree") }?.0)
}

/// Writes the tree to `path` atomically (a temporary file, then a rename).
///
/// # Safety
/// `tree` must be a live handle, `path` a NUL-terminated UTF-8 string.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_partition_save(
    tree: *const SrclocPartitionTree,
    path: *const c_char,
) -> SrclocStatus {
    guard(|| {
        // SAFETY: the caller's contract.
        let tree = unsafe { tree_ref(tree) }?;
        tree.save(path_arg(path)?)?;
        Ok(())
    })
}

/// Fills `out` with the sizes of `tree`.
///
/// # Safety
/// `tree` must be a live handle, `out` writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_partition_info(
    tree: *const SrclocPartitionTree,
    out: *mut SrclocPartitionInfo,
) -> SrclocStatus {
    guard(|| {
        // SAFETY: the caller's contract (both).
        let tree = unsafe { tree_ref(tree) }?;
        let out = unsafe { output(out, 1, "out") }?;
        let mut branching = [0; SRCLOC_MAX_LEVELS];
        // Trees with more levels cannot be described; building them is refused too, but a
        // file could still hold one.
        if tree.n_levels() > SRCLOC_MAX_LEVELS {
            return Err(Failure::invalid(
                "tree",
                format!(
                    "has {} levels, the C ABI describes at most {SRCLOC_MAX_LEVELS}",
                    tree.n_levels()
                ),
            ));
        }
        branching[..tree.n_levels()].copy_from_slice(tree.branching());
        out[0] = SrclocPartitionInfo {
            n_levels: tree.n_levels(),
            branching,
            n_leaves: tree.n_leaves(),
            leaf_centers: tree.leaf_centers_per_leaf(),
        };
        Ok(())
    })
}

/// The body of [`srcloc_partition_leaf_of`] and [`srcloc_partition_path_of`]: checks the
/// tree, the points (`points_len = 3 P`) and `out` (its pointer, length and name), which
/// must hold `P ·` the width that `width` gives (and says why), then writes what `query`
/// returns for the points to it as `int64_t`s.
///
/// # Safety
/// As those two functions.
unsafe fn per_point_query(
    tree: *const SrclocPartitionTree,
    points: *const f64,
    points_len: usize,
    (out, out_len, arg): (*mut i64, usize, &str),
    width: impl FnOnce(&PartitionTree) -> (usize, &'static str),
    query: impl FnOnce(&PartitionTree, &[Point]) -> Result<Vec<u32>, KmeansError>,
) -> SrclocStatus {
    guard(|| {
        // SAFETY: the caller's contract (all three).
        let tree = unsafe { tree_ref(tree) }?;
        let points = unsafe { points_arg(points, points_len) }?;
        let (per_point, what) = width(tree);
        let out = unsafe { output_exact(out, out_len, arg, points.len() * per_point, what) }?;
        for (o, id) in out.iter_mut().zip(query(tree, &points)?) {
            *o = i64::from(id);
        }
        Ok(())
    })
}

/// Per point (`points_len = 3 P`), its dense leaf id: by descending the tree, or with
/// `exact != 0` the nearest leaf centre over all leaves. `leaf_ids_len` must be `P`.
///
/// # Safety
/// `tree` must be a live handle; the arrays must hold the given numbers of elements.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_partition_leaf_of(
    tree: *const SrclocPartitionTree,
    points: *const f64,
    points_len: usize,
    exact: i32,
    leaf_ids: *mut i64,
    leaf_ids_len: usize,
) -> SrclocStatus {
    let out = (leaf_ids, leaf_ids_len, "leaf_ids");
    let width = |_: &PartitionTree| (1, "one per point");
    let query = |tree: &PartitionTree, points: &[Point]| tree.leaf_of(points, exact != 0);
    // SAFETY: the caller's contract.
    unsafe { per_point_query(tree, points, points_len, out, width, query) }
}

/// Per point, the child index taken at each level: `P × n_levels` row-major, so
/// `path_len` must be `P · n_levels`.
///
/// # Safety
/// `tree` must be a live handle; the arrays must hold the given numbers of elements.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_partition_path_of(
    tree: *const SrclocPartitionTree,
    points: *const f64,
    points_len: usize,
    path: *mut i64,
    path_len: usize,
) -> SrclocStatus {
    let out = (path, path_len, "path");
    let width = |tree: &PartitionTree| (tree.n_levels(), "P x n_levels");
    // SAFETY: the caller's contract.
    unsafe { per_point_query(tree, points, points_len, out, width, PartitionTree::path_of) }
}

/// The candidate table: `n_leaves × q × 3` doubles, NaN-padded where a leaf has fewer
/// than `q` centres — directly usable as [`srcloc_ransac`](crate::srcloc_ransac)'s rows once gathered per pixel.
/// `candidates_len` must be `3 · n_leaves · q`.
///
/// # Safety
/// `tree` must be a live handle, `candidates` hold `candidates_len` writable doubles.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_partition_candidates(
    tree: *const SrclocPartitionTree,
    candidates: *mut f64,
    candidates_len: usize,
) -> SrclocStatus {
    guard(|| {
        // SAFETY: the caller's contract (both).
        let tree = unsafe { tree_ref(tree) }?;
        let table = tree.candidates();
        let (want, what) = (table.len() * 3, "n_leaves x q x 3");
        let out = unsafe { output_exact(candidates, candidates_len, "candidates", want, what) }?;
        for (o, v) in out.iter_mut().zip(table.iter().flatten()) {
            *o = *v;
        }
        Ok(())
    })
}

/// Frees a tree handle; null is a no-op.
///
/// # Safety
/// `tree` must be null or a live handle, not used afterwards.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srcloc_partition_free(tree: *mut SrclocPartitionTree) {
    // SAFETY: the caller's contract.
    unsafe { free_handle(tree) }
}
