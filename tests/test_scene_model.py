"""SceneModel files: round trip, atomic write, and refusal of corrupt/truncated/newer files."""

import io
import os

import numpy as np
import pytest
import torch

import srcloc
from srcloc.errors import ModelFileError
from srcloc.matching import DescriptorBank
from srcloc.models.classifier import ClassifierConfig, HierarchicalClassifier
from srcloc.partition import PartitionTree
from srcloc.scene_model import FORMAT_VERSION, SceneModel

torch.set_num_threads(1)


def _model(seed: int = 0) -> SceneModel:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    # Two dense blobs and a few stragglers: some (4, 5) children stay empty.
    cloud = np.concatenate([rng.normal(size=(300, 3)), rng.normal(5, 0.1, size=(40, 3))])
    tree = PartitionTree.build(cloud, branching=(4, 5), leaf_centers=3, seed=seed)
    cfg = ClassifierConfig(in_channels=16, branching=(4, 5), width=16, mlp_width=16)
    n_leaves = len(tree.leaf_candidates)
    return SceneModel(
        extractor_name="aliked-n16",
        extractor_digest="ab" * 32,
        classifier_config=cfg,
        classifier_state=HierarchicalClassifier(cfg).state_dict(),
        tree_bytes=tree.to_bytes(),
        leaf_id_table=tree.leaf_id_table,
        leaf_candidates=tree.leaf_candidates,
        leaf_centers=tree.leaf_centers,
        map_config={"steps": 10, "branching": [4, 5]},
        training_log={"step": [1, 2], "loss": [2.0, 1.5], "acc": [0.1, 0.2]},
        info={"n_frames": 3},
        bank=DescriptorBank.from_descriptors(
            torch.randn(7, 16),
            rng.normal(size=(7, 3)).astype(np.float32),
            np.array([0, 2, 2, 5] + [7] * (n_leaves - 3)),
        ),
    )


def _format_2_dict(model: SceneModel) -> dict:
    """What srcloc wrote before format 3: float32 weights, bf16 bank descriptors, and the
    leaf candidates and centres beside the tree."""
    d = model.to_dict()
    d["format_version"] = 2
    d["classifier_state"] = {k: v.float() for k, v in d["classifier_state"].items()}
    d["leaf_candidates"] = torch.from_numpy(model.leaf_candidates)
    d["leaf_centers"] = torch.from_numpy(model.leaf_centers)
    rows = model.bank.descriptors_of(np.arange(len(model.bank)))
    d["bank"] = {k: v for k, v in d["bank"].items() if k not in ("codes", "basis")}
    d["bank"]["descriptors"] = torch.from_numpy(rows).bfloat16()
    return d


def test_round_trip_gives_identical_predictions(tmp_path):
    model = _model()
    path = tmp_path / "scene.srcloc"
    model.save(path)
    loaded = SceneModel.load(path)
    feats = torch.randn(2, 16, 6, 8)
    a = model.classifier().predict(feats, model.leaf_id_table)
    b = loaded.classifier().predict(feats, loaded.leaf_id_table)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    assert loaded.tree_bytes == model.tree_bytes
    assert loaded.extractor_name == "aliked-n16" and loaded.extractor_digest == "ab" * 32
    np.testing.assert_array_equal(loaded.leaf_id_table, model.leaf_id_table)
    np.testing.assert_array_equal(loaded.leaf_candidates, model.leaf_candidates)  # NaN-aware
    assert loaded.training_log == model.training_log
    assert loaded.map_config == model.map_config
    assert loaded.classifier_config == model.classifier_config
    assert loaded.format_version == FORMAT_VERSION
    assert loaded.srcloc_version == srcloc.__version__
    assert torch.equal(loaded.bank.codes_MK, model.bank.codes_MK)
    assert torch.equal(loaded.bank.basis_CK, model.bank.basis_CK)
    np.testing.assert_array_equal(loaded.bank.points_M3, model.bank.points_M3)
    np.testing.assert_array_equal(loaded.bank.leaf_starts, model.bank.leaf_starts)
    # Only the model file is left: the write went through a temp file that was renamed.
    assert os.listdir(tmp_path) == ["scene.srcloc"]


def _write_dict(path, d) -> None:
    buf = io.BytesIO()
    torch.save(d, buf)
    path.write_bytes(buf.getvalue())


def test_newer_version_is_refused(tmp_path):
    d = _model().to_dict()
    d["format_version"] = FORMAT_VERSION + 1
    _write_dict(tmp_path / "new.srcloc", d)
    with pytest.raises(ModelFileError, match="newer"):
        SceneModel.load(tmp_path / "new.srcloc")


def test_the_file_stores_half_precision_weights_and_8_bit_descriptors(tmp_path):
    model = _model()
    d = model.to_dict()
    assert all(v.dtype in (torch.float16, torch.int64) for v in d["classifier_state"].values())
    assert d["bank"]["codes"].dtype == torch.int8
    assert d["leaf_candidates"] is None  # read back from the tree (an update's are stored)
    # The model in memory already holds what the file holds.
    for k, v in model.classifier_state.items():
        assert torch.equal(v, d["classifier_state"][k].to(v.dtype)), k


def test_a_format_2_file_loads_and_predicts_as_before(tmp_path):
    model = _model(seed=3)
    _write_dict(tmp_path / "v2.srcloc", _format_2_dict(model))
    loaded = SceneModel.load(tmp_path / "v2.srcloc")
    assert loaded.format_version == 2
    np.testing.assert_array_equal(loaded.leaf_candidates, model.leaf_candidates)
    rows = np.arange(len(model.bank))
    cosine = (loaded.bank.descriptors_of(rows) * model.bank.descriptors_of(rows)).sum(1)
    assert cosine.min() > 0.999
    feats = torch.randn(1, 16, 6, 8)
    for x, y in zip(
        model.classifier().predict(feats, model.leaf_id_table),
        loaded.classifier().predict(feats, loaded.leaf_id_table),
        strict=True,
    ):
        assert torch.equal(x, y)


def test_a_corrupt_tree_is_refused_with_the_file_name(tmp_path):
    d = _model().to_dict()
    d["tree_bytes"] = b"not a tree"
    _write_dict(tmp_path / "tree.srcloc", d)
    with pytest.raises(ModelFileError, match="tree.srcloc: partition tree"):
        SceneModel.load(tmp_path / "tree.srcloc")


def test_a_format_1_file_loads_without_a_descriptor_bank(tmp_path):
    d = _format_2_dict(_model())
    del d["bank"]
    d["format_version"] = 1
    _write_dict(tmp_path / "v1.srcloc", d)
    assert SceneModel.load(tmp_path / "v1.srcloc").bank is None


def test_an_inconsistent_descriptor_bank_is_refused(tmp_path):
    d = _model().to_dict()
    d["bank"]["leaf_starts"] = d["bank"]["leaf_starts"][:-1]
    _write_dict(tmp_path / "bad.srcloc", d)
    with pytest.raises(ModelFileError, match="bank leaf_starts"):
        SceneModel.load(tmp_path / "bad.srcloc")


def test_truncated_corrupt_and_foreign_files_are_refused(tmp_path):
    model = _model()
    good = tmp_path / "good.srcloc"
    model.save(good)
    data = good.read_bytes()
    for cut in (len(data) // 2, len(data) - 10, 100):
        (tmp_path / "cut.srcloc").write_bytes(data[:cut])
        with pytest.raises(ModelFileError, match="cut.srcloc"):
            SceneModel.load(tmp_path / "cut.srcloc")
    # Flipped bytes inside the stored tensors are caught by the archive's CRC checks.
    bad = bytearray(data)
    mid = len(bad) // 2
    bad[mid : mid + 64] = bytes(64)
    (tmp_path / "flip.srcloc").write_bytes(bytes(bad))
    with pytest.raises(ModelFileError):
        SceneModel.load(tmp_path / "flip.srcloc")
    (tmp_path / "text.srcloc").write_text("hello")
    with pytest.raises(ModelFileError, match="not a srcloc model"):
        SceneModel.load(tmp_path / "text.srcloc")
    _write_dict(tmp_path / "state.pth", model.classifier_state)  # a bare state dict
    with pytest.raises(ModelFileError, match="magic"):
        SceneModel.load(tmp_path / "state.pth")
    with pytest.raises(ModelFileError, match="no such"):
        SceneModel.load(tmp_path / "missing.srcloc")


def test_inconsistent_contents_are_refused(tmp_path):
    d = _model().to_dict()
    d["classifier_config"]["width"] = 32  # weights no longer fit the config
    _write_dict(tmp_path / "w.srcloc", d)
    with pytest.raises(ModelFileError, match="do not fit"):
        SceneModel.load(tmp_path / "w.srcloc")
    d = _model().to_dict()
    del d["tree_bytes"]
    _write_dict(tmp_path / "t.srcloc", d)
    with pytest.raises(ModelFileError, match="incomplete"):
        SceneModel.load(tmp_path / "t.srcloc")


def test_code_in_a_file_is_not_run(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    d = _model().to_dict()
    d["info"] = {"x": Evil()}
    _write_dict(tmp_path / "evil.srcloc", d)
    with pytest.raises(ModelFileError):
        SceneModel.load(tmp_path / "evil.srcloc")
    assert not (tmp_path / "pwned").exists()


def test_an_old_file_saved_again_is_written_in_the_current_format(tmp_path):
    model = _model(seed=4)
    _write_dict(tmp_path / "v2.srcloc", _format_2_dict(model))
    SceneModel.load(tmp_path / "v2.srcloc").save(tmp_path / "v3.srcloc")
    again = SceneModel.load(tmp_path / "v3.srcloc")
    assert again.format_version == FORMAT_VERSION
    assert again.srcloc_version == srcloc.__version__
    assert (tmp_path / "v3.srcloc").stat().st_size < (tmp_path / "v2.srcloc").stat().st_size
