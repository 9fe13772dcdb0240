"""Stanford 12-Scenes."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from srcloc.data.frame import FrameList
from srcloc.data.readers.build import (
    DepthCamera,
    _build,
    _check_split,
    _info_matrix,
    _Spec,
    _tracking_lost,
)
from srcloc.errors import DataError
from srcloc.geometry import scale_intrinsics

TWELVE_SCENES_FOCAL = 572.0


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
            reason = _tracking_lost(pose)
            if reason is not None:
                lost.append((stem, reason))
                continue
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
