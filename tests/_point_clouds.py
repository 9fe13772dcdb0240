"""Point clouds for tests/test_partition.py, shared with benches/peers_partition.py (through
benches/common.py): Gaussian blobs, voxel means (a reference for the Rust voxel
down-sampling) and a real fused cloud of a SUN3D fragment. It imports numpy and OpenCV only,
not pytest or conftest, so that the benches can import it too."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def gaussian_blobs(n: int, n_blobs: int, seed: int = 0, spread_m: float = 0.15) -> np.ndarray:
    """(n, 3) points around ``n_blobs`` centres in a 6 × 5 × 3 m room."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform([0, 0, 0], [6, 5, 3], size=(n_blobs, 3))
    return centres[rng.integers(0, n_blobs, size=n)] + rng.normal(scale=spread_m, size=(n, 3))


def voxel_means(points_P3: np.ndarray, voxel_m: float) -> np.ndarray:
    """One mean point per occupied voxel, in voxel-key order."""
    keys = np.floor(points_P3 / voxel_m).astype(np.int64)
    keys -= keys.min(0)
    dims = keys.max(0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, points_P3[:, a]) for a in range(3)], 1)
    return sums / counts[:, None]


def fused_sun3d(
    folder: Path, n_frames: int = 8, voxel_m: float = 0.03, stride_px: int = 4
) -> np.ndarray:
    """A real fused cloud: ``n_frames`` depth maps spread over the SUN3D fragment ``folder``
    (uint16 mm, 0 invalid; K in ``camera-intrinsics.txt`` beside the fragment) lifted with K
    and their camera-to-world poses, then voxel means."""
    K_33 = np.loadtxt(folder.parent / "camera-intrinsics.txt")
    depth_files = sorted(folder.glob("frame-*.depth.png"))
    picks = np.linspace(0, len(depth_files) - 1, n_frames).round().astype(int)
    clouds = []
    for i in picks:
        depth = cv2.imread(str(depth_files[i]), cv2.IMREAD_UNCHANGED)[::stride_px, ::stride_px]
        depth_m = depth.astype(np.float64) / 1000.0
        v, u = np.nonzero((depth_m > 0.1) & (depth_m < 10.0))
        z = depth_m[v, u]
        x = (u * stride_px - K_33[0, 2]) * z / K_33[0, 0]
        y = (v * stride_px - K_33[1, 2]) * z / K_33[1, 1]
        cam_to_world = np.loadtxt(folder / depth_files[i].name.replace(".depth.png", ".pose.txt"))
        clouds.append(np.stack([x, y, z], 1) @ cam_to_world[:3, :3].T + cam_to_world[:3, 3])
    return voxel_means(np.concatenate(clouds), voxel_m)
