"""The synthetic scenes' geometry: textured faces and boxes, the camera walk of a scene
kind (:class:`Walk`, :class:`Layout`), the room (:func:`build_room`: its walls and the boxes
standing in it), and the texture atlas (with its mip pyramid) that holds every face's texels.

:class:`srcloc.data.synthetic.SyntheticScene` builds a scene kind's layout (the room here,
the courtyard in :mod:`srcloc.data.outdoor`) and ray-casts it.
Units: metres in the world frame (z up); a face's texels are ``Face.texel_m`` metres
(``TEXEL_M`` in the room).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from srcloc.data.textures import TEXEL_M, face_texture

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
    texel_m: float = TEXEL_M  # metres a texel of its texture spans
    style: str = "surface"  # its texture's kind (srcloc.data.textures.face_texture)


@dataclass
class Box:
    """A box standing on the floor, yawed about the vertical."""

    centre: np.ndarray  # (3,) world
    half: np.ndarray  # (3,) half extents in the box frame
    R: np.ndarray  # (3, 3) box-to-world rotation (yaw about z)
    faces: list[int]  # indices of its faces, ordered by (axis, sign): -x, +x, -y, +y, -z, +z


@dataclass
class Walk:
    """The loop a scene's camera walks (``SyntheticScene.pose_at``): an ellipse of half axes
    ``a``, ``b`` (m) about ``centre_xy`` at ``height_m``, looking outward, each of position,
    height, yaw, pitch and roll wobbling by its amplitude (m or rad)."""

    centre_xy: tuple[float, float]
    a: float
    b: float
    height_m: float
    xy_wobble_m: float
    z_wobble_m: float
    yaw_wobble: float
    pitch: float
    pitch_wobble: float
    roll_wobble: float


@dataclass
class Layout:
    """What a scene kind builds: its faces, boxes and walk; ``room`` (Lx, Ly, Lz) for a room
    seen from inside, or ``ground`` for an open scene (a plane z = 0 of square tiles, ray-cast
    as a plane: ``(x0, y0, tile_m, face ids (ny, nx))``, sky where a ray hits nothing);
    ``light_w`` a point light (room) or ``sun_w`` a direction towards the sun (outdoors)."""

    faces: list[Face]
    boxes: list[Box]
    walk: Walk
    room: np.ndarray | None = None
    ground: tuple[float, float, float, np.ndarray] | None = None
    light_w: np.ndarray | None = None
    sun_w: np.ndarray | None = None


def build_room(rng) -> Layout:
    """The room: a box of about 7 x 6 x 2.8 m seen from inside, up to 7 boxes against its
    walls, a light under the ceiling, and an elliptic walk at head height."""
    room = np.array([rng.uniform(6.5, 7.5), rng.uniform(5.5, 6.5), rng.uniform(2.6, 3.0)])
    faces: list[Face] = []
    # Room faces seen from inside, indexed by (axis, side): side 0 = the min plane.
    for axis in range(3):
        for side in range(2):
            faces.append(box_face(room / 2, room / 2, np.eye(3), axis, side, inward=True))
    boxes: list[Box] = []
    for _ in range(30):
        if len(boxes) >= 7:
            break
        box = random_box(rng, room)
        if all(not boxes_overlap(box, other) for other in boxes):
            add_box(box, faces)
            boxes.append(box)
    Lx, Ly, Lz = room
    walk = Walk(
        centre_xy=(Lx / 2, Ly / 2),
        a=Lx / 2 - 2.0,
        b=Ly / 2 - 1.9,
        height_m=1.45,
        xy_wobble_m=0.25,
        z_wobble_m=0.12,
        yaw_wobble=0.45,
        pitch=-0.22,
        pitch_wobble=0.25,
        roll_wobble=0.08,
    )
    return Layout(faces, boxes, walk, room=room, light_w=np.array([Lx * 0.5, Ly * 0.5, Lz - 0.2]))


def add_box(box: Box, faces: list[Face], **face_fields) -> None:
    """Append the box's six outward faces to ``faces`` (``face_fields`` set on each, e.g.
    ``texel_m``) and record their indices in ``box.faces``."""
    box.faces = []
    for axis in range(3):
        for side in range(2):
            box.faces.append(len(faces))
            face = box_face(box.centre, box.half, box.R, axis, side, inward=False)
            for k, v in face_fields.items():
                setattr(face, k, v)
            faces.append(face)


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
        (int(math.ceil(f.size_t / f.texel_m)) + 1, int(math.ceil(f.size_s / f.texel_m)) + 1)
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
        tex = face_texture(rng, h, w, faces[i].style, faces[i].texel_m)
        tex = cv2.copyMakeBorder(tex, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REPLICATE)
        px, py = placed[i]
        atlas[py : py + h + 2 * _PAD, px : px + w + 2 * _PAD] = tex
        faces[i].atlas_xy = (px + _PAD, py + _PAD)
    levels = [atlas]
    for _ in range(MIP_LEVELS - 1):
        levels.append(cv2.pyrDown(levels[-1]))
    return levels
