"""Option validation and the shared helpers: each bad field raises one InputError naming it;
torch's thread count is restored; frames are checked in one place; PoseLib is optional."""

import sys

import numpy as np
import pytest
import torch

from srcloc import _core
from srcloc.baselines.pnp_peers import import_poselib, poselib_camera
from srcloc.data import Frame
from srcloc.data.frame import check_frames
from srcloc.errors import InputError, SrclocError
from srcloc.localize import LocalizeConfig
from srcloc.mapping import MapConfig
from srcloc.threads import torch_threads

LOCALIZE_BAD = [
    ("hypotheses", 0),
    ("hypotheses", 2.5),
    ("threshold_px", 0.0),
    ("threshold_px", float("nan")),
    ("threshold_px", "10"),
    ("refine_iters", -1),
    ("max_pixels", 3),
    ("max_pixels", 100.0),
    ("match_refine", 1),
    ("match_threshold_px", -4.0),
    ("match_subcell", None),
    ("match_cauchy_px", -1.0),
    ("match_cauchy_px", float("inf")),
    ("match_projected", 1),
    ("match_projected", "rescue"),
    ("bf16", 1),
    ("seed", -1),
    ("seed", True),
    ("num_threads", 0),
]


@pytest.mark.parametrize(("name", "value"), LOCALIZE_BAD)
def test_localize_config_names_each_bad_field(name, value):
    with pytest.raises(InputError, match=rf"^LocalizeConfig\.{name}: .*got") as info:
        LocalizeConfig(**{name: value}).validate()
    assert "\n" not in str(info.value)


def test_localize_config_defaults_and_edges_are_valid():
    LocalizeConfig().validate()
    LocalizeConfig(max_pixels=None, refine_iters=0, num_threads=1, seed=np.int64(3)).validate()
    for projected in (None, False, True):
        LocalizeConfig(match_projected=projected).validate()


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("rotation_deg", -1.0),
        ("brightness", -1.0),
        ("eval_every", 0),
        ("patience", 0),
        ("novel_views", -1),
        ("novel_shift_m", -0.1),
        ("novel_yaw_deg", 120.0),
        ("novel_sources", 0),
        ("bf16", "yes"),
    ],
)
def test_map_config_names_the_field_it_rejects(name, value):
    with pytest.raises(InputError, match=rf"^MapConfig\.{name}: "):
        MapConfig(**{name: value}).validate()


def test_torch_threads_restores_the_count_even_on_error():
    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(1):
        raise RuntimeError("inside")
    assert torch.get_num_threads() == before
    with torch_threads(None):
        assert torch.get_num_threads() == before
    with pytest.raises(InputError, match="num_threads"), torch_threads(0):
        pass


def _frame(name, size=(16, 24), depth=True):
    depth_HW = np.ones(size, np.float32) if depth else None
    K = np.array([[20.0, 0, 12], [0, 20.0, 8], [0, 0, 1]])
    return Frame(np.zeros((*size, 3), np.uint8), depth_HW, K, np.eye(4), name)


def test_check_frames_says_what_is_wrong():
    check_frames([_frame("a"), _frame("b")], "frames", depth_for="mapping", grid_stride=8)
    with pytest.raises(InputError, match="^frames: no frames given$"):
        check_frames([], "frames")
    with pytest.raises(InputError, match=r"frames\[1\] \('b'\): mapping needs depth"):
        check_frames([_frame("a"), _frame("b", depth=False)], "frames", depth_for="mapping")
    with pytest.raises(InputError, match="one size"):
        check_frames([_frame("a"), _frame("b", (24, 24))], "frames", grid_stride=8)
    with pytest.raises(InputError, match="multiples of 8, got 12x24"):
        check_frames([_frame("a", (12, 24))], "frames", grid_stride=8)


def test_poselib_camera_takes_the_image_size():
    K = np.array([[500.0, 0, 300], [0, 510.0, 200], [0, 0, 1]])
    assert poselib_camera(K, (600, 400)) == {
        "model": "PINHOLE",
        "width": 600,
        "height": 400,
        "params": [500.0, 510.0, 300.0, 200.0],
    }


def test_missing_poselib_is_a_one_line_error_saying_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "poselib", None)  # makes `import poselib` fail
    with pytest.raises(SrclocError, match=r"^poselib: not installed; .*pip install") as info:
        import_poselib()
    assert "\n" not in str(info.value)


class _ThreadProbe:
    """Stands in for the extractor and the classifier: records torch's thread count."""

    fine_stride_px = 0  # no fine map

    def __init__(self) -> None:
        self.seen: list[int] = []

    def extract_levels(self, image):
        self.seen.append(torch.get_num_threads())
        grid = torch.randn(8, image.shape[0] // 8, image.shape[1] // 8)
        return torch.nn.functional.normalize(grid, dim=0), None

    def predict(self, feats, table):
        self.seen.append(torch.get_num_threads())
        _, _, h, w = feats.shape
        leaf = torch.arange(h * w).reshape(1, h, w)
        return leaf, torch.ones(1, h, w), None


def test_localize_runs_torch_on_num_threads_and_restores_the_callers_count():
    from srcloc.localize import Localizer

    rng = np.random.default_rng(0)
    probe = _ThreadProbe()
    loc = Localizer.__new__(Localizer)
    loc.extractor = loc.classifier = probe
    loc.leaf_id_table = np.arange(24).reshape(4, 6)
    loc.scene = _core.QueryScene(rng.uniform([-1, -1, 1], [1, 1, 3], size=(24, 2, 3)))
    loc.image_size = (32, 48)
    K = np.array([[40.0, 0, 24], [0, 40.0, 16], [0, 0, 1]])
    before = torch.get_num_threads()
    want = 1 if before > 1 else 2
    loc.localize(np.zeros((32, 48, 3), np.uint8), K, LocalizeConfig(num_threads=want, bf16=False))
    assert probe.seen == [want, want]
    assert torch.get_num_threads() == before
