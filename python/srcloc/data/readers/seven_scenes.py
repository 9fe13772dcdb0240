"""Microsoft 7-Scenes (docs/design.md §4)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from srcloc.data.frame import Frame, FrameList
from srcloc.data.readers.build import (
    DepthCamera,
    _build,
    _check_split,
    _Spec,
)
from srcloc.errors import DataError

# 7-Scenes (docs/design.md §4): Kinect colour and depth cameras and the depth->colour extrinsic.
SEVEN_SCENES_K_RGB = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
SEVEN_SCENES_K_DEPTH = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
SEVEN_SCENES_DEPTH_TO_RGB = np.array(
    [
        [
            9.9996518012567637e-01,
            2.6765126468950343e-03,
            -7.9041012313000904e-03,
            -2.5558943178152542e-02,
        ],
        [
            -2.7409311281316700e-03,
            9.9996302803027592e-01,
            -8.1504520778013286e-03,
            1.0109636268061706e-04,
        ],
        [
            7.8819942130445332e-03,
            8.1718328771890631e-03,
            9.9993554558014031e-01,
            2.0318321729487039e-03,
        ],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
# Mapping frames per scene in the paper's few-shot protocol.
SEVEN_SCENES_FEW_SHOT = {
    "chess": 20, "fire": 10, "heads": 10, "office": 30, "pumpkin": 20, "redkitchen": 35,
    "stairs": 20,
}  # fmt: skip


class SevenScenes:
    """The original 7-Scenes layout: ``ROOT/SCENE/{TrainSplit,TestSplit}.txt``, ``seq-NN/``.

    Depth is registered to the colour camera with the Kinect calibration of docs/design.md §4 and
    poses are moved from the depth sensor to the colour camera, unless calibrated
    (already registered) depth maps are found: `calibrated_depth` names their folder
    (files ``seq-NN-frame-NNNNNN.depth.png`` or ``seq-NN/frame-NNNNNN.depth.png``), by default
    ``ROOT/SCENE/depth_cali`` if it exists. Those maps were made for the poses as given, so
    the poses are then used unchanged. ``calibrate=False`` takes depth and pose as they are.
    """

    def __init__(
        self,
        root: str | Path,
        scene: str,
        *,
        calibrate: bool = True,
        calibrated_depth: str | Path | None = None,
        skip_bad: bool = False,
    ) -> None:
        self.root = Path(root)
        self.scene = scene
        self.folder = self.root / scene
        if not self.folder.is_dir():
            raise DataError(f"{self.folder}: 7-Scenes scene folder not found")
        self.calibrate = calibrate
        if calibrated_depth is None and (self.folder / "depth_cali").is_dir():
            calibrated_depth = self.folder / "depth_cali"
        self.calibrated_depth = Path(calibrated_depth) if calibrated_depth else None
        if self.calibrated_depth is not None and not self.calibrated_depth.is_dir():
            raise DataError(f"{self.calibrated_depth}: calibrated depth folder not found")
        self.skip_bad = skip_bad

    @property
    def few_shot_count(self) -> int:
        """The paper's number of mapping frames for this scene (20 for unknown scenes)."""
        return SEVEN_SCENES_FEW_SHOT.get(self.scene, 20)

    def sequences(self, split: str) -> list[str]:
        """Sequence folder names (``seq-NN``) of a split, from Train/TestSplit.txt."""
        split_file = (
            self.folder / {"train": "TrainSplit.txt", "test": "TestSplit.txt"}[_check_split(split)]
        )
        try:
            text = split_file.read_text()
        except OSError as exc:
            raise DataError(f"{split_file}: split file is missing or unreadable") from exc
        seqs = []
        for line in text.split():
            m = re.fullmatch(r"sequence(\d+)", line.strip())
            if not m:
                raise DataError(f"{split_file}: cannot parse line {line!r} (want sequenceN)")
            seqs.append(f"seq-{int(m.group(1)):02d}")
        if not seqs:
            raise DataError(f"{split_file}: lists no sequences")
        return seqs

    def split(self, split: str) -> FrameList:
        """All frames of the "train" or "test" split, in sequence order."""
        specs: list[_Spec] = []
        for seq in self.sequences(split):
            seq_dir = self.folder / seq
            if not seq_dir.is_dir():
                raise DataError(f"{seq_dir}: sequence folder listed in the split is missing")
            stems = sorted(
                {p.name.split(".")[0] for p in seq_dir.glob("frame-*.color.png")},
                key=lambda s: int(s.split("-")[1]),
            )
            if not stems:
                raise DataError(f"{seq_dir}: no frame-NNNNNN.color.png files")
            for stem in stems:
                depth = seq_dir / f"{stem}.depth.png"
                if self.calibrated_depth is not None:
                    flat = self.calibrated_depth / f"{seq}-{stem}.depth.png"
                    nested = self.calibrated_depth / seq / f"{stem}.depth.png"
                    depth = nested if nested.exists() else flat
                specs.append(
                    _Spec(
                        name=f"{seq}/{stem}",
                        color=seq_dir / f"{stem}.color.png",
                        depth=depth,
                        pose=seq_dir / f"{stem}.pose.txt",
                    )
                )
        raw = not self.calibrate or self.calibrated_depth is not None
        return _build(
            specs,
            K=SEVEN_SCENES_K_RGB,
            depth_camera=None
            if raw
            else DepthCamera(SEVEN_SCENES_K_DEPTH, (480, 640), SEVEN_SCENES_DEPTH_TO_RGB),
            pose_of="rgb" if raw else "depth",
            skip_bad=self.skip_bad,
            where=f"{self.folder} ({split})",
        )

    def few_shot(self, n: int | None = None) -> list[Frame]:
        """The paper's few-shot mapping set: `n` (default: the paper's count) training frames."""
        from srcloc.data.frame import few_shot

        return few_shot(self.split("train"), n or self.few_shot_count)
