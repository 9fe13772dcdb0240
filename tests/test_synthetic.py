"""The synthetic room: exact geometry, determinism, camera path, distinctive texture."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from srcloc.data import synthetic
from srcloc.errors import InputError


def _look(centre, forward, up=(0.0, 0.0, 1.0)):
    f = np.asarray(forward, float) / np.linalg.norm(forward)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([r, np.cross(f, r), f])
    T[:3, 3] = centre
    return T


def test_depth_of_a_plane_is_exact(synthetic_scene):
    sc = synthetic_scene
    Lx, Ly, Lz = sc.room
    # Straight up from above every box: every ray ends on the ceiling, at depth Lz - z.
    T = _look([Lx / 2, Ly / 2, 1.6], [0, 0, 1], up=(0, 1, 0))
    f = sc.render(T)
    np.testing.assert_allclose(f.depth, Lz - 1.6, atol=1e-5)
    # Looking at the x = 0 wall from 1 m away, slanted by 30 deg: depth = d / (n . ray) per pixel.
    yaw = np.deg2rad(180 + 30)
    T = _look([1.0, Ly / 2, 2.3], [np.cos(yaw), np.sin(yaw), 0.0])
    f = sc.render(T, size=(120, 160), K=np.array([[130.0, 0, 80], [0, 130, 60], [0, 0, 1]]))
    rays = np.stack(np.meshgrid(np.arange(160), np.arange(120)), -1) - [80, 60]
    rays = np.concatenate([rays / 130.0, np.ones((120, 160, 1))], -1) @ T[:3, :3].T
    expect = 1.0 / -rays[..., 0]
    hits_wall = np.abs(2.3 + rays[..., 2] * expect - 1.4) < 1.2  # rays reaching the wall
    assert hits_wall.mean() > 0.5
    np.testing.assert_allclose(f.depth[hits_wall], expect[hits_wall], rtol=1e-5)


def test_render_is_deterministic_and_seeded():
    a = synthetic.make_frames(2, seed=0, size=(96, 128), K=np.diag([105.0, 105.0, 1.0]))
    b = synthetic.make_frames(2, seed=0, size=(96, 128), K=np.diag([105.0, 105.0, 1.0]))
    assert np.array_equal(a[1].image, b[1].image) and np.array_equal(a[1].depth, b[1].depth)
    other = synthetic.SyntheticScene(7)
    assert not np.allclose(other.room, synthetic.scene(0).room)


def test_trajectory_is_a_smooth_loop_in_free_space(synthetic_scene):
    sc = synthetic_scene
    fine = sc.trajectory(200)
    coarse = sc.trajectory(20)
    for i in range(20):
        np.testing.assert_allclose(fine[10 * i], coarse[i], atol=1e-12)
    for a, b in zip(fine, fine[1:] + fine[:1], strict=True):
        assert np.linalg.norm(a[:3, 3] - b[:3, 3]) < 0.1
        cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 5.0
        assert np.all(a[:3, 3] > 0.5) and np.all(a[:3, 3] < sc.room - 0.5)
    for T in coarse[::4]:
        f = sc.render(T, size=(120, 160), K=np.array([[131.25, 0, 80], [0, 131.25, 60], [0, 0, 1]]))
        assert f.depth.min() > 0.4  # never pressed against a surface


def _distinctiveness(image: np.ndarray) -> tuple[float, np.ndarray]:
    """(fraction of 8x8 cells with texture, best NCC of 24x24 grid patches elsewhere)."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    cells = gray.reshape(60, 8, 80, 8).std(axis=(1, 3))
    rng = np.random.default_rng(0)
    best = []
    for _ in range(40):
        y, x = 4 + 8 * rng.integers(3, 57), 4 + 8 * rng.integers(3, 77)
        score = cv2.matchTemplate(
            gray, gray[y - 12 : y + 12, x - 12 : x + 12], cv2.TM_CCOEFF_NORMED
        )
        score[max(0, y - 20) : y - 3, max(0, x - 20) : x - 3] = -1  # its own location +-8 px
        best.append(score.max())
    return float(np.mean(cells > 3.0)), np.array(best)


def test_every_grid_cell_is_textured_and_locally_distinctive(synthetic_frames, sun3d_fragment1):
    from srcloc.data import read_frames

    real = read_frames(sun3d_fragment1)
    real_best = np.concatenate([_distinctiveness(real[i].image)[1] for i in (0, 25)])
    for f in synthetic_frames[::3]:
        textured, best = _distinctiveness(f.image)
        assert textured > 0.98
        assert np.mean(best < 0.9) > 0.9
        # More distinctive than real indoor imagery (which has flat walls and repeated edges).
        assert np.median(best) < np.median(real_best) - 0.1


def test_bad_render_arguments():
    sc = synthetic.scene(0)
    with pytest.raises(InputError, match="outside the free space"):
        sc.render(_look([-1.0, 1.0, 1.0], [1, 0, 0]))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(InputError, match="rigid"):
        sc.render(bad)
    with pytest.raises(InputError, match="positive integer"):
        sc.trajectory(0)


def test_aliked_describes_the_room_as_well_as_real_imagery(synthetic_scene, sun3d_fragment1):
    """Nearest-neighbour descriptor matching between nearby views (docs/design.md §5 protocol)."""
    from srcloc.data import read_frames
    from srcloc.data.labels import grid_world_points
    from srcloc.models.extractor_study import nn_precision
    from srcloc.models.extractors import get_extractor
    from srcloc.threads import torch_threads

    with torch_threads(1):
        ex = get_extractor("aliked-n16")

        def precision(pairs):
            right = total = 0
            for a, b in pairs:
                r, t = nn_precision(
                    ex.extract(a.image),
                    grid_world_points(a),
                    ex.extract(b.image),
                    grid_world_points(b),
                )
                right, total = right + r, total + t
            return right / total

        sc = synthetic_scene
        # Half the spacing of 20 mapping views: where the demo's queries sit.
        syn = precision(
            [(sc.render(sc.pose_at(s)), sc.render(sc.pose_at(s + 0.025))) for s in (0, 0.5)]
        )
        real = read_frames(sun3d_fragment1)
        ref = precision([(real[15], real[25])])  # measured: docs/measurements.md, "Extractor"
        assert syn > 0.7 and syn > ref - 0.05
