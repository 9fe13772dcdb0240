"""Dataset readers on real data and on tiny fixture folders in every layout, broken ones too."""

from __future__ import annotations

import pickle
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import depth_to_png, write_frames_folder
from srcloc.data import (
    AceLayout,
    Cambridge,
    SevenScenes,
    TwelveScenes,
    few_shot,
    read_frames,
    synthetic,
)
from srcloc.data.readers import SEVEN_SCENES_DEPTH_TO_RGB, SEVEN_SCENES_K_DEPTH, SEVEN_SCENES_K_RGB
from srcloc.errors import DataError, InputError

SMALL = (96, 128)
K_SMALL = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def small_frames():
    return synthetic.make_frames(4, seed=0, K=K_SMALL, size=SMALL)


def test_read_frames_real_sun3d(sun3d_fragment1):
    frames = read_frames(sun3d_fragment1)
    assert len(frames) == 50 and frames.skipped == []
    assert [f.name for f in frames] == sorted(f.name for f in frames)
    f = frames[0]
    np.testing.assert_allclose(f.K, [[570.342205, 0, 320], [0, 570.342205, 240], [0, 0, 1]])
    raw = cv2.imread(str(sun3d_fragment1 / f"{f.name}.depth.png"), cv2.IMREAD_UNCHANGED)
    depth = f.depth
    assert depth.dtype == np.float32 and depth.shape == (480, 640)
    np.testing.assert_array_equal(depth == 0, raw == 0)
    np.testing.assert_allclose(depth[raw > 0], raw[raw > 0] / 1000.0, rtol=1e-6)
    bgr = cv2.imread(str(sun3d_fragment1 / f"{f.name}.color.webp"))
    np.testing.assert_array_equal(f.image, bgr[..., ::-1])
    np.testing.assert_allclose(
        f.cam_to_world, np.loadtxt(sun3d_fragment1 / f"{f.name}.pose.txt"), atol=1e-4
    )


def test_frames_round_trip(tmp_path, small_frames):
    folder = write_frames_folder(tmp_path / "seq", small_frames)
    frames = read_frames(folder)
    assert len(frames) == 4
    for got, want in zip(frames, small_frames, strict=True):
        np.testing.assert_array_equal(got.image, want.image)
        np.testing.assert_allclose(got.depth, want.depth, atol=5e-4)
        np.testing.assert_allclose(got.cam_to_world, want.cam_to_world, atol=1e-9)
        np.testing.assert_allclose(got.K, K_SMALL)
    # Lazily loading frames survive pickling (e.g. into DataLoader worker processes).
    again = pickle.loads(pickle.dumps(frames[2]))
    np.testing.assert_array_equal(again.image, small_frames[2].image)
    np.testing.assert_array_equal(again.depth, frames[2].depth)
    # Resized on load, K scaled with the image: a pixel's ray through K must not move.
    half = read_frames(folder, image_size=(48, 64))
    assert half[0].image.shape == (48, 64, 3) and half[0].depth.shape == (48, 64)
    np.testing.assert_allclose(half[0].K[0, 0], 50.0)
    np.testing.assert_allclose(half[0].K[:2, 2], [31.5, 23.5])


def test_frames_jpg_colour_and_png_preferred(tmp_path, small_frames):
    folder = write_frames_folder(tmp_path / "jpg", small_frames, ext="jpg")
    frames = read_frames(folder)
    assert len(frames) == 4
    diff = np.abs(frames[1].image.astype(int) - small_frames[1].image.astype(int))
    assert diff.mean() < 12  # lossy, but the same picture
    # Both present: the lossless PNG is read.
    cv2.imwrite(str(folder / "frame-000001.color.png"), small_frames[1].image[..., ::-1])
    np.testing.assert_array_equal(read_frames(folder)[1].image, small_frames[1].image)


def test_frames_lossless_webp_colour(tmp_path, small_frames):
    folder = write_frames_folder(tmp_path / "webp", small_frames, ext="webp")
    cv2.imwrite(
        str(folder / "frame-000003.color.webp"),
        small_frames[3].image[..., ::-1],
        [cv2.IMWRITE_WEBP_QUALITY, 101],  # > 100: lossless
    )
    frames = read_frames(folder)
    np.testing.assert_array_equal(frames[3].image, small_frames[3].image)
    # A lossy JPEG beside the WebP is not read; a PNG beside it is.
    cv2.imwrite(str(folder / "frame-000003.color.jpg"), np.zeros_like(small_frames[3].image))
    np.testing.assert_array_equal(read_frames(folder)[3].image, small_frames[3].image)
    cv2.imwrite(str(folder / "frame-000003.color.png"), np.zeros_like(small_frames[3].image))
    assert read_frames(folder)[3].image.max() == 0


def _break(folder: Path, how: str) -> Path:
    """Damage one file of a frames folder; return the file that the error must name."""
    f = folder / "frame-000002"
    if how == "missing pose":
        Path(f"{f}.pose.txt").unlink()
        return Path(f"{f}.pose.txt")
    if how == "garbage image":
        Path(f"{f}.color.png").write_bytes(b"not a png at all")
        return Path(f"{f}.color.png")
    if how == "truncated image":
        p = Path(f"{f}.color.png")
        p.write_bytes(p.read_bytes()[:-200])
        return p
    if how == "non-rigid pose":
        T = np.loadtxt(f"{f}.pose.txt")
        T[:3, :3] *= 1.1
        np.savetxt(f"{f}.pose.txt", T)
        return Path(f"{f}.pose.txt")
    if how == "unparsable pose":
        Path(f"{f}.pose.txt").write_text("1 2 3\nfoo\n")
        return Path(f"{f}.pose.txt")
    if how == "depth wrong size":
        cv2.imwrite(f"{f}.depth.png", np.ones((10, 12), np.uint16))
        return Path(f"{f}.depth.png")
    if how == "8-bit depth":
        cv2.imwrite(f"{f}.depth.png", np.ones(SMALL, np.uint8))
        return Path(f"{f}.depth.png")
    if how == "missing depth":
        Path(f"{f}.depth.png").unlink()
        return Path(f"{f}.depth.png")
    if how == "image of another size":
        cv2.imwrite(f"{f}.color.png", np.zeros((50, 60, 3), np.uint8))
        return Path(f"{f}.color.png")
    raise AssertionError(how)


BREAKS = [
    "missing pose", "garbage image", "truncated image", "non-rigid pose", "unparsable pose",
    "depth wrong size", "8-bit depth", "missing depth", "image of another size",
]  # fmt: skip


@pytest.mark.parametrize("how", BREAKS)
def test_broken_frames_folder_names_the_file(tmp_path, small_frames, how):
    folder = write_frames_folder(tmp_path / "seq", small_frames)
    bad = _break(folder, how)
    with pytest.raises(DataError, match=bad.name):
        read_frames(folder)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        frames = read_frames(folder, skip_bad=True)
    assert [f.name for f in frames] == ["frame-000000", "frame-000001", "frame-000003"]
    assert len(frames.skipped) == 1 and bad.name in frames.skipped[0][1]
    assert any("skipped 1 bad frame" in str(w.message) for w in caught)


def test_frames_folder_errors(tmp_path, small_frames):
    with pytest.raises(DataError, match="not a folder"):
        read_frames(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no frame-NNNNNN"):
        read_frames(tmp_path / "empty")
    folder = write_frames_folder(tmp_path / "noK", small_frames, intrinsics=False)
    with pytest.raises(DataError, match="camera-intrinsics.txt"):
        read_frames(folder)
    assert len(read_frames(folder, intrinsics=K_SMALL)) == 4
    # A decodable header over undecodable pixels is caught when the pixels load.
    p = folder / "frame-000001.color.png"
    data = bytearray(p.read_bytes())
    frames = read_frames(folder, intrinsics=K_SMALL)
    data[60:90] = b"\x00" * 30
    p.write_bytes(bytes(data))
    with pytest.raises(DataError, match="frame-000001.color.png"):
        frames[1].image  # noqa: B018


def test_odd_first_frame_is_the_inconsistent_one(tmp_path, small_frames):
    folder = write_frames_folder(tmp_path / "seq", small_frames)
    cv2.imwrite(str(folder / "frame-000000.color.png"), np.zeros((50, 60, 3), np.uint8))
    with pytest.raises(DataError, match="frame-000000.color.png.*inconsistent"):
        read_frames(folder)
    with pytest.warns(UserWarning):
        assert len(read_frames(folder, skip_bad=True)) == 3


def test_few_shot_is_uniform_and_deterministic(small_frames):
    frames = list(range(100))
    picked = few_shot(frames, 5)
    assert picked == [0, 25, 50, 74, 99] and few_shot(frames, 5) == picked
    assert few_shot(frames, 1) == [0]
    assert few_shot(frames[:3], 10) == [0, 1, 2]
    gaps = np.diff(few_shot(frames, 20))
    assert gaps.max() - gaps.min() <= 1
    for bad in (0, -1, 2.5, True):
        with pytest.raises(InputError):
            few_shot(frames, bad)


# --- 7-Scenes -------------------------------------------------------------------------------


def _write_seven_scenes(root: Path, sc, poses_rgb, scene="chess"):
    """7-Scenes layout rendered like a Kinect: depth from the depth camera, poses of it."""
    d = root / scene
    d.mkdir(parents=True)
    (d / "TrainSplit.txt").write_text("sequence1\n")
    (d / "TestSplit.txt").write_text("sequence2\n")
    seqs = {"seq-01": poses_rgb[:2], "seq-02": poses_rgb[2:]}
    for seq, poses in seqs.items():
        (d / seq).mkdir()
        for i, T_rgb in enumerate(poses):
            stem = d / seq / f"frame-{i:06d}"
            # X_w = T_rgb X_rgb = T_rgb d2r X_depth: the depth sensor's camera-to-world.
            T_depth = T_rgb @ SEVEN_SCENES_DEPTH_TO_RGB
            rgb = sc.render(T_rgb, SEVEN_SCENES_K_RGB)
            dep = sc.render(T_depth, SEVEN_SCENES_K_DEPTH)
            cv2.imwrite(f"{stem}.color.png", cv2.cvtColor(rgb.image, cv2.COLOR_RGB2BGR))
            cv2.imwrite(f"{stem}.depth.png", depth_to_png(dep.depth))
            np.savetxt(f"{stem}.pose.txt", T_depth)
    return d


def registered_fraction(depth_reg, depth_true, tol_m=2e-3):
    """Fraction of registered pixels whose depth is the true depth within 1 px.

    A pixel is right when its registered depth lies within the range of the true depths of
    its 3x3 neighbourhood (plus the mm PNG quantisation): i.e. misplaced by < 1 pixel.
    """
    lo = cv2.erode(depth_true, np.ones((3, 3), np.uint8))
    hi = cv2.dilate(depth_true, np.ones((3, 3), np.uint8))
    m = depth_reg > 0
    ok = (depth_reg[m] >= lo[m] - tol_m) & (depth_reg[m] <= hi[m] + tol_m)
    return float(ok.mean()), float(m.mean())


@pytest.fixture(scope="module")
def seven_scenes_root(tmp_path_factory, synthetic_scene):
    root = tmp_path_factory.mktemp("7scenes")
    poses = synthetic_scene.trajectory(40)[::10]
    _write_seven_scenes(root, synthetic_scene, poses)
    return root, poses


def test_seven_scenes_calibration_registers_depth_to_colour(seven_scenes_root, synthetic_scene):
    sc = synthetic_scene
    tmp_path, poses = seven_scenes_root
    ds = SevenScenes(tmp_path, "chess")
    assert ds.few_shot_count == 20 and ds.sequences("test") == ["seq-02"]
    train = ds.split("train")
    assert [f.name for f in train] == ["seq-01/frame-000000", "seq-01/frame-000001"]
    for f, T_rgb in zip(train, poses[:2], strict=True):
        np.testing.assert_allclose(f.cam_to_world, T_rgb, atol=1e-9)
        np.testing.assert_allclose(f.K, SEVEN_SCENES_K_RGB)
        truth = sc.render(T_rgb, SEVEN_SCENES_K_RGB).depth
        frac_ok, coverage = registered_fraction(f.depth, truth)
        assert frac_ok > 0.995 and coverage > 0.8
    # The same depth taken as already registered (no calibration) is visibly wrong.
    raw = SevenScenes(tmp_path, "chess", calibrate=False).split("train")[0]
    frac_raw, _ = registered_fraction(raw.depth, sc.render(poses[0], SEVEN_SCENES_K_RGB).depth)
    assert frac_raw < 0.9
    assert len(ds.split("test")) == 2 and len(ds.few_shot(1)) == 1


def test_seven_scenes_errors(tmp_path, synthetic_scene):
    with pytest.raises(DataError, match="scene folder not found"):
        SevenScenes(tmp_path, "chess")
    d = tmp_path / "fire"
    d.mkdir()
    with pytest.raises(DataError, match="TrainSplit.txt"):
        SevenScenes(tmp_path, "fire").split("train")
    (d / "TrainSplit.txt").write_text("sequence3\n")
    with pytest.raises(DataError, match="seq-03"):
        SevenScenes(tmp_path, "fire").split("train")
    (d / "TrainSplit.txt").write_text("seq 3\n")
    with pytest.raises(DataError, match="cannot parse"):
        SevenScenes(tmp_path, "fire").split("train")
    with pytest.raises(InputError, match="split"):
        SevenScenes(tmp_path, "fire").split("val")


def test_seven_scenes_calibrated_depth_folder(tmp_path, seven_scenes_root, synthetic_scene):
    sc = synthetic_scene
    shutil.copytree(seven_scenes_root[0] / "chess", tmp_path / "chess")
    d = tmp_path / "chess"
    cali = d / "depth_cali"
    cali.mkdir()
    for seq in ("seq-01", "seq-02"):
        for i in range(2):
            T = np.loadtxt(d / seq / f"frame-{i:06d}.pose.txt")
            depth = sc.render(T, SEVEN_SCENES_K_RGB).depth  # registered to RGB for these poses
            cv2.imwrite(str(cali / f"{seq}-frame-{i:06d}.depth.png"), depth_to_png(depth))
    f = SevenScenes(tmp_path, "chess").split("train")[1]
    T = np.loadtxt(d / "seq-01" / "frame-000001.pose.txt")
    np.testing.assert_allclose(f.cam_to_world, T, atol=1e-9)  # used as given
    np.testing.assert_allclose(f.depth, sc.render(T, SEVEN_SCENES_K_RGB).depth, atol=5e-4)


# --- 12-Scenes ------------------------------------------------------------------------------


def test_twelve_scenes(tmp_path, synthetic_scene):
    sc = synthetic_scene
    scene = tmp_path / "apt1" / "kitchen"
    data = scene / "data"
    data.mkdir(parents=True)
    K_c = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])  # colour as stored: 160x120
    K_d = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])  # depth: 128x96

    def mat(K):
        M = np.eye(4)
        M[:3, :3] = K
        return " ".join(f"{v:g}" for v in M.ravel())

    (scene / "info.txt").write_text(
        f"m_colorWidth = 160\nm_colorHeight = 120\nm_depthWidth = 128\nm_depthHeight = 96\n"
        f"m_depthShift = 1000\nm_calibrationColorIntrinsic = {mat(K_c)}\n"
        f"m_calibrationDepthIntrinsic = {mat(K_d)}\n"
    )
    (scene / "split.txt").write_text("sequence0 [frames=2]  [start=0 ; end=1]\n")
    poses = sc.trajectory(50)[::10]
    for i, T in enumerate(poses):
        stem = data / f"frame-{i:06d}"
        cv2.imwrite(f"{stem}.color.jpg", cv2.cvtColor(sc.render(T, K_c, (120, 160)).image,
                                                      cv2.COLOR_RGB2BGR))  # fmt: skip
        cv2.imwrite(f"{stem}.depth.png", depth_to_png(sc.render(T, K_d, (96, 128)).depth))
        if i == 3:
            Path(f"{stem}.pose.txt").write_text("-inf -inf -inf -inf\n" * 4)
        else:
            np.savetxt(f"{stem}.pose.txt", T)
    ds = TwelveScenes(tmp_path, "apt1/kitchen", image_size=(60, 80))
    test = ds.split("test")
    with pytest.warns(UserWarning, match="frame-000003.pose.txt: tracking lost"):
        train = ds.split("train")
    assert [f.name for f in test] == ["frame-000000", "frame-000001"]
    assert [f.name for f in train] == ["frame-000002", "frame-000004"]
    assert len(train.skipped) == 1 and "INF" in train.skipped[0][1]
    f = train[0]
    assert f.image.shape == (60, 80, 3)
    np.testing.assert_allclose(f.K, [[60.0, 0, 39.75], [0, 60.0, 29.75], [0, 0, 1]])
    truth = sc.render(poses[2], f.K, (60, 80)).depth
    frac_ok, coverage = registered_fraction(f.depth, truth, tol_m=3e-3)
    assert frac_ok > 0.99 and coverage > 0.9
    (scene / "split.txt").write_text("garbage\n")
    with pytest.raises(DataError, match="split.txt"):
        ds.split("train")


# --- Cambridge ------------------------------------------------------------------------------


def test_cambridge(tmp_path, synthetic_scene):
    sc = synthetic_scene
    scene = tmp_path / "KingsCollege"
    (scene / "seq1").mkdir(parents=True)
    (scene / "depth" / "seq1").mkdir(parents=True)
    K = np.array([[60.0, 0, 53.0], [0, 60.0, 30.0], [0, 0, 1]])  # 106x60
    poses = sc.trajectory(30)[::10]
    lines = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]
    for i, T in enumerate(poses):
        name = f"seq1/frame{i + 1:05d}.png"
        fr = sc.render(T, K, (60, 106))
        cv2.imwrite(str(scene / name), cv2.cvtColor(fr.image, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(scene / "depth" / "seq1" / f"frame{i + 1:05d}.depth.png"),
                    depth_to_png(fr.depth))  # fmt: skip
        x, y, z, w = Rotation.from_matrix(T[:3, :3].T).as_quat()  # world-to-camera rotation
        c = T[:3, 3]
        lines.append(f"{name} {c[0]} {c[1]} {c[2]} {w} {x} {y} {z}")
    (scene / "dataset_train.txt").write_text("\n".join(lines) + "\n")
    (scene / "dataset_test.txt").write_text("\n".join(lines[:4]) + "\n")
    ds = Cambridge(tmp_path, "KingsCollege", image_size=(60, 106), focal=60.0)
    train = ds.split("train")
    assert [f.name for f in train] == ["seq1/frame00001", "seq1/frame00002", "seq1/frame00003"]
    for f, T in zip(train, poses, strict=True):
        np.testing.assert_allclose(f.cam_to_world, T, atol=1e-9)
        np.testing.assert_allclose(f.K, K)
        np.testing.assert_allclose(f.depth, sc.render(T, K, (60, 106)).depth, atol=5e-4)
    assert len(ds.split("test")) == 1
    bad = lines[:4] + ["seq1/frame00002.png 1 2 3 0.5 0.5 0.5 0.9"]
    (scene / "dataset_test.txt").write_text("\n".join(bad) + "\n")
    with pytest.raises(DataError, match="dataset_test.txt line 5"):
        ds.split("test")
    skipped = Cambridge(tmp_path, "KingsCollege", image_size=(60, 106), skip_bad=True)
    with pytest.warns(UserWarning):
        assert len(skipped.split("test")) == 1


# --- ACE / DSAC* layout ------------------------------------------------------------------------


def test_ace_layout(tmp_path, small_frames):
    root = tmp_path / "scene"
    for split, frames in (("train", small_frames[:3]), ("test", small_frames[3:])):
        for sub in ("rgb", "poses", "calibration", "depth"):
            (root / split / sub).mkdir(parents=True)
        for i, f in enumerate(frames):
            stem = f"seq-01-frame-{i:06d}"
            cv2.imwrite(str(root / split / "rgb" / f"{stem}.color.png"),
                        cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))  # fmt: skip
            np.savetxt(root / split / "poses" / f"{stem}.pose.txt", f.cam_to_world)
            calib = root / split / "calibration" / f"{stem}.calibration.txt"
            if i == 0:
                calib.write_text("100.0\n")  # focal only: principal point at the centre
            else:
                np.savetxt(calib, f.K)
            cv2.imwrite(str(root / split / "depth" / f"{stem}.depth.png"), depth_to_png(f.depth))
    ds = AceLayout(root)
    train = ds.split("train")
    assert len(train) == 3 and len(ds.split("test")) == 1
    np.testing.assert_allclose(train[0].K, [[100, 0, 64], [0, 100, 48], [0, 0, 1]])
    np.testing.assert_allclose(train[1].K, K_SMALL)
    for got, want in zip(train, small_frames[:3], strict=True):
        np.testing.assert_allclose(got.cam_to_world, want.cam_to_world, atol=1e-9)
        np.testing.assert_allclose(got.depth, want.depth, atol=5e-4)
    assert len(AceLayout(root / "train").split()) == 3
    (root / "train" / "calibration" / "seq-01-frame-000001.calibration.txt").unlink()
    with pytest.raises(DataError, match="seq-01-frame-000001"):
        ds.split("train")
    with pytest.warns(UserWarning):
        part = AceLayout(root, skip_bad=True).split("train")
    assert len(part) == 2 and "calibration missing" in part.skipped[0][1]
