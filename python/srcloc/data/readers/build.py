"""What every reader shares: the depth camera, intrinsics and pose files, lazy loaders, and
`_build`, which validates a whole set of frames before any pixel is loaded."""

from __future__ import annotations

import math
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
from srcloc.geometry import scale_intrinsics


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
    size: tuple[int, int] | None = None  # (H, W) the layout's camera says the image has
    size_what: str = ""


def _rotation_from_quaternion(quat_wxyz, what: str = "pose") -> np.ndarray:
    """(3, 3) rotation of a unit Hamilton quaternion (w, x, y, z); DataError naming `what` if
    its norm is off 1 by more than 1 % (a wrong column, not rounding)."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or abs(norm - 1.0) > 1e-2:
        raise DataError(f"{what}: quaternion norm is {norm:.4g}, not 1")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_from_centre_quaternion(centre_3, quat_wxyz, what: str = "pose") -> np.ndarray:
    """cam_to_world from a camera centre and a world-to-camera rotation quaternion (w, x, y, z)."""
    R_cw = _rotation_from_quaternion(quat_wxyz, what)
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


def _intrinsics_from_corner_origin(fx, fy, cx, cy, what: str) -> np.ndarray:
    """K (pixel centres at integers, OpenCV) of a principal point given with the top-left
    pixel's centre at (0.5, 0.5), as COLMAP and nerfstudio write it: (cx, cy) - 0.5."""
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]], dtype=np.float64)
    return check_intrinsics(K, what)


def _tracking_lost(pose_path: Path) -> str | None:
    """The reason to leave a frame out when its pose file holds INF (12-Scenes, ScanNet: the
    tracker lost the camera), else None; an unreadable file is left for `_build` to report."""
    try:
        if "inf" in pose_path.read_text().lower():
            return f"{pose_path}: tracking lost (INF pose)"
    except OSError:
        pass
    return None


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
        intrinsics = _find_intrinsics_file(folder)
        if intrinsics is None:
            raise DataError(
                f"{folder}: no camera-intrinsics.txt here or in the parent folder; "
                "pass intrinsics= (a 3x3 K or a file)"
            )
    return load_intrinsics_file(intrinsics, _first_size(specs, skip_bad))


def _first_size(specs: list[_Spec], skip_bad: bool) -> tuple[int, int] | None:
    """(H, W) of the first readable colour image (of the first image unless `skip_bad`: a bad
    one is then reported by `_build`), None if there is none."""
    for s in specs:
        try:
            return _image_header(s.color)[0]
        except DataError:
            if not skip_bad:
                return None
    return None


def _find_intrinsics_file(folder: Path) -> Path | None:
    """``camera-intrinsics.txt`` in `folder`, else in its parent (3DMatch layout), or None."""
    for cand in (folder / "camera-intrinsics.txt", folder.parent / "camera-intrinsics.txt"):
        if cand.exists():
            return cand
    return None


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
    depth_resized: bool = False,
    skip_bad: bool = False,
    skipped: list[tuple[str, str]] | None = None,
    where: str = "",
) -> FrameList:
    """Validate every spec, then make lazily loading Frames; DataError or skip on the bad ones.

    `K` (one, or one per spec) is of the image as stored when `K_native`, else of the output
    (`image_size`) image already. `depth_resized` (without `depth_camera`): a depth map of
    another size than its image (registered, of the same view: nerfstudio's rule) is resized
    to it by nearest neighbour; otherwise it must have the image's size, or `depth_camera`'s.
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
            if s.size is not None and native != s.size:
                raise DataError(
                    f"{s.color}: image is {native[1]}x{native[0]}, {s.size_what} says "
                    f"{s.size[1]}x{s.size[0]}"
                )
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
                if depth_resized:
                    aspect_gap = abs(dsize[1] * native[0] / (dsize[0] * native[1]) - 1.0)
                    if aspect_gap > 0.02:
                        raise DataError(
                            f"{s.depth}: depth map is {dsize[1]}x{dsize[0]}, not of the "
                            f"{native[1]}x{native[0]} image's aspect ratio"
                        )
                elif dsize != expect and (depth_camera is not None or dsize != native):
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
