"""What the Python peer benchmarks in ``benches/`` share. Import it before anything else:
it sets ``OMP_WAIT_POLICY`` before numpy, torch or scikit-learn load an OpenMP runtime (see
``srcloc/__init__.py`` for why)."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

# The real SUN3D sample kept in the repository (docs/design.md §4).
SUN3D = Path(__file__).resolve().parents[1] / "tests" / "data" / "sun3d-office"


def timed(fn, *args, **kwargs):
    """Result, wall ms and process CPU ms (all threads): on a shared, loaded machine the
    single-thread CPU time is the better estimate of the wall time on an idle one."""
    start, cpu = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, ((time.perf_counter() - start) * 1e3, (time.process_time() - cpu) * 1e3)


def voxel_means(points_P3: np.ndarray, voxel_m: float) -> np.ndarray:
    """One mean point per occupied voxel, in voxel-key order."""
    keys = np.floor(points_P3 / voxel_m).astype(np.int64)
    keys -= keys.min(0)
    dims = keys.max(0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse, points_P3[:, a]) for a in range(3)], 1)
    return sums / counts[:, None]


def fused_sun3d(n_frames: int = 8, voxel_m: float = 0.03, stride_px: int = 4) -> np.ndarray:
    """A real fused cloud: ``n_frames`` depth maps spread over SUN3D fragment 1 (uint16 mm,
    0 invalid) lifted with K and their camera-to-world poses, then voxel means."""
    import cv2

    folder = SUN3D / "fragment-1-rgbd-frames"
    K_33 = np.loadtxt(SUN3D / "camera-intrinsics.txt")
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
