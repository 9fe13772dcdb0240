"""nerfstudio / ARKit captures: a ``transforms.json`` with depth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from srcloc.data.frame import FrameList, check_rigid
from srcloc.data.readers.build import _build, _intrinsics_from_corner_origin, _Spec
from srcloc.errors import DataError

# OpenGL / Blender camera axes (x right, y up, z back) to OpenCV's (x right, y down, z
# forward): cam_to_world_cv = cam_to_world_gl @ this.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
_INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
_DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")
# The camera models that are a pinhole once their distortion is zero (OPENCV is the default).
_PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")
# nerfstudio's default depth unit: millimetre PNGs (its depth_unit_scale_factor, m per unit).
NERFSTUDIO_DEPTH_UNIT_M = 1e-3


def read_nerfstudio(
    path: str | Path,
    *,
    depth_unit_m: float = NERFSTUDIO_DEPTH_UNIT_M,
    use_depth: bool = True,
    skip_bad: bool = False,
) -> FrameList:
    """Read a nerfstudio ``transforms.json`` (or the folder holding it), as ns-process-data,
    Record3D, Polycam and ARKit exporters write it.

    Intrinsics ``fl_x fl_y cx cy w h`` (and ``camera_model``, default OPENCV) are at the top
    level or per frame (a frame's override the top's); the model must be a pinhole once its
    distortion ``k1..k4, p1, p2`` is zero (all absent or 0), and the principal point is
    nerfstudio's, with the top-left pixel's centre at (0.5, 0.5): K's is 0.5 px less. Each
    frame's ``transform_matrix`` is camera-to-world in the OpenGL / Blender camera axes (x
    right, y up, z back), turned into OpenCV's by flipping y and z; its scale is the file's
    (metres for RGB-D captures). ``file_path`` and ``depth_file_path`` are relative to the
    file's folder; a depth map is a uint16 PNG in `depth_unit_m` m (nerfstudio's
    ``depth_unit_scale_factor``, 1e-3 by default; 0 = invalid), registered to its image and
    resized to it by nearest neighbour when smaller (as nerfstudio does). Frames are named
    by ``file_path`` without its suffix and sorted by it (nerfstudio's order); the file's
    train / eval lists, if any, are not read: it is one sequence.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "transforms.json"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise DataError(f"{path}: file is missing") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: not a readable JSON file ({exc})") from exc
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise DataError(f"{path}: no 'frames' list")
    if not meta["frames"]:
        raise DataError(f"{path}: 'frames' is empty")
    folder = path.parent
    specs, Ks, bad = [], [], []
    for i, frame in enumerate(meta["frames"]):
        what = f"{path} frames[{i}]"
        try:
            if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
                raise DataError(f"{what}: no 'file_path'")
            K, size = _camera({**meta, **frame}, what)
            matrix_what = f"{what} transform_matrix"
            cam_to_world_gl = check_rigid(_matrix(frame.get("transform_matrix"), what), matrix_what)
        except DataError as exc:
            if not skip_bad:
                raise
            bad.append((what, str(exc)))
            continue
        depth_rel = frame.get("depth_file_path") if use_depth else None
        specs.append(
            _Spec(
                str(Path(frame["file_path"]).with_suffix("")),
                folder / frame["file_path"],
                folder / depth_rel if isinstance(depth_rel, str) else None,
                cam_to_world_gl @ OPENGL_TO_OPENCV,
                what,
                size,
                f"{what} (w, h)",
            )
        )
        Ks.append(K)
    order = sorted(range(len(specs)), key=lambda j: specs[j].name)
    return _build(
        [specs[j] for j in order],
        K=[Ks[j] for j in order],
        depth_scale=1.0 / depth_unit_m,
        depth_resized=True,
        skip_bad=skip_bad,
        skipped=bad,
        where=str(path),
    )


def _camera(fields: dict, what: str) -> tuple[np.ndarray, tuple[int, int]]:
    """(K, (H, W)) of a frame from its own and the file's top-level fields."""
    missing = [k for k in _INTRINSICS if k not in fields]
    if missing:
        raise DataError(f"{what}: no {', '.join(missing)} (neither in the frame nor at the top)")
    model = fields.get("camera_model", "OPENCV")
    if model not in _PINHOLE_MODELS:
        raise DataError(f"{what}: camera_model {model!r} is not a pinhole model")
    try:
        fx, fy, cx, cy, w, h = (float(fields[k]) for k in _INTRINSICS)
        distortion = [float(fields.get(k, 0.0)) for k in _DISTORTION]
    except (TypeError, ValueError) as exc:
        raise DataError(f"{what}: intrinsics must be numbers ({exc})") from exc
    if any(distortion):
        raise DataError(
            f"{what}: distortion {dict(zip(_DISTORTION, distortion, strict=True))} is not "
            "zero; undistort the images first"
        )
    return _intrinsics_from_corner_origin(fx, fy, cx, cy, what), (int(h), int(w))


def _matrix(value, what: str) -> np.ndarray:
    try:
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{what}: transform_matrix is not a matrix of numbers") from exc
