"""Fuse posed depth maps into one voxel-down-sampled, coloured world point cloud (§1 step 1)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from srcloc.data.frame import Frame
from srcloc.errors import InputError

# Voxel keys pack three signed 21-bit voxel coordinates into one int64, so np.unique sorts
# plain integers: +-2^20 voxels is +-21 km at 2 cm, far beyond any scene.
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


def _voxel_keys(points_N3: np.ndarray, voxel_m: float) -> np.ndarray:
    ijk = np.floor(points_N3 / voxel_m).astype(np.int64) + _KEY_OFFSET
    if ijk.min(initial=0) < 0 or ijk.max(initial=0) >= (1 << _KEY_BITS):
        raise InputError(f"fuse: points span more than 2^21 voxels of {voxel_m} m")
    return (ijk[:, 0] << (2 * _KEY_BITS)) | (ijk[:, 1] << _KEY_BITS) | ijk[:, 2]


def _reduce(keys: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum the rows of `vals` (N, C) per distinct key: (sorted unique keys, (U, C) sums)."""
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    starts = np.concatenate([[0], np.flatnonzero(ks[1:] != ks[:-1]) + 1])
    return ks[starts], np.add.reduceat(vals[order], starts, axis=0)


def fuse(
    frames: Sequence[Frame],
    voxel_m: float = 0.02,
    *,
    min_depth_m: float = 0.1,
    max_depth_m: float = 20.0,
    outlier_factor: float = 3.0,
    return_counts: bool = False,
):
    """World point cloud of the frames' depth maps: (points_P3 float64, colors_P3 uint8).

    Every valid depth pixel (min_depth_m < z < max_depth_m) of every frame is lifted at full
    resolution, moved to the world by cam_to_world and averaged (position and colour) per
    `voxel_m` voxel. Far outliers are dropped: voxels farther from the cloud's median than
    `outlier_factor` times the 90th-percentile distance (0 disables). With `return_counts`,
    also returns (P,) the number of pixels behind each point. Output order is deterministic.
    """
    if not isinstance(voxel_m, (int, float)) or not voxel_m > 0:
        raise InputError(f"fuse: voxel_m must be a positive number, got {voxel_m!r}")
    if len(frames) == 0:
        raise InputError("fuse: frames is empty")
    if not 0 <= min_depth_m < max_depth_m:
        raise InputError(
            f"fuse: need 0 <= min_depth_m < max_depth_m, got {min_depth_m}, {max_depth_m}"
        )
    parts_k, parts_v = [], []
    for f in frames:
        depth = f.depth
        if depth is None:
            raise InputError(f"fuse: frame {f.name!r} has no depth")
        H, W = f.size
        idx = np.flatnonzero((depth > min_depth_m) & (depth < max_depth_m))
        if len(idx) == 0:
            continue
        z = depth.ravel()[idx].astype(np.float64)
        v, u = np.divmod(idx, W)
        Kinv = np.linalg.inv(f.K)
        x = (Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]) * z
        y = (Kinv[1, 1] * v + Kinv[1, 2]) * z
        R, t = f.cam_to_world[:3, :3], f.cam_to_world[:3, 3]
        # One (N, 7) block [x y z r g b 1] so a single sort + reduceat averages everything.
        vals = np.empty((len(idx), 7))
        for r in range(3):
            vals[:, r] = R[r, 0] * x + R[r, 1] * y + R[r, 2] * z + t[r]
        vals[:, 3:6] = f.image.reshape(-1, 3)[idx]
        vals[:, 6] = 1.0
        # Reduce per frame first: a frame's pixels collapse ~10-50x, so the final merge is small.
        k, sums = _reduce(_voxel_keys(vals[:, :3], voxel_m), vals)
        parts_k.append(k)
        parts_v.append(sums)
    if not parts_k:
        raise InputError("fuse: no frame has valid depth")
    _, sums = _reduce(np.concatenate(parts_k), np.concatenate(parts_v))
    cnt = sums[:, 6]
    xyz, rgb = sums[:, :3], sums[:, 3:6]
    points = xyz / cnt[:, None]
    colors = np.clip(np.rint(rgb / cnt[:, None]), 0, 255).astype(np.uint8)
    if outlier_factor > 0 and len(points) > 10:
        dist = np.linalg.norm(points - np.median(points, axis=0), axis=1)
        keep = dist <= outlier_factor * np.percentile(dist, 90)
        points, colors, cnt = points[keep], colors[keep], cnt[keep]
    if return_counts:
        return points, colors, cnt.astype(np.int64)
    return points, colors
