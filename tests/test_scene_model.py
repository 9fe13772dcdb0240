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
from srcloc.scene_model import FORMAT_VERSION, SceneModel

torch.set_num_threads(1)


def _model(seed: int = 0) -> SceneModel:
    torch.manual_seed(seed)
    cfg = ClassifierConfig(in_channels=16, branching=(4, 5), width=16, mlp_width=16)
    net = HierarchicalClassifier(cfg)
    table = np.arange(20, dtype=np.int64).reshape(4, 5)
    table[0, 4] = -1  # an absent child
    table[table > 4] -= 1
    rng = np.random.default_rng(seed)
    cands = rng.normal(size=(19, 3, 3))
    cands[2, 1:] = np.nan  # NaN padding of a small leaf
    return SceneModel(
        extractor_name="aliked-n16",
        extractor_digest="ab" * 32,
        classifier_config=cfg,
        classifier_state=net.state_dict(),
        tree_bytes=b"tree-file-bytes\x00\x01",
        leaf_id_table=table,
        leaf_candidates=cands,
        leaf_centers=rng.normal(size=(19, 3)),
        map_config={"steps": 10, "branching": [4, 5]},
        training_log={"step": [1, 2], "loss": [2.0, 1.5], "acc": [0.1, 0.2]},
        info={"n_frames": 3},
        bank=DescriptorBank(
            descriptors_MC=torch.nn.functional.normalize(torch.randn(7, 16), dim=1).bfloat16(),
            points_M3=rng.normal(size=(7, 3)).astype(np.float32),
            leaf_starts=np.array([0, 2, 2, 5] + [7] * 16),
        ),
    )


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
    assert torch.equal(loaded.bank.descriptors_MC, model.bank.descriptors_MC)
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


def test_a_format_1_file_loads_without_a_descriptor_bank(tmp_path):
    d = _model().to_dict()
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
