"""The realistic degradations of `srcloc bench viewpoints --degrade` (srcloc.data.degrade),
checked against closed forms and against the synthetic renderer itself."""

import dataclasses

import numpy as np
import pytest

from srcloc.data import degrade, synthetic
from srcloc.data.degrade import NONE, Degradation, degrade_frames, kinect_sigma_m
from srcloc.errors import InputError


@pytest.fixture(scope="module")
def frames():
    return synthetic.make_frames(6, seed=0)


def _only(**fields) -> Degradation:
    return dataclasses.replace(NONE, **fields)


def test_no_degradation_keeps_every_pixel_and_the_pose(frames):
    out = degrade_frames(frames[:2], NONE)
    for f, g in zip(frames[:2], out, strict=True):
        np.testing.assert_array_equal(g.image, f.image)
        np.testing.assert_array_equal(g.depth, f.depth)
        np.testing.assert_allclose(g.cam_to_world, f.cam_to_world, atol=1e-12)
        np.testing.assert_array_equal(g.K, f.K)
        assert g.name == f"{f.name}+degraded"


def test_depth_noise_grows_with_distance_as_the_kinect_model(frames):
    f = frames[0]
    g = degrade_frames([f], _only(depth_noise=1.0), seed=1)[0]
    z, residual = f.depth.astype(np.float64), g.depth.astype(np.float64) - f.depth
    checked = 0
    for lo in (1.5, 2.0, 2.5):
        band = (z > lo) & (z < lo + 0.5)
        if band.sum() < 2000:
            continue
        want = float(np.sqrt(np.mean(kinect_sigma_m(z[band]) ** 2)))
        assert np.std(residual[band]) == pytest.approx(want, rel=0.05)
        assert abs(np.mean(residual[band])) < 0.1 * want
        checked += 1
    assert checked == 3
    # Rounded to disparity steps of 2.85 mm z²: every depth a whole number of its step.
    q = degrade_frames([f], _only(depth_quantise=True))[0].depth.astype(np.float64)
    steps = q[q > 0] / (0.00285 * f.depth[q > 0].astype(np.float64) ** 2)
    assert np.abs(steps - np.rint(steps)).max() < 0.05


def test_the_time_offset_gives_the_depth_the_moved_camera_renders(frames):
    # The depth of a camera 8 mm and 0.5 deg away, the colour and the pose kept: the warp
    # must agree with the renderer at that camera wherever both have depth and no surface
    # edge is near (the draws are degrade_frame's first).
    f = frames[1]
    cfg = _only(depth_shift_m=0.008, depth_turn_deg=0.5)
    g = degrade_frames([f], cfg, seed=4)[0]
    moved = degrade._small_motion(0.008, 0.5, np.random.default_rng([4, 0, 0xD16]))
    np.testing.assert_allclose(np.linalg.norm(moved[:3, 3]), 0.008)
    truth = synthetic.scene(0).render(f.cam_to_world @ moved).depth
    both = (g.depth > 0) & (truth > 0)
    assert both.mean() > 0.97
    diff = np.abs(g.depth[both] - truth[both])
    assert np.median(diff) < 0.002
    assert np.mean(diff < 0.01) > 0.97
    # ... and differs from the undisplaced depth by more than that.
    assert np.median(np.abs(f.depth[both] - g.depth[both])) > 2 * np.median(diff)
    np.testing.assert_array_equal(g.image, f.image)


def test_holes_at_edges_on_dark_pixels_in_blobs_and_beyond_range(frames):
    f = frames[3]  # the view with the most box edges
    z = f.depth
    edges = degrade_frames([f], _only(edge_band_px=2, edge_jump=0.04))[0].depth
    jump = np.zeros(z.shape, dtype=bool)
    step = np.abs(np.diff(z, axis=1)) > 0.04 * np.minimum(z[:, 1:], z[:, :-1])
    jump[:, 1:] |= step
    jump[:, :-1] |= step
    assert jump.any() and (edges[jump] == 0).all()
    assert 0.0 < (edges == 0).mean() < 0.2
    far = degrade_frames([f], _only(max_range_m=3.0))[0].depth
    assert (far[z > 3.0] == 0).all() and (far[z <= 3.0] == z[z <= 3.0]).all()
    blobs = degrade_frames([f], _only(blob_fraction=0.05))[0].depth
    assert (blobs == 0).mean() == pytest.approx(0.05, abs=0.01)
    dark = degrade_frames([f], _only(dark_level=256.0, dark_loss=0.5))[0].depth
    assert (dark == 0).mean() == pytest.approx(0.5, abs=0.02)


def test_colour_degradations_keep_the_picture_and_repeat_for_a_seed(frames):
    f = frames[0]
    cfg = _only(blur_px=6.0, exposure=0.4, rgb_noise=2.0, jpeg_quality=80)
    a, b = (degrade_frames([f], cfg, seed=7)[0] for _ in range(2))
    np.testing.assert_array_equal(a.image, b.image)
    other = degrade_frames([f], cfg, seed=8)[0]
    assert (other.image != a.image).mean() > 0.5
    x, y = a.image.astype(np.float64), f.image.astype(np.float64)
    assert (x != y).mean() > 0.5
    # Still the same picture: a gain and gamma change leaves it strongly correlated.
    assert np.corrcoef(x.ravel(), y.ravel())[0, 1] > 0.8
    # JPEG alone at quality 80 changes grey levels by a few units, not the scene.
    jpeg = degrade_frames([f], _only(jpeg_quality=80))[0].image.astype(np.float64)
    assert 0.5 < np.abs(jpeg - y).mean() < 8.0
    # A motion-blur kernel is a unit-sum line of the asked length.
    kernel = degrade._line_kernel(5.0, 0.0)
    assert kernel.sum() == pytest.approx(1.0) and (kernel > 0).sum() == 5


def test_the_defaults_degrade_depth_and_colour_and_bad_values_name_their_field(frames):
    g = degrade_frames(frames[:1])[0]
    assert 0.02 < (g.depth == 0).mean() - (frames[0].depth == 0).mean() < 0.4
    assert (g.image != frames[0].image).mean() > 0.5
    for field, value in [("depth_noise", -1.0), ("jpeg_quality", 101), ("depth_turn_deg", 30.0)]:
        with pytest.raises(InputError, match=field):
            degrade_frames(frames[:1], dataclasses.replace(Degradation(), **{field: value}))
