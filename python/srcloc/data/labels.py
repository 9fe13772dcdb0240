"""Per-pixel region labels of training frames on the 1/8 grid (§1 step 3)."""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np

from srcloc.data.frame import Frame
from srcloc.errors import InputError
from srcloc.geometry import GRID_OFFSET, GRID_STRIDE

_CACHE_MAX = 512


def grid_shape(size: tuple[int, int]) -> tuple[int, int]:
    """(H8, W8) of the 1/8 grid of an (H, W) image: whole 8x8 cells only."""
    return size[0] // GRID_STRIDE, size[1] // GRID_STRIDE


def grid_pixels(size: tuple[int, int]) -> np.ndarray:
    """(H8, W8, 2) pixel coordinates (u, v) = (4 + 8 j, 4 + 8 i) of the grid."""
    H8, W8 = grid_shape(size)
    u = GRID_OFFSET + GRID_STRIDE * np.arange(W8)
    v = GRID_OFFSET + GRID_STRIDE * np.arange(H8)
    return np.stack(np.meshgrid(u, v), axis=-1)


def grid_world_points(frame: Frame) -> np.ndarray:
    """(H8, W8, 3) float64 world points of the grid pixels, NaN where depth is invalid."""
    depth = frame.depth
    if depth is None:
        raise InputError(f"frame {frame.name!r} has no depth to label")
    uv = grid_pixels(frame.size).astype(np.float64)
    iv = (GRID_OFFSET + GRID_STRIDE * np.arange(uv.shape[0]))[:, None]
    iu = (GRID_OFFSET + GRID_STRIDE * np.arange(uv.shape[1]))[None, :]
    z = depth[iv, iu].astype(np.float64)
    Kinv = np.linalg.inv(frame.K)
    rays = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], axis=-1) @ Kinv.T
    T = frame.cam_to_world
    pts = (rays * z[..., None]) @ T[:3, :3].T + T[:3, 3]
    pts[~(z > 0)] = np.nan
    return pts


class _LabelCache:
    """LRU of label maps keyed by (tree, frame name, frame geometry).

    An entry holds its tree, so the tree's id() cannot be reused by another tree while the
    entry lives; frame geometry (K, pose, size) is in the key so two different frames that
    share a name never collide.
    """

    def __init__(self, max_entries: int = _CACHE_MAX) -> None:
        self.max_entries = max_entries
        self._d: OrderedDict[tuple, tuple[object, np.ndarray]] = OrderedDict()

    @staticmethod
    def key(frame: Frame, tree) -> tuple:
        geo = hashlib.blake2b(
            frame.K.tobytes() + frame.cam_to_world.tobytes() + repr(frame.size).encode(),
            digest_size=16,
        ).digest()
        return (id(tree), frame.name, geo)

    def get(self, key: tuple) -> np.ndarray | None:
        hit = self._d.get(key)
        if hit is None:
            return None
        self._d.move_to_end(key)
        return hit[1]

    def put(self, key: tuple, tree, labels: np.ndarray) -> None:
        self._d[key] = (tree, labels)
        self._d.move_to_end(key)
        while len(self._d) > self.max_entries:
            self._d.popitem(last=False)

    def clear(self) -> None:
        self._d.clear()


label_cache = _LabelCache()


def label_frame(frame: Frame, tree, *, use_cache: bool = True) -> np.ndarray:
    """(n_levels, H8, W8) int64 child-index path of each grid pixel, -1 where depth is invalid.

    Level l holds the child index within its parent, as `tree.path_of` returns it.
    """
    key = _LabelCache.key(frame, tree) if use_cache else None
    if key is not None:
        hit = label_cache.get(key)
        if hit is not None:
            return hit.copy()
    pts = grid_world_points(frame)
    H8, W8 = pts.shape[:2]
    n_levels = int(tree.n_levels)
    out = np.full((n_levels, H8 * W8), -1, dtype=np.int64)
    flat = pts.reshape(-1, 3)
    valid = np.isfinite(flat[:, 0])
    if valid.any():
        path = np.asarray(tree.path_of(np.ascontiguousarray(flat[valid])), dtype=np.int64)
        if path.shape != (int(valid.sum()), n_levels):
            raise InputError(
                f"tree.path_of returned shape {path.shape}, expected "
                f"({int(valid.sum())}, {n_levels})"
            )
        out[:, valid] = path.T
    out = out.reshape(n_levels, H8, W8)
    if key is not None:
        label_cache.put(key, tree, out)
        return out.copy()
    return out


def label_frames(frames: Sequence[Frame], tree, *, use_cache: bool = True) -> np.ndarray:
    """(F, n_levels, H8, W8) int64 labels of the frames' 1/8 grids (see `label_frame`).

    All frames must share one image size. Results are cached per frame and tree.
    """
    if len(frames) == 0:
        raise InputError("label_frames: frames is empty")
    sizes = {f.size for f in frames}
    if len(sizes) != 1:
        raise InputError(f"label_frames: frames have different sizes {sorted(sizes)}")
    return np.stack([label_frame(f, tree, use_cache=use_cache) for f in frames])


def leaf_labels(labels: np.ndarray, tree) -> np.ndarray:
    """Dense leaf ids (..., H8, W8) of path labels (..., n_levels, H8, W8); -1 stays -1."""
    table = np.asarray(tree.leaf_id_table, dtype=np.int64)
    lab = np.moveaxis(np.asarray(labels), -3, -1)
    valid = np.all(lab >= 0, axis=-1)
    out = np.full(lab.shape[:-1], -1, dtype=np.int64)
    out[valid] = table[tuple(lab[valid].T)]
    return out
