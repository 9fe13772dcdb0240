"""ScanNet scans as the SensReader exports a ``.sens`` file: ``color/ depth/ pose/ intrinsic/``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from srcloc.data.frame import FrameList
from srcloc.data.readers.build import (
    DepthCamera,
    _build,
    _first_size,
    _image_header,
    _Spec,
    _tracking_lost,
    load_intrinsics_file,
)
from srcloc.errors import DataError
from srcloc.geometry import scale_intrinsics

SCANNET_DEPTH_SHIFT = 1000.0  # .sens m_depthShift: depth PNG units per metre


def read_scannet(
    folder: str | Path,
    *,
    image_size: tuple[int, int] | None = None,
    skip_bad: bool = False,
) -> FrameList:
    """Read a ScanNet scan exported by SensReader (``reader.py --export_color_images
    --export_depth_images --export_poses --export_intrinsics``).

    ``color/N.jpg`` (1296x968 in ScanNet), ``depth/N.png`` (uint16 mm, 640x480, of the depth
    camera), ``pose/N.txt`` (4x4 camera-to-world, metres) and ``intrinsic/`` with
    ``intrinsic_color.txt`` / ``intrinsic_depth.txt`` (4x4, pixel centres at integers) and
    ``extrinsic_color.txt`` / ``extrinsic_depth.txt``. Those extrinsics are the identity in
    ScanNet (the poses are of both cameras); any other is a DataError rather than a guess at
    its direction. Frames come out at `image_size`, by default the depth maps' size: colour
    is resized to it (K scaled with it) and depth registered into that colour camera
    (lifted with the depth K, projected with the colour K, z-buffered), so that every
    output pixel has its own depth measurement, which upsampling depth to the colour's
    resolution would not give. Frames whose pose holds -inf (tracking lost) are always
    left out and listed in ``.skipped``. Frames are named N and ordered by it.
    """
    folder = Path(folder)
    if not (folder / "color").is_dir():
        raise DataError(f"{folder / 'color'}: ScanNet colour folder not found")
    ids = sorted((p.stem for p in (folder / "color").glob("*.jpg") if p.stem.isdigit()), key=int)
    if not ids:
        raise DataError(f"{folder / 'color'}: no N.jpg images")
    intrinsic = folder / "intrinsic"
    for side in ("color", "depth"):
        path = intrinsic / f"extrinsic_{side}.txt"
        if path.exists() and not _is_identity(_matrix_file(path)):
            raise DataError(f"{path}: not the identity; this reader takes ScanNet's (identity)")
    specs, lost = [], []
    for n in ids:
        pose = folder / "pose" / f"{n}.txt"
        reason = _tracking_lost(pose)
        if reason is not None:
            lost.append((n, reason))
            continue
        specs.append(_Spec(n, folder / "color" / f"{n}.jpg", folder / "depth" / f"{n}.png", pose))
    if not specs:
        raise DataError(f"{folder}: no usable frames ({lost[0][1]})")
    # The sizes of the first readable files: `_build` reports the unreadable ones.
    color_size, depth_size = _first_size(specs, True), _first_depth_size(specs)
    if color_size is None or depth_size is None:
        raise DataError(f"{folder}: no readable colour image or no readable depth map")
    out_size = tuple(image_size) if image_size is not None else depth_size
    K_rgb = scale_intrinsics(
        load_intrinsics_file(intrinsic / "intrinsic_color.txt"), color_size, out_size
    )
    K_depth = load_intrinsics_file(intrinsic / "intrinsic_depth.txt")
    return _build(
        specs,
        K=K_rgb,
        depth_camera=DepthCamera(K_depth, depth_size, np.eye(4)),
        pose_of="rgb",
        depth_scale=SCANNET_DEPTH_SHIFT,
        image_size=out_size,
        K_native=False,
        skip_bad=skip_bad,
        skipped=lost,
        where=str(folder),
    )


def _is_identity(M: np.ndarray) -> bool:
    return M.shape == (4, 4) and bool(np.allclose(M, np.eye(4), atol=1e-6))


def _first_depth_size(specs: list[_Spec]) -> tuple[int, int] | None:
    for s in specs:
        try:
            return _image_header(s.depth)[0]
        except DataError:
            continue
    return None


def _matrix_file(path: Path) -> np.ndarray:
    try:
        return np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: unreadable matrix file ({exc})") from exc
