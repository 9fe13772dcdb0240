"""The outdoor synthetic scene's geometry: a paved courtyard ringed by buildings, with a
second ring of buildings seen through the streets that leave it and a few objects standing
in it, and a pedestrian's walk around it.

:class:`srcloc.data.synthetic.SyntheticScene` (kind ``"outdoor"``) builds it with
:func:`build_courtyard` and ray-casts it with the room's renderer; the sky is what a ray that
hits nothing sees (depth 0). Units: metres, z up, the courtyard centred on the origin.
"""

from __future__ import annotations

import math

import numpy as np

from srcloc.data.room import Box, Face, Layout, Walk, add_box, boxes_overlap

# The ground: square tiles (faces of one texture each) over [-GROUND_HALF_M, GROUND_HALF_M]².
GROUND_HALF_M = 55.0
TILE_M = 10.0
# Facades of the outer ring stay within this distance of the courtyard's centre, so that no
# surface a camera on the walk sees is much farther than 60 m.
OUTER_RADIUS_M = 50.0
# Objects standing in the courtyard keep this far from the walk (their bounding circles).
OBJECT_CLEARANCE_M = 5.0
# A face's texel is its nearest distance to a camera over this many metres (about 1.5 px of
# DEFAULT_K's 525 px focal length where it is nearest), within these bounds; faces that no
# camera faces get the coarsest texel, as nobody sees them.
TEXEL_PER_M = 1.0 / 350.0
FINE_TEXEL_M, FAR_TEXEL_M, UNSEEN_TEXEL_M = 0.02, 0.08, 0.5
# Where the texels are judged from: the walk, moved up to this far sideways (the off-path
# views of `srcloc bench viewpoints`), at these heights.
CAMERA_REACH_M = 5.0
CAMERA_HEIGHTS_M = (0.6, 1.6, 3.6)


def build_courtyard(rng: np.random.Generator) -> Layout:
    """A courtyard of about 48 x 35 m: a row of buildings (5-16 m high) along each side with
    streets between some, a second ring of buildings 38-50 m from the centre, up to 6
    objects (kiosks, planters, pillars, benches) at least 5 m from the walk, ground tiles,
    a sun, and an elliptic walk at 1.6 m, about 11 m from the facades and looking 7 deg up,
    whose cameras see the ground from 5 m and the farthest facades at up to 60 m."""
    hx, hy = rng.uniform(22.0, 26.0), rng.uniform(16.0, 19.0)
    walk = Walk(
        centre_xy=(0.0, 0.0),
        a=hx - 11.5,
        b=hy - 10.0,
        height_m=1.6,
        xy_wobble_m=0.6,
        z_wobble_m=0.05,
        yaw_wobble=0.35,
        pitch=0.12,
        pitch_wobble=0.08,
        roll_wobble=0.03,
    )
    buildings: list[Box] = []
    for side in range(4):
        buildings += _frontage(rng, side, hx, hy)
    for k in range(14):
        box = _outer_building(rng, k, 14)
        if box is not None and not any(_footprints_overlap(box, b, 1.0) for b in buildings):
            buildings.append(box)
    objects: list[Box] = []
    path_xy = _walk_points(walk, 0.0)
    for _ in range(40):
        if len(objects) >= 6:
            break
        box = _courtyard_object(rng, hx, hy)
        radius = float(np.linalg.norm(box.half[:2]))
        clear = np.min(np.linalg.norm(path_xy - box.centre[:2], axis=1)) - radius
        outside = (box.centre[0] / walk.a) ** 2 + (box.centre[1] / walk.b) ** 2 > 1.0
        free = not any(boxes_overlap(box, o) for o in objects)
        if clear >= OBJECT_CLEARANCE_M and outside and free:
            objects.append(box)
    faces: list[Face] = []
    n_tiles = int(round(2 * GROUND_HALF_M / TILE_M))
    ids = np.arange(n_tiles * n_tiles).reshape(n_tiles, n_tiles)
    up, east, north = np.array([0.0, 0, 1]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    for iy in range(n_tiles):
        for ix in range(n_tiles):
            origin = np.array([-GROUND_HALF_M + ix * TILE_M, -GROUND_HALF_M + iy * TILE_M, 0.0])
            faces.append(Face(origin, east, north, up, TILE_M, TILE_M, style="paving"))
    for box in buildings:
        add_box(box, faces, style="facade")
    for box in objects:
        add_box(box, faces)
    cameras = _camera_points(walk)
    for face in faces:
        face.texel_m = _texel_m(face, cameras)
    el, az = math.radians(rng.uniform(35.0, 60.0)), rng.uniform(0.0, 2 * math.pi)
    sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    ground = (-GROUND_HALF_M, -GROUND_HALF_M, TILE_M, ids)
    return Layout(faces, buildings + objects, walk, ground=ground, sun_w=sun)


def _frontage(rng: np.random.Generator, side: int, hx: float, hy: float) -> list[Box]:
    """The buildings along one side of the courtyard (0: y = -hy, 1: y = hy, 2: x = -hx,
    3: x = hx), their fronts on its edge or set back up to 1.5 m, a street of 6-10 m now and
    then between them."""
    along_half, line = (hx, hy) if side < 2 else (hy, hx)
    outward = -1.0 if side in (0, 2) else 1.0
    pos, out = -along_half, []
    while pos < along_half - 4.0:
        if out and rng.random() < 0.25:
            pos += rng.uniform(6.0, 10.0)
            continue
        width = min(rng.uniform(7.0, 15.0), along_half - pos)
        depth, height, setback = rng.uniform(6.0, 10.0), rng.uniform(5.0, 16.0), rng.uniform(0, 1.5)
        c_along, c_out = pos + width / 2, outward * (line + setback + depth / 2)
        if side < 2:
            centre, half = (c_along, c_out), (width / 2, depth / 2)
        else:
            centre, half = (c_out, c_along), (depth / 2, width / 2)
        out.append(
            Box(np.array([*centre, height / 2]), np.array([*half, height / 2]), np.eye(3), [])
        )
        pos += width + rng.uniform(0.0, 0.5)
    return out


def _outer_building(rng: np.random.Generator, k: int, n: int) -> Box | None:
    """The k-th of n buildings of the outer ring, facing the centre; None where a corner of
    its footprint would lie beyond OUTER_RADIUS_M."""
    theta = 2 * math.pi * (k + rng.uniform(-0.3, 0.3)) / n
    radius, width = rng.uniform(38.0, 42.0), rng.uniform(10.0, 18.0)
    depth, height = rng.uniform(6.0, 8.0), rng.uniform(10.0, 24.0)
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    box = Box(
        np.array([(radius + depth / 2) * c, (radius + depth / 2) * s, height / 2]),
        np.array([depth / 2, width / 2, height / 2]),
        R,
        [],
    )
    far = np.linalg.norm(_footprint_corners(box), axis=1).max()
    return box if far <= OUTER_RADIUS_M else None


def _courtyard_object(rng: np.random.Generator, hx: float, hy: float) -> Box:
    """A kiosk, planter, pillar or bench at a random place and yaw in the courtyard."""
    kind = rng.integers(4)
    if kind == 0:
        half = [rng.uniform(1.0, 1.5), rng.uniform(1.0, 1.5), rng.uniform(1.2, 1.5)]
    elif kind == 1:
        half = [rng.uniform(0.5, 1.0), rng.uniform(0.5, 1.0), rng.uniform(0.25, 0.45)]
    elif kind == 2:
        half = [rng.uniform(0.25, 0.4), rng.uniform(0.25, 0.4), rng.uniform(1.25, 2.0)]
    else:
        half = [0.9, 0.25, 0.23]
    x, y = rng.uniform(-hx + 2.0, hx - 2.0), rng.uniform(-hy + 2.0, hy - 2.0)
    yaw = rng.uniform(0.0, math.pi)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Box(np.array([x, y, half[2]]), np.array(half), R, [])


def _footprint_corners(box: Box) -> np.ndarray:
    """(4, 2) corners of a box's footprint in the world."""
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    return box.centre[:2] + (signs * box.half[:2]) @ box.R[:2, :2].T


def _footprints_overlap(a: Box, b: Box, margin_m: float) -> bool:
    """Whether the axis-aligned bounds of two footprints come within ``margin_m``
    (conservative for yawed boxes)."""
    ca, cb = _footprint_corners(a), _footprint_corners(b)
    return bool(
        np.all(ca.min(axis=0) - margin_m < cb.max(axis=0))
        and np.all(cb.min(axis=0) - margin_m < ca.max(axis=0))
    )


def _walk_points(walk: Walk, offset_m: float, n: int = 256) -> np.ndarray:
    """(n, 2) points of the walk's ellipse, moved ``offset_m`` outward (radially)."""
    phi = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    xy = np.stack([walk.a * np.cos(phi), walk.b * np.sin(phi)], axis=1)
    radial = xy / np.linalg.norm(xy, axis=1, keepdims=True)
    return np.asarray(walk.centre_xy) + xy + offset_m * radial


def _camera_points(walk: Walk) -> np.ndarray:
    """(N, 3) places a camera of the walk or of its off-path views may stand at."""
    pts = []
    for off in (-CAMERA_REACH_M, 0.0, CAMERA_REACH_M):
        xy = _walk_points(walk, off, 64)
        for z in CAMERA_HEIGHTS_M:
            pts.append(np.column_stack([xy, np.full(len(xy), z)]))
    return np.concatenate(pts)


def _texel_m(face: Face, cameras_N3: np.ndarray) -> float:
    """The face's texel: UNSEEN_TEXEL_M where every camera is behind it, else its nearest
    distance to a camera times TEXEL_PER_M, within [FINE_TEXEL_M, FAR_TEXEL_M]."""
    rel = cameras_N3 - face.origin
    if not np.any(rel @ face.normal > 0):
        return UNSEEN_TEXEL_M
    s = np.clip(rel @ face.axis_s, 0.0, face.size_s)
    t = np.clip(rel @ face.axis_t, 0.0, face.size_t)
    nearest = face.origin + s[:, None] * face.axis_s + t[:, None] * face.axis_t
    dist = float(np.min(np.linalg.norm(cameras_N3 - nearest, axis=1)))
    return float(np.clip(dist * TEXEL_PER_M, FINE_TEXEL_M, FAR_TEXEL_M))


__all__ = ["GROUND_HALF_M", "OUTER_RADIUS_M", "build_courtyard"]
