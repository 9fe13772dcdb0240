"""A map that grows (issue #33): `srcloc.mapping.update_scene` and `srcloc update`.

A small room model is mapped from the first half of its loop and updated with 5 frames of
the second half (a new part: its points lie outside the old tree, so the tree is built
again). Queries near the new frames must localize after the update and not before; queries
near the old frames must not get worse. Frames of another room are refused unless forced.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from _update_room import (
    K_HALF,
    MAP_CONFIG,
    SIZE,
    UPDATE_CONFIG,
    between,
    errors_cm_deg,
    loop_frames,
    recall,
)
from conftest import run_cli, write_frames_folder
from srcloc.data import synthetic
from srcloc.data.frame import Frame
from srcloc.data.synthetic import DEFAULT_K
from srcloc.errors import InputError
from srcloc.export import export_model, read_export
from srcloc.mapping import map_scene, update_scene
from srcloc.scene_model import FORMAT_VERSION, SceneModel


@pytest.fixture(scope="module")
def grown():
    """(old model, updated model, new frames, queries near the new part, near the old)."""
    frames = loop_frames()
    old = map_scene(frames[:12], MAP_CONFIG)
    new = frames[13:22:2]
    return (
        old,
        update_scene(old, new, UPDATE_CONFIG),
        new,
        between(range(13, 21)),
        between([1, 4, 7, 10]),
    )


def test_queries_near_the_new_frames_localize_after_the_update_only(grown):
    old, updated, _, near_new, near_old = grown
    before, after = errors_cm_deg(old, near_new), errors_cm_deg(updated, near_new)
    assert recall(after) >= 0.75, after
    assert recall(after) >= recall(before) + 0.5, (before, after)
    assert np.median(after[:, 0]) < 2.0
    # Near the old frames nothing is lost: every query still within 5 cm / 5°, and the
    # median no more than 10 % (or 0.5 cm) worse.
    old_before, old_after = errors_cm_deg(old, near_old), errors_cm_deg(updated, near_old)
    assert recall(old_after) >= recall(old_before)
    assert np.median(old_after[:, 0]) <= 1.1 * np.median(old_before[:, 0]) + 0.5


def test_the_update_records_what_it_did(grown):
    old, updated, new, _, _ = grown
    record = updated.info["updates"][-1]
    # The second half of the loop sees walls the first half does not: most of its points
    # lie beyond the old leaves' reach, so the tree was built again.
    assert record["outside_share"] > UPDATE_CONFIG.max_outside and record["repartitioned"]
    assert updated.tree_bytes != old.tree_bytes
    assert max(record["seen_shares"]) >= UPDATE_CONFIG.min_seen
    assert updated.info["frame_names"] == old.info["frame_names"] + [f.name for f in new]
    assert updated.info["n_frames"] == 17
    assert record["rehearsed_views"] == old.bank.n_views == 12
    assert updated.bank.n_views == 17 and len(updated.bank) > len(old.bank)
    # The old rows kept their codes (the basis is the model's) and all rows are in their leaf.
    np.testing.assert_array_equal(updated.bank.basis_CK, old.bank.basis_CK)
    leaf = updated.tree().leaf_of(updated.bank.points_M3.astype(np.float64))
    np.testing.assert_array_equal(
        leaf, np.repeat(np.arange(updated.n_leaves), np.diff(updated.bank.leaf_starts))
    )
    assert old.info.get("updates") is None  # the old model is unchanged


def test_an_updated_model_file_loads_and_localizes_alike(grown, tmp_path):
    _, updated, _, near_new, _ = grown
    updated.save(tmp_path / "grown.srcloc")
    loaded = SceneModel.load(tmp_path / "grown.srcloc")
    assert loaded.format_version == FORMAT_VERSION == 4
    np.testing.assert_array_equal(loaded.bank.cells_M, updated.bank.cells_M)
    np.testing.assert_array_equal(loaded.leaf_candidates, updated.leaf_candidates)
    for query in near_new[:2]:
        a, b = updated.localize(query.image, query.K), loaded.localize(query.image, query.K)
        # The estimate, accepted or rejected alike (a rejected one is kept beside the verdict).
        assert a.estimated_cam_to_world is not None and a.found == b.found, query.name
        np.testing.assert_allclose(a.estimated_cam_to_world, b.estimated_cam_to_world, atol=1e-9)
        assert abs(a.confidence - b.confidence) < 1e-9, query.name
    # A format-3 file (no cell positions) still loads, and cannot be updated.
    d = loaded.to_dict()
    d["format_version"] = 3
    for key in ("cells", "grid_hw"):
        del d["bank"][key]
    v3 = SceneModel.from_dict(d)
    assert v3.bank.cells_M is None
    with pytest.raises(InputError, match="map the scene again"):
        update_scene(v3, near_new[:1], UPDATE_CONFIG)


def test_frames_inside_the_tree_keep_it_and_grow_its_bank(grown, tmp_path):
    old, _, _, _, _ = grown
    inside = between([2, 8])  # between old mapping views
    updated = update_scene(old, inside, dataclasses.replace(UPDATE_CONFIG, steps=5))
    record = updated.info["updates"][-1]
    assert record["outside_share"] <= UPDATE_CONFIG.max_outside and not record["repartitioned"]
    assert updated.tree_bytes == old.tree_bytes
    assert updated.bank.n_views == 14
    # The old rows are the old bank's, in their places within each leaf.
    rows = updated.bank.cells_M < 12 * np.prod(old.bank.grid_hw)
    np.testing.assert_array_equal(updated.bank.codes_MK[torch.from_numpy(rows)], old.bank.codes_MK)
    counts = np.sum(np.isfinite(updated.leaf_candidates[..., 0]), axis=1)
    old_counts = np.sum(np.isfinite(old.leaf_candidates[..., 0]), axis=1)
    assert np.all(counts >= old_counts) and record["grown_leaves"] == np.sum(counts > old_counts)
    # Grown or not, the candidates localize (the query core takes any width up to 64).
    assert recall(errors_cm_deg(updated, between([5]))) == 1.0
    # The native export carries them (tests/test_native.py reads exports in Rust).
    export_model(updated, tmp_path / "grown.srcnative")
    arrays = read_export(tmp_path / "grown.srcnative").arrays
    np.testing.assert_array_equal(arrays["leaf_candidates"], updated.leaf_candidates)
    np.testing.assert_array_equal(arrays["bank_codes"], updated.bank.codes_MK.numpy())


def test_an_update_is_deterministic_for_a_seed(grown):
    old, _, new, _, _ = grown
    cfg = dataclasses.replace(UPDATE_CONFIG, steps=5)
    a, b = update_scene(old, new[:2], cfg), update_scene(old, new[:2], cfg)
    for k, v in a.classifier_state.items():
        assert torch.equal(v, b.classifier_state[k]), k
    assert a.tree_bytes == b.tree_bytes
    np.testing.assert_array_equal(a.bank.codes_MK, b.bank.codes_MK)


def test_frames_of_another_scene_are_refused_unless_forced(grown):
    old, _, _, _, _ = grown
    other = synthetic.make_frames(5, seed=1, size=SIZE, K=K_HALF)
    with pytest.raises(InputError, match="another scene") as err:
        update_scene(old, other, UPDATE_CONFIG)
    assert "\n" not in str(err.value) and "force" in str(err.value)
    forced = update_scene(old, other, dataclasses.replace(UPDATE_CONFIG, steps=0), force=True)
    assert forced.info["updates"][-1]["forced"]
    assert forced.info["n_frames"] == 17


def test_bad_frames_are_one_line_errors(grown):
    old, _, new, _, _ = grown
    no_depth = Frame(new[0].image, None, new[0].K, new[0].cam_to_world, name="nodepth")
    with pytest.raises(InputError, match=r"frames\[0\] \('nodepth'\): updating needs depth"):
        update_scene(old, [no_depth], UPDATE_CONFIG)
    small = synthetic.make_frames(
        1, seed=0, size=(120, 160), K=np.diag([0.25, 0.25, 1.0]) @ DEFAULT_K
    )
    with pytest.raises(InputError, match="120x160 images, the model was mapped at 240x320"):
        update_scene(old, small, UPDATE_CONFIG)
    with pytest.raises(InputError, match="no frames"):
        update_scene(old, [], UPDATE_CONFIG)
    with pytest.raises(InputError, match="UpdateConfig.new_share"):
        update_scene(old, new, dataclasses.replace(UPDATE_CONFIG, new_share=0))


def test_the_update_command_writes_a_model_that_loads(grown, tmp_path):
    old, _, new, _, _ = grown
    old.save(tmp_path / "old.srcloc")
    write_frames_folder(tmp_path / "new", new[:2])
    result = run_cli(
        "--json", "update", str(tmp_path / "old.srcloc"), f"frames:{tmp_path / 'new'}",
        "-o", str(tmp_path / "new.srcloc"), "--steps", "2", "--threads", "2",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["frames_added"] == 2
    assert SceneModel.load(tmp_path / "new.srcloc").info["n_frames"] == 14
    other = synthetic.make_frames(2, seed=2, size=SIZE, K=K_HALF)
    write_frames_folder(tmp_path / "other", other)
    result = run_cli(
        "--json", "update", str(tmp_path / "old.srcloc"), f"frames:{tmp_path / 'other'}",
        "-o", str(tmp_path / "bad.srcloc"), "--steps", "2",
    )  # fmt: skip
    assert result.returncode == 1
    assert result.stderr.startswith("srcloc update: error: frames: none looks like")
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad.srcloc").exists()
