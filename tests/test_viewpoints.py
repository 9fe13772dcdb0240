"""Views from where no mapping camera stood: the off-path synthetic queries of
`srcloc bench viewpoints` and the temporal split of `srcloc bench temporal`."""

import math

import numpy as np
import pytest
import torch

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from srcloc.bench import temporal_split
from srcloc.data import synthetic


def _yaw_deg(T: np.ndarray) -> float:
    return math.degrees(math.atan2(T[1, 2], T[0, 2]))


def test_off_path_pose_moves_and_turns_by_the_asked_amounts(synthetic_scene):
    on = synthetic_scene.pose_at(0.3)
    np.testing.assert_array_equal(synthetic_scene.off_path_pose(0.3), on)
    off = synthetic_scene.off_path_pose(0.3, side_m=0.5, up_m=-0.25, yaw_deg=30.0)
    move = off[:3, 3] - on[:3, 3]
    right = on[:3, 0] - on[2, 0] * np.array([0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    np.testing.assert_allclose(move, 0.5 * right + [0.0, 0.0, -0.25], atol=1e-12)
    # Turning about the world vertical keeps the pitch and adds the yaw.
    np.testing.assert_allclose(off[2, 2], on[2, 2], atol=1e-12)
    assert (_yaw_deg(off) - _yaw_deg(on) - 30.0 + 180.0) % 360.0 - 180.0 == pytest.approx(0.0)
    np.testing.assert_allclose(off[:3, :3].T @ off[:3, :3], np.eye(3), atol=1e-12)


def test_off_path_frames_go_each_way_by_the_shift():
    seed, shift = 3, 0.5
    frames = synthetic.off_path_frames(8, seed, shift_m=shift, yaw_deg=15.0)
    room = synthetic.scene(seed)
    ups, sides = [], []
    for i, f in enumerate(frames):
        on = room.pose_at((i + 0.37) / 8, seed)
        move = f.cam_to_world[:3, 3] - on[:3, 3]
        assert np.linalg.norm(move) == pytest.approx(shift)
        ups.append(round(move[2] / shift))
        sides.append(round(float(np.hypot(move[0], move[1])) / shift))
        turn = (_yaw_deg(f.cam_to_world) - _yaw_deg(on) + 180.0) % 360.0 - 180.0
        assert abs(turn) == pytest.approx(15.0)
        assert f.depth.min() > 0 and f.image.std() > 10
    assert sorted(ups) == [-1, -1, 0, 0, 0, 0, 1, 1] and sum(sides) == 4


def test_temporal_split_maps_from_the_first_half_only():
    frames = list(range(50))
    mapping, queries = temporal_split(frames, stride=3)
    assert mapping == list(range(0, 25, 3)) and queries == list(range(25, 50))


def test_query_leaf_accuracy_is_the_training_evaluations_accuracy(synthetic_mapped):
    from srcloc.data.labels import label_frames
    from srcloc.evaluation import query_leaf_accuracy
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import evaluate_pool

    _, queries, model = synthetic_mapped
    queries = queries[:5]
    extractor = model.extractor()
    feats = torch.stack([extractor.extract(q.image) for q in queries])
    paths = torch.from_numpy(label_frames(queries, model.tree()))
    for bf16 in (False, True):
        theirs = evaluate_pool(model.classifier(), feats, paths, model.leaf_id_table, bf16=bf16)
        ours = query_leaf_accuracy(model, queries, LocalizeConfig(bf16=bf16))
        # bf16: a bf16 copy of the weights against autocast: the same leaves on ~99 % of cells.
        assert ours == pytest.approx(theirs, abs=1e-9 if not bf16 else 0.01)
