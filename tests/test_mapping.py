"""map_scene end to end on the synthetic room: accuracy on unseen views, file round trip,
determinism, Reptile initialisation, and input errors."""

import numpy as np
import pytest
import torch

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from conftest import tiny_map_config
from srcloc.data import Frame, synthetic
from srcloc.data.labels import label_frames
from srcloc.data.synthetic import DEFAULT_K, make_frames
from srcloc.errors import InputError, ModelFileError
from srcloc.mapping import MapConfig, evaluate_pool, map_scene, reptile, save_init
from srcloc.models.classifier import HierarchicalClassifier, native_bf16
from srcloc.scene_model import SceneModel, stored_precision

SIZE = (240, 320)
K_HALF = np.diag([0.5, 0.5, 1.0]) @ DEFAULT_K  # the default camera at half resolution
# Small enough to train in minutes on 2 shared cores; the bound below is on views the model
# never saw.
CFG = tiny_map_config(
    64,
    400,
    8,
    20,
    lr=1e-3,
    eval_every=50,
    patience=10,
    aug_views=0,
    # Novel views are for the defaults' budget: at 400 steps they cut this test's between-view
    # accuracy from >= 0.8 to 0.72 (docs/measurements.md, "New viewpoints").
    novel_views=0,
    num_threads=2,
    progress=False,
)


@pytest.fixture(scope="module")
def mapped():
    frames = make_frames(40, seed=0, size=SIZE, K=K_HALF)
    model = map_scene(frames, MapConfig(**CFG))
    # Views halfway between the mapping views: never trained on, never used for early stop.
    room = synthetic.scene(0)
    queries = [
        room.render(room.pose_at((i + 0.5) / 40, 0), K_HALF, SIZE, name=f"query-{i}")
        for i in range(3, 40, 7)
    ]
    return frames, model, queries


def _query_accuracy(model: SceneModel, queries) -> tuple[float, torch.Tensor]:
    ex = model.extractor()
    feats = torch.stack([ex.extract(f.image) for f in queries])
    paths = torch.from_numpy(label_frames(queries, model.tree()))
    acc = evaluate_pool(model.classifier(), feats, paths, model.leaf_id_table, bf16=native_bf16())
    return acc, feats


def test_map_scene_classifies_unseen_views(mapped):
    _, model, queries = mapped
    acc, _ = _query_accuracy(model, queries)
    assert acc >= 0.8, f"held-out leaf accuracy {acc:.3f}"
    log = model.training_log
    assert len(log["loss"]) == len(log["acc"]) == model.info["steps_run"] > 0
    assert np.mean(log["loss"][-20:]) < np.mean(log["loss"][:20])
    assert model.extractor_name == "aliked-n16" and len(model.extractor_digest) == 64
    tree = model.tree()
    assert model.leaf_candidates.shape == (tree.n_leaves, 10, 3)
    np.testing.assert_array_equal(model.leaf_id_table, tree.leaf_id_table)


def test_model_file_round_trip_predicts_identically(mapped, tmp_path):
    _, model, queries = mapped
    _, feats = _query_accuracy(model, queries[:2])
    model.save(tmp_path / "room.srcloc")
    loaded = SceneModel.load(tmp_path / "room.srcloc")
    a = model.classifier().predict(feats, model.leaf_id_table)
    b = loaded.classifier().predict(feats, loaded.leaf_id_table)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    pts = np.random.default_rng(0).uniform(0, 3, size=(100, 3))
    np.testing.assert_array_equal(loaded.tree().leaf_of(pts), model.tree().leaf_of(pts))
    # The file records the precision this CPU trained in (bf16=None resolved).
    assert loaded.map_config == MapConfig(**CFG, bf16=native_bf16()).to_dict()
    assert MapConfig.from_dict(loaded.map_config) == MapConfig(**CFG, bf16=native_bf16())


def test_map_scene_is_deterministic_for_a_seed():
    frames = make_frames(6, seed=2, size=SIZE, K=K_HALF)
    cfg = MapConfig(**{**CFG, "steps": 15, "eval_every": 5})
    a, b = map_scene(frames, cfg), map_scene(frames, cfg)
    assert a.training_log["loss"] == b.training_log["loss"]
    for k, v in a.classifier_state.items():
        assert torch.equal(v, b.classifier_state[k]), k
    assert a.tree_bytes == b.tree_bytes


def test_reptile_init_file_feeds_map_scene(tmp_path):
    scenes = [make_frames(4, seed=s, size=SIZE, K=K_HALF) for s in (3, 4)]
    cfg = MapConfig(**{**CFG, "steps": 10, "eval_every": 5, "holdout_frames": 1})
    state = reptile(scenes, cfg, outer_steps=3, out_path=tmp_path / "init.pt")
    fresh = HierarchicalClassifier(cfg.classifier_config(128, cfg.branching)).state_dict()
    assert state.keys() == fresh.keys()
    assert any(not torch.equal(state[k], fresh[k]) for k in state)
    # steps=0: the mapped classifier is exactly the initialisation, at the model file's
    # float16 precision.
    model = map_scene(
        scenes[0], MapConfig(**{**CFG, "steps": 0, "init_path": str(tmp_path / "init.pt")})
    )
    for k, v in stored_precision(state).items():
        assert torch.equal(model.classifier_state[k], v), k
    save_init(state, tmp_path / "wrong.pt")
    with pytest.raises(ModelFileError, match="does not fit"):
        map_scene(
            scenes[0], MapConfig(**{**CFG, "width": 32, "init_path": str(tmp_path / "wrong.pt")})
        )
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ModelFileError, match="junk.pt"):
        map_scene(scenes[0], MapConfig(**{**CFG, "init_path": str(tmp_path / "junk.pt")}))


def test_bad_frames_are_input_errors():
    frames = make_frames(3, seed=0, size=SIZE, K=K_HALF)
    no_depth = [Frame(f.image, None, f.K, f.cam_to_world, f.name) for f in frames]
    with pytest.raises(InputError, match="depth"):
        map_scene(no_depth, MapConfig(**CFG))
    with pytest.raises(InputError, match="frames"):
        map_scene([], MapConfig(**CFG))
    with pytest.raises(InputError, match="holdout"):
        map_scene(frames[:1], MapConfig(**CFG))
    with pytest.raises(InputError, match="branching"):
        map_scene(frames, MapConfig(**{**CFG, "branching": (1000, 1000)}))
