"""Shared pytest fixtures (data helper's; others may add theirs below)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

# The real SUN3D sample kept in the repository (docs/design.md §4): fragment 1 has all 50
# frames, fragment 2 its first 30; colour is lossless WebP, depth the original 16-bit PNGs.
SUN3D = Path(__file__).resolve().parent / "data" / "sun3d-office"
SUN3D_FRAGMENT1 = SUN3D / "fragment-1-rgbd-frames"


def sun3d_folder(name: str = "fragment-1-rgbd-frames") -> Path:
    """A fragment of the repository's SUN3D sample; a test failure (never a skip) if missing."""
    folder = SUN3D / name
    if not folder.is_dir():
        pytest.fail(f"the real SUN3D sample is missing: {folder} (it is part of the repository)")
    return folder


@pytest.fixture(scope="session")
def sun3d_fragment1() -> Path:
    """The real SUN3D sample, fragment 1 (50 registered RGB-D frames, "frames" layout)."""
    return sun3d_folder()


# The two mapped scenes that several test files localize in (each is mapped once a session).
SUN3D_MAP_CONFIG = {"steps": 600, "aug_views": 2, "num_threads": 2, "progress": False}


@pytest.fixture(scope="session")
def sun3d_mapped():
    """(frames, model) of SUN3D fragment 1 mapped from every 5th of its 50 frames."""
    import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
    from srcloc.data import read_frames
    from srcloc.mapping import MapConfig, map_scene

    frames = read_frames(sun3d_folder())
    return frames, map_scene(frames[::5], MapConfig(**SUN3D_MAP_CONFIG))


@pytest.fixture(scope="session")
def synthetic_mapped():
    """(mapping views, 20 unseen query views, model) of the demo's synthetic room (seed 0),
    mapped with the default MapConfig as `srcloc demo` does."""
    import srcloc  # noqa: F401
    from srcloc.data import synthetic
    from srcloc.demo import SYNTHETIC_MAPPING_FRAMES, SYNTHETIC_QUERY_OFFSET
    from srcloc.mapping import MapConfig, map_scene

    mapping = synthetic.make_frames(SYNTHETIC_MAPPING_FRAMES, seed=0)
    queries = synthetic.make_frames(20, seed=0, offset=SYNTHETIC_QUERY_OFFSET)
    for q in queries:
        q.name = f"query-{q.name}"
    return mapping, queries, map_scene(mapping, MapConfig(num_threads=2, progress=False))


@pytest.fixture(scope="session")
def synthetic_scene():
    """The shared synthetic room of seed 0."""
    from srcloc.data import synthetic

    return synthetic.scene(0)


@pytest.fixture(scope="session")
def synthetic_frames():
    """8 rendered 480x640 RGB-D frames around the loop of the seed-0 room."""
    from srcloc.data import synthetic

    return synthetic.make_frames(8, seed=0)


def tiny_map_config(width: int, steps: int, batch_size: int, crop: int, **kw) -> dict:
    """MapConfig fields of a small training run for tests that map in seconds or minutes: a
    4 x 4 tree, convolutions and MLP `width` wide, `steps` steps of `batch_size` crops of
    `crop` x `crop` cells; `kw` sets any other field."""
    return dict(
        branching=(4, 4),
        width=width,
        mlp_width=width,
        steps=steps,
        batch_size=batch_size,
        crop=(crop, crop),
        **kw,
    )


def write_frames_folder(folder: Path, frames, *, ext: str = "png", intrinsics: bool = True):
    """Write frames in the "frames" layout (uint16 mm depth, camera-to-world pose text)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        stem = folder / f"frame-{i:06d}"
        cv2.imwrite(f"{stem}.color.{ext}", cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR))
        if f.depth is not None:
            cv2.imwrite(f"{stem}.depth.png", depth_to_png(f.depth))
        np.savetxt(f"{stem}.pose.txt", f.cam_to_world)
    if intrinsics:
        np.savetxt(folder / "camera-intrinsics.txt", frames[0].K)
    return folder


def depth_to_png(depth_m: np.ndarray) -> np.ndarray:
    """Metres to uint16 millimetres (0 stays 0 = invalid)."""
    return np.clip(np.rint(depth_m * 1000.0), 0, 65535).astype(np.uint16)


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m srcloc.cli ARGS`` in a new process, its stdout and stderr kept as text."""
    return subprocess.run(
        [sys.executable, "-m", "srcloc.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_localizes(
    report, n_queries: int, median_t_cm: float, median_r_deg: float, recall_5cm_5deg: float
) -> None:
    """An :class:`srcloc.evaluation.Report` of ``n_queries`` queries with a pose for every
    one, medians under ``median_t_cm`` / ``median_r_deg`` and at least ``recall_5cm_5deg``
    of them within 5 cm / 5°."""
    assert len(report.rows) == n_queries
    assert report.failures == 0
    assert report.median_t_cm < median_t_cm
    assert report.median_r_deg < median_r_deg
    assert report.recall(5, 5) >= recall_5cm_5deg
