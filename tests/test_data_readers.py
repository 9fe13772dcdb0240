"""Dataset readers on real data and on tiny fixture folders in every layout, broken ones too."""

from __future__ import annotations

import importlib.util
import json
import pickle
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from conftest import depth_to_png, write_frames_folder
from srcloc.data import (
    AceLayout,
    Cambridge,
    SevenScenes,
    TwelveScenes,
    few_shot,
    read_colmap,
    read_frames,
    read_nerfstudio,
    read_scannet,
    read_tum,
    synthetic,
)
from srcloc.data.frame import camera_points
from srcloc.data.readers import (
    SEVEN_SCENES_DEPTH_TO_RGB,
    SEVEN_SCENES_K_DEPTH,
    SEVEN_SCENES_K_RGB,
    TUM_DEFAULT_K,
    scale_intrinsics,
)
from srcloc.data.registration import transform
from srcloc.distributed.scenes import scene_name
from srcloc.errors import DataError, InputError
from srcloc.geometry import pose_errors_cm_deg
from srcloc.specs import expand_specs, open_dataset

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


# --- capture formats: the samples in tests/data/formats (written by make_samples.py) ----------

FORMATS = Path(__file__).resolve().parent / "data" / "formats"


def _load_sample_writer():
    """make_samples.py as a module: the samples' ground truth (phases, K, sizes) is its own."""
    spec = importlib.util.spec_from_file_location("make_samples", FORMATS / "make_samples.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


SAMPLES = _load_sample_writer()


def _sample(name: str, tmp_path: Path | None = None) -> Path:
    """The repository's sample of one format (a failure, never a skip, if it is missing); a
    copy under `tmp_path` to break."""
    folder = FORMATS / name
    if not folder.is_dir():
        pytest.fail(f"the {name} sample is missing: {folder} (make_samples.py writes it)")
    if tmp_path is None:
        return folder
    return Path(shutil.copytree(folder, tmp_path / name))


def _truth(phases) -> list[np.ndarray]:
    sc = synthetic.scene(SAMPLES.SEED)
    return [sc.pose_at(p) for p in phases]


def _assert_depth_is(depth: np.ndarray, png: Path, units_per_m: float) -> None:
    """`depth` is the PNG's values in metres, 0 (invalid) exactly where the PNG is 0."""
    raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.float32 and depth.shape == raw.shape
    np.testing.assert_array_equal(depth == 0, raw == 0)
    assert np.all(depth[SAMPLES.HOLE] == 0) and (raw > 0).mean() > 0.9
    np.testing.assert_allclose(depth[raw > 0], raw[raw > 0] / units_per_m, rtol=1e-6)


def assert_views_agree(a, b, *, tol_m: float = 0.03) -> None:
    """Frame A's depth, lifted with A's K and pose and projected with B's, lands on B's depth.

    Independent of how the sample was written: a wrong axis convention, pose direction or
    depth unit puts A's points behind B, outside it or at other depths.
    """
    v, u = np.nonzero(a.depth > 0)
    z_a = a.depth[v, u].astype(np.float64)
    world = transform(a.cam_to_world, camera_points(a.K, u.astype(float), v.astype(float), z_a))
    p = transform(np.linalg.inv(b.cam_to_world), world)
    z = p[:, 2]
    front = z > 0.1
    uv = p[front] @ b.K.T
    ub, vb = np.rint(uv[:, 0] / uv[:, 2]), np.rint(uv[:, 1] / uv[:, 2])
    H, W = b.size
    inside = (ub >= 0) & (ub < W) & (vb >= 0) & (vb < H)
    assert inside.sum() > 0.3 * len(z), "A's points mostly miss B"
    z_b = b.depth[vb[inside].astype(int), ub[inside].astype(int)]
    seen = z_b > 0
    agree = np.abs(z_b[seen] - z[front][inside][seen]) < tol_m
    assert agree.mean() > 0.9, f"only {agree.mean():.2f} of A's points agree with B's depth"


def _one_line(exc: pytest.ExceptionInfo) -> str:
    message = str(exc.value)
    assert "\n" not in message
    return message


# COLMAP


def test_colmap_sample_binary_and_text(tmp_path):
    folder = _sample("colmap")
    frames = read_colmap(folder)  # sparse/0/*.bin, preferred over the .txt beside them
    assert [f.name for f in frames] == [f"frame_{i:03d}" for i in range(4)]
    assert frames.skipped == []
    Ks = {1: SAMPLES.K_A, 2: SAMPLES.K_B}
    for i, (f, T) in enumerate(zip(frames, _truth(SAMPLES.PHASES), strict=True)):
        np.testing.assert_allclose(f.cam_to_world, T, atol=1e-9)
        np.testing.assert_allclose(f.K, Ks[SAMPLES.COLMAP_CAMERA[i]], atol=1e-12)
        assert f.image.shape == (*SAMPLES.SIZE, 3)
        _assert_depth_is(f.depth, folder / "depth" / f"{f.name}.png", 1000.0)
    assert_views_agree(frames[0], frames[1])
    assert_views_agree(frames[3], frames[2])
    # The text model (as model_converter writes it) reads the same.
    copy = _sample("colmap", tmp_path)
    for p in (copy / "sparse" / "0").glob("*.bin"):
        p.unlink()
    text = read_colmap(copy)
    for got, want in zip(text, frames, strict=True):
        assert got.name == want.name
        np.testing.assert_allclose(got.cam_to_world, want.cam_to_world, atol=1e-12)
        np.testing.assert_allclose(got.K, want.K, atol=1e-12)
    shutil.rmtree(copy / "depth")
    assert not any(f.has_depth for f in read_colmap(copy))


def _break_colmap(folder: Path, how: str) -> tuple[str, list[str]]:
    """Damage a COLMAP sample (text model); the error's fragments, and the frames left."""
    model = folder / "sparse" / "0"
    for p in model.glob("*.bin"):
        p.unlink()
    cams = model / "cameras.txt"
    all_frames = [f"frame_{i:03d}" for i in range(4)]
    if how == "distortion":
        cams.write_text(cams.read_text().replace("64 48 0 0 0 0", "64 48 0.1 0 0 0"))
        return r"cameras.txt camera 2: OPENCV camera has distortion", all_frames[:2]
    if how == "fisheye":
        cams.write_text(cams.read_text().replace("2 OPENCV ", "2 OPENCV_FISHEYE "))
        return r"camera 2: camera model OPENCV_FISHEYE is not pinhole-type", all_frames[:2]
    if how == "missing image":
        (folder / "images" / "frame_002.jpg").unlink()
        return r"frame_002.jpg: file is missing", all_frames[:2] + all_frames[3:]
    if how == "image of another size":
        cv2.imwrite(str(folder / "images" / "frame_001.jpg"), np.zeros((50, 60, 3), np.uint8))
        return r"frame_001.jpg: image is 60x50, .*camera 1 says 128x96", [
            all_frames[0],
            *all_frames[2:],
        ]
    if how == "bad quaternion":
        images = model / "images.txt"
        images.write_text(
            images.read_text().replace("3 0.53785335314376459", "3 1.53785335314376459")
        )
        return r"images.txt line 4: quaternion norm", all_frames[1:]
    raise AssertionError(how)


@pytest.mark.parametrize(
    "how", ["distortion", "fisheye", "missing image", "image of another size", "bad quaternion"]
)
def test_broken_colmap_names_the_file(tmp_path, how):
    folder = _sample("colmap", tmp_path)
    fragment, left = _break_colmap(folder, how)
    with pytest.raises(DataError, match=fragment) as exc:
        read_colmap(folder)
    _one_line(exc)
    with pytest.warns(UserWarning, match="skipped"):
        frames = read_colmap(folder, skip_bad=True)
    assert [f.name for f in frames] == left


def test_colmap_model_errors(tmp_path):
    folder = _sample("colmap", tmp_path)
    images_bin = folder / "sparse" / "0" / "images.bin"
    images_bin.write_bytes(images_bin.read_bytes()[:150])
    with pytest.raises(DataError, match=r"images.bin: truncated at byte"):
        read_colmap(folder)
    cams = folder / "sparse" / "0" / "cameras.txt"
    for p in (folder / "sparse" / "0").glob("*.bin"):
        p.unlink()
    cams.write_text("1 PINHOLE 128 96 110 105 62.8\n")
    with pytest.raises(DataError, match=r"cameras.txt line 1: .*PINHOLE takes 4 parameters"):
        read_colmap(folder)
    shutil.rmtree(folder / "sparse")
    with pytest.raises(DataError, match="no COLMAP model"):
        read_colmap(folder)


# TUM RGB-D


def test_tum_sample_associates_by_timestamp(tmp_path):
    folder = _sample("tum")
    with pytest.warns(UserWarning, match="skipped 1 bad frame"):
        frames = read_tum(folder)
    stamps = [f"{SAMPLES.TUM_T0 + i * SAMPLES.TUM_FRAME_S:.6f}" for i in range(5)]
    assert [f.name for f in frames] == stamps[1:]
    assert frames.skipped[0][0] == stamps[0]  # before the ground truth starts
    assert "rgb.txt line 4: no ground truth on both sides within 0.02 s" in frames.skipped[0][1]
    for f, T in zip(frames, _truth(SAMPLES.PHASES), strict=True):
        np.testing.assert_allclose(f.cam_to_world, T, atol=2e-6)  # 6 decimals in the file
        np.testing.assert_allclose(f.K, SAMPLES.K_A)  # camera-intrinsics.txt
        lag = f"{float(f.name) + SAMPLES.TUM_DEPTH_LAG_S:.6f}"
        _assert_depth_is(f.depth, folder / "depth" / f"{lag}.png", 5000.0)
    assert_views_agree(frames[0], frames[1])
    assert_views_agree(frames[3], frames[2])


def test_tum_interpolates_the_pose_between_samples(tmp_path):
    folder = _sample("tum", tmp_path)
    gt = folder / "groundtruth.txt"
    t = f"{SAMPLES.TUM_T0 + 2 * SAMPLES.TUM_FRAME_S:.6f}"  # frames[1]'s sample goes
    gt.write_text("".join(ln for ln in gt.read_text().splitlines(True) if not ln.startswith(t)))
    with pytest.warns(UserWarning):
        frame = read_tum(folder)[1]
    rows = {ln.split()[0]: np.array(ln.split()[1:], float) for ln in gt.read_text().splitlines()
            if not ln.startswith("#")}  # fmt: skip
    gap = SAMPLES.TUM_GT_S
    before, after = (rows[f"{float(t) + d:.6f}"] for d in (-gap, gap))
    halfway = Slerp([0, 1], Rotation.from_quat([before[3:], after[3:]]))(0.5)
    # Halfway to within float64's resolution of 1.3e9 s timestamps (~2e-7 s of 0.02 s).
    np.testing.assert_allclose(frame.cam_to_world[:3, :3], halfway.as_matrix(), atol=1e-6)
    np.testing.assert_allclose(frame.cam_to_world[:3, 3], (before[:3] + after[:3]) / 2, atol=1e-6)
    # And near the true pose: the chord of 20 ms of the (fast) synthetic walk.
    t_cm, r_deg = pose_errors_cm_deg(frame.cam_to_world, _truth([SAMPLES.PHASES[1]])[0])
    assert t_cm < 0.2 and r_deg < 0.2


def test_tum_default_intrinsics_only_for_640x480(tmp_path):
    folder = _sample("tum", tmp_path)
    (folder / "camera-intrinsics.txt").unlink()
    with pytest.raises(DataError, match="images are 128x96; TUM's default .*camera-intrinsics"):
        read_tum(folder)
    for p in (folder / "rgb").iterdir():
        cv2.imwrite(str(p), np.zeros((480, 640, 3), np.uint8))
    for p in (folder / "depth").iterdir():
        cv2.imwrite(str(p), np.full((480, 640), 5000, np.uint16))
    with pytest.warns(UserWarning):
        frames = read_tum(folder)
    np.testing.assert_allclose(frames[0].K, TUM_DEFAULT_K)
    np.testing.assert_allclose(frames[0].depth, 1.0)


def test_broken_tum_names_the_file(tmp_path):
    folder = _sample("tum", tmp_path)
    depth_txt = folder / "depth.txt"
    good = depth_txt.read_text()
    # Depth timestamps a second off: no image has depth within 0.02 s.
    lines = [ln if ln.startswith("#") else f"{float(ln.split()[0]) + 1:.6f} {ln.split()[1]}"
             for ln in good.splitlines()]  # fmt: skip
    depth_txt.write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning), pytest.raises(DataError, match="no usable frames") as exc:
        read_tum(folder)
    assert "rgb.txt line 4: no depth image within 0.02 s" in _one_line(exc)
    depth_txt.write_text(good)
    gt = folder / "groundtruth.txt"
    gt_text = gt.read_text()
    gt.write_text(gt_text.replace(" 0.646032 ", " 0.9 ", 1))
    with pytest.raises(DataError, match=r"groundtruth.txt line 5: quaternion norm"):
        read_tum(folder)
    gt.write_text(gt_text + "1305031103.0 1 2 3\n")
    last = len(gt_text.splitlines()) + 1
    with pytest.raises(DataError, match=rf"groundtruth.txt line {last}: 4 fields, want 8"):
        read_tum(folder)
    gt.unlink()
    with pytest.raises(DataError, match=r"groundtruth.txt: file is missing"):
        read_tum(folder)


# nerfstudio


def test_nerfstudio_sample_opengl_poses(tmp_path):
    path = _sample("nerfstudio") / "transforms.json"
    frames = read_nerfstudio(path)
    assert [f.name for f in frames] == [f"images/frame_{i + 1:05d}" for i in range(4)]
    for i, (f, T) in enumerate(zip(frames, _truth(SAMPLES.PHASES), strict=True)):
        np.testing.assert_allclose(f.cam_to_world, T, atol=1e-9)
        np.testing.assert_allclose(f.K, SAMPLES.nerfstudio_K(i), atol=1e-12)
        _assert_depth_is(f.depth, path.parent / "depth" / f"frame_{i + 1:05d}.png", 1000.0)
    assert_views_agree(frames[0], frames[1])
    assert_views_agree(frames[3], frames[2])
    assert [f.name for f in read_nerfstudio(path.parent)] == [f.name for f in frames]
    # A smaller depth map of the same view is resized to its image, as nerfstudio does.
    copy = _sample("nerfstudio", tmp_path)
    small = cv2.imread(str(copy / "depth" / "frame_00002.png"), cv2.IMREAD_UNCHANGED)[::2, ::2]
    cv2.imwrite(str(copy / "depth" / "frame_00002.png"), small)
    depth = read_nerfstudio(copy)[1].depth
    assert depth.shape == SAMPLES.SIZE
    np.testing.assert_allclose(depth[::2, ::2], small / 1000.0, rtol=1e-6)


def _edit_json(path: Path, edit) -> None:
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


def test_broken_nerfstudio_names_the_field(tmp_path):
    folder = _sample("nerfstudio", tmp_path)
    path = folder / "transforms.json"
    good = path.read_text()
    _edit_json(path, lambda m: m.update(k1=0.05))
    with pytest.raises(DataError, match=r"transforms.json frames\[0\]: distortion .*'k1': 0.05"):
        read_nerfstudio(path)
    path.write_text(good)
    _edit_json(path, lambda m: m.pop("fl_x"))  # frame 3 (frames[2]) has its own
    with pytest.raises(DataError, match=r"frames\[0\]: no fl_x") as exc:
        read_nerfstudio(path)
    _one_line(exc)
    with pytest.warns(UserWarning, match="skipped 3 bad frame"):
        assert [f.name for f in read_nerfstudio(path, skip_bad=True)] == ["images/frame_00004"]
    path.write_text(good)
    _edit_json(path, lambda m: m.update(camera_model="OPENCV_FISHEYE"))
    with pytest.raises(DataError, match="camera_model 'OPENCV_FISHEYE' is not a pinhole"):
        read_nerfstudio(path)
    path.write_text(good)
    _edit_json(path, lambda m: m["frames"][1].update(transform_matrix=[[1, 0, 0], [0, 1, 0]]))
    with pytest.raises(DataError, match=r"frames\[1\] transform_matrix: pose must be a 4x4"):
        read_nerfstudio(path)
    path.write_text(good)
    (folder / "depth" / "frame_00002.png").unlink()
    with pytest.raises(DataError, match=r"depth/frame_00002.png: file is missing"):
        read_nerfstudio(path)
    path.write_text(good[:-20])
    with pytest.raises(DataError, match=r"transforms.json: not a readable JSON file"):
        read_nerfstudio(folder)


# ScanNet


def test_scannet_sample_registers_depth_into_colour(tmp_path):
    folder = _sample("scannet")
    with pytest.warns(UserWarning, match="pose/40.txt: tracking lost"):
        frames = read_scannet(folder)
    assert [f.name for f in frames] == ["0", "20", "60", "80"]
    assert frames.skipped[0][0] == "40" and "INF" in frames.skipped[0][1]
    K_rgb = scale_intrinsics(
        SAMPLES.K_33(SAMPLES.SCANNET_COLOR_INTRINSIC),
        SAMPLES.SCANNET_COLOR_SIZE,
        SAMPLES.SCANNET_DEPTH_SIZE,
    )
    sc = synthetic.scene(SAMPLES.SEED)
    for f, T in zip(frames, _truth(SAMPLES.PHASES), strict=True):
        assert f.size == SAMPLES.SCANNET_DEPTH_SIZE and f.image.shape == (*f.size, 3)
        np.testing.assert_allclose(f.cam_to_world, T, atol=1e-6)  # "%f" pose files
        np.testing.assert_allclose(f.K, K_rgb, atol=1e-5)
        truth = sc.render(T, K_rgb, f.size).depth
        frac_ok, coverage = registered_fraction(f.depth, truth, tol_m=3e-3)
        assert frac_ok > 0.99 and coverage > 0.85
        assert np.all(f.depth[:7, :11] == 0)  # the depth camera's hole, not filled in
    assert_views_agree(frames[0], frames[1])
    assert_views_agree(frames[3], frames[2])


def test_broken_scannet_names_the_file(tmp_path):
    folder = _sample("scannet", tmp_path)
    (folder / "depth" / "20.png").unlink()
    with pytest.raises(DataError, match=r"depth/20.png: file is missing"):
        read_scannet(folder)
    with pytest.warns(UserWarning, match="skipped 2 bad frame"):
        assert [f.name for f in read_scannet(folder, skip_bad=True)] == ["0", "60", "80"]
    extrinsic = folder / "intrinsic" / "extrinsic_color.txt"
    M = np.eye(4)
    M[0, 3] = 0.025
    np.savetxt(extrinsic, M)
    with pytest.raises(DataError, match="extrinsic_color.txt: not the identity"):
        read_scannet(folder)
    extrinsic.unlink()
    (folder / "intrinsic" / "intrinsic_depth.txt").unlink()
    with pytest.raises(DataError, match="intrinsic_depth.txt: intrinsics file is missing"):
        read_scannet(folder)


# Specs of the command line


def test_capture_format_specs_open_one_sequence():
    cases = {
        "colmap": FORMATS / "colmap",
        "nerfstudio": FORMATS / "nerfstudio" / "transforms.json",
        "scannet": FORMATS / "scannet",
        "tum": FORMATS / "tum",
    }
    for kind, path in cases.items():
        spec = f"{kind}:{path}"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the samples' skipped frames
            dataset = open_dataset(spec)
        assert len(dataset.train) == 4 and dataset.test is dataset.train  # no split
        assert expand_specs([spec]) == [spec]
        assert scene_name(spec) == kind  # the nerfstudio file is named after its folder
    assert scene_name(f"nerfstudio:{FORMATS / 'nerfstudio'}") == "nerfstudio"
