"""`Frame`: one posed RGB(-D) image, with lazily loaded pixels, and the checks shared by readers."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from srcloc.errors import DataError, InputError

ImageSource = np.ndarray | Callable[[], np.ndarray]
DepthSource = np.ndarray | Callable[[], np.ndarray] | None

# Dataset poses are written with ~6 significant digits, so their rotations are orthonormal only
# to ~1e-5; anything further off is a wrong file (a projection matrix, a scaled pose), not noise.
RIGID_TOL = 1e-3


def check_rigid(T: np.ndarray, what: str, *, tol: float = RIGID_TOL) -> np.ndarray:
    """Return `T` as a (4, 4) float64 rigid transform (rotation re-orthonormalised), or raise.

    `what` names the file or argument in the error message.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise DataError(f"{what}: pose must be a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise DataError(f"{what}: pose has non-finite entries")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise DataError(f"{what}: pose's last row is {T[3].tolist()}, not [0, 0, 0, 1]")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol or np.linalg.det(R) <= 0:
        raise DataError(
            f"{what}: pose is not a rigid transform (|R^T R - I| = {err:.2g}, "
            f"det R = {np.linalg.det(R):.3g})"
        )
    U, _, Vt = np.linalg.svd(R)
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def check_intrinsics(K: np.ndarray, what: str) -> np.ndarray:
    """Return `K` as a (3, 3) float64 pinhole matrix, or raise a DataError naming `what`."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise DataError(f"{what}: intrinsics must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise DataError(f"{what}: intrinsics have non-finite entries")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise DataError(f"{what}: not a pinhole matrix (need fx, fy > 0, last row [0, 0, 1])")
    return K


def camera_points(K_33: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``(N, 3)`` float64 camera-frame points (m) of pixels ``(u, v)`` (px) at depths ``z``
    (m): ``z K⁻¹ (u, v, 1)``, written out so that K's skew term is kept."""
    K = K_33
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def load_pose_file(path: Path) -> np.ndarray:
    """Read a 4x4 camera-to-world text pose file; DataError naming the file if it is bad."""
    try:
        T = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except FileNotFoundError as exc:
        raise DataError(f"{path}: pose file is missing") from exc
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: unreadable pose file ({exc})") from exc
    return check_rigid(T, str(path))


class Frame:
    """One posed image: `image` (H, W, 3) uint8 RGB, `depth` (H, W) float32 metres or None.

    `depth` is registered to the colour camera, 0 where invalid. `K` (3, 3) and `cam_to_world`
    (4, 4) belong to the colour camera. `image` and `depth` may be given as arrays or as
    loader callables; loaders run on every access (no cache), so a list of thousands of frames
    stays small in memory. `size` is (H, W) and is known without loading pixels.
    """

    __slots__ = ("name", "K", "cam_to_world", "size", "_image", "_depth")

    def __init__(
        self,
        image: ImageSource,
        depth: DepthSource,
        K: np.ndarray,
        cam_to_world: np.ndarray,
        name: str = "",
        *,
        size: tuple[int, int] | None = None,
    ) -> None:
        self.name = str(name)
        self.K = check_intrinsics(K, f"frame {name!r} K")
        self.cam_to_world = check_rigid(cam_to_world, f"frame {name!r} cam_to_world")
        if isinstance(image, np.ndarray):
            image = _check_image(image, self.name)
            size = image.shape[:2]
        elif not callable(image):
            raise InputError(f"frame {name!r}: image must be an array or a loader callable")
        elif size is None:
            raise InputError(f"frame {name!r}: a lazily loaded image needs its size=(H, W)")
        if isinstance(depth, np.ndarray):
            depth = _check_depth(depth, tuple(size), self.name)
        elif depth is not None and not callable(depth):
            raise InputError(f"frame {name!r}: depth must be an array, a loader or None")
        self.size = (int(size[0]), int(size[1]))
        self._image = image
        self._depth = depth

    @property
    def image(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        if isinstance(self._image, np.ndarray):
            return self._image
        return _check_image(self._image(), self.name, self.size)

    @property
    def depth(self) -> np.ndarray | None:
        """(H, W) float32 metres in the colour camera, 0 = invalid; None without depth."""
        if self._depth is None or isinstance(self._depth, np.ndarray):
            return self._depth
        return _check_depth(self._depth(), self.size, self.name)

    @property
    def has_depth(self) -> bool:
        return self._depth is not None

    @property
    def world_to_cam(self) -> np.ndarray:
        """(4, 4) world-to-camera (OpenCV convention, what RANSAC speaks)."""
        return np.linalg.inv(self.cam_to_world)

    def loaded(self) -> Frame:
        """A copy holding its pixels in memory (for frames reused many times, e.g. training)."""
        return Frame(self.image, self.depth, self.K, self.cam_to_world, self.name)

    def __repr__(self) -> str:
        kind = "RGB-D" if self.has_depth else "RGB"
        return f"Frame({self.name!r}, {kind}, {self.size[1]}x{self.size[0]})"


def _check_image(img: np.ndarray, name: str, size: tuple[int, int] | None = None) -> np.ndarray:
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise DataError(f"{name}: image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    if size is not None and img.shape[:2] != tuple(size):
        raise DataError(f"{name}: image is {img.shape[:2]}, expected {tuple(size)}")
    return img


def _check_depth(depth: np.ndarray, size: tuple[int, int], name: str) -> np.ndarray:
    if depth.ndim != 2 or depth.shape != tuple(size):
        raise DataError(f"{name}: depth map is {depth.shape}, expected {tuple(size)}")
    if depth.dtype != np.float32:
        depth = depth.astype(np.float32)
    return depth


class FrameList(list):
    """A list of frames that also says which frames a reader skipped and why.

    `skipped` holds (file, reason) pairs; it is empty unless the reader ran with skip_bad=True.
    """

    def __init__(self, frames: Sequence[Frame] = (), skipped: Sequence[tuple[str, str]] = ()):
        super().__init__(frames)
        self.skipped: list[tuple[str, str]] = list(skipped)


def check_frames(
    frames: Sequence[Frame],
    what: str,
    *,
    depth_for: str | None = None,
    grid_stride: int | None = None,
) -> None:
    """Raise :class:`InputError` naming ``what`` unless ``frames`` suits its use.

    Always: at least one frame. ``depth_for`` (the user, named in the message, e.g.
    "mapping"): every frame has depth. ``grid_stride``: all frames share one size whose height
    and width are multiples of it (the feature grid's stride).
    """
    if len(frames) == 0:
        raise InputError(f"{what}: no frames given")
    if grid_stride is not None:
        sizes = {tuple(f.size) for f in frames}
        if len(sizes) != 1:
            raise InputError(f"{what}: all frames must have one size, got {sorted(sizes)}")
        (h, w) = sizes.pop()
        if h % grid_stride or w % grid_stride:
            raise InputError(
                f"{what}: height and width must be multiples of {grid_stride}, got {h}x{w}"
            )
    if depth_for is not None:
        missing = [(i, f.name) for i, f in enumerate(frames) if not f.has_depth]
        if missing:
            i, name = missing[0]
            raise InputError(
                f"{what}[{i}] ({name!r}): {depth_for} needs depth "
                f"({len(missing)} frame(s) without it)"
            )


def check_count(n, what: str) -> None:
    """Raise an InputError naming `what`, the function that takes `n`, unless `n` is a
    positive integer (not a bool)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"{what}: n must be a positive integer, got {n!r}")


def few_shot(frames: Sequence[Frame], n: int) -> list[Frame]:
    """`n` frames spread uniformly over the sequence (the paper's protocol), deterministic.

    Picks indices round(linspace(0, len - 1, n)); all frames when n >= len(frames).
    """
    check_count(n, "few_shot")
    if len(frames) == 0:
        raise InputError("few_shot: frames is empty")
    if n >= len(frames):
        return list(frames)
    idx = np.round(np.linspace(0, len(frames) - 1, int(n))).astype(int)
    return [frames[i] for i in idx]
