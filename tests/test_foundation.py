"""The skeleton: the _core round trip, the error hierarchy and its Rust mapping, the CLI."""

import cv2
import numpy as np
import pytest

import srcloc
from conftest import run_cli
from srcloc import _core

K_33 = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])


def _random_pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    rvec = rng.normal(scale=0.3, size=3)
    tvec = rng.normal(scale=0.2, size=3) + np.array([0.0, 0.0, 3.0])
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = cv2.Rodrigues(rvec)[0]
    cam_from_world[:3, 3] = tvec
    return rvec, cam_from_world


def test_project_points_matches_opencv():
    rng = np.random.default_rng(0)
    rvec, cam_from_world = _random_pose(rng)
    points_N3 = rng.uniform(-1.0, 1.0, size=(500, 3))
    expected = cv2.projectPoints(points_N3, rvec, cam_from_world[:3, 3], K_33, None)[0][:, 0]
    pixels_N2 = _core.project_points(points_N3, K_33, cam_from_world)
    assert pixels_N2.shape == (500, 2) and pixels_N2.dtype == np.float64
    np.testing.assert_allclose(pixels_N2, expected, atol=1e-8)


def test_project_points_accepts_float32_and_non_contiguous():
    rng = np.random.default_rng(1)
    _, cam_from_world = _random_pose(rng)
    points_N6 = rng.uniform(-1.0, 1.0, size=(50, 6))
    strided = points_N6[:, ::2]
    assert not strided.flags.c_contiguous
    reference = _core.project_points(np.ascontiguousarray(strided), K_33, cam_from_world)
    np.testing.assert_array_equal(_core.project_points(strided, K_33, cam_from_world), reference)
    as_f32 = _core.project_points(strided.astype(np.float32), K_33, cam_from_world)
    np.testing.assert_allclose(as_f32, reference, atol=1e-3)


def test_points_behind_the_camera_project_to_nan():
    pixels = _core.project_points(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]), K_33, np.eye(4))
    assert np.isnan(pixels[0]).all()
    np.testing.assert_allclose(pixels[1], [320.0, 240.0])


@pytest.mark.parametrize(
    ("points", "K", "pose", "message"),
    [
        (np.zeros((3, 2)), K_33, np.eye(4), r"^points: must have shape \(N, 3\)"),
        (np.zeros(3), K_33, np.eye(4), r"^points: must be a 2-D array"),
        (np.array([[0.0, np.nan, 1.0]]), K_33, np.eye(4), r"^points: row 0 is not finite"),
        (np.zeros((1, 3)), np.zeros((3, 3)), np.eye(4), r"^K: "),
        (np.zeros((1, 3)), np.eye(4), np.eye(4), r"^K: must have shape \(3, 3\)"),
        (np.zeros((1, 3)), K_33, 2 * np.eye(4), r"^cam_from_world: is not a rigid transform"),
        (np.zeros((1, 3)), K_33, "pose", r"^cam_from_world: cannot be read"),
    ],
)
def test_bad_input_is_an_input_error_naming_the_argument(points, K, pose, message):
    with pytest.raises(srcloc.InputError, match=message) as info:
        _core.project_points(points, K, pose)
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, srcloc.SrclocError)


def test_error_hierarchy():
    assert issubclass(srcloc.InputError, srcloc.SrclocError)
    assert issubclass(srcloc.InputError, ValueError)
    assert issubclass(srcloc.DataError, srcloc.InputError)
    assert issubclass(srcloc.ModelFileError, srcloc.SrclocError)
    assert not issubclass(srcloc.ModelFileError, ValueError)


def _bad_tree_file(tmp_path):
    path = tmp_path / "tree.bin"
    path.write_bytes(b"not a partition tree")
    return path


# Each core error variant, reached through real bad input (no test-only entry point ships).
CORE_ERROR_VARIANTS = {
    "ransac_core::InvalidInput": (
        lambda tmp_path: srcloc.pnp.ransac(np.zeros((4, 2)), np.zeros((4, 3)), np.eye(3) * 0),
        srcloc.InputError,
    ),
    "descriptor_bank::InvalidInput": (
        lambda tmp_path: _core.match_in_leaves(
            np.zeros((1, 4), np.float32),
            np.array([5]),
            np.zeros((2, 4), np.float32),
            np.array([0, 2]),
        ),
        srcloc.InputError,
    ),
    "kmeans_tree::InvalidInput": (
        lambda tmp_path: srcloc.partition.PartitionTree.build(np.full((10, 3), np.nan)),
        srcloc.InputError,
    ),
    "kmeans_tree::BadFile": (
        lambda tmp_path: srcloc.partition.PartitionTree.load(_bad_tree_file(tmp_path)),
        srcloc.ModelFileError,
    ),
    "kmeans_tree::Io": (
        lambda tmp_path: srcloc.partition.PartitionTree.load(tmp_path / "missing.bin"),
        FileNotFoundError,
    ),
}


@pytest.mark.parametrize("variant", sorted(CORE_ERROR_VARIANTS))
def test_every_core_error_variant_maps_to_its_exception(variant, tmp_path):
    call, cls = CORE_ERROR_VARIANTS[variant]
    with pytest.raises(cls):
        call(tmp_path)


def test_no_test_only_entry_point_ships():
    assert not hasattr(_core, "raise_core_error")


def test_cli_version_and_help_list_the_subcommands():
    version = run_cli("--version", timeout=120)
    assert version.returncode == 0
    assert version.stdout.strip() == f"srcloc {srcloc.__version__}"
    help_text = run_cli("--help", timeout=120)
    assert help_text.returncode == 0
    for name in ("map", "localize", "eval", "pretrain", "demo", "bench"):
        assert name in help_text.stdout


def test_cli_unknown_subcommand_is_a_usage_error():
    result = run_cli("frobnicate", timeout=120)
    assert result.returncode == 2
    assert "invalid choice" in result.stderr
