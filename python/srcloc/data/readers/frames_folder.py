"""The "frames" folder layout (SUN3D, 3DMatch): ``frame-NNNNNN.color.png`` + ``.depth.png`` +
``.pose.txt``."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from srcloc.data.frame import FrameList
from srcloc.data.readers.build import (
    DepthCamera,
    _build,
    _resolve_intrinsics,
    _Spec,
)
from srcloc.errors import DataError

_FRAME_RE = re.compile(r"^(frame-\d+)\.(color\.png|color\.webp|color\.jpg|depth\.png|pose\.txt)$")
# When a frame has colour in several formats, the first of these is read (lossless before lossy).
_COLOR_PREFERENCE = (".png", ".webp", ".jpg")


def read_frames(
    folder: str | Path,
    *,
    intrinsics: str | Path | np.ndarray | None = None,
    depth_camera: DepthCamera | None = None,
    pose_of: str | None = None,
    depth_scale: float = 1000.0,
    use_depth: bool = True,
    image_size: tuple[int, int] | None = None,
    skip_bad: bool = False,
) -> FrameList:
    """Read a "frames" folder: ``frame-NNNNNN.color.png|.webp|.jpg``, ``.depth.png``, ``.pose.txt``.

    Depth PNGs are uint16 in 1/`depth_scale` m (mm by default; 0 and 65535 = invalid), poses
    are 4x4 camera-to-world in metres. `intrinsics`: a 3x3 matrix or a file (3x3, 4x4 or one
    focal length); by default ``camera-intrinsics.txt`` in the folder, else in its parent
    (3DMatch layout). Depth is taken as registered to colour unless `depth_camera` is given:
    then each depth map is re-projected into the colour camera (z-buffered) and, as
    `pose_of` defaults to "depth" in that case, poses are converted to the colour camera
    (cam_to_world_rgb = pose @ inv(depth_to_rgb)). `image_size` (H, W) resizes colour images
    (K scaled with them). Frames are ordered by their number.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder")
    groups: dict[str, dict[str, Path]] = {}
    for p in folder.iterdir():
        m = _FRAME_RE.match(p.name)
        if m:
            kind = m.group(2).split(".")[0]
            seen = groups.get(m.group(1), {}).get(kind)
            if kind == "color" and seen is not None:
                if _COLOR_PREFERENCE.index(p.suffix) > _COLOR_PREFERENCE.index(seen.suffix):
                    continue
            groups.setdefault(m.group(1), {})[kind] = p
    if not groups:
        raise DataError(f"{folder}: no frame-NNNNNN.color.png/.webp/.jpg files found")
    names = sorted(groups, key=lambda s: int(s.split("-")[1]))
    want_depth = use_depth and any("depth" in groups[n] for n in names)
    specs = []
    for n in names:
        g = groups[n]
        specs.append(
            _Spec(
                name=n,
                color=g.get("color", folder / f"{n}.color.png"),
                depth=g.get("depth", folder / f"{n}.depth.png") if want_depth else None,
                pose=g.get("pose", folder / f"{n}.pose.txt"),
            )
        )
    K = _resolve_intrinsics(intrinsics, folder, specs, skip_bad)
    return _build(
        specs,
        K=K,
        depth_camera=depth_camera,
        pose_of=pose_of,
        depth_scale=depth_scale,
        image_size=image_size,
        skip_bad=skip_bad,
        where=str(folder),
    )
