"""Dataset readers: folders on disk to lists of `Frame`s, validated up front, loaded lazily.

Every reader checks the whole set before returning (files present, image/depth headers
readable and of the right size, poses rigid, sets consistent), so a broken file fails in
milliseconds with a DataError naming it, not an hour into mapping. With ``skip_bad=True`` bad
frames are left out instead and listed in the returned list's ``.skipped``.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from srcloc.data.frame import Frame, FrameList, check_intrinsics, check_rigid, load_pose_file
from srcloc.data.registration import decode_depth_png, register_depth
from srcloc.errors import DataError, InputError

# 7-Scenes (DESIGN.md §4): Kinect colour and depth cameras and the depth->colour extrinsic.
SEVEN_SCENES_K_RGB = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
SEVEN_SCENES_K_DEPTH = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
SEVEN_SCENES_DEPTH_TO_RGB = np.array(
    [
        [
            9.9996518012567637e-01,
            2.6765126468950343e-03,
            -7.9041012313000904e-03,
            -2.5558943178152542e-02,
        ],
        [
            -2.7409311281316700e-03,
            9.9996302803027592e-01,
            -8.1504520778013286e-03,
            1.0109636268061706e-04,
        ],
        [
            7.8819942130445332e-03,
            8.1718328771890631e-03,
            9.9993554558014031e-01,
            2.0318321729487039e-03,
        ],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
# Mapping frames per scene in the paper's few-shot protocol.
SEVEN_SCENES_FEW_SHOT = {
    "chess": 20, "fire": 10, "heads": 10, "office": 30, "pumpkin": 20, "redkitchen": 35,
    "stairs": 20,
}  # fmt: skip
TWELVE_SCENES_FOCAL = 572.0
CAMBRIDGE_SIZE = (480, 852)
CAMBRIDGE_FOCAL = 744.375

_FRAME_RE = re.compile(r"^(frame-\d+)\.(color\.png|color\.webp|color\.jpg|depth\.png|pose\.txt)$")
# When a frame has colour in several formats, the first of these is read (lossless before lossy).
_COLOR_PREFERENCE = (".png", ".webp", ".jpg")


@dataclass
class DepthCamera:
    """A depth sensor that is not registered to the colour camera.

    `K` (3, 3) and `size` (H, W) of the depth images; `depth_to_rgb` (4, 4) maps depth-camera
    coordinates to colour-camera coordinates.
    """

    K: np.ndarray
    size: tuple[int, int]
    depth_to_rgb: np.ndarray


@dataclass
class _Spec:
    """What a reader found for one frame, before validation."""

    name: str
    color: Path | None
    depth: Path | None
    pose: Path | np.ndarray | None
    pose_what: str = ""


def read_frames(
    folder: str | Path,
    *,
    intrinsics: str | Path | np.ndarray | None = None,
    depth_camera: DepthCamera | None = None,
    pose_of: str | None = None,
    depth_scale: float = 1000.0,
    use_depth: bool = True,
    image_size: tuple[int, int] | None = None,
    skip_bad: bool = False,
) -> FrameList:
    """Read a "frames" folder: ``frame-NNNNNN.color.png|.webp|.jpg``, ``.depth.png``, ``.pose.txt``.

    Depth PNGs are uint16 in 1/`depth_scale` m (mm by default; 0 and 65535 = invalid), poses
    are 4x4 camera-to-world in metres. `intrinsics`: a 3x3 matrix or a file (3x3, 4x4 or one
    focal length); by default ``camera-intrinsics.txt`` in the folder, else in its parent
    (3DMatch layout). Depth is taken as registered to colour unless `depth_camera` is given:
    then each depth map is re-projected into the colour camera (z-buffered) and, as
    `pose_of` defaults to "depth" in that case, poses are converted to the colour camera
    (cam_to_world_rgb = pose @ inv(depth_to_rgb)). `image_size` (H, W) resizes colour images
    (K scaled with them). Frames are ordered by their number.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder")
    groups: dict[str, dict[str, Path]] = {}
    for p in folder.iterdir():
        m = _FRAME_RE.match(p.name)
        if m:
            kind = m.group(2).split(".")[0]
            seen = groups.get(m.group(1), {}).get(kind)
            if kind == "color" and seen is not None:
                if _COLOR_PREFERENCE.index(p.suffix) > _COLOR_PREFERENCE.index(seen.suffix):
                    continue
            groups.setdefault(m.group(1), {})[kind] = p
    if not groups:
        raise DataError(f"{folder}: no frame-NNNNNN.color.png/.webp/.jpg files found")
    names = sorted(groups, key=lambda s: int(s.split("-")[1]))
    want_depth = use_depth and any("depth" in groups[n] for n in names)
    specs = []
    for n in names:
        g = groups[n]
        specs.append(
            _Spec(
                name=n,
                color=g.get("color", folder / f"{n}.color.png"),
                depth=g.get("depth", folder / f"{n}.depth.png") if want_depth else None,
                pose=g.get("pose", folder / f"{n}.pose.txt"),
            )
        )
    K = _resolve_intrinsics(intrinsics, folder, specs, skip_bad)
    return _build(
        specs,
        K=K,
        depth_camera=depth_camera,
        pose_of=pose_of,
        depth_scale=depth_scale,
        image_size=image_size,
        skip_bad=skip_bad,
        where=str(folder),
    )


class SevenScenes:
    """The original 7-Scenes layout: ``ROOT/SCENE/{TrainSplit,TestSplit}.txt``, ``seq-NN/``.

    Depth is registered to the colour camera with the Kinect calibration of DESIGN.md §4 and
    poses are moved from the depth sensor to the colour camera, unless calibrated
    (already registered) depth maps are found: `calibrated_depth` names their folder
    (files ``seq-NN-frame-NNNNNN.depth.png`` or ``seq-NN/frame-NNNNNN.depth.png``), by default
    ``ROOT/SCENE/depth_cali`` if it exists. Those maps were made for the poses as given, so
    the poses are then used unchanged. ``calibrate=False`` takes depth and pose as they are.
    """

    def __init__(
        self,
        root: str | Path,
        scene: str,
        *,
        calibrate: bool = True,
        calibrated_depth: str | Path | None = None,
        skip_bad: bool = False,
    ) -> None:
        self.root = Path(root)
        self.scene = scene
        self.folder = self.root / scene
        if not self.folder.is_dir():
            raise DataError(f"{self.folder}: 7-Scenes scene folder not found")
        self.calibrate = calibrate
        if calibrated_depth is None and (self.folder / "depth_cali").is_dir():
            calibrated_depth = self.folder / "depth_cali"
        self.calibrated_depth = Path(calibrated_depth) if calibrated_depth else None
        if self.calibrated_depth is not None and not self.calibrated_depth.is_dir():
            raise DataError(f"{self.calibrated_depth}: calibrated depth folder not found")
        self.skip_bad = skip_bad

    @property
    def few_shot_count(self) -> int:
        """The paper's number of mapping frames for this scene (20 for unknown scenes)."""
        return SEVEN_SCENES_FEW_SHOT.get(self.scene, 20)

    def sequences(self, split: str) -> list[str]:
        """Sequence folder names (``seq-NN``) of a split, from Train/TestSplit.txt."""
        split_file = (
            self.folder / {"train": "TrainSplit.txt", "test": "TestSplit.txt"}[_check_split(split)]
        )
        try:
            text = split_file.read_text()
        except OSError as exc:
            raise DataError(f"{split_file}: split file is missing or unreadable") from exc
        seqs = []
        for line in text.split():
            m = re.fullmatch(r"sequence(\d+)", line.strip())
            if not m:
                raise DataError(f"{split_file}: cannot parse line {line!r} (want sequenceN)")
            seqs.append(f"seq-{int(m.group(1)):02d}")
        if not seqs:
            raise DataError(f"{split_file}: lists no sequences")
        return seqs

    def split(self, split: str) -> FrameList:
        """All frames of the "train" or "test" split, in sequence order."""
        specs: list[_Spec] = []
        for seq in self.sequences(split):
            seq_dir = self.folder / seq
            if not seq_dir.is_dir():
                raise DataError(f"{seq_dir}: sequence folder listed in the split is missing")
            stems = sorted(
                {p.name.split(".")[0] for p in seq_dir.glob("frame-*.color.png")},
                key=lambda s: int(s.split("-")[1]),
            )
            if not stems:
                raise DataError(f"{seq_dir}: no frame-NNNNNN.color.png files")
            for stem in stems:
                depth = seq_dir / f"{stem}.depth.png"
                if self.calibrated_depth is not None:
                    flat = self.calibrated_depth / f"{seq}-{stem}.depth.png"
                    nested = self.calibrated_depth / seq / f"{stem}.depth.png"
                    depth = nested if nested.exists() else flat
                specs.append(
                    _Spec(
                        name=f"{seq}/{stem}",
                        color=seq_dir / f"{stem}.color.png",
                        depth=depth,
                        pose=seq_dir / f"{stem}.pose.txt",
                    )
                )
        raw = not self.calibrate or self.calibrated_depth is not None
        return _build(
            specs,
            K=SEVEN_SCENES_K_RGB,
            depth_camera=None
            if raw
            else DepthCamera(SEVEN_SCENES_K_DEPTH, (480, 640), SEVEN_SCENES_DEPTH_TO_RGB),
            pose_of="rgb" if raw else "depth",
            skip_bad=self.skip_bad,
            where=f"{self.folder} ({split})",
        )

    def few_shot(self, n: int | None = None) -> list[Frame]:
        """The paper's few-shot mapping set: `n` (default: the paper's count) training frames."""
        from srcloc.data.frame import few_shot

        return few_shot(self.split("train"), n or self.few_shot_count)


class TwelveScenes:
    """12-Scenes: ``ROOT/SCENE/data/frame-NNNNNN.{color.jpg,depth.png,pose.txt}``, info.txt.

    ``split.txt``'s first line (``sequence0 [frames=..] [start=a ; end=b]``) is the test range,
    all other frames train (the DSAC++ convention). Colour images are resized to `image_size`
    (default 480x640, as in DSAC++/SRC); intrinsics come from ``info.txt`` scaled to that
    size (focal 572 without it), and depth is registered into the colour camera when
    info.txt's depth intrinsics differ from the colour ones. Frames whose pose file holds
    INF (tracking lost, a known property of the dataset) are always skipped and reported.
    """

    def __init__(
        self,
        root: str | Path,
        scene: str,
        *,
        image_size: tuple[int, int] = (480, 640),
        skip_bad: bool = False,
    ) -> None:
        self.folder = Path(root) / scene
        self.data = self.folder / "data"
        if not self.data.is_dir():
            raise DataError(f"{self.data}: 12-Scenes data folder not found")
        self.image_size = image_size
        self.skip_bad = skip_bad

    def _info(self) -> dict[str, str]:
        path = self.folder / "info.txt"
        if not path.exists():
            return {}
        out = {}
        for line in path.read_text().splitlines():
            if "=" in line:
                k, v = line.split("=", 1)
                out[k.strip()] = v.strip()
        return out

    def _cameras(self) -> tuple[np.ndarray, DepthCamera | None]:
        H, W = self.image_size
        info = self._info()
        if "m_calibrationColorIntrinsic" not in info:
            f = TWELVE_SCENES_FOCAL
            return np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]]), None
        what = self.folder / "info.txt"
        try:
            K_c = _info_matrix(info["m_calibrationColorIntrinsic"])
            Wc, Hc = int(info["m_colorWidth"]), int(info["m_colorHeight"])
            K_d = _info_matrix(info["m_calibrationDepthIntrinsic"])
            Wd, Hd = int(info["m_depthWidth"]), int(info["m_depthHeight"])
        except (KeyError, ValueError) as exc:
            raise DataError(f"{what}: cannot parse camera calibration ({exc})") from exc
        K_rgb = scale_intrinsics(K_c, (Hc, Wc), (H, W))
        if (Hd, Wd) == (H, W) and np.allclose(K_rgb, K_d, atol=1e-3):
            return K_rgb, None
        return K_rgb, DepthCamera(K_d, (Hd, Wd), np.eye(4))

    def _test_range(self) -> tuple[int, int]:
        path = self.folder / "split.txt"
        try:
            first = path.read_text().splitlines()[0]
        except (OSError, IndexError) as exc:
            raise DataError(f"{path}: split file is missing or empty") from exc
        m = re.search(r"start\s*=\s*(\d+)\s*;\s*end\s*=\s*(\d+)", first)
        if not m:
            raise DataError(f"{path}: cannot parse {first!r} (want [start=a ; end=b])")
        return int(m.group(1)), int(m.group(2))

    def split(self, split: str) -> FrameList:
        """Frames of the "train" or "test" split."""
        test = _check_split(split) == "test"
        lo, hi = self._test_range()
        stems = sorted(
            {p.name.split(".")[0] for p in self.data.glob("frame-*.color.jpg")},
            key=lambda s: int(s.split("-")[1]),
        )
        if not stems:
            raise DataError(f"{self.data}: no frame-NNNNNN.color.jpg files")
        specs, lost = [], []
        for stem in stems:
            if (lo <= int(stem.split("-")[1]) <= hi) != test:
                continue
            pose = self.data / f"{stem}.pose.txt"
            try:
                if "inf" in pose.read_text().lower():
                    lost.append((stem, f"{pose}: tracking lost (INF pose)"))
                    continue
            except OSError:
                pass  # reported as a missing pose by _build
            specs.append(
                _Spec(stem, self.data / f"{stem}.color.jpg", self.data / f"{stem}.depth.png", pose)
            )
        K_rgb, depth_camera = self._cameras()
        return _build(
            specs,
            K=K_rgb,
            depth_camera=depth_camera,
            pose_of="rgb",
            image_size=self.image_size,
            K_native=False,
            skip_bad=self.skip_bad,
            skipped=lost,
            where=f"{self.folder} ({split})",
        )


class Cambridge:
    """Cambridge Landmarks: ``ROOT/SCENE/dataset_{train,test}.txt`` + ``seqN/frameNNNNN.png``.

    Pose lines are ``seqN/frameNNNNN.png X Y Z W P Q R``: camera centre and the world-to-camera
    rotation quaternion (PoseNet convention). Images are resized to 852x480 with focal
    744.375 (DSAC++). Depth (the DSAC++ renderings) is optional: `depth_dir` (default
    ``ROOT/SCENE/depth`` if it exists) holds ``seqN/frameNNNNN.depth.png`` (uint16 mm) or
    ``.depth.tiff`` (float32 metres) at the output size.
    """

    def __init__(
        self,
        root: str | Path,
        scene: str,
        *,
        depth_dir: str | Path | None = None,
        image_size: tuple[int, int] = CAMBRIDGE_SIZE,
        focal: float = CAMBRIDGE_FOCAL,
        skip_bad: bool = False,
    ) -> None:
        self.folder = Path(root) / scene
        if not self.folder.is_dir():
            raise DataError(f"{self.folder}: Cambridge scene folder not found")
        if depth_dir is None and (self.folder / "depth").is_dir():
            depth_dir = self.folder / "depth"
        self.depth_dir = Path(depth_dir) if depth_dir is not None else None
        self.image_size = image_size
        self.focal = focal
        self.skip_bad = skip_bad

    def split(self, split: str) -> FrameList:
        """Frames of the "train" or "test" split, in file order."""
        path = self.folder / f"dataset_{_check_split(split)}.txt"
        try:
            lines = path.read_text().splitlines()
        except OSError as exc:
            raise DataError(f"{path}: pose list is missing or unreadable") from exc
        specs, bad = [], []
        for i, line in enumerate(lines):
            parts = line.split()
            if len(parts) != 8 or not parts[0].lower().endswith((".png", ".jpg")):
                continue  # the 3 header lines
            what = f"{path} line {i + 1}"
            try:
                vals = np.array([float(x) for x in parts[1:]])
                pose = pose_from_centre_quaternion(vals[:3], vals[3:], what)
            except (ValueError, DataError) as exc:
                if not self.skip_bad:
                    raise DataError(f"{what}: bad pose ({exc})") from exc
                bad.append((what, str(exc)))
                continue
            rel = Path(parts[0])
            depth = None
            if self.depth_dir is not None:
                stem = rel.with_suffix("")
                depth = self.depth_dir / f"{stem}.depth.png"
                if not depth.exists() and (self.depth_dir / f"{stem}.depth.tiff").exists():
                    depth = self.depth_dir / f"{stem}.depth.tiff"
            specs.append(_Spec(str(rel.with_suffix("")), self.folder / rel, depth, pose, what))
        if not specs and not bad:
            raise DataError(f"{path}: no image lines (want 'seqN/frameNNNNN.png X Y Z W P Q R')")
        H, W = self.image_size
        K = np.array([[self.focal, 0, W / 2], [0, self.focal, H / 2], [0, 0, 1.0]])
        return _build(
            specs,
            K=K,
            image_size=self.image_size,
            K_native=False,
            skip_bad=self.skip_bad,
            skipped=bad,
            where=f"{self.folder} ({split})",
        )


class AceLayout:
    """The ACE / DSAC* custom-data layout: ``[ROOT/{train,test}/]{rgb,poses,calibration,depth}/``.

    Files are matched by the part of their name before the first dot. ``poses/*.txt``: 4x4
    camera-to-world; ``calibration/*.txt``: one focal length (principal point at the image
    centre) or a full 3x3 K; ``depth/*.png`` (optional): uint16 mm registered to the RGB image.
    `root` may be the scene folder (with train/ and test/) or one split folder.
    """

    def __init__(self, root: str | Path, *, depth_scale: float = 1000.0, skip_bad: bool = False):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: ACE dataset folder not found")
        self.depth_scale = depth_scale
        self.skip_bad = skip_bad

    def split(self, split: str | None = None) -> FrameList:
        """Frames of "train" or "test" (or of the root itself when it is one split folder)."""
        folder = self.root if split is None else self.root / _check_split(split)
        rgb_dir = folder / "rgb"
        if not rgb_dir.is_dir():
            raise DataError(f"{rgb_dir}: ACE rgb folder not found")
        images = sorted(p for p in rgb_dir.iterdir() if p.suffix.lower() in (".png", ".jpg"))
        if not images:
            raise DataError(f"{rgb_dir}: no .png/.jpg images")

        def by_stem(sub: str) -> dict[str, Path]:
            d = folder / sub
            return {p.name.split(".")[0]: p for p in d.iterdir()} if d.is_dir() else {}

        poses, calibs, depths = by_stem("poses"), by_stem("calibration"), by_stem("depth")
        specs, Ks, bad = [], [], []
        for img in images:
            stem = img.name.split(".")[0]
            try:
                calib = calibs.get(stem)
                if calib is None:
                    raise DataError(f"{folder / 'calibration' / stem}.txt: calibration missing")
                size = _image_header(img)[0]
                K = load_intrinsics_file(calib, size)
            except DataError as exc:
                if not self.skip_bad:
                    raise
                bad.append((str(img), str(exc)))
                continue
            specs.append(
                _Spec(
                    stem,
                    img,
                    depths.get(stem, folder / "depth" / f"{stem}.depth.png") if depths else None,
                    poses.get(stem, folder / "poses" / f"{stem}.pose.txt"),
                )
            )
            Ks.append(K)
        return _build(
            specs,
            K=Ks,
            depth_scale=self.depth_scale,
            skip_bad=self.skip_bad,
            skipped=bad,
            where=str(folder),
        )


# --- helpers ---------------------------------------------------------------------------------


def scale_intrinsics(K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]):
    """K of an image resized from (H, W) `from_size` to `to_size` (pixel centres at integers)."""
    sy, sx = to_size[0] / from_size[0], to_size[1] / from_size[1]
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    return S @ np.asarray(K, dtype=np.float64)


def pose_from_centre_quaternion(centre_3, quat_wxyz, what: str = "pose") -> np.ndarray:
    """cam_to_world from a camera centre and a world-to-camera rotation quaternion (w, x, y, z)."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or abs(norm - 1.0) > 1e-2:
        raise DataError(f"{what}: quaternion norm is {norm:.4g}, not 1")
    w, x, y, z = q / norm
    R_cw = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    T = np.eye(4)
    T[:3, :3] = R_cw.T
    T[:3, 3] = np.asarray(centre_3, dtype=np.float64)
    return check_rigid(T, what)


def load_intrinsics_file(path: str | Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """A 3x3 K from a text file holding a 3x3 or 4x4 matrix, or a single focal length.

    A focal length alone puts the principal point at the image centre of `size` (H, W).
    """
    path = Path(path)
    try:
        vals = np.loadtxt(path, dtype=np.float64, ndmin=1).ravel()
    except FileNotFoundError as exc:
        raise DataError(f"{path}: intrinsics file is missing") from exc
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: unreadable intrinsics file ({exc})") from exc
    if vals.size == 1:
        if size is None:
            raise DataError(f"{path}: holds only a focal length; the image size is unknown")
        H, W = size
        f = float(vals[0])
        K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    elif vals.size == 9:
        K = vals.reshape(3, 3)
    elif vals.size == 16:
        K = vals.reshape(4, 4)[:3, :3]
    else:
        raise DataError(
            f"{path}: want a 3x3 / 4x4 matrix or one focal length, got {vals.size} numbers"
        )
    return check_intrinsics(K, str(path))


def _info_matrix(text: str) -> np.ndarray:
    vals = [float(v) for v in text.split()]
    if len(vals) != 16:
        raise ValueError(f"intrinsic has {len(vals)} numbers, want 16")
    return np.array(vals).reshape(4, 4)[:3, :3]


def _check_split(split: str) -> str:
    if split not in ("train", "test"):
        raise InputError(f"split must be 'train' or 'test', got {split!r}")
    return split


def _resolve_intrinsics(intrinsics, folder: Path, specs: list[_Spec], skip_bad: bool):
    if isinstance(intrinsics, np.ndarray) or (
        isinstance(intrinsics, Sequence) and not isinstance(intrinsics, str)
    ):
        return check_intrinsics(np.asarray(intrinsics, dtype=np.float64), "intrinsics")
    if intrinsics is None:
        for cand in (folder / "camera-intrinsics.txt", folder.parent / "camera-intrinsics.txt"):
            if cand.exists():
                intrinsics = cand
                break
        else:
            raise DataError(
                f"{folder}: no camera-intrinsics.txt here or in the parent folder; "
                "pass intrinsics= (a 3x3 K or a file)"
            )
    size = None
    for s in specs:
        try:
            size = _image_header(s.color)[0]
            break
        except DataError:
            if not skip_bad:
                break
    return load_intrinsics_file(intrinsics, size)


def _image_header(path: Path) -> tuple[tuple[int, int], str]:
    """((H, W), PIL mode) of an image, checking the file's integrity without decoding it."""
    try:
        with Image.open(path) as im:
            size, mode = (im.height, im.width), im.mode
            im.verify()
    except FileNotFoundError as exc:
        raise DataError(f"{path}: file is missing") from exc
    except Exception as exc:  # PIL raises many types for corrupt files
        raise DataError(
            f"{path}: corrupt or unreadable image ({type(exc).__name__}: {exc})"
        ) from exc
    return size, mode


class _ColorLoader:
    """Loads one colour image as RGB at `out_size` (a class, not a closure: picklable)."""

    def __init__(self, path: Path, out_size: tuple[int, int]) -> None:
        self.path, self.out_size = path, out_size

    def __call__(self) -> np.ndarray:
        img = cv2.imread(str(self.path), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"{self.path}: cannot decode image")
        if img.shape[:2] != self.out_size:
            H, W = self.out_size
            img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_depth_file(path: Path, depth_scale: float) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise DataError(f"{path}: cannot decode depth map")
    if raw.dtype == np.uint16:
        return decode_depth_png(raw, depth_scale)
    if raw.dtype == np.float32:
        out = raw.copy()
        out[~np.isfinite(out) | (out < 0)] = 0.0
        return out
    raise DataError(f"{path}: depth must be uint16 (mm) or float32 (m), got {raw.dtype}")


class _DepthLoader:
    """Loads one depth map in metres, registered to the colour camera (picklable)."""

    def __init__(self, path, depth_scale, K_rgb, out_size, depth_camera) -> None:
        self.path, self.depth_scale, self.K_rgb = path, depth_scale, K_rgb
        self.out_size, self.depth_camera = out_size, depth_camera

    def __call__(self) -> np.ndarray:
        depth = _read_depth_file(self.path, self.depth_scale)
        cam = self.depth_camera
        if cam is not None:
            return register_depth(depth, cam.K, self.K_rgb, cam.depth_to_rgb, self.out_size)
        if depth.shape != self.out_size:
            H, W = self.out_size
            depth = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
        return depth


def _build(
    specs: list[_Spec],
    *,
    K: np.ndarray | list[np.ndarray],
    depth_camera: DepthCamera | None = None,
    pose_of: str | None = None,
    depth_scale: float = 1000.0,
    image_size: tuple[int, int] | None = None,
    K_native: bool = True,
    skip_bad: bool = False,
    skipped: list[tuple[str, str]] | None = None,
    where: str = "",
) -> FrameList:
    """Validate every spec, then make lazily loading Frames; DataError or skip on the bad ones.

    `K` (one, or one per spec) is of the image as stored when `K_native`, else of the output
    (`image_size`) image already.
    """
    if pose_of is None:
        pose_of = "depth" if depth_camera is not None else "rgb"
    if pose_of not in ("rgb", "depth"):
        raise InputError(f"pose_of must be 'rgb' or 'depth', got {pose_of!r}")
    if pose_of == "depth" and depth_camera is None:
        raise InputError("pose_of='depth' needs a depth_camera (its extrinsic)")
    if depth_scale <= 0 or not math.isfinite(depth_scale):
        raise InputError(f"depth_scale must be a positive number, got {depth_scale}")
    rgb_from_depth = np.linalg.inv(depth_camera.depth_to_rgb) if pose_of == "depth" else None

    frames: list[Frame] = []
    skipped = list(skipped or [])  # what the reader itself already left out
    headers: list[tuple[int, int] | DataError] = []
    for s in specs:
        try:
            headers.append(_image_header(s.color)[0])
        except DataError as exc:
            headers.append(exc)
    sizes = [h for h in headers if not isinstance(h, DataError)]
    # The odd one out is the inconsistent frame, whichever position it has.
    common = max(set(sizes), key=sizes.count) if sizes else None
    for i, s in enumerate(specs):
        try:
            native = headers[i]
            if isinstance(native, DataError):
                raise native
            if image_size is None and native != common:
                raise DataError(
                    f"{s.color}: image is {native[1]}x{native[0]}, the others are "
                    f"{common[1]}x{common[0]} (inconsistent set)"
                )
            out_size = tuple(image_size) if image_size is not None else native
            K_i = np.asarray(K[i] if isinstance(K, list) else K, dtype=np.float64)
            if K_native and native != out_size:
                K_i = scale_intrinsics(K_i, native, out_size)
            pose = (
                load_pose_file(s.pose)
                if isinstance(s.pose, Path)
                else check_rigid(s.pose, s.pose_what or s.name)
            )
            if rgb_from_depth is not None:
                pose = pose @ rgb_from_depth
            depth = None
            if s.depth is not None:
                dsize, mode = _image_header(s.depth)
                expect = depth_camera.size if depth_camera is not None else out_size
                if mode not in ("I;16", "I;16B", "I;16L", "I", "F") and s.depth.suffix != ".tiff":
                    raise DataError(f"{s.depth}: depth must be a 16-bit PNG (mm), got mode {mode}")
                if dsize != expect and (depth_camera is not None or dsize != native):
                    raise DataError(
                        f"{s.depth}: depth map is {dsize[1]}x{dsize[0]}, expected "
                        f"{expect[1]}x{expect[0]}"
                    )
                depth = _DepthLoader(s.depth, depth_scale, K_i, out_size, depth_camera)
            frames.append(
                Frame(_ColorLoader(s.color, out_size), depth, K_i, pose, s.name, size=out_size)
            )
        except DataError as exc:
            if not skip_bad:
                raise
            skipped.append((s.name, str(exc)))
    if skipped:
        warnings.warn(
            f"{where}: skipped {len(skipped)} bad frame(s), first: {skipped[0][1]}", stacklevel=3
        )
    if not frames:
        raise DataError(f"{where}: no usable frames" + (f" ({skipped[0][1]})" if skipped else ""))
    return FrameList(frames, skipped)
