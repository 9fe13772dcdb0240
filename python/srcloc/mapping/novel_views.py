"""`novel_view`: a training view from where no mapping camera stood, warped from RGB-D frames.

The mapping frames have depth, so their pixels are coloured world points. Projected into a
virtual camera near a frame (moved and turned as a person walking on would be) with a
z-buffer, they make the image that camera would have seen, except where no frame saw the
surface: there the depth is 0, so the tree gives those pixels no label and the loss skips
them (:func:`srcloc.data.labels.label_frame`). The classifier thus trains on views off the
mapping path, with labels that come free from the tree.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from srcloc.data.frame import camera_points
from srcloc.geometry import scale_intrinsics
from srcloc.mapping.config import MapConfig

# The virtual view is splatted at this fraction of the frame size: each target pixel then
# gathers ~4 source pixels, so moving up to 2x closer leaves no cracks; the extractor
# reads the image at half resolution anyway.
_SPLAT_SCALE = 0.5
# Points within this relative depth of a pixel's nearest one are the visible surface.
_DEPTH_TOLERANCE = 0.02
# Labelled pixels keep this far (px, full size) from any hole: the extractor's features
# next to a hole describe its edge, which no real query shows.
_HOLE_MARGIN_PX = 8


def virtual_pose(cam_to_world: np.ndarray, rng: np.random.Generator, cfg: MapConfig) -> np.ndarray:
    """``cam_to_world`` moved within ±``cfg.novel_shift_m`` metres along its horizontal
    right, horizontal forward and world up (z) axes, then turned within
    ±``cfg.novel_yaw_deg`` degrees about the world vertical and a third of that in pitch.
    Draws the three shifts, the yaw and the pitch from ``rng``, in that order."""
    T = np.asarray(cam_to_world, dtype=np.float64)
    forward = T[:3, 2].copy()
    forward[2] = 0.0
    norm = np.linalg.norm(forward)
    forward = forward / norm if norm > 1e-6 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    shift = rng.uniform(-cfg.novel_shift_m, cfg.novel_shift_m, size=3)
    yaw = math.radians(float(rng.uniform(-cfg.novel_yaw_deg, cfg.novel_yaw_deg)))
    pitch = math.radians(float(rng.uniform(-cfg.novel_yaw_deg, cfg.novel_yaw_deg)) / 3)
    Rz = np.array(
        [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    )
    # Pitch about the camera's own x axis (right), applied in the camera frame.
    Rx = np.array(
        [[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]]
    )
    out = np.eye(4)
    out[:3, :3] = Rz @ T[:3, :3] @ Rx
    out[:3, 3] = T[:3, 3] + shift[0] * right + shift[1] * forward + shift[2] * np.array([0, 0, 1.0])
    return out


def coloured_points(frame) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 3)`` float32 world points (m) and ``(N, 3)`` uint8 colours of a frame's pixels
    with depth."""
    depth = frame.depth.astype(np.float64)
    v, u = np.nonzero(depth > 0)
    T = frame.cam_to_world
    points = camera_points(frame.K, u, v, depth[v, u]) @ T[:3, :3].T + T[:3, 3]
    return points.astype(np.float32), frame.image[v, u]


def splat(
    points_N3: np.ndarray,
    colours_N3: np.ndarray,
    cam_to_world: np.ndarray,
    K_33: np.ndarray,
    size_hw: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Forward-project coloured world points into a camera with a z-buffer.

    Returns ``(image (H, W, 3) uint8, depth (H, W) float32 m)``; depth 0 (and black) where
    no point lands. Each pixel's colour averages the points within 2 % of its nearest depth.
    """
    h, w = size_hw
    # One 3x4 projection in float32: the millions of points of a few frames dominate.
    P = (np.asarray(K_33, dtype=np.float64) @ np.linalg.inv(cam_to_world)[:3]).astype(np.float32)
    uvw = points_N3.astype(np.float32, copy=False) @ P[:, :3].T + P[:, 3]
    z = uvw[:, 2]
    ahead = z > 0.05
    uvw, z, colours = uvw[ahead], z[ahead], colours_N3[ahead]
    # Rounding to the nearest pixel centre; truncation is floor once x + 0.5 >= 0.
    u, v = uvw[:, 0] / z + 0.5, uvw[:, 1] / z + 0.5
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    lin = v[inside].astype(np.int64) * w + u[inside].astype(np.int64)
    z, colours = z[inside], colours[inside]
    zbuf = np.full(h * w, np.inf, dtype=np.float32)
    np.minimum.at(zbuf, lin, z)
    visible = z <= zbuf[lin] * (1 + _DEPTH_TOLERANCE)
    lin, colours = lin[visible], colours[visible]
    count = np.bincount(lin, minlength=h * w)
    image = np.stack(
        [np.bincount(lin, weights=colours[:, c], minlength=h * w) for c in range(3)], axis=1
    )
    seen = count > 0
    image[seen] /= count[seen, None]
    depth = np.where(seen, zbuf, 0.0)
    return image.reshape(h, w, 3).round().astype(np.uint8), depth.reshape(h, w).astype(np.float32)


def nearest_frames(cam_to_world: np.ndarray, frames: Sequence, k: int) -> list[int]:
    """Indices of the ``k`` frames whose cameras are nearest to ``cam_to_world``: distance
    between centres (m) plus one minus the cosine between viewing directions."""
    centre, forward = cam_to_world[:3, 3], cam_to_world[:3, 2]
    cost = [
        float(np.linalg.norm(f.cam_to_world[:3, 3] - centre))
        + 1.0
        - float(f.cam_to_world[:3, 2] @ forward)
        for f in frames
    ]
    return [int(i) for i in np.argsort(cost, kind="stable")[:k]]


def novel_view(
    cam_to_world: np.ndarray,
    clouds: Sequence,
    K_33: np.ndarray,
    size_hw: tuple[int, int],
    name: str,
):
    """The ``size_hw`` :class:`srcloc.data.Frame` a camera at ``cam_to_world`` with ``K_33``
    would see, splatted from the coloured points ``clouds`` (one per source frame, from
    :func:`coloured_points`), e.g. those of the ``MapConfig.novel_sources`` nearest frames.

    Holes are inpainted in the image (so the extractor sees no black edges) and 0 in the
    depth, widened by ``_HOLE_MARGIN_PX`` so the pixels whose features see a hole get no
    label.
    """
    import cv2

    from srcloc.data import Frame

    h, w = size_hw
    hs, ws = round(h * _SPLAT_SCALE), round(w * _SPLAT_SCALE)
    points = np.concatenate([c[0] for c in clouds])
    colours = np.concatenate([c[1] for c in clouds])
    K_small = scale_intrinsics(K_33, (h, w), (hs, ws))
    small, depth_small = splat(points, colours, cam_to_world, K_small, (hs, ws))
    holes = (depth_small == 0).astype(np.uint8)
    if holes.any():
        small = cv2.inpaint(small, holes, 3, cv2.INPAINT_TELEA)
    image = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    depth = cv2.resize(depth_small, (w, h), interpolation=cv2.INTER_NEAREST)
    margin = 2 * _HOLE_MARGIN_PX + 1
    valid = cv2.erode((depth > 0).astype(np.uint8), np.ones((margin, margin), np.uint8))
    depth[valid == 0] = 0.0
    return Frame(image, depth, np.asarray(K_33, dtype=np.float64), cam_to_world, name)


def novel_views(frames: Sequence, rng: np.random.Generator, cfg: MapConfig) -> list:
    """``cfg.novel_views`` virtual views around each of ``frames`` (:func:`virtual_pose`),
    each splatted from its ``cfg.novel_sources`` nearest frames (:func:`novel_view`)."""
    if cfg.novel_views == 0 or not frames:
        return []
    clouds = [coloured_points(f) for f in frames]
    views = []
    for f in frames:
        for a in range(cfg.novel_views):
            pose = virtual_pose(f.cam_to_world, rng, cfg)
            near = nearest_frames(pose, frames, cfg.novel_sources)
            views.append(
                novel_view(pose, [clouds[i] for i in near], f.K, f.size, f"{f.name}#novel{a}")
            )
    return views


__all__ = [
    "coloured_points",
    "nearest_frames",
    "novel_view",
    "novel_views",
    "splat",
    "virtual_pose",
]
