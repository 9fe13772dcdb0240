"""The outdoor synthetic scene (issue #32): its geometry against its own depth, the sky
without depth, the distances it is seen from, determinism, and its one-line errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from srcloc.data import synthetic
from srcloc.data.frame import camera_points
from srcloc.data.outdoor import build_courtyard
from srcloc.errors import InputError

# A quarter of the demo's 480 x 640 frames, with DEFAULT_K scaled to it: renders in tens of ms.
SIZE = (120, 160)
K_SMALL = np.diag([0.25, 0.25, 1.0]) @ synthetic.DEFAULT_K


@pytest.fixture(scope="module")
def courtyard():
    """The outdoor scene of seed 0 (built once, a few seconds)."""
    return synthetic.scene(0, kind="outdoor")


def _world_points(frame) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points of the frame's pixels with depth and their (N,) flat indices."""
    v, u = np.nonzero(frame.depth > 0)
    T = frame.cam_to_world
    pts = camera_points(frame.K, u.astype(float), v.astype(float), frame.depth[v, u])
    return pts @ T[:3, :3].T + T[:3, 3], v * frame.size[1] + u


def _agreement(a, b, b_cam_to_world: np.ndarray) -> tuple[float, float]:
    """(share of a's pixels seen in b at b's depth within 2 %, median colour difference of
    a's pixels and where they land in b) when a's depth is lifted and projected into b
    posed at ``b_cam_to_world``."""
    pts, flat = _world_points(a)
    w2c = np.linalg.inv(b_cam_to_world)
    cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
    uvw = cam @ K_SMALL.T
    u, v = np.rint(uvw[:, 0] / uvw[:, 2]).astype(int), np.rint(uvw[:, 1] / uvw[:, 2]).astype(int)
    inside = (cam[:, 2] > 0) & (u >= 0) & (u < SIZE[1]) & (v >= 0) & (v < SIZE[0])
    assert inside.mean() > 0.4
    close = np.abs(b.depth[v[inside], u[inside]] - cam[inside, 2]) < 0.02 * cam[inside, 2]
    colour_a = a.image.reshape(-1, 3)[flat[inside]].astype(float)
    colour_b = b.image[v[inside], u[inside]].astype(float)
    return float(close.mean()), float(np.median(np.abs(colour_a - colour_b).mean(axis=1)))


def test_depth_lifted_into_another_view_meets_its_depth_and_colour(courtyard):
    # Two views 2.5 m and 18 deg apart on the walk: one's depth, lifted with its pose and K
    # and projected into the other, lands on the other's depth and colour wherever it is
    # not hidden there (measured: 93 %, 2.7 grey levels); a wrong pose direction, axis or
    # depth unit would fail it.
    a = courtyard.render(courtyard.pose_at(0.10), K_SMALL, SIZE)
    b = courtyard.render(courtyard.pose_at(0.15), K_SMALL, SIZE)
    close, colour = _agreement(a, b, b.cam_to_world)
    assert close > 0.85 and colour < 5.0
    # Judged with b's pose 30 cm too high (70 %, 11.7 levels), they disagree.
    T = b.cam_to_world.copy()
    T[2, 3] += 0.3
    close, colour = _agreement(a, b, T)
    assert close < 0.8 and colour > 8.0


def test_the_sky_has_no_depth_and_a_plain_gradient(courtyard):
    # Straight up from the walk (camera z along world z): no building reaches the middle.
    T = np.eye(4)
    T[:3, 3] = courtyard.pose_at(0.3)[:3, 3]
    f = courtyard.render(T, K_SMALL, SIZE)
    sky = f.depth == 0
    assert sky.mean() > 0.5 and sky[SIZE[0] // 2, SIZE[1] // 2]
    elevation = _elevations(f)[sky]
    up = np.sqrt(elevation)[:, None]
    expect = [196.0, 212.0, 228.0] + up * ([92.0, 136.0, 204.0] - np.array([196.0, 212.0, 228.0]))
    assert np.abs(f.image[sky] - expect).max() <= 1.0
    # Everything that is not sky is a surface with a finite positive depth.
    assert np.all(np.isfinite(f.depth)) and np.all(f.depth[~sky] > 0)
    # On the walk the sky is part of some views, above the facades.
    walk = [courtyard.render(T, K_SMALL, SIZE) for T in courtyard.trajectory(20)]
    shares = [float(np.mean(w.depth == 0)) for w in walk]
    assert max(shares) > 0.03 and min(shares) < 0.5
    # Rays below the horizon see the ground, unless they pass beyond its end (55 m away).
    lowest = min(float(_elevations(w)[w.depth == 0].min(initial=1.0)) for w in walk)
    assert lowest > -math.atan(1.7 / 40.0)


def _elevations(frame) -> np.ndarray:
    """(H, W) sine of each pixel ray's elevation above the horizon."""
    v, u = np.mgrid[: frame.size[0], : frame.size[1]]
    rays = np.stack([u - frame.K[0, 2], v - frame.K[1, 2], np.full(u.shape, frame.K[0, 0])], -1)
    rays = rays @ frame.cam_to_world[:3, :3].T
    return rays[..., 2] / np.linalg.norm(rays, axis=-1)


def test_the_walk_sees_facades_from_5_to_60_m_and_the_ground_from_3_m(courtyard):
    near, far, ground = [], [], []
    for T in courtyard.trajectory(20):
        f = courtyard.render(T, K_SMALL, SIZE)
        pts, _ = _world_points(f)
        dist = np.linalg.norm(pts - T[:3, 3], axis=1)
        above = pts[:, 2] > 0.05
        near.append(dist[above].min())
        far.append(dist[above].max())
        ground.append(dist[~above].min())
        # The camera stands at a pedestrian's height.
        assert T[2, 3] == pytest.approx(1.6, abs=0.1)
    assert min(near) >= 4.0 and max(far) <= 60.0 and max(far) > 30.0
    assert min(ground) >= 3.0
    # The facades cover most of what the walk sees beyond 5 m.
    assert np.median(near) > 5.0


def test_the_courtyard_is_deterministic_for_a_seed(courtyard):
    def rows(boxes):
        return np.array([np.concatenate([b.centre, b.half, b.R.ravel()]) for b in boxes])

    def boxes(seed):
        return rows(build_courtyard(np.random.default_rng([seed, 0x0D7D00])).boxes)

    np.testing.assert_array_equal(boxes(0), rows(courtyard.boxes))
    assert boxes(1).shape != boxes(0).shape or not np.allclose(boxes(1), boxes(0))
    a = synthetic.make_frames(2, 0, K=K_SMALL, size=SIZE, kind="outdoor")
    b = synthetic.make_frames(2, 0, K=K_SMALL, size=SIZE, kind="outdoor")
    assert np.array_equal(a[1].image, b[1].image) and np.array_equal(a[1].depth, b[1].depth)
    assert a[0].name == "outdoor-0-0.000000"


def test_off_path_views_move_by_metres_and_never_below_the_ground(courtyard):
    shift = 2.0
    frames = synthetic.off_path_frames(8, 0, shift_m=shift, yaw_deg=30.0, size=SIZE, kind="outdoor")
    ups = []
    for i, f in enumerate(frames):
        on = courtyard.pose_at((i + 0.37) / 8)
        move = f.cam_to_world[:3, 3] - on[:3, 3]
        assert np.linalg.norm(move) == pytest.approx(shift)
        ups.append(round(move[2] / shift))
        assert f.cam_to_world[2, 3] > 0.05
    # 2 m down from 1.6 m is below the ground: those go up instead.
    assert sorted(ups) == [0, 0, 0, 0, 1, 1, 1, 1]


def test_bad_outdoor_input_is_one_line(courtyard):
    with pytest.raises(InputError, match=r"^kind: choose from \['room', 'outdoor'\]"):
        synthetic.scene(0, kind="street")
    with pytest.raises(InputError, match="^kind: "):
        synthetic.make_frames(1, 0, kind="Outdoor")
    inside = np.eye(4)
    inside[:3, 3] = courtyard.boxes[0].centre
    below = courtyard.pose_at(0.0)
    below[2, 3] = -1.0
    for T in (inside, below):
        with pytest.raises(InputError, match="outside the free space of the outdoor$"):
            courtyard.render(T, K_SMALL, SIZE)
