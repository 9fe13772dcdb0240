"""Constants and pose arithmetic that every stage shares, importing only the Rust core and
the errors, so that any module may import it: the 1/8 grid's stride, the smallest query, and
the error between two poses, and K of a resized image."""

from __future__ import annotations

import math

import numpy as np

from srcloc import _core
from srcloc.errors import InputError

# Dense features, labels and the descriptor bank live on a 1/8 grid: cell (i, j) describes
# pixel (GRID_OFFSET + GRID_STRIDE * j, GRID_OFFSET + GRID_STRIDE * i). Both constants are
# the Rust query core's (query_core::GRID_STRIDE, MIN_QUERY_SIDE_PX), their one source.
GRID_STRIDE: int = _core.GRID_STRIDE
GRID_OFFSET = GRID_STRIDE // 2
# Each side of a query must be at least this many pixels: up-sampling a thumbnail to the
# working size invents the detail the networks read.
MIN_QUERY_SIDE_PX: int = _core.MIN_QUERY_SIDE_PX


def scale_intrinsics(K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]):
    """K of an image resized from (H, W) `from_size` to `to_size` (pixel centres at integers)."""
    sy, sx = to_size[0] / from_size[0], to_size[1] / from_size[1]
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    return S @ np.asarray(K, dtype=np.float64)


def pose_errors_cm_deg(
    cam_to_world_est: np.ndarray | None, cam_to_world_gt: np.ndarray
) -> tuple[float, float]:
    """Errors of an estimated pose against the ground truth, both (4, 4) camera → world with
    translations in metres: the distance between the camera centres (cm) and the angle of
    ``R_estᵀ R_gt`` (degrees); (inf, inf) when there is no estimate (``None``)."""
    if cam_to_world_est is None:
        return math.inf, math.inf
    est = np.asarray(cam_to_world_est, dtype=np.float64)
    gt = np.asarray(cam_to_world_gt, dtype=np.float64)
    for name, pose in (("cam_to_world_est", est), ("cam_to_world_gt", gt)):
        if pose.shape != (4, 4):
            raise InputError(f"{name}: must have shape (4, 4), got {pose.shape}")
    t_err_cm = 100.0 * float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))
    r_delta = est[:3, :3].T @ gt[:3, :3]
    cos_angle = np.clip((np.trace(r_delta) - 1.0) / 2.0, -1.0, 1.0)
    return t_err_cm, math.degrees(math.acos(cos_angle))


__all__ = [
    "GRID_OFFSET",
    "GRID_STRIDE",
    "MIN_QUERY_SIDE_PX",
    "pose_errors_cm_deg",
    "scale_intrinsics",
]
