"""The ACE / DSAC* custom-data layout."""

from __future__ import annotations

from pathlib import Path

from srcloc.data.frame import FrameList
from srcloc.data.readers.build import (
    _build,
    _check_split,
    _image_header,
    _Spec,
    load_intrinsics_file,
)
from srcloc.errors import DataError


class AceLayout:
    """The ACE / DSAC* custom-data layout: ``[ROOT/{train,test}/]{rgb,poses,calibration,depth}/``.

    Files are matched by the part of their name before the first dot. ``poses/*.txt``: 4x4
    camera-to-world; ``calibration/*.txt``: one focal length (principal point at the image
    centre) or a full 3x3 K; ``depth/*.png`` (optional): uint16 mm registered to the RGB image.
    `root` may be the scene folder (with train/ and test/) or one split folder.
    """

    def __init__(self, root: str | Path, *, depth_scale: float = 1000.0, skip_bad: bool = False):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: ACE dataset folder not found")
        self.depth_scale = depth_scale
        self.skip_bad = skip_bad

    def split(self, split: str | None = None) -> FrameList:
        """Frames of "train" or "test" (or of the root itself when it is one split folder)."""
        folder = self.root if split is None else self.root / _check_split(split)
        rgb_dir = folder / "rgb"
        if not rgb_dir.is_dir():
            raise DataError(f"{rgb_dir}: ACE rgb folder not found")
        images = sorted(p for p in rgb_dir.iterdir() if p.suffix.lower() in (".png", ".jpg"))
        if not images:
            raise DataError(f"{rgb_dir}: no .png/.jpg images")

        def by_stem(sub: str) -> dict[str, Path]:
            d = folder / sub
            return {p.name.split(".")[0]: p for p in d.iterdir()} if d.is_dir() else {}

        poses, calibs, depths = by_stem("poses"), by_stem("calibration"), by_stem("depth")
        specs, Ks, bad = [], [], []
        for img in images:
            stem = img.name.split(".")[0]
            try:
                calib = calibs.get(stem)
                if calib is None:
                    raise DataError(f"{folder / 'calibration' / stem}.txt: calibration missing")
                size = _image_header(img)[0]
                K = load_intrinsics_file(calib, size)
            except DataError as exc:
                if not self.skip_bad:
                    raise
                bad.append((str(img), str(exc)))
                continue
            specs.append(
                _Spec(
                    stem,
                    img,
                    depths.get(stem, folder / "depth" / f"{stem}.depth.png") if depths else None,
                    poses.get(stem, folder / "poses" / f"{stem}.pose.txt"),
                )
            )
            Ks.append(K)
        return _build(
            specs,
            K=Ks,
            depth_scale=self.depth_scale,
            skip_bad=self.skip_bad,
            skipped=bad,
            where=str(folder),
        )


# --- helpers ---------------------------------------------------------------------------------
