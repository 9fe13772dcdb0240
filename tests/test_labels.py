"""1/8-grid labels: every labelled pixel's world point lies in its leaf; -1 exactly at no depth."""

from __future__ import annotations

import numpy as np
import pytest

from _standin_tree import StandinTree
from srcloc.data import Frame
from srcloc.data.fusion import fuse
from srcloc.data.labels import label_cache, label_frames, leaf_labels
from srcloc.errors import InputError
from srcloc.partition import PartitionTree


@pytest.fixture(scope="module")
def holed_frames(synthetic_frames):
    """Four synthetic frames with random holes and a missing band in their depth."""
    rng = np.random.default_rng(3)
    out = []
    for f in synthetic_frames[:4]:
        depth = f.depth.copy()
        depth[rng.random(depth.shape) < 0.3] = 0.0
        depth[:40] = 0.0
        out.append(Frame(f.image, depth, f.K, f.cam_to_world, f.name + "-holed"))
    return out


@pytest.fixture(scope="module", params=["standin", "partition"])
def tree(request, synthetic_frames):
    points, _ = fuse(synthetic_frames[:4], voxel_m=0.05)
    if request.param == "standin":
        return StandinTree.build(points, branching=(8, 8), seed=0)
    return PartitionTree.build(points, branching=(8, 8), leaf_centers=4, seed=0)


def _grid_world(frame):
    """World points of pixels (4 + 8 j, 4 + 8 i), computed without srcloc's helpers."""
    H8, W8 = frame.size[0] // 8, frame.size[1] // 8
    v, u = np.mgrid[0:H8, 0:W8] * 8 + 4
    z = frame.depth[v, u].astype(np.float64)
    K = frame.K
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    T = frame.cam_to_world
    return cam @ T[:3, :3].T + T[:3, 3], z > 0


def test_labels_put_every_point_in_its_leaf(holed_frames, tree):
    labels = label_frames(holed_frames, tree, use_cache=False)
    F, L, H8, W8 = labels.shape
    assert (F, L, H8, W8) == (4, tree.n_levels, 60, 80) and labels.dtype == np.int64
    for f, lab in zip(holed_frames, labels, strict=True):
        world, valid = _grid_world(f)
        assert np.array_equal(np.all(lab >= 0, axis=0), valid)  # -1 exactly where no depth
        assert np.all(lab[:, ~valid] == -1)
        for level, m in enumerate(tree.branching):
            assert np.all(lab[level][valid] < m)
        leaf = leaf_labels(lab, tree)
        np.testing.assert_array_equal(leaf[valid], tree.leaf_of(world[valid], exact=False))
        np.testing.assert_array_equal(leaf[~valid], -1)
        if isinstance(tree, StandinTree):  # the leaf is the greedy nearest centre per level
            pts = world[valid]
            l1 = np.argmin(((pts[:, None] - tree.centers_1[None]) ** 2).sum(-1), axis=1)
            np.testing.assert_array_equal(lab[0][valid], l1)
            for i in np.unique(l1):
                c2 = tree.centers_2[i]
                sel = l1 == i
                l2 = np.argmin(((pts[sel][:, None] - c2[None]) ** 2).sum(-1), axis=1)
                np.testing.assert_array_equal(lab[1][valid][sel], l2)


def test_labels_are_cached_per_frame(holed_frames):
    tree = StandinTree.build(np.random.default_rng(0).uniform(0, 6, (2000, 3)), (4, 4))
    calls = []
    real_path_of = tree.path_of
    tree.path_of = lambda p: calls.append(len(p)) or real_path_of(p)
    label_cache.clear()
    first = label_frames(holed_frames[:2], tree)
    first[0, 0, 0, 0] = 12345  # callers own their copy
    again = label_frames(holed_frames[:2], tree)
    assert len(calls) == 2 and again[0, 0, 0, 0] != 12345
    np.testing.assert_array_equal(again[1], label_frames(holed_frames[1:2], tree)[0])
    moved = holed_frames[0]
    T = moved.cam_to_world.copy()
    T[0, 3] += 0.1  # same name, other pose: not served from the cache
    label_frames([Frame(moved.image, moved.depth, moved.K, T, moved.name)], tree)
    assert len(calls) == 3


def test_label_errors(holed_frames, synthetic_frames):
    tree = StandinTree.build(np.random.default_rng(0).uniform(0, 6, (500, 3)), (4, 4))
    f = holed_frames[0]
    small = Frame(f.image[:240], f.depth[:240], f.K, f.cam_to_world, "small")
    with pytest.raises(InputError, match="different sizes"):
        label_frames([f, small], tree)
    with pytest.raises(InputError, match="no depth"):
        label_frames([Frame(f.image, None, f.K, f.cam_to_world, "rgb")], tree)
    with pytest.raises(InputError, match="empty"):
        label_frames([], tree)
