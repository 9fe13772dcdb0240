"""srcloc.matching against a brute-force loop and a real leaf partition."""

import numpy as np
import pytest
import torch

from srcloc import _core
from srcloc.errors import InputError, ModelFileError
from srcloc.matching import (
    BANK_DIMENSIONS,
    CODE_MAX,
    DescriptorBank,
    fine_rows_at_grid,
    quantize_rows,
)
from srcloc.partition import PartitionTree


class _Grid:
    """A stand-in tree: leaf = which of 4 x-slabs a point lies in."""

    def leaf_of(self, points):
        return np.clip(np.floor(np.asarray(points)[:, 0]), 0, 3).astype(np.int64)


def _views(rng, n_views=3, c=16, h=6, w=8):
    feats = [
        torch.randn(c, h, w, generator=torch.Generator().manual_seed(i)) for i in range(n_views)
    ]
    points = [rng.uniform(0, 4, size=(h, w, 3)) for _ in range(n_views)]
    points[0][0, :3] = np.nan  # cells without depth are left out
    return feats, points


def test_bank_groups_cells_by_leaf_and_drops_cells_without_depth():
    rng = np.random.default_rng(0)
    feats, points = _views(rng)
    bank = DescriptorBank.build(feats, points, _Grid(), n_leaves=5)
    assert len(bank) == 3 * 48 - 3
    assert bank.leaf_starts.tolist()[0] == 0 and bank.leaf_starts[-1] == len(bank)
    assert bank.leaf_starts[4] == bank.leaf_starts[5]  # leaf 4 is empty
    leaves = _Grid().leaf_of(bank.points_M3)
    for leaf in range(5):
        a, b = bank.leaf_starts[leaf], bank.leaf_starts[leaf + 1]
        assert np.all(leaves[a:b] == leaf)
    norms = np.linalg.norm(bank.descriptors_of(np.arange(len(bank))), axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-6)
    bank.check(5, 16)  # consistent: no error
    with pytest.raises(ModelFileError, match="bank points .* 17 channels"):
        bank.check(5, 17)
    with pytest.raises(ModelFileError, match="does not cover"):
        bank.check(6, 16)


def test_fine_descriptors_are_the_unit_map_at_each_grid_pixel_and_follow_their_cells():
    # Stride 2: grid cell (i, j) sees image pixel (4 + 8 j, 4 + 8 i), i.e. fine-map position
    # 1.75 + 4 j: a quarter of map pixel 1 + 4 j and three quarters of 2 + 4 j per axis.
    g = torch.Generator().manual_seed(3)
    unit = torch.nn.functional.normalize(torch.randn(12, 16, 5, generator=g), dim=2)
    rows = fine_rows_at_grid(unit, 2)
    assert rows.shape == (3, 4, 5)
    unit = unit.numpy()
    i, j = 2, 3
    r0, r1, c0, c1 = 1 + 4 * i, 2 + 4 * i, 1 + 4 * j, 2 + 4 * j
    want = 0.25 * (0.25 * unit[r0, c0] + 0.75 * unit[r0, c1]) + 0.75 * (
        0.25 * unit[r1, c0] + 0.75 * unit[r1, c1]
    )
    np.testing.assert_allclose(rows[i, j], want, atol=1e-6)
    # In the bank each row keeps its own cell's fine descriptor, as int8 of its direction.
    rng = np.random.default_rng(0)
    feats, points = _views(rng, c=16, h=3, w=4)
    fines = [rng.normal(size=(3, 4, 5)).astype(np.float32) for _ in feats]
    bank = DescriptorBank.build(feats, points, _Grid(), 5, fines, fine_stride_px=2)
    bank.check(5, 16)
    cells = np.concatenate([p.reshape(-1, 3) for p in points])
    flat = np.concatenate([f.reshape(-1, 5) for f in fines])
    ok = np.isfinite(cells).all(1)
    for row in (0, 7, len(bank) - 1):
        (src,) = np.flatnonzero(ok & (np.abs(cells - bank.points_M3[row]).max(1) < 1e-6))
        code = bank.fine_codes_MC[row].float().numpy()
        cosine = code @ flat[src] / np.linalg.norm(code) / np.linalg.norm(flat[src])
        assert cosine > 0.9999
    restored = DescriptorBank.from_dict(bank.to_dict())
    assert torch.equal(restored.fine_codes_MC, bank.fine_codes_MC)
    assert restored.fine_stride_px == 2
    restored.fine_codes_MC = restored.fine_codes_MC[:-1]
    with pytest.raises(ModelFileError, match="fine codes"):
        restored.check(5, 16)


def test_match_equals_a_brute_force_loop():
    rng = np.random.default_rng(1)
    feats, points = _views(rng)
    bank = DescriptorBank.build(feats, points, _Grid(), n_leaves=5)
    query = torch.randn(16, 200, generator=torch.Generator().manual_seed(9))
    leaf = rng.integers(0, 5, size=200)
    got = bank.match(query, leaf)
    descs = torch.from_numpy(bank.descriptors_of(np.arange(len(bank))))
    q = torch.nn.functional.normalize(query.T, dim=1)
    for j in range(200):
        a, b = bank.leaf_starts[leaf[j]], bank.leaf_starts[leaf[j] + 1]
        if a == b:
            assert np.isnan(got[j]).all()
            continue
        best = a + int(torch.argmax(descs[a:b] @ q[j]))
        np.testing.assert_allclose(got[j], bank.points_M3[best], rtol=0, atol=0)


def test_a_query_equal_to_a_bank_cell_finds_that_cell_in_a_real_tree():
    rng = np.random.default_rng(2)
    cloud = rng.uniform(0, 1, size=(4000, 3))
    tree = PartitionTree.build(cloud, branching=(4, 4), leaf_centers=2, seed=0)
    feats, points = [torch.randn(32, 10, 10)], [rng.uniform(0, 1, size=(10, 10, 3))]
    bank = DescriptorBank.build(feats, points, tree, len(tree.leaf_candidates))
    cells = np.arange(0, 100, 7)
    query = feats[0].reshape(32, -1)[:, cells] * 3.0  # scale does not matter
    leaf = tree.leaf_of(points[0].reshape(-1, 3)[cells])
    np.testing.assert_allclose(bank.match(query, leaf), points[0].reshape(-1, 3)[cells], atol=1e-6)


def test_mismatched_grids_are_an_input_error():
    with pytest.raises(ValueError, match="grids differ"):
        DescriptorBank.build([torch.zeros(4, 3, 3)], [np.zeros((3, 4, 3))], _Grid(), 4)


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        ((np.zeros((3, 5)), [0, 0, 0], np.zeros((4, 4)), [0, 4]), "query_NC"),
        ((np.zeros((3, 4)), [0, 0, 5], np.zeros((4, 4)), [0, 4]), "leaf: 5"),
        ((np.zeros((3, 4)), [0, 0, 0], np.zeros((4, 4)), [0, 3]), "leaf_starts"),
        ((np.zeros((3, 4)), [0, 0, 0], np.zeros((4, 4)), [0, -1, 4]), "leaf_starts"),
        ((np.zeros((3, 4)), [0, 0, 0], np.zeros(4), [0, 4]), "bank_MC"),
    ],
)
def test_the_core_search_names_a_bad_argument(args, fragment):
    from srcloc import _core

    with pytest.raises(ValueError, match=fragment):
        _core.match_in_leaves(*args)


def test_codes_keep_each_rows_direction():
    rows = torch.randn(500, 64) * 3.0  # any scale
    codes = quantize_rows(rows)
    assert codes.dtype == torch.int8 and int(codes.abs().max()) == CODE_MAX
    cosine = torch.nn.functional.cosine_similarity(codes.float(), rows, dim=1)
    assert float(cosine.min()) > 0.999
    assert torch.equal(quantize_rows(torch.zeros(2, 8)), torch.zeros(2, 8, dtype=torch.int8))


def test_a_bank_of_real_descriptors_decodes_to_their_directions():
    from conftest import sun3d_folder
    from srcloc.data import read_frames
    from srcloc.models.extractors import get_extractor

    frames = read_frames(sun3d_folder())
    feats = get_extractor("aliked-n16").extract(np.stack([f.image for f in frames[:30:10]]))
    rows_MC = torch.nn.functional.normalize(feats.permute(0, 2, 3, 1).reshape(-1, 128), dim=1)
    points = np.zeros((len(rows_MC), 3), np.float32)
    bank = DescriptorBank.from_descriptors(rows_MC, points, np.array([0, len(rows_MC)]))
    assert tuple(bank.codes_MK.shape) == (len(rows_MC), BANK_DIMENSIONS)
    assert bank.codes_MK.element_size() * bank.codes_MK.numel() == len(rows_MC) * 64
    decoded = bank.descriptors_of(np.arange(len(bank)))
    cosine = (decoded * rows_MC.numpy()).sum(1)
    # ALIKED's 128 channels lie close to a 64-dimensional subspace of each scene.
    assert np.median(cosine) > 0.995 and np.percentile(cosine, 5) > 0.99
    # Each decoded row is still nearest to its own descriptor among its neighbours'.
    near = rows_MC[:2000].numpy() @ decoded[:2000].T
    assert np.mean(near.argmax(0) == np.arange(2000)) > 0.99


def _voxel_descriptors(points_N3: np.ndarray, channels: int = 32, voxel_m: float = 0.05):
    """(N, channels) unit descriptors, one random direction per 5 cm voxel of the world:
    two cells look alike exactly when they see the same voxel."""
    keys = np.floor(points_N3 / voxel_m).astype(np.int64)
    seeds = np.abs((keys * np.array([73856093, 19349663, 83492791])).sum(axis=1)) % 2**31
    rows = np.stack([np.random.default_rng(int(s)).standard_normal(channels) for s in seeds])
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def test_projected_cells_find_the_surface_point_a_cell_sees_under_its_pose(synthetic_scene):
    # A bank of one rendered view; a query 10 cm along the walk, whose cells carry the
    # descriptor of the voxel they truly see. Under the query's true pose, each cell's match
    # must be a bank point of its own voxel; under a pose 30 cm off it must not.
    from srcloc.data.labels import grid_world_points

    room = synthetic_scene
    mapping = room.render(room.pose_at(0.10), name="map")
    query = room.render(room.pose_at(0.11), name="query")
    bank_points = grid_world_points(mapping).reshape(-1, 3)
    bank_points = bank_points[np.isfinite(bank_points).all(axis=1)]
    bank = DescriptorBank.from_descriptors(
        torch.from_numpy(_voxel_descriptors(bank_points)).float(),
        bank_points.astype(np.float32),
        np.array([0, len(bank_points)]),
    )
    truth_HW3 = grid_world_points(query)
    seen = np.isfinite(truth_HW3).all(axis=2).ravel()
    truth = truth_HW3.reshape(-1, 3)
    query_NC = np.random.default_rng(0).standard_normal((len(truth), 32))
    query_NC[seen] = _voxel_descriptors(truth[seen])
    h, w = truth_HW3.shape[:2]
    features = torch.from_numpy(query_NC.T.reshape(32, h, w).copy()).float()

    def voxel_hits(cam_to_world: np.ndarray) -> float:
        best = bank.projected_cells(features, query.K, np.linalg.inv(cam_to_world), 1)
        cells = np.flatnonzero(seen & (best >= 0))
        same = np.all(
            np.floor(bank.points_M3[best[cells]] / 0.05) == np.floor(truth[cells] / 0.05), axis=1
        )
        return same.sum() / seen.sum()

    assert voxel_hits(query.cam_to_world) > 0.8
    off = query.cam_to_world.copy()
    off[:3, 3] += off[:3, 0] * 0.3  # 30 cm to the camera's right
    assert voxel_hits(off) < 0.2


def test_projected_cells_names_a_bad_argument():
    bank = DescriptorBank.from_descriptors(
        torch.ones(2, 4), np.zeros((2, 3), np.float32) + [0, 0, 1], np.array([0, 2])
    )
    K = np.array([[100.0, 0, 16], [0, 100.0, 16], [0, 0, 1]])
    # query_HWC, bank_MC, points_M3 that agree, then one of them wrong at a time.
    good = [np.ones((4, 4, 4), np.float32), np.ones((2, 4), np.float32), np.zeros((2, 3))]
    for position, bad, message in (
        (2, np.zeros((3, 3)), "^points_M3: must have 2 rows"),
        (0, np.ones((4, 4, 3), np.float32), "^query_HWC: must have 4 channels"),
    ):
        arrays = [bad if i == position else a for i, a in enumerate(good)]
        with pytest.raises(InputError, match=message):
            _core.match_projected(*arrays, K, np.eye(4), 8.0, 1)
    with pytest.raises(InputError, match="^cam_from_world"):
        bank.projected_cells(torch.ones(4, 4, 4), K, np.eye(3), 1)
