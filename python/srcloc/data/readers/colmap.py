"""COLMAP sparse models (``cameras`` / ``images``, text or binary) with a folder of depth maps."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from srcloc.data.frame import FrameList, check_rigid
from srcloc.data.readers.build import (
    _build,
    _intrinsics_from_corner_origin,
    _rotation_from_quaternion,
    _Spec,
)
from srcloc.errors import DataError

# COLMAP's camera models: id -> (name, number of parameters) (src/colmap/sensor/models.h).
_MODELS = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
_N_PARAMS = dict(_MODELS.values())
# The models that are a pinhole when their distortion is zero: name -> how many leading
# parameters are the pinhole's (3: f, cx, cy; 4: fx, fy, cx, cy). Fisheye and FOV models
# project differently even without distortion.
_PINHOLE_PARAMS = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 3,
    "RADIAL": 3,
    "OPENCV": 4,
    "FULL_OPENCV": 4,
}
# Where a project keeps its model, tried in this order (the mapper's and image_undistorter's).
_MODEL_DIRS = (".", "sparse/0", "sparse")


def read_colmap(
    folder: str | Path,
    *,
    depth_scale: float = 1000.0,
    use_depth: bool = True,
    skip_bad: bool = False,
) -> FrameList:
    """Read a COLMAP project: a sparse model, ``images/`` and optionally ``depth/``.

    The model (``cameras.bin`` + ``images.bin``, else ``cameras.txt`` + ``images.txt``) is
    looked for in `folder`, then ``sparse/0/``, then ``sparse/``. An image line is ``IMAGE_ID
    QW QX QY QZ TX TY TZ CAMERA_ID NAME``: the world-to-camera rotation (unit quaternion) and
    translation, so cam_to_world = inv([R | t]); the images' scale is the model's (metres
    only if the model was made metric, e.g. from depth). Cameras must be pinhole-type
    (SIMPLE_PINHOLE, PINHOLE, or SIMPLE_RADIAL / RADIAL / OPENCV / FULL_OPENCV with zero
    distortion: run ``colmap image_undistorter`` first), of the size of their images;
    COLMAP's principal point puts the top-left pixel's centre at (0.5, 0.5), so K's is 0.5 px
    less. ``depth/`` holds, per image NAME, NAME with the suffix ``.png``: uint16 in
    1/`depth_scale` m (mm by default; 0 = invalid) registered to the image. Frames are named
    NAME without its suffix and ordered by NAME (the model's ids carry no order).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder")
    cameras, images = _read_model(folder)
    depth_dir = folder / "depth"
    with_depth = use_depth and depth_dir.is_dir()
    specs, Ks, bad = [], [], []
    for name in sorted(images):
        q_wxyz, t_cw, camera_id, what = images[name]
        try:
            if camera_id not in cameras:
                raise DataError(f"{what}: camera {camera_id} is not in the cameras file")
            K, size, camera_what = cameras[camera_id]
            if isinstance(K, DataError):
                raise K
            R_cw = _rotation_from_quaternion(q_wxyz, what)
            cam_to_world = np.eye(4)
            cam_to_world[:3, :3] = R_cw.T
            cam_to_world[:3, 3] = -R_cw.T @ t_cw
            cam_to_world = check_rigid(cam_to_world, what)
        except DataError as exc:
            if not skip_bad:
                raise
            bad.append((name, str(exc)))
            continue
        stem = str(Path(name).with_suffix(""))
        depth = depth_dir / Path(name).with_suffix(".png") if with_depth else None
        specs.append(
            _Spec(stem, folder / "images" / name, depth, cam_to_world, what, size, camera_what)
        )
        Ks.append(K)
    if not specs and not bad:
        raise DataError(f"{folder}: the COLMAP model has no images")
    return _build(
        specs,
        K=Ks,
        depth_scale=depth_scale,
        skip_bad=skip_bad,
        skipped=bad,
        where=str(folder),
    )


def _read_model(folder: Path):
    """({camera_id: (K or the DataError saying why not, (H, W), what)},
    {NAME: (q_wxyz, t_cw, camera_id, what)}) of the first model found."""
    for sub in _MODEL_DIRS:
        d = folder / sub
        for ext, read_cameras, read_images in (
            (".bin", _cameras_bin, _images_bin),
            (".txt", _cameras_txt, _images_txt),
        ):
            cam_path, img_path = d / f"cameras{ext}", d / f"images{ext}"
            if cam_path.exists() and img_path.exists():
                cameras = {
                    cid: _camera(model, w, h, params, f"{cam_path} camera {cid}")
                    for cid, (model, w, h, params) in read_cameras(cam_path).items()
                }
                return cameras, read_images(img_path)
    raise DataError(
        f"{folder}: no COLMAP model (cameras + images, .bin or .txt) here, in sparse/0 or sparse"
    )


def _camera(model: str, width: int, height: int, params: np.ndarray, what: str):
    """(K or the DataError that rejects the camera, (H, W), what): rejected cameras fail only
    the images that use them."""
    size = (int(height), int(width))
    n = _PINHOLE_PARAMS.get(model)
    if n is None:
        err = f"{what}: camera model {model} is not pinhole-type; undistort the images first"
        return DataError(err), size, what
    if np.any(params[n:] != 0):
        err = (
            f"{what}: {model} camera has distortion {params[n:].tolist()}; undistort the images "
            "first (colmap image_undistorter)"
        )
        return DataError(err), size, what
    fx, fy, cx, cy = (params[0], params[0], *params[1:3]) if n == 3 else params[:4]
    try:
        return _intrinsics_from_corner_origin(fx, fy, cx, cy, what), size, what
    except DataError as exc:
        return exc, size, what


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(1-based line number, text) of every line of a COLMAP text file, comments dropped."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: unreadable COLMAP file ({exc})") from exc
    return [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if not ln.startswith("#")]


def _cameras_txt(path: Path) -> dict[int, tuple[str, int, int, np.ndarray]]:
    """``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]`` lines."""
    out = {}
    for no, line in _data_lines(path):
        parts = line.split()
        if not parts:
            continue
        try:
            model = parts[1]
            if model not in _N_PARAMS:
                raise ValueError(f"unknown camera model {model!r}")
            params = np.array([float(v) for v in parts[4:]])
            if len(params) != _N_PARAMS[model]:
                raise ValueError(f"{model} takes {_N_PARAMS[model]} parameters, not {len(params)}")
            out[int(parts[0])] = (model, int(parts[2]), int(parts[3]), params)
        except (IndexError, ValueError) as exc:
            raise DataError(f"{path} line {no}: bad camera line ({exc})") from exc
    return out


def _images_txt(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, int, str]]:
    """Two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``, then its 2D
    points (which may be an empty line, so the line after an image line is always its)."""
    out = {}
    lines = iter(_data_lines(path))
    for no, line in lines:
        parts = line.split()
        if not parts:
            continue
        next(lines, None)  # the 2D points
        try:
            if len(parts) < 10:
                raise ValueError(f"{len(parts)} fields, want 10")
            vals = np.array([float(v) for v in parts[1:8]])
            name = " ".join(parts[9:])  # a NAME may hold spaces
            out[name] = (vals[:4], vals[4:], int(parts[8]), f"{path} line {no}")
        except ValueError as exc:
            raise DataError(f"{path} line {no}: bad image line ({exc})") from exc
    return out


class _Reader:
    """Little-endian fields of a COLMAP binary file; a short read is a DataError naming it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as exc:
            raise DataError(f"{path}: unreadable COLMAP file ({exc})") from exc
        self.pos = 0

    def read(self, fmt: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise DataError(f"{self.path}: truncated at byte {self.pos}")
        vals = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return vals

    def name(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise DataError(f"{self.path}: truncated at byte {self.pos} (in an image name)")
        text = self.data[self.pos : end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return text


def _cameras_bin(path: Path) -> dict[int, tuple[str, int, int, np.ndarray]]:
    """uint64 count; per camera int32 id, int32 model id, uint64 width, height, double params."""
    r = _Reader(path)
    out = {}
    for _ in range(r.read("Q")[0]):
        cid, model_id, width, height = r.read("iiQQ")
        if model_id not in _MODELS:
            raise DataError(f"{path}: camera {cid} has unknown model id {model_id}")
        model, n = _MODELS[model_id]
        out[cid] = (model, width, height, np.array(r.read("d" * n)))
    return out


def _images_bin(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, int, str]]:
    """uint64 count; per image int32 id, 4 + 3 doubles (q, t), int32 camera id, the name
    NUL-terminated, uint64 count of 2D points and 24 bytes each (x, y, point3D id)."""
    r = _Reader(path)
    out = {}
    for _ in range(r.read("Q")[0]):
        image_id, *vals, camera_id = r.read("i7di")
        name = r.name()
        n_points = r.read("Q")[0]
        r.read(f"{24 * n_points}x")
        vals = np.array(vals)
        out[name] = (vals[:4], vals[4:], camera_id, f"{path} image {image_id} ({name})")
    return out
