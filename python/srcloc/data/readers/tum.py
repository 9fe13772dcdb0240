"""TUM RGB-D sequences: ``rgb.txt``, ``depth.txt`` and ``groundtruth.txt``, associated by time."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from srcloc.data.frame import FrameList, check_rigid
from srcloc.data.readers.build import (
    _build,
    _find_intrinsics_file,
    _first_size,
    _resolve_intrinsics,
    _rotation_from_quaternion,
    _Spec,
)
from srcloc.errors import DataError

# TUM's recommended intrinsics for the registered depth of every freiburg sequence (the ROS
# default of the Kinect's 640x480 colour camera): the per-sensor calibrations are for
# undistorted images, which the dataset does not ship.
TUM_DEFAULT_K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
TUM_DEFAULT_SIZE = (480, 640)
TUM_DEPTH_SCALE = 5000.0  # depth PNG units per metre
# associate.py's default: streams' timestamps closer than this are one moment.
TUM_MAX_DIFFERENCE_S = 0.02


def read_tum(
    folder: str | Path,
    *,
    intrinsics: str | Path | np.ndarray | None = None,
    max_difference_s: float = TUM_MAX_DIFFERENCE_S,
    depth_scale: float = TUM_DEPTH_SCALE,
    skip_bad: bool = False,
) -> FrameList:
    """Read a TUM RGB-D sequence folder (``rgbd_dataset_freiburg*``).

    ``rgb.txt`` / ``depth.txt`` list ``timestamp filename`` (``#`` comments);
    ``groundtruth.txt`` lists ``timestamp tx ty tz qx qy qz qw``: the colour camera's optical
    centre and orientation in the motion-capture world (camera-to-world, metres, unit
    quaternion with w last). Each colour image is paired with a depth image as TUM's
    ``associate.py`` does: among pairs closer than `max_difference_s` (0.02 s), closest first,
    each image used once. Its pose is interpolated at its timestamp (translation linearly,
    rotation by slerp) between the ground-truth samples just before and after it, both within
    `max_difference_s` of it (the mocap runs at 100 Hz, the camera at 30 Hz). Images with no
    depth or no ground truth so near are left out and listed in ``.skipped`` (the streams
    start and stop at different times, so every sequence has some). Depth PNGs are uint16 in
    1/5000 m, registered to colour. Intrinsics: `intrinsics` (3x3 or a file), else
    ``camera-intrinsics.txt`` in the folder or its parent, else TUM's ROS default
    (525, 525, 319.5, 239.5; 640x480 images only). Frames are named by their colour
    timestamp and ordered by it.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder")
    rgb = _read_list(folder / "rgb.txt", 1)
    depth = _read_list(folder / "depth.txt", 1)
    truth = _read_list(folder / "groundtruth.txt", 7, numbers=True)
    for _, vals, what in truth:
        _rotation_from_quaternion(np.array(vals)[[6, 3, 4, 5]], what)  # a bad line fails now
    depth_of = _associate(rgb, depth, max_difference_s)
    gt_t = np.array([t for t, _, _ in truth])
    if np.any(np.diff(gt_t) <= 0):
        raise DataError(f"{folder / 'groundtruth.txt'}: two samples have one timestamp")
    gt_vals = np.array([vals for _, vals, _ in truth])
    specs, left_out = [], []
    for i, (t, (name,), what) in enumerate(rgb):
        stem = Path(name).stem
        if i not in depth_of:
            left_out.append((stem, f"{what}: no depth image within {max_difference_s} s"))
            continue
        try:
            pose = _pose_at(t, gt_t, gt_vals, max_difference_s, what)
        except DataError as exc:
            left_out.append((stem, str(exc)))
            continue
        specs.append(_Spec(stem, folder / name, folder / depth[depth_of[i]][1][0], pose, what))
    if intrinsics is None and _find_intrinsics_file(folder) is None:
        size = _first_size(specs, skip_bad)
        if size is not None and size != TUM_DEFAULT_SIZE:
            raise DataError(
                f"{folder}: images are {size[1]}x{size[0]}; TUM's default intrinsics are for "
                "640x480: put a camera-intrinsics.txt here or pass intrinsics="
            )
        intrinsics = TUM_DEFAULT_K
    K = _resolve_intrinsics(intrinsics, folder, specs, skip_bad)
    return _build(
        specs,
        K=K,
        depth_scale=depth_scale,
        skip_bad=skip_bad,
        skipped=left_out,
        where=str(folder),
    )


def _read_list(
    path: Path, n_values: int, *, numbers: bool = False
) -> list[tuple[float, list, str]]:
    """(timestamp s, its `n_values` values (floats if `numbers`), "FILE line N") per line,
    sorted by timestamp."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError as exc:
        raise DataError(f"{path}: file is missing") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: unreadable ({exc})") from exc
    out = []
    for no, line in enumerate(lines, 1):
        parts = line.replace(",", " ").split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 1 + n_values:
            raise DataError(f"{path} line {no}: {len(parts)} fields, want {1 + n_values}")
        try:
            t = float(parts[0])
            vals = [float(v) for v in parts[1:]] if numbers else parts[1:]
        except ValueError as exc:
            raise DataError(f"{path} line {no}: not a number ({exc})") from exc
        out.append((t, vals, f"{path} line {no}"))
    if not out:
        raise DataError(f"{path}: no timestamped lines")
    return sorted(out, key=lambda row: row[0])


def _associate(first, second, max_difference_s: float) -> dict[int, int]:
    """{index in `first`: index in `second`}: associate.py's greedy matching of timestamps."""
    t2 = np.array([t for t, _, _ in second])
    pairs = []
    for i, (t, _, _) in enumerate(first):
        lo = np.searchsorted(t2, t - max_difference_s, "left")
        hi = np.searchsorted(t2, t + max_difference_s, "right")
        pairs += [
            (abs(t - t2[j]), i, j) for j in range(lo, hi) if abs(t - t2[j]) < max_difference_s
        ]
    out, used = {}, set()
    for _, i, j in sorted(pairs):
        if i not in out and j not in used:
            out[i] = j
            used.add(j)
    return out


def _pose_at(t: float, gt_t: np.ndarray, gt_vals: np.ndarray, max_gap_s: float, what: str):
    """cam_to_world at time `t`, interpolated between the bracketing ground-truth samples."""
    k = int(np.searchsorted(gt_t, t))
    if k < len(gt_t) and gt_t[k] == t:
        before = after = k
    elif 0 < k < len(gt_t) and t - gt_t[k - 1] <= max_gap_s and gt_t[k] - t <= max_gap_s:
        before, after = k - 1, k
    else:
        raise DataError(f"{what}: no ground truth on both sides within {max_gap_s} s")
    q0, q1 = (gt_vals[j, [6, 3, 4, 5]] for j in (before, after))  # (w, x, y, z)
    w = 0.0 if after == before else (t - gt_t[before]) / (gt_t[after] - gt_t[before])
    T = np.eye(4)
    T[:3, :3] = _rotation_from_quaternion(_slerp(q0, q1, w), what)
    T[:3, 3] = (1 - w) * gt_vals[before, :3] + w * gt_vals[after, :3]
    return check_rigid(T, what)


def _slerp(q0: np.ndarray, q1: np.ndarray, w: float) -> np.ndarray:
    """The unit quaternion a fraction `w` of the way from q0 to q1 on the shorter arc."""
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    dot = float(q0 @ q1)
    if dot < 0:  # q and -q are one rotation: take the shorter way
        q1, dot = -q1, -dot
    if dot > 1 - 1e-9:
        q = q0 + w * (q1 - q0)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - w) * theta) * q0 + np.sin(w * theta) * q1) / np.sin(theta)
    return q / np.linalg.norm(q)
