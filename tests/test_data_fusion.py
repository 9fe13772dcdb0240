"""Depth registration and fusion against real SUN3D data and exact synthetic geometry."""

from __future__ import annotations

import numpy as np
import pytest

from srcloc.data import Frame, read_frames
from srcloc.data.fusion import fuse
from srcloc.data.registration import register_depth, splat_depth, transform
from srcloc.errors import InputError


def _reproject_median_dz(points_world, frame_b, cam_to_world_b=None):
    """Median |z_point - depth_B| of world points that land on valid pixels of frame B."""
    T = frame_b.cam_to_world if cam_to_world_b is None else cam_to_world_b
    pts = transform(np.linalg.inv(T), points_world)
    pts = pts[pts[:, 2] > 0.1]
    u = np.rint(frame_b.K[0, 0] * pts[:, 0] / pts[:, 2] + frame_b.K[0, 2]).astype(int)
    v = np.rint(frame_b.K[1, 1] * pts[:, 1] / pts[:, 2] + frame_b.K[1, 2]).astype(int)
    H, W = frame_b.size
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    depth_b = frame_b.depth[v[inside], u[inside]]
    ok = depth_b > 0
    return float(np.median(np.abs(pts[inside][ok, 2] - depth_b[ok]))), int(ok.sum())


def test_real_sun3d_fused_frame_reprojects_onto_another(sun3d_fragment1):
    frames = read_frames(sun3d_fragment1)
    a, b = frames[10], frames[15]  # 5 cm and a few degrees apart; median depth 3.5 m
    points, colors = fuse([a], voxel_m=0.01)
    assert colors.shape == points.shape and colors.dtype == np.uint8
    dz, overlap = _reproject_median_dz(points, b)
    # Kinect noise at 3.5 m is ~2 cm per map, so two maps differ by ~2 cm at best.
    assert overlap > 50000 and dz < 0.03
    # Controls: B's pose pushed 15 cm along its optical axis, or poses read as world-to-camera.
    shifted = b.cam_to_world.copy()
    shifted[:3, 3] += 0.15 * shifted[:3, 2]
    assert _reproject_median_dz(points, b, shifted)[0] > 0.05
    inv = [Frame(f.image, f.depth, f.K, np.linalg.inv(f.cam_to_world), f.name) for f in (a, b)]
    assert _reproject_median_dz(fuse([inv[0]], voxel_m=0.01)[0], inv[1])[0] > 0.05


def _distance_to_scene(sc, points):
    """Exact distance of points to the nearest face rectangle of the synthetic room."""
    best = np.full(len(points), np.inf)
    for f in sc.faces:
        rel = points - f.origin
        s = np.clip(rel @ f.axis_s, 0, f.size_s)
        t = np.clip(rel @ f.axis_t, 0, f.size_t)
        nearest = f.origin + s[:, None] * f.axis_s + t[:, None] * f.axis_t
        best = np.minimum(best, np.linalg.norm(points - nearest, axis=1))
    return best


def test_synthetic_fusion_reproduces_the_geometry(synthetic_scene, synthetic_frames):
    sc = synthetic_scene
    frames = synthetic_frames[:4]
    fine = fuse(frames[:2], voxel_m=0.002)[0]  # ~1 pixel per voxel: no averaging across edges
    assert _distance_to_scene(sc, fine[::7]).max() < 1e-3
    points, colors, counts = fuse(frames, voxel_m=0.02, return_counts=True)
    dist = _distance_to_scene(sc, points)
    # 2 cm voxels average points of two faces only where they straddle an edge.
    assert np.median(dist) < 1e-4 and np.mean(dist < 1e-3) > 0.95
    assert counts.sum() == sum(int((f.depth > 0.1).sum()) for f in frames)
    voxel = np.floor(points / 0.02)
    assert len(np.unique(voxel, axis=0)) >= 0.97 * len(points)  # means stay in their voxel
    assert colors.dtype == np.uint8 and colors.std() > 10


def test_fusion_matches_a_plain_per_voxel_average():
    rng = np.random.default_rng(1)
    K = np.array([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
    frames = []
    for i in range(3):
        depth = rng.uniform(0.5, 2.0, (12, 16)).astype(np.float32)
        depth[rng.random((12, 16)) < 0.2] = 0.0
        T = np.eye(4)
        T[:3, 3] = [0.1 * i, 0, 0]
        img = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
        frames.append(Frame(img, depth, K, T, f"f{i}"))
    points, colors = fuse(frames, voxel_m=0.05, outlier_factor=0)
    sums: dict = {}
    for f in frames:
        for v in range(12):
            for u in range(16):
                z = float(f.depth[v, u])
                if not 0.1 < z < 20:
                    continue
                p = np.array([(u - 7.5) / 20 * z, (v - 5.5) / 20 * z, z]) + f.cam_to_world[:3, 3]
                key = tuple(np.floor(p / 0.05).astype(int))
                acc = sums.setdefault(key, [np.zeros(3), np.zeros(3), 0])
                acc[0] += p
                acc[1] += f.image[v, u]
                acc[2] += 1
    want = sorted((tuple(a[0] / a[2]), tuple(np.rint(a[1] / a[2]))) for a in sums.values())
    got = sorted(zip(map(tuple, points), map(tuple, colors.astype(float)), strict=True))
    assert len(got) == len(want)
    np.testing.assert_allclose([g[0] for g in got], [w[0] for w in want], atol=1e-9)
    np.testing.assert_allclose([g[1] for g in got], [w[1] for w in want], atol=1.0)


def test_fusion_rejects_invalid_depth_and_far_outliers(synthetic_frames):
    f = synthetic_frames[0]
    depth = f.depth.copy()
    depth[:100] = 0.0  # invalid
    depth[200:202, 300:302] = 19.5  # flying pixels far behind the wall
    g = Frame(f.image, depth, f.K, f.cam_to_world, "holes")
    points, _ = fuse([g], voxel_m=0.02)
    cam = np.linalg.inv(g.cam_to_world)
    local = transform(cam, points)
    assert local[:, 2].max() < 5.0  # the 19.5 m outliers are gone
    v = g.K[1, 1] * local[:, 1] / local[:, 2] + g.K[1, 2]
    assert v.min() > 99.0  # nothing from the invalid rows
    with pytest.raises(InputError, match="voxel_m"):
        fuse([g], voxel_m=0)
    with pytest.raises(InputError, match="no depth"):
        fuse([Frame(f.image, None, f.K, f.cam_to_world, "rgb-only")])


def test_register_depth_identity_and_occlusion():
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    depth = np.full((24, 32), 2.0, np.float32)
    depth[8:16, 8:16] = 1.0
    same = register_depth(depth, K, K, np.eye(4), (24, 32))
    np.testing.assert_allclose(same, depth, atol=1e-6)
    # Two points on one pixel: the nearer one wins.
    pts = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 1.5], [0.0, 0.0, 2.0]])
    out = splat_depth(pts, K, (24, 32))
    assert out[12, 16] == pytest.approx(1.5) and (out > 0).sum() == 1
