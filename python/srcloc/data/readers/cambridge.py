"""Cambridge Landmarks."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from srcloc.data.frame import FrameList
from srcloc.data.readers.build import (
    _build,
    _check_split,
    _Spec,
    pose_from_centre_quaternion,
)
from srcloc.errors import DataError

CAMBRIDGE_SIZE = (480, 852)
CAMBRIDGE_FOCAL = 744.375


class Cambridge:
    """Cambridge Landmarks: ``ROOT/SCENE/dataset_{train,test}.txt`` + ``seqN/frameNNNNN.png``.

    Pose lines are ``seqN/frameNNNNN.png X Y Z W P Q R``: camera centre and the world-to-camera
    rotation quaternion (PoseNet convention). Images are resized to 852x480 with focal
    744.375 (DSAC++). Depth (the DSAC++ renderings) is optional: `depth_dir` (default
    ``ROOT/SCENE/depth`` if it exists) holds ``seqN/frameNNNNN.depth.png`` (uint16 mm) or
    ``.depth.tiff`` (float32 metres) at the output size.
    """

    def __init__(
        self,
        root: str | Path,
        scene: str,
        *,
        depth_dir: str | Path | None = None,
        image_size: tuple[int, int] = CAMBRIDGE_SIZE,
        focal: float = CAMBRIDGE_FOCAL,
        skip_bad: bool = False,
    ) -> None:
        self.folder = Path(root) / scene
        if not self.folder.is_dir():
            raise DataError(f"{self.folder}: Cambridge scene folder not found")
        if depth_dir is None and (self.folder / "depth").is_dir():
            depth_dir = self.folder / "depth"
        self.depth_dir = Path(depth_dir) if depth_dir is not None else None
        self.image_size = image_size
        self.focal = focal
        self.skip_bad = skip_bad

    def split(self, split: str) -> FrameList:
        """Frames of the "train" or "test" split, in file order."""
        path = self.folder / f"dataset_{_check_split(split)}.txt"
        try:
            lines = path.read_text().splitlines()
        except OSError as exc:
            raise DataError(f"{path}: pose list is missing or unreadable") from exc
        specs, bad = [], []
        for i, line in enumerate(lines):
            parts = line.split()
            if len(parts) != 8 or not parts[0].lower().endswith((".png", ".jpg")):
                continue  # the 3 header lines
            what = f"{path} line {i + 1}"
            try:
                vals = np.array([float(x) for x in parts[1:]])
                pose = pose_from_centre_quaternion(vals[:3], vals[3:], what)
            except (ValueError, DataError) as exc:
                if not self.skip_bad:
                    raise DataError(f"{what}: bad pose ({exc})") from exc
                bad.append((what, str(exc)))
                continue
            rel = Path(parts[0])
            depth = None
            if self.depth_dir is not None:
                stem = rel.with_suffix("")
                depth = self.depth_dir / f"{stem}.depth.png"
                if not depth.exists() and (self.depth_dir / f"{stem}.depth.tiff").exists():
                    depth = self.depth_dir / f"{stem}.depth.tiff"
            specs.append(_Spec(str(rel.with_suffix("")), self.folder / rel, depth, pose, what))
        if not specs and not bad:
            raise DataError(f"{path}: no image lines (want 'seqN/frameNNNNN.png X Y Z W P Q R')")
        H, W = self.image_size
        K = np.array([[self.focal, 0, W / 2], [0, self.focal, H / 2], [0, 0, 1.0]])
        return _build(
            specs,
            K=K,
            image_size=self.image_size,
            K_native=False,
            skip_bad=self.skip_bad,
            skipped=bad,
            where=f"{self.folder} ({split})",
        )
