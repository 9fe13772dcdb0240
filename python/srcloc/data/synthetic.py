"""Procedurally textured synthetic scenes, ray-cast from any pose: colour + metric depth.

Two kinds (:data:`SCENE_KINDS`), one renderer. The ``"room"`` (walls, floor, ceiling and
several boxes standing on the floor near the walls, :func:`srcloc.data.room.build_room`) is
textured with seeded multi-octave value noise plus thousands of random shapes, lines and
glyphs in per-surface colours, so every 8x8 pixel cell of a render holds distinctive
structure that a pretrained keypoint network (ALIKED) can describe. The ``"outdoor"``
courtyard (:func:`srcloc.data.outdoor.build_courtyard`) is buildings as boxes around a paved
square, seen from 5 to 60 m, under a sky that has no depth (0, as in Cambridge Landmarks'
rendered depth). Rendering is vectorised numpy ray casting plus mip-mapped texture look-ups
(cv2.remap). The faces, boxes and texture atlas are built by :mod:`srcloc.data.room`.

World frame: metres, z up, floor or ground at z = 0; the room spans [0, Lx] x [0, Ly] x
[0, Lz], the courtyard is centred on the origin. Cameras follow OpenCV (x right, y down,
z forward); poses are camera-to-world.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from srcloc.data.frame import Frame, check_count, check_intrinsics, check_rigid
from srcloc.data.outdoor import build_courtyard
from srcloc.data.room import MIP_LEVELS, Box, build_atlas, build_room
from srcloc.errors import InputError

DEMO_FRAMES = 20  # mapping frames of `srcloc demo` (the paper's typical few-shot count)
DEFAULT_K = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
SCENE_KINDS = ("room", "outdoor")
# Frame names start with the kind's prefix (the room's are those of before the outdoor kind).
_NAME_PREFIX = {"room": "synthetic", "outdoor": "outdoor"}
# The sky's colour at the horizon and at the zenith (RGB), for rays that hit nothing.
_SKY_HORIZON = np.array([196.0, 212.0, 228.0], dtype=np.float32)
_SKY_ZENITH = np.array([92.0, 136.0, 204.0], dtype=np.float32)


def check_kind(kind) -> str:
    """``kind`` if it is one of :data:`SCENE_KINDS`, else a one-line InputError."""
    if kind not in SCENE_KINDS:
        raise InputError(f"kind: choose from {list(SCENE_KINDS)}, got {kind!r}")
    return kind


class SyntheticScene:
    """A seeded textured scene of ``kind`` ("room" or "outdoor").
    ``render(cam_to_world)`` -> Frame with image, depth (0 where a ray sees sky), K, pose."""

    def __init__(self, seed: int = 0, kind: str = "room") -> None:
        self.seed = int(seed)
        self.kind = check_kind(kind)
        if kind == "room":
            rng = np.random.default_rng([self.seed, 0x5CE4E])
            layout = build_room(rng)
        else:
            rng = np.random.default_rng([self.seed, 0x0D7D00])
            layout = build_courtyard(rng)
        self.faces = layout.faces
        self.boxes: list[Box] = layout.boxes
        self.walk = layout.walk
        self.room = layout.room  # (Lx, Ly, Lz), None outdoors
        self.ground = layout.ground
        self.light_w, self.sun_w = layout.light_w, layout.sun_w
        self._atlas = build_atlas(self.faces, rng)
        self._origin = np.array([f.origin for f in self.faces])
        self._axis_s = np.array([f.axis_s for f in self.faces])
        self._axis_t = np.array([f.axis_t for f in self.faces])
        self._normal = np.array([f.normal for f in self.faces])
        self._size_st = np.array([[f.size_s, f.size_t] for f in self.faces])
        self._atlas_xy = np.array([f.atlas_xy for f in self.faces], dtype=np.float64)
        self._texel_m = np.array([f.texel_m for f in self.faces])

    @property
    def name_prefix(self) -> str:
        """What this kind's frame names start with: "synthetic" (room) or "outdoor"."""
        return _NAME_PREFIX[self.kind]

    # --- rendering -------------------------------------------------------------------------

    def render(
        self,
        cam_to_world: np.ndarray,
        K: np.ndarray | None = None,
        size: tuple[int, int] = (480, 640),
        *,
        name: str = "",
    ) -> Frame:
        """Ray-cast the scene from `cam_to_world`: a Frame with RGB, depth (metres along the
        camera's z; 0 where the ray hits nothing, the sky), K, pose."""
        T = check_rigid(cam_to_world, "render: cam_to_world")
        K = DEFAULT_K if K is None else check_intrinsics(K, "render: K")
        H, W = int(size[0]), int(size[1])
        if H < 8 or W < 8:
            raise InputError(f"render: size must be at least 8x8, got {size}")
        o = T[:3, 3]
        if not self.in_free_space(o):
            raise InputError(
                f"render: camera centre {o.round(3).tolist()} is outside the free space of "
                f"the {self.kind}"
            )
        d = _rays(K.tobytes(), H, W) @ T[:3, :3].T  # camera z-component 1: t is depth

        if self.room is not None:
            t_best, face_id = self._cast_room(o, d)
        else:
            t_best, face_id = self._cast_ground(o, d)
        d_norm = np.sqrt(np.einsum("ij,ij->i", d, d))
        for box in self.boxes:
            idx, t_box, f_box = self._cast_box(o, d, d_norm, box)
            closer = t_box < t_best[idx]
            t_best[idx[closer]] = t_box[closer]
            face_id[idx[closer]] = f_box[closer]

        hit = np.isfinite(t_best)
        colour = np.empty((len(t_best), 3), dtype=np.uint8)
        colour[~hit] = _sky(d[~hit] / d_norm[~hit, None])
        colour[hit] = self._shade(
            o + d[hit] * t_best[hit, None], d[hit], d_norm[hit], t_best[hit], face_id[hit], K
        )
        image = colour.reshape(H, W, 3)
        depth = np.where(hit, t_best, 0.0).reshape(H, W).astype(np.float32)
        return Frame(image, depth, K, T, name or f"{self.name_prefix}-{self.seed}")

    def in_free_space(self, p: np.ndarray) -> bool:
        """Whether a camera may stand at ``p``: more than 5 cm inside the room, or above the
        ground inside its tiles, and more than 5 cm from every box."""
        if self.room is not None:
            inside = bool(np.all((p > 0.05) & (p < self.room - 0.05)))
        else:
            x0, y0, tile_m, ids = self.ground
            extent = np.array([x0 + tile_m * ids.shape[1], y0 + tile_m * ids.shape[0]])
            inside = bool(p[2] > 0.05 and np.all(p[:2] > [x0, y0]) and np.all(p[:2] < extent))
        return inside and not self._inside_box(p)

    def _inside_box(self, p: np.ndarray) -> bool:
        for b in self.boxes:
            q = b.R.T @ (p - b.centre)
            if np.all(np.abs(q) < b.half + 0.05):
                return True
        return False

    def _cast_room(self, o, d):
        with np.errstate(divide="ignore", invalid="ignore"):
            t_max = np.where(d > 0, (self.room - o) / d, np.where(d < 0, -o / d, np.inf))
        axis = np.argmin(t_max, axis=1)
        t = t_max[np.arange(len(d)), axis]
        side = (d[np.arange(len(d)), axis] > 0).astype(np.int64)
        # build_room's first six faces are the room's, in (axis, side) order.
        return t, 2 * axis + side

    def _cast_ground(self, o, d):
        """Rays o + t d down to the ground plane inside its tiles: (t, face ids); inf and
        -1 where a ray misses it."""
        x0, y0, tile_m, ids = self.ground
        t = np.full(len(d), np.inf)
        face_id = np.full(len(d), -1, dtype=np.int64)
        down = np.flatnonzero(d[:, 2] < 0)
        t_down = -o[2] / d[down, 2]
        ix = np.floor((o[0] + t_down * d[down, 0] - x0) / tile_m).astype(np.int64)
        iy = np.floor((o[1] + t_down * d[down, 1] - y0) / tile_m).astype(np.int64)
        on = (ix >= 0) & (ix < ids.shape[1]) & (iy >= 0) & (iy < ids.shape[0])
        t[down[on]] = t_down[on]
        face_id[down[on]] = ids[iy[on], ix[on]]
        return t, face_id

    def _cast_box(self, o, d, d_norm, box: Box):
        """Rays o + t d that hit one box: (their indices, hit depths, face ids)."""
        # Only rays passing within the bounding sphere can hit: test those (a few %).
        rel = box.centre - o
        radius = float(np.linalg.norm(box.half))
        along = d @ rel / d_norm
        cand = np.flatnonzero((along > 0) & (rel @ rel - along**2 < radius**2))
        if len(cand) == 0:
            return cand, np.zeros(0), np.zeros(0, dtype=np.int64)
        ol = box.R.T @ (o - box.centre)
        dl = d[cand] @ box.R
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t1 = (-box.half - ol) * inv
            t2 = (box.half - ol) * inv
        tn = np.nan_to_num(np.minimum(t1, t2), nan=-np.inf)
        tf = np.nan_to_num(np.maximum(t1, t2), nan=np.inf)
        axis = np.argmax(tn, axis=1)
        rows = np.arange(len(cand))
        t_near = tn[rows, axis]
        ok = (t_near <= tf.min(axis=1)) & (t_near > 1e-6)
        side = (dl[rows, axis] < 0).astype(np.int64)  # entering through the far side's face
        faces = np.asarray(box.faces).reshape(3, 2)
        return cand[ok], t_near[ok], faces[axis[ok], side[ok]]

    def _shade(self, hit, d, d_norm, t, face_id, K):
        origin, axis_s, axis_t = self._origin, self._axis_s, self._axis_t
        normal, size_st, atlas_xy = self._normal, self._size_st, self._atlas_xy
        rel = hit - origin[face_id]
        s = np.einsum("ij,ij->i", rel, axis_s[face_id])
        tt = np.einsum("ij,ij->i", rel, axis_t[face_id])
        s = np.clip(s, 0.0, size_st[face_id, 0])
        tt = np.clip(tt, 0.0, size_st[face_id, 1])
        texel_m = self._texel_m[face_id]
        tex_x = atlas_xy[face_id, 0] + s / texel_m
        tex_y = atlas_xy[face_id, 1] + tt / texel_m
        n = normal[face_id]
        dist = d_norm * t
        cos_view = np.abs(np.einsum("ij,ij->i", n, d)) / d_norm
        # Texels per pixel along the surface: picks the mip level (trilinear filtering).
        f_px = math.sqrt(K[0, 0] * K[1, 1])
        footprint = dist / (f_px * np.maximum(cos_view, 0.2) * texel_m)
        level = np.clip(np.log2(np.maximum(footprint, 1e-6)), 0, MIP_LEVELS - 1)
        lo = np.floor(level).astype(np.int64)
        frac = (level - lo).astype(np.float32)
        hi = np.minimum(lo + 1, MIP_LEVELS - 1)
        albedo = np.zeros((len(t), 3), dtype=np.float32)
        for lev in range(MIP_LEVELS):
            sel = np.flatnonzero((lo == lev) | (hi == lev))
            if len(sel) == 0:
                continue
            w = np.where(lo[sel] == lev, 1 - frac[sel], 0) + np.where(hi[sel] == lev, frac[sel], 0)
            sc = 0.5**lev
            # remap wants maps under 32767 wide: fold the samples into rows of 1024.
            mx = _fold(((tex_x[sel] + 0.5) * sc - 0.5).astype(np.float32))
            my = _fold(((tex_y[sel] + 0.5) * sc - 0.5).astype(np.float32))
            out = cv2.remap(
                self._atlas[lev], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
            albedo[sel] += out.reshape(-1, 3)[: len(sel)] * w[:, None]
        if self.sun_w is not None:
            # Sunlight is parallel and does not fade; faces turned away get the sky's light.
            shade = 0.55 + 0.55 * np.clip(n @ self.sun_w, 0.0, 1.0)
        else:
            to_light = self.light_w - hit
            ldist = np.sqrt(np.einsum("ij,ij->i", to_light, to_light))
            lambert = np.clip(np.einsum("ij,ij->i", n, to_light) / ldist, 0.0, 1.0)
            shade = 0.5 + 0.65 * lambert / (1.0 + 0.04 * ldist**2)
        return np.clip(albedo * shade[:, None], 0, 255).astype(np.uint8)

    # --- camera paths ------------------------------------------------------------------------

    def pose_at(self, s: float, seed: int = 0) -> np.ndarray:
        """cam_to_world at phase `s` (period 1) of a smooth hand-held loop around the scene.

        The camera walks the scene's :class:`~srcloc.data.room.Walk`, an ellipse in the
        middle of the room at head height (in the courtyard at a pedestrian's 1.6 m), looking
        outward at the walls and boxes (façades) with slowly varying yaw, pitch and roll.
        `trajectory(n)` samples s = i / n, so trajectory(k * n)[::k] == trajectory(n): views
        between mapping frames. `seed` picks the wobble: another seed is another walk around
        the same scene, in the room up to ~0.5 m and ~40 deg away from seed 0's view at the
        same s (queries far from mapping).
        """
        rng = np.random.default_rng([self.seed, int(seed), 0x7A1])
        ph = rng.uniform(0, 2 * np.pi, size=(6, 3))
        phi = 2 * np.pi * float(s)

        def wobble(row: int, amp: float) -> float:
            k = np.array([2.0, 3.0, 5.0])
            return float(amp * np.sum(np.sin(k * phi + ph[row]) / k))

        w = self.walk
        centre = np.array(
            [
                w.centre_xy[0] + w.a * math.cos(phi) + wobble(0, w.xy_wobble_m),
                w.centre_xy[1] + w.b * math.sin(phi) + wobble(1, w.xy_wobble_m),
                w.height_m + wobble(2, w.z_wobble_m),
            ]
        )
        yaw = phi + wobble(3, w.yaw_wobble)
        pitch = w.pitch + wobble(4, w.pitch_wobble)
        roll = wobble(5, w.roll_wobble)
        fwd = np.array(
            [math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)]
        )
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        cr, sr = math.cos(roll), math.sin(roll)
        right, down = cr * right + sr * down, -sr * right + cr * down
        T = np.eye(4)
        T[:3, :3] = np.column_stack([right, down, fwd])
        T[:3, 3] = centre
        return T

    def off_path_pose(
        self,
        s: float,
        *,
        side_m: float = 0.0,
        up_m: float = 0.0,
        yaw_deg: float = 0.0,
        seed: int = 0,
    ) -> np.ndarray:
        """`pose_at(s, seed)` moved off the walk: `side_m` metres along the camera's
        horizontal right, `up_m` metres up (world z), then turned `yaw_deg` degrees about the
        world vertical through its centre (positive turns the view to the left, seen from
        above). A view from where no camera of the loop stood (`srcloc bench viewpoints`)."""
        T = self.pose_at(s, seed)
        right = T[:3, 0].copy()
        right[2] = 0.0
        right /= np.linalg.norm(right)
        a = math.radians(float(yaw_deg))
        Rz = np.array(
            [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]
        )
        out = T.copy()
        out[:3, :3] = Rz @ T[:3, :3]
        out[:3, 3] = T[:3, 3] + float(side_m) * right + np.array([0.0, 0.0, float(up_m)])
        return out

    def trajectory(self, n: int, seed: int = 0) -> list[np.ndarray]:
        """`n` cam_to_world poses evenly spaced around one loop (see `pose_at`)."""
        check_count(n, "trajectory")
        return [self.pose_at(i / n, seed) for i in range(int(n))]


def scene(seed: int = 0, kind: str = "room") -> SyntheticScene:
    """A shared SyntheticScene per seed and kind (building a room takes about a second, the
    courtyard a few)."""
    return _scene(int(seed), check_kind(kind))


@functools.lru_cache(maxsize=4)
def _scene(seed: int, kind: str) -> SyntheticScene:
    return SyntheticScene(seed, kind)


def make_frames(
    n: int,
    seed: int = 0,
    *,
    K: np.ndarray | None = None,
    size: tuple[int, int] = (480, 640),
    offset: float = 0.0,
    kind: str = "room",
) -> list[Frame]:
    """`n` rendered frames around the loop of scene `seed` of `kind`, at phases
    (i + offset) / n.

    offset=0 gives the mapping views; e.g. offset=0.5 gives views halfway between them.
    """
    sc = scene(seed, kind)
    check_count(n, "make_frames")
    return [
        sc.render(
            sc.pose_at((i + offset) / n, seed),
            K,
            size,
            name=f"{sc.name_prefix}-{seed}-{(i + offset) / n:.6f}",
        )
        for i in range(int(n))
    ]


# Frames of one loop of the walk at a video's rate: the loops are 7-8 m long, so this is a
# camera carried at ~0.75 m/s, turning ~1.4 deg a frame, filmed at 30 frames a second.
WALK_LOOP_FRAMES = 300


def walk_frames(n: int, seed: int = 0, *, start: float = 0.0) -> list[Frame]:
    """`n` consecutive frames of a video along the loop of scene `seed` from phase `start`:
    phases start + i / WALK_LOOP_FRAMES (`srcloc bench sequence`, tracking tests)."""
    check_count(n, "walk_frames")
    sc = scene(seed)
    phases = [float(start) + i / WALK_LOOP_FRAMES for i in range(int(n))]
    return [sc.render(sc.pose_at(s, seed), name=f"walk-{seed}-{s:.6f}") for s in phases]


# Direction of query i's displacement in `off_path_frames`: right, left, up, down (x, z).
_OFF_PATH_DIRECTIONS = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))


def off_path_frames(
    n: int,
    seed: int = 0,
    *,
    shift_m: float,
    yaw_deg: float,
    offset: float = 0.37,
    size: tuple[int, int] = (480, 640),
    kind: str = "room",
) -> list[Frame]:
    """`n` views of scene `seed` of `kind` at phases (i + offset) / n, displaced from the walk.

    Query i moves `shift_m` metres right, left, up or down (i mod 4) and turns `yaw_deg`
    degrees left for even i, right for odd i (so a move right always turns left). A
    displacement that would leave the scene's free space (the room, the space above the
    ground and outside the buildings) goes the opposite way.
    """
    sc = scene(seed, kind)
    check_count(n, "off_path_frames")
    frames = []
    for i in range(int(n)):
        s = (i + offset) / n
        sx, sz = _OFF_PATH_DIRECTIONS[i % 4]
        yaw = yaw_deg if i % 2 == 0 else -yaw_deg
        name = f"{sc.name_prefix}-{seed}-{s:.6f}-off{shift_m:g}m{yaw_deg:g}deg"
        try:
            T = sc.off_path_pose(s, side_m=sx * shift_m, up_m=sz * shift_m, yaw_deg=yaw, seed=seed)
            frames.append(sc.render(T, size=size, name=name))
        except InputError:
            T = sc.off_path_pose(
                s, side_m=-sx * shift_m, up_m=-sz * shift_m, yaw_deg=yaw, seed=seed
            )
            frames.append(sc.render(T, size=size, name=name))
    return frames


@functools.lru_cache(maxsize=8)
def _rays(K_bytes: bytes, H: int, W: int) -> np.ndarray:
    Kinv = np.linalg.inv(np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3))
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3) @ Kinv.T
    rays.setflags(write=False)
    return rays


def _sky(directions_N3: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 sky colour of unit ray directions: a plain gradient from the horizon's
    haze to the zenith's blue by elevation (rays below the horizon see the haze)."""
    up = np.sqrt(np.clip(directions_N3[:, 2], 0.0, 1.0))[:, None].astype(np.float32)
    return (_SKY_HORIZON + up * (_SKY_ZENITH - _SKY_HORIZON)).astype(np.uint8)


def _fold(x: np.ndarray, width: int = 1024) -> np.ndarray:
    pad = (-len(x)) % width
    return np.concatenate([x, np.zeros(pad, dtype=x.dtype)]).reshape(-1, width)
