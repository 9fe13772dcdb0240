"""The nearest-frame and HLoc-style baselines on the real SUN3D sample (issue 7's split).

Mapping: every 5th frame of fragment 1 (10 frames); queries: every 4th of the other 40 (10).
Pose error convention: distance between camera centres (cm), angle of R_est^T R_gt (deg).
"""

from __future__ import annotations

import dataclasses
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from srcloc import baselines  # noqa: E402
from srcloc.data import Frame, read_frames  # noqa: E402
from srcloc.errors import InputError, ModelFileError  # noqa: E402
from srcloc.evaluation import pose_errors_cm_deg  # noqa: E402

THREADS = 2
# 512 keypoints keep the test inside its time budget; the accuracy bounds below hold with them
# (docs/measurements.md, "Baselines", has what they measured; benches/studies/baselines_study.py
# measures the full split).
TEST_CONFIG = baselines.HlocConfig(max_keypoints=512)


@pytest.fixture(scope="module")
def split(sun3d_fragment1):
    frames = read_frames(sun3d_fragment1)
    mapping = frames[::5]
    others = [f for i, f in enumerate(frames) if i % 5]
    return [f.loaded() for f in mapping], [f.loaded() for f in others[::4]]


@pytest.fixture(scope="module")
def hloc(split):
    mapping, _ = split
    return baselines.HlocBaseline(mapping, TEST_CONFIG, num_threads=THREADS)


@pytest.fixture(scope="module")
def hloc_results(hloc, split):
    _, queries = split
    return [hloc.localize(q.image, q.K, q.name) for q in queries]


def _errors(results, queries):
    return np.array(
        [
            pose_errors_cm_deg(r.cam_to_world, q.cam_to_world)
            for r, q in zip(results, queries, strict=True)
        ]
    )


def test_lightglue_weights_load_strict():
    net = baselines.load_lightglue()
    assert not net.training
    state = torch.load(baselines.lightglue_weights_path(), map_location="cpu", weights_only=True)
    params = dict(net.named_parameters())
    # strict=True already refused missing or extra keys; every learned tensor is the file's.
    assert set(params) == set(state)
    for name, value in state.items():
        assert torch.equal(params[name], value), name


def test_corrupt_lightglue_weights_raise_model_file_error(tmp_path, monkeypatch):
    bad = tmp_path / "aliked_lightglue.pth"
    torch.save({"input_proj.weight": torch.zeros(3, 3)}, bad)
    monkeypatch.setattr(baselines.features, "lightglue_weights_path", lambda: bad)
    with pytest.raises(ModelFileError, match="aliked_lightglue.pth"):
        baselines.load_lightglue.__wrapped__(0.1)


def test_hloc_localizes_sun3d_queries(hloc_results, split):
    _, queries = split
    err = _errors(hloc_results, queries)
    # The bounds leave a margin over what this split measured (docs/measurements.md,
    # "Baselines"); the nearest-frame baseline's median rotation error is above 0.5 deg, so
    # the rotation bound is one only real localization meets.
    assert np.median(err[:, 0]) < 2.0
    assert np.median(err[:, 1]) < 0.5
    assert np.all(err[:, 0] < 5.0) and np.all(err[:, 1] < 2.0)
    for r in hloc_results:
        assert r.n_inliers >= TEST_CONFIG.min_inliers
        assert len(r.retrieved) == TEST_CONFIG.top_k
        assert set(r.timings_ms) == {"extract", "retrieve", "match", "pnp", "total"}


def test_hloc_pose_is_poselib_on_the_depth_lifted_matches(hloc, hloc_results, split):
    """The pose explains its matches: the mapping keypoints, lifted with the mapping depth,
    reproject near the query keypoints through the estimated pose, far better than through the
    nearest mapping camera's pose (a pose that did not use the geometry)."""
    mapping, queries = split
    q = queries[0]
    feats = hloc._extract(q.image, "q")
    res = hloc_results[0]
    i = res.retrieved[0]
    pairs = hloc._match(feats, hloc._feats[i])
    pts = hloc._points[i][pairs[:, 1]]
    ok = np.isfinite(pts[:, 0])
    pix = feats.keypoints_N2.numpy()[pairs[ok, 0]]

    def reproj_px(cam_to_world):
        cam_from_world = np.linalg.inv(cam_to_world)
        cam = pts[ok] @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        uv = cam @ q.K.T
        return np.median(np.linalg.norm(uv[:, :2] / uv[:, 2:] - pix, axis=1))

    assert reproj_px(res.cam_to_world) < 2.0
    assert reproj_px(res.cam_to_world) < 0.5 * reproj_px(mapping[i].cam_to_world)


def test_nearest_frame_returns_a_mapping_pose(split):
    mapping, queries = split
    # Half resolution keeps the test fast; it retrieves as well as full resolution here.
    results = baselines.nearest_frame_baseline(
        mapping, queries, image_scale=0.5, num_threads=THREADS
    )
    assert len(results) == len(queries)
    for r, q in zip(results, queries, strict=True):
        (best,) = r.retrieved
        assert np.array_equal(r.cam_to_world, mapping[best].cam_to_world)
        assert r.cam_to_world is not mapping[best].cam_to_world
        t_cm, _ = pose_errors_cm_deg(r.cam_to_world, q.cam_to_world)
        gap = mapping[best].cam_to_world[:3, 3] - q.cam_to_world[:3, 3]
        assert t_cm == pytest.approx(100 * np.linalg.norm(gap))
    # The retrieval is nearly the oracle: the median camera gap is within 1.25x of the gap to
    # the truly nearest mapping camera (measured: docs/measurements.md, "Baselines").
    err = _errors(results, queries)
    oracle = [
        min(pose_errors_cm_deg(m.cam_to_world, q.cam_to_world)[0] for m in mapping) for q in queries
    ]
    assert np.median(err[:, 0]) <= 1.25 * np.median(oracle)


def test_downscaled_keypoints_map_back_to_original_pixels(split):
    """A 2x-upsampled image seen at image_scale=0.5 gives the network (nearly) the original
    image, so its keypoints must land at 2 k + 0.5, k being the original image's keypoints
    (pixel centres at integers; cv2's bilinear resize maps centre k to 2 k + 0.5)."""
    image = split[0][0].image
    h, w = image.shape[:2]
    up = cv2.resize(image, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR)
    orig = baselines.extract_features(image, max_keypoints=512).keypoints_N2.numpy()
    seen = baselines.extract_features(up, max_keypoints=512, image_scale=0.5)
    assert seen.size_wh == (2 * w, 2 * h)
    kp = seen.keypoints_N2.numpy()
    d = kp[:, None, :] - (2 * orig + 0.5)[None, :, :]
    dist = np.linalg.norm(d, axis=2)
    offsets = d[np.arange(len(kp)), dist.argmin(axis=1)]
    close = dist.min(axis=1) < 1.0
    # A centre-convention slip (x / s instead of (x + 0.5) / s - 0.5) would move every
    # keypoint by 0.5 px; what the right convention measures: docs/measurements.md.
    assert close.mean() > 0.75
    assert np.all(np.abs(np.median(offsets[close], axis=0)) < 0.15)


def test_query_without_matches_gets_no_pose(hloc, split):
    _, queries = split
    grey = np.full_like(queries[0].image, 128)
    res = hloc.localize(grey, queries[0].K, "grey")
    assert res.cam_to_world is None
    assert res.n_inliers < TEST_CONFIG.min_inliers


def test_mapping_without_valid_depth_gives_no_pose(split):
    mapping, queries = split
    m = mapping[0]
    blind = Frame(m.image, np.zeros_like(m.depth), m.K, m.cam_to_world, "blind")
    res = baselines.hloc_baseline(
        [blind], queries[:1], config=dataclasses.replace(TEST_CONFIG, top_k=1), num_threads=THREADS
    )
    assert res[0].cam_to_world is None and res[0].n_matches == 0


def test_bad_inputs_raise_one_line_input_errors(split):
    mapping, queries = split
    m = mapping[0]
    rgb_only = Frame(m.image, None, m.K, m.cam_to_world, "rgb-only")
    with pytest.raises(InputError, match="rgb-only.*needs depth"):
        baselines.HlocBaseline([rgb_only])
    with pytest.raises(InputError, match="mapping_frames: no frames"):
        baselines.nearest_frame_baseline([], queries)
    with pytest.raises(InputError, match="num_threads"):
        baselines.nearest_frame_baseline(mapping[:1], queries[:1], num_threads=0)
    with pytest.raises(InputError, match="threshold_px"):
        baselines.HlocConfig(threshold_px=-1.0).validate()
    with pytest.raises(InputError, match="top_k"):
        baselines.hloc_baseline(mapping, queries, config=baselines.HlocConfig(top_k=0))
    with pytest.raises(InputError, match="image must be"):
        baselines.extract_features(np.zeros((48, 64), np.uint8))


def test_num_threads_is_restored(split):
    mapping, queries = split
    before = torch.get_num_threads()
    tiny = Frame(mapping[0].image[:64, :64].copy(), None, mapping[0].K, np.eye(4), "tiny")
    baselines.nearest_frame_baseline([tiny], [tiny], num_threads=1)
    assert torch.get_num_threads() == before
