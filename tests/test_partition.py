"""srcloc.partition.PartitionTree against scikit-learn and brute-force references."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.cluster import KMeans

import srcloc
from _point_clouds import fused_sun3d, gaussian_blobs, voxel_means
from conftest import sun3d_folder
from srcloc.partition import PartitionTree

# --- brute-force references ------------------------------------------------------------------


def sq_dist(points_P3: np.ndarray, centres_K3: np.ndarray) -> np.ndarray:
    """(P, K) squared distances, NaN centres at +inf, same arithmetic order as the core."""
    d = (
        (points_P3[:, None, 0] - centres_K3[None, :, 0]) ** 2
        + (points_P3[:, None, 1] - centres_K3[None, :, 1]) ** 2
        + (points_P3[:, None, 2] - centres_K3[None, :, 2]) ** 2
    )
    return np.where(np.isnan(d), np.inf, d)


def brute_path(tree: PartitionTree, points_P3: np.ndarray) -> np.ndarray:
    """Child index per level by brute-force nearest-child search."""
    path = np.zeros((len(points_P3), tree.n_levels), np.int64)
    parent = np.zeros(len(points_P3), np.int64)
    for level, m in enumerate(tree.branching):
        centres = tree.level_centers(level).reshape(-1, m, 3)
        for p in np.unique(parent):
            rows = parent == p
            path[rows, level] = np.argmin(sq_dist(points_P3[rows], centres[p]), axis=1)
        parent = parent * m + path[:, level]
    return path


def node_ids(path: np.ndarray, branching: tuple[int, ...], level: int) -> np.ndarray:
    """Flat slot id of every point's node at ``level``."""
    ids = np.zeros(len(path), np.int64)
    for lv in range(level + 1):
        ids = ids * branching[lv] + path[:, lv]
    return ids


def check_structure(tree: PartitionTree, points_P3: np.ndarray) -> None:
    """Every structural promise of the tree, on its own build points."""
    path = tree.path_of(points_P3)
    leaf = tree.leaf_of(points_P3)
    assert path.dtype == np.int64 and path.shape == (len(points_P3), tree.n_levels)
    np.testing.assert_array_equal(path, brute_path(tree, points_P3))
    assert (path < np.array(tree.branching)).all() and (path >= 0).all()
    table = tree.leaf_id_table
    assert table.shape == tree.branching
    np.testing.assert_array_equal(leaf, table[tuple(path.T)])
    np.testing.assert_array_equal(np.sort(table[table >= 0]), np.arange(tree.n_leaves))
    # The leaves partition the points.
    np.testing.assert_array_equal(
        np.bincount(leaf, minlength=tree.n_leaves), tree.leaf_point_counts
    )
    assert tree.leaf_point_counts.sum() == len(points_P3)
    # Candidates: real rows first, NaN padding, never more than the leaf's points.
    cand = tree.leaf_candidates
    counts = tree.candidate_counts
    assert cand.shape == (tree.n_leaves, tree.q, 3)
    real = np.arange(tree.q)[None, :] < counts[:, None]
    assert np.isfinite(cand[real]).all() and np.isnan(cand[~real]).all()
    assert (counts >= 1).all() and (counts <= tree.leaf_point_counts).all()
    # Children are dense: present ones first under every parent.
    for level, m in enumerate(tree.branching):
        present = ~np.isnan(tree.level_centers(level).reshape(-1, m, 3)[..., 0])
        assert (np.diff(present.astype(int), axis=1) <= 0).all()


def level_inertia(tree: PartitionTree, points_P3: np.ndarray, level: int) -> float:
    path = tree.path_of(points_P3)
    centres = tree.level_centers(level).reshape(-1, 3)
    diff = points_P3 - centres[node_ids(path, tree.branching, level)]
    return float((diff**2).sum())


def sklearn_level_inertia(tree, points_P3, level, seed) -> float:
    """scikit-learn ``KMeans(n_init=1)`` on every node of ``level`` (our parent partition)."""
    if level == 0:
        return KMeans(tree.branching[0], n_init=1, random_state=seed).fit(points_P3).inertia_
    parents = node_ids(tree.path_of(points_P3), tree.branching, level - 1)
    total = 0.0
    for p in np.unique(parents):
        sub = points_P3[parents == p]
        k = min(tree.branching[level], len(np.unique(sub, axis=0)))
        total += KMeans(k, n_init=1, random_state=seed).fit(sub).inertia_
    return total


# --- agreement with scikit-learn -------------------------------------------------------------


@pytest.fixture(scope="module")
def sun3d_points() -> np.ndarray:
    return fused_sun3d(sun3d_folder())


@pytest.mark.parametrize("cloud", ["blobs", "sun3d"])
def test_level_inertia_within_two_percent_of_sklearn(cloud, request):
    if cloud == "blobs":
        points, branching = gaussian_blobs(20_000, 200, seed=0), (64, 4)
    else:
        points, branching = request.getfixturevalue("sun3d_points"), (16, 8)
    # Single runs of either reach different local optima (±2-10 % here): compare means.
    seeds = range(6)
    ours = np.zeros((len(seeds), 2))
    ref = np.zeros((len(seeds), 2))
    for s in seeds:
        tree = PartitionTree.build(points, branching=branching, leaf_centers=5, seed=s)
        for level in range(2):
            ours[s, level] = tree.level_inertia[level]
            assert ours[s, level] == pytest.approx(level_inertia(tree, points, level), rel=1e-9)
            ref[s, level] = sklearn_level_inertia(tree, points, level, seed=s)
    ratio = ours.mean(0) / ref.mean(0)
    assert np.all(np.abs(ratio - 1) <= 0.02), ratio


def test_leaf_candidates_match_sklearn_inertia(sun3d_points):
    points = sun3d_points
    tree = PartitionTree.build(points, branching=(8, 8), leaf_centers=10, seed=1)
    leaf = tree.leaf_of(points)
    ours = ref = 0.0
    for lf in range(tree.n_leaves):
        sub = points[leaf == lf]
        cand = tree.leaf_candidates[lf, : tree.candidate_counts[lf]]
        ours += sq_dist(sub, cand).min(1).sum()
        k = min(tree.q, len(np.unique(sub, axis=0)))
        ref += KMeans(k, n_init=1, random_state=lf).fit(sub).inertia_
    assert abs(ours / ref - 1) <= 0.02


# --- labels, partition, queries --------------------------------------------------------------


def test_structure_and_brute_force_labels_on_real_cloud(sun3d_points):
    tree = PartitionTree.build(sun3d_points, branching=(16, 16), leaf_centers=10, seed=0)
    assert tree.n_levels == 2 and tree.branching == (16, 16)
    assert tree.n_leaves == 256
    check_structure(tree, sun3d_points)


def test_exact_leaf_is_nearest_leaf_centre():
    points = gaussian_blobs(10_000, 30, seed=2)
    tree = PartitionTree.build(points, branching=(8, 8), leaf_centers=4, seed=0)
    queries = gaussian_blobs(3_000, 10, seed=7)
    exact = tree.leaf_of(queries, exact=True)
    d = sq_dist(queries, tree.leaf_centers)
    np.testing.assert_array_equal(d[np.arange(len(queries)), exact], d.min(1))
    assert tree.leaf_centers.shape == (tree.n_leaves, 3)
    # Descending agrees with the flat search for most, not all, points (the tree is greedy).
    agree = (tree.leaf_of(queries) == exact).mean()
    assert 0.5 < agree < 1.0


def test_fewer_points_than_children_and_duplicates():
    points = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0], [5, 0, 0], [5, 0, 0]], float)
    tree = PartitionTree.build(points, branching=(8, 4), leaf_centers=10)
    assert tree.n_leaves == 3
    assert (tree.leaf_id_table[3:] == -1).all() and (tree.leaf_id_table[:3, 1:] == -1).all()
    np.testing.assert_array_equal(tree.candidate_counts, [1, 1, 1])
    assert np.isnan(tree.leaf_candidates[:, 1:]).all()
    check_structure(tree, points)
    same = PartitionTree.build(np.ones((500, 3)), branching=(64, 64), leaf_centers=10)
    assert same.n_leaves == 1 and same.level_inertia == (0.0, 0.0)


def test_same_tree_for_any_thread_count_and_seed_matters():
    points = gaussian_blobs(30_000, 25, seed=3)

    def build(**kw):
        return PartitionTree.build(points, branching=(12, 6), leaf_centers=4, seed=5, **kw)

    one, two = build(num_threads=1), build(num_threads=2)
    assert one.level_inertia == two.level_inertia
    np.testing.assert_array_equal(one.leaf_candidates, two.leaf_candidates)
    np.testing.assert_array_equal(one.level_centers(1), two.level_centers(1))
    other = PartitionTree.build(points, branching=(12, 6), leaf_centers=4, seed=6)
    assert not np.array_equal(other.level_centers(0), one.level_centers(0), equal_nan=True)


def test_weights_and_voxel_downsampling():
    points = gaussian_blobs(6_000, 8, seed=4)
    weights = np.random.default_rng(0).uniform(0.5, 3.0, len(points))
    tree = PartitionTree.build(points, branching=(6, 4), leaf_centers=3, weights=weights)
    check_structure(tree, points)
    path = tree.path_of(points)
    centres = tree.level_centers(0).reshape(-1, 3)[path[:, 0]]
    weighted = float((weights * ((points - centres) ** 2).sum(1)).sum())
    assert tree.level_inertia[0] == pytest.approx(weighted, rel=1e-9)
    # Each level-1 centre is the weighted mean of its points (Lloyd's fixed point, up to tol).
    for c in range(tree.branching[0]):
        rows = path[:, 0] == c
        mean = np.average(points[rows], axis=0, weights=weights[rows])
        np.testing.assert_allclose(tree.level_centers(0)[c], mean, atol=0.05)
    voxel = PartitionTree.build(points, branching=(6, 4), leaf_centers=3, voxel_m=0.1)
    reference = voxel_means(points, 0.1)
    assert voxel.leaf_point_counts.sum() == len(reference)
    check_structure(voxel, reference)


# --- files -----------------------------------------------------------------------------------


def test_save_load_round_trip_is_exact(tmp_path):
    points = gaussian_blobs(5_000, 10, seed=5)
    tree = PartitionTree.build(points, branching=(7, 5), leaf_centers=6, seed=9)
    path = tmp_path / "scene.tree"
    tree.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["scene.tree"]  # no temp file left
    loaded = PartitionTree.load(path)
    assert (loaded.branching, loaded.q, loaded.seed) == (tree.branching, tree.q, tree.seed)
    assert loaded.level_inertia == tree.level_inertia
    for name in ("leaf_candidates", "leaf_centers", "leaf_id_table", "candidate_counts"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(tree, name))
    for level in range(2):
        np.testing.assert_array_equal(loaded.level_centers(level), tree.level_centers(level))
    np.testing.assert_array_equal(loaded.leaf_of(points), tree.leaf_of(points))
    np.testing.assert_array_equal(loaded.leaf_of(points, exact=True), tree.leaf_of(points, True))
    tree.save(str(path))  # overwriting goes through the same temp + rename
    assert path.read_bytes() == (tmp_path / "scene.tree").read_bytes()


def test_bytes_are_the_file_format(tmp_path):
    tree = PartitionTree.build(gaussian_blobs(2_000, 5), branching=(4, 4), leaf_centers=3)
    path = tmp_path / "scene.tree"
    tree.save(path)
    data = tree.to_bytes()
    assert isinstance(data, bytes) and data == path.read_bytes()
    loaded = PartitionTree.from_bytes(data)
    assert loaded.to_bytes() == data
    np.testing.assert_array_equal(loaded.leaf_candidates, tree.leaf_candidates)
    with pytest.raises(srcloc.ModelFileError, match="checksum"):
        PartitionTree.from_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(srcloc.ModelFileError, match="magic"):
        PartitionTree.from_bytes(b"")


@pytest.mark.parametrize(
    ("corrupt", "message"),
    [
        (lambda b: b[: len(b) // 2], "checksum"),
        (lambda b: b[:10], "truncated"),
        (lambda b: b"PK\x03\x04" + b[4:], "magic"),
        (lambda b: b[:8] + (99).to_bytes(4, "little") + b[12:], "version 99"),
        (lambda b: b[:200] + bytes([b[200] ^ 0x10]) + b[201:], "checksum"),
        (lambda b: b"", "magic"),
    ],
)
def test_corrupt_files_are_rejected(tmp_path, corrupt, message):
    tree = PartitionTree.build(gaussian_blobs(2_000, 5), branching=(4, 4), leaf_centers=3)
    good = tmp_path / "good.tree"
    tree.save(good)
    bad = tmp_path / "bad.tree"
    bad.write_bytes(corrupt(good.read_bytes()))
    with pytest.raises(srcloc.ModelFileError, match=message) as info:
        PartitionTree.load(bad)
    assert "bad.tree" in str(info.value)


def test_missing_file_and_unwritable_path(tmp_path):
    with pytest.raises(FileNotFoundError):
        PartitionTree.load(tmp_path / "nope.tree")
    tree = PartitionTree.build(gaussian_blobs(500, 3), branching=(2,), leaf_centers=2)
    with pytest.raises(OSError):
        tree.save(tmp_path / "no_such_dir" / "x.tree")


# --- bad input -------------------------------------------------------------------------------


def test_bad_input_is_a_one_line_input_error():
    points = gaussian_blobs(100, 3)
    bad = points.copy()
    bad[5, 2] = np.nan
    with pytest.raises(srcloc.InputError, match=r"^points: row 5 is not finite"):
        PartitionTree.build(bad)
    bad[5, 2] = np.inf
    tree = PartitionTree.build(points, branching=(3,), leaf_centers=2)
    with pytest.raises(srcloc.InputError, match="row 5"):
        tree.leaf_of(bad, exact=True)
    with pytest.raises(srcloc.InputError, match="row 5"):
        tree.path_of(bad)
    cases = [
        (dict(points_P3=points[:, :2]), "points"),
        (dict(points_P3=points[:0]), "points: is empty"),
        (dict(points_P3=points, branching=(4, 0)), "branching"),
        (dict(points_P3=points, branching=()), "branching"),
        (dict(points_P3=points, leaf_centers=0), "leaf_centers"),
        (dict(points_P3=points, weights=np.ones(99)), "weights: has 99 values"),
        (dict(points_P3=points, weights=-np.ones(100)), "weights: row 0"),
        (dict(points_P3=points, voxel_m=0.0), "voxel_m"),
        (dict(points_P3=points, num_threads=0), "num_threads"),
    ]
    for kwargs, message in cases:
        with pytest.raises(srcloc.InputError, match=message):
            PartitionTree.build(**kwargs)
    with pytest.raises(ValueError):
        tree.level_centers(1)


# --- properties ------------------------------------------------------------------------------

grid_points = st.lists(
    st.tuples(st.integers(0, 5), st.integers(0, 5), st.integers(0, 2)), min_size=1, max_size=60
)


@settings(max_examples=40, deadline=None)
@given(
    base=grid_points,
    repeat=st.integers(1, 3),
    branching=st.lists(st.integers(1, 6), min_size=1, max_size=3),
    q=st.integers(1, 4),
    seed=st.integers(0, 2**32),
)
def test_property_small_clouds_with_duplicates(base, repeat, branching, q, seed):
    points = np.repeat(np.array(base, float) * [1.0, 0.5, 1.0], repeat, axis=0)
    tree = PartitionTree.build(points, branching=branching, leaf_centers=q, seed=seed)
    check_structure(tree, points)
    n_distinct = len(np.unique(points, axis=0))
    assert tree.n_leaves <= min(n_distinct, int(np.prod(branching)))
    assert tree.candidate_counts.sum() <= n_distinct
    again = PartitionTree.build(
        points, branching=branching, leaf_centers=q, seed=seed, num_threads=1
    )
    np.testing.assert_array_equal(again.leaf_candidates, tree.leaf_candidates)
