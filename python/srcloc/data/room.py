"""The synthetic room's geometry: textured faces of the room and of the boxes standing in
it, and the texture atlas (with its mip pyramid) that holds every face's texels.

:class:`srcloc.data.synthetic.SyntheticScene` builds its room from these and ray-casts it.
Units: metres in the world frame (z up), texels of ``TEXEL_M`` metres in the atlas.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from srcloc.data.textures import TEXEL_M, surface_texture

_PAD = 8  # texels of replicated border around each face in the atlas (bilinear/mip bleed)
MIP_LEVELS = 4  # levels of the atlas's mip pyramid, full resolution first
_ATLAS_WIDTH = 4096


@dataclass
class Face:
    """A textured rectangle: origin + s axis_s + t axis_t, 0 <= s <= size_s, 0 <= t <= size_t."""

    origin: np.ndarray
    axis_s: np.ndarray
    axis_t: np.ndarray
    normal: np.ndarray  # pointing to the visible side
    size_s: float
    size_t: float
    atlas_xy: tuple[int, int] = (0, 0)  # top-left texel of the face (inside its padding)


@dataclass
class Box:
    """A box standing on the floor, yawed about the vertical."""

    centre: np.ndarray  # (3,) world
    half: np.ndarray  # (3,) half extents in the box frame
    R: np.ndarray  # (3, 3) box-to-world rotation (yaw about z)
    faces: list[int]  # indices of its faces, ordered by (axis, sign): -x, +x, -y, +y, -z, +z


def box_face(centre, half, R, axis, side, *, inward: bool) -> Face:
    """Face (axis, side) of a box; normal inward (room) or outward (box)."""
    # Walls: s horizontal, t vertical; floor/ceiling: s along x, t along y.
    b_ax = 1 if axis == 0 else 0
    c_ax = 2 if axis < 2 else 1
    sign = 1.0 if side == 1 else -1.0
    n_local = np.zeros(3)
    n_local[axis] = -sign if inward else sign
    corner = -half.copy()
    corner[axis] = sign * half[axis]
    es = np.zeros(3)
    es[b_ax] = 1.0
    et = np.zeros(3)
    et[c_ax] = 1.0
    origin = centre + R @ corner
    return Face(origin, R @ es, R @ et, R @ n_local, 2 * half[b_ax], 2 * half[c_ax])


def random_box(rng, room) -> Box:
    """A random box against one of the four walls of a ``room`` (Lx, Ly, Lz) metres large,
    its faces not yet added (``faces`` empty)."""
    Lx, Ly, Lz = room
    half = np.array([rng.uniform(0.2, 0.6), rng.uniform(0.15, 0.45), rng.uniform(0.2, 0.75)])
    wall = rng.integers(4)
    gap = rng.uniform(0.05, 0.5)
    yaw = rng.uniform(-0.4, 0.4)
    if wall < 2:  # against the x = 0 or x = Lx wall
        x = gap + half[1] + 0.1 if wall == 0 else Lx - gap - half[1] - 0.1
        y = rng.uniform(0.9, Ly - 0.9)
        yaw += np.pi / 2
    else:
        y = gap + half[1] + 0.1 if wall == 2 else Ly - gap - half[1] - 0.1
        x = rng.uniform(0.9, Lx - 0.9)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Box(np.array([x, y, half[2]]), half, R, [])


def boxes_overlap(a: Box, b: Box) -> bool:
    """Whether two boxes' footprints (their bounding circles) come within 10 cm."""
    ra = float(np.linalg.norm(a.half[:2]))
    rb = float(np.linalg.norm(b.half[:2]))
    return float(np.linalg.norm(a.centre[:2] - b.centre[:2])) < ra + rb + 0.1


def build_atlas(faces: list[Face], rng) -> list[np.ndarray]:
    """Pack every face's texture into one atlas (shelf packing) and its mip pyramid."""
    dims = [
        (int(math.ceil(f.size_t / TEXEL_M)) + 1, int(math.ceil(f.size_s / TEXEL_M)) + 1)
        for f in faces
    ]
    order = sorted(range(len(faces)), key=lambda i: -dims[i][0])
    x = y = shelf_h = 0
    placed = {}
    for i in order:
        h, w = dims[i][0] + 2 * _PAD, dims[i][1] + 2 * _PAD
        if x + w > _ATLAS_WIDTH:
            x, y, shelf_h = 0, y + shelf_h, 0
        placed[i] = (x, y)
        x += w
        shelf_h = max(shelf_h, h)
    height = y + shelf_h
    height += (-height) % (1 << MIP_LEVELS)
    atlas = np.zeros((height, _ATLAS_WIDTH, 3), dtype=np.uint8)
    for i in range(len(faces)):  # generation order fixed by face index: seed-deterministic
        h, w = dims[i]
        tex = surface_texture(rng, h, w)
        tex = cv2.copyMakeBorder(tex, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REPLICATE)
        px, py = placed[i]
        atlas[py : py + h + 2 * _PAD, px : px + w + 2 * _PAD] = tex
        faces[i].atlas_xy = (px + _PAD, py + _PAD)
    levels = [atlas]
    for _ in range(MIP_LEVELS - 1):
        levels.append(cv2.pyrDown(levels[-1]))
    return levels
