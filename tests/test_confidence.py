"""Confidence, rejection and SceneSet on scenes the calibration never saw.

`benches/fit_confidence.py` fits `srcloc.confidence` on the synthetic room of seed 1 and
SUN3D fragment 2 (with the room of seed 2 and unrelated images of seed 0 as negatives);
here the models are the synthetic room of seed 0 and SUN3D fragment 1, the other rooms'
images are of seed 3 and the unrelated images of seed 1. The rates asked for are the
issue's: at the default `min_confidence`, at least 98 % of the right poses accepted, at
most 2 % of the images of other places.
"""

import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

import srcloc
from srcloc.confidence import DEFAULT_MIN_CONFIDENCE, unrelated_images
from srcloc.data import synthetic
from srcloc.demo import SYNTHETIC_QUERY_OFFSET
from srcloc.evaluation import FrameResult, Report, pose_errors_cm_deg
from srcloc.localize import LocalizeConfig

ALL = LocalizeConfig(min_confidence=0.0, num_threads=2)


def _correct(loc, cam_to_world_gt, t_cm: float = 5.0, r_deg: float = 5.0) -> bool:
    if loc.estimated_cam_to_world is None:
        return False
    t, r = pose_errors_cm_deg(loc.estimated_cam_to_world, cam_to_world_gt)
    return t <= t_cm and r <= r_deg


@pytest.fixture(scope="module")
def scenes(synthetic_mapped, sun3d_mapped):
    """{name: (model, its query frames)} of the two held-out scenes."""
    _, room_queries, room = synthetic_mapped
    frames, office = sun3d_mapped
    mapped = {f.name for f in frames[::5]}
    return {
        "room": (room, list(room_queries)),
        "office": (office, [f for f in frames if f.name not in mapped]),
    }


def test_right_poses_are_accepted(scenes):
    confident, right = 0, 0
    for model, queries in scenes.values():
        for q in queries:
            loc = model.localize(q.image, q.K, ALL)
            assert 0.0 <= loc.confidence <= 1.0
            if _correct(loc, q.cam_to_world):
                right += 1
                confident += loc.confidence >= DEFAULT_MIN_CONFIDENCE
    assert right >= 55  # of 60: the pipeline itself is tested in the end-to-end files
    assert confident >= 0.98 * right, f"{confident} of {right} right poses accepted"


def test_images_of_other_places_are_rejected(scenes):
    room, room_queries = scenes["room"]
    office, office_queries = scenes["office"]
    other_room = synthetic.make_frames(10, seed=3, offset=SYNTHETIC_QUERY_OFFSET)
    negatives = {
        "office in the room": [(room, f.image, f.K) for f in office_queries[::4]],
        "room in the office": [(office, f.image, f.K) for f in room_queries[::2]],
        "another room": [(room, f.image, f.K) for f in other_room],
        "mirrored room": [(room, f.image[:, ::-1].copy(), f.K) for f in room_queries[::2]],
        "mirrored office": [(office, f.image[:, ::-1].copy(), f.K) for f in office_queries[::4]],
        "unrelated in the room": [(room, im, room_queries[0].K) for im in unrelated_images(seed=1)],
        "unrelated in the office": [
            (office, im, office_queries[0].K) for im in unrelated_images(seed=1)
        ],
    }
    accepted, total, which = 0, 0, []
    for kind, cases in negatives.items():
        for model, image, K in cases:
            loc = model.localize(image, K, LocalizeConfig(num_threads=2))
            total += 1
            if loc.found:
                accepted += 1
                which.append(f"{kind} ({loc.confidence:.2f})")
    assert total == 66
    assert accepted <= 0.02 * total, f"accepted {accepted} of {total}: {which}"


def test_a_rejected_pose_is_kept_for_debugging(scenes):
    room, queries = scenes["room"]
    black = np.zeros((480, 640, 3), np.uint8)
    rejected = room.localize(black, queries[0].K, LocalizeConfig(num_threads=2))
    assert rejected.cam_to_world is None and rejected.rejected
    assert rejected.estimated_cam_to_world is not None
    assert rejected.confidence < DEFAULT_MIN_CONFIDENCE
    # The rejection ran the projected match to rescue the pose; min_confidence 0 runs it
    # only when asked to, and then returns the same pose and confidence.
    assert rejected.evidence["projected_pixels"] > 0
    everything = room.localize(
        black, queries[0].K, LocalizeConfig(min_confidence=0.0, match_projected=True, num_threads=2)
    )
    np.testing.assert_array_equal(everything.cam_to_world, rejected.estimated_cam_to_world)
    assert not everything.rejected and everything.confidence == rejected.confidence
    with pytest.raises(srcloc.InputError, match="min_confidence"):
        room.localize(black, queries[0].K, LocalizeConfig(min_confidence=1.5))


def _wrong_camera(image, K, kind):
    """The query as a user with the wrong camera model passes it: both focal lengths
    scaled, or the image resized to half its size with the full-size K kept."""
    K = np.asarray(K, float).copy()
    if kind == "half-size image":
        h, w = image.shape[:2]
        return cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA), K
    K[:2, :2] *= kind
    return image, K


def test_a_wrong_camera_model_is_caught_and_the_right_one_is_not(scenes):
    # The rates: a focal length 0.8x or 1.3x the true one, or an image resized
    # without its K, flagged or rejected on >= 95 % of queries; the true K flagged on
    # <= 1 %. A flagged pose gets confidence 0, so it is rejected too.
    cases = [(model, q) for model, queries in scenes.values() for q in queries[::2]]
    assert len(cases) == 30
    right_flagged = sum(
        model.localize(q.image, q.K, LocalizeConfig(num_threads=2)).intrinsics_suspect
        for model, q in cases
    )
    assert right_flagged == 0
    for kind in (0.8, 1.3, "half-size image"):
        caught, ratios = 0, []
        for model, q in cases:
            loc = model.localize(*_wrong_camera(q.image, q.K, kind), LocalizeConfig(num_threads=2))
            caught += loc.intrinsics_suspect or not loc.found
            if loc.intrinsics_suspect:
                assert loc.confidence == 0.0 and loc.rejected
                ratios.append(loc.evidence["focal_ratio"])
        assert caught >= 0.95 * len(cases), f"{kind}: {caught} of {len(cases)} caught"
        # What the fit says is the truth: the focal length it finds over the given one.
        want = 0.5 if kind == "half-size image" else 1.0 / kind
        assert abs(np.median(ratios) / want - 1.0) < 0.03, f"{kind}: {np.median(ratios)}"
    # The check off: the same wrong model gives a confident, wrong pose.
    model, q = cases[0]
    loc = model.localize(
        *_wrong_camera(q.image, q.K, 1.3), LocalizeConfig(num_threads=2, check_intrinsics=False)
    )
    assert loc.found and not loc.intrinsics_suspect and loc.evidence["focal_ratio"] == 0.0
    assert not _correct(loc, q.cam_to_world)


def test_scene_set_routes_each_query_to_its_scene(scenes):
    names = list(scenes)
    scene_set = srcloc.SceneSet([scenes[n][0] for n in names], names)
    routed, total = 0, 0
    for name, (_, queries) in scenes.items():
        for q in queries[:: 2 if name == "office" else 1]:
            loc = scene_set.localize(q.image, q.K, LocalizeConfig(num_threads=2))
            total += 1
            routed += loc.scene == name and loc.found and _correct(loc, q.cam_to_world, 10, 10)
    assert total == 40
    assert routed >= 0.98 * total, f"{routed} of {total} routed to their scene"
    blank = scene_set.localize(np.full((480, 640, 3), 128, np.uint8), scenes["room"][1][0].K)
    assert blank.scene is None and blank.cam_to_world is None


def test_cli_localizes_in_whichever_scene_accepts(scenes, tmp_path):
    paths = []
    for name, (model, _) in scenes.items():
        paths.append(str(tmp_path / f"{name}.srcloc"))
        model.save(paths[-1])
    office_query = scenes["office"][1][7]
    cv2.imwrite(str(tmp_path / "q.png"), office_query.image[..., ::-1])
    cv2.imwrite(str(tmp_path / "blank.png"), np.zeros((480, 640, 3), np.uint8))
    np.savetxt(tmp_path / "K.txt", office_query.K)
    result = subprocess.run(
        [sys.executable, "-m", "srcloc", "--json", "localize", *paths, "--images",
         str(tmp_path / "q.png"), str(tmp_path / "blank.png"),
         "--intrinsics", str(tmp_path / "K.txt"), "--threads", "2"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    q, blank = json.loads(result.stdout)["results"]
    assert q["scene"] == "office" and q["confidence"] >= DEFAULT_MIN_CONFIDENCE
    t_cm, _ = pose_errors_cm_deg(np.array(q["cam_to_world"]), office_query.cam_to_world)
    assert t_cm < 5.0
    assert blank["scene"] is None and blank["cam_to_world"] is None


def test_coverage_curve_against_brute_force():
    rng = np.random.default_rng(0)
    rows = []
    for i in range(50):
        conf = float(rng.choice([0.1, 0.4, 0.4, 0.8, 0.95]))
        err = float(rng.choice([1.0, 3.0, 20.0])) if i % 7 else math.inf
        found = err < math.inf and conf >= 0.5
        rows.append(
            FrameResult(f"q{i}", err if found else math.inf, 1.0 if found else math.inf, 0,
                        confidence=conf if err < math.inf else 0.0,
                        estimated_t_err_cm=err, estimated_r_err_deg=1.0)
        )  # fmt: skip
    report = Report(rows)
    curve = report.coverage_curve(5.0, 5.0)
    assert [p["min_confidence"] for p in curve] == sorted({r.confidence for r in rows})
    for p in curve:
        kept = [r for r in rows if r.confidence >= p["min_confidence"]]
        assert p["coverage"] == pytest.approx(len(kept) / 50)
        good = [r.estimated_t_err_cm <= 5.0 for r in kept]
        assert p["accuracy"] == pytest.approx(sum(good) / len(kept))
    accepted = [r for r in rows if r.found]
    assert report.accepted_fraction == pytest.approx(len(accepted) / 50)
    assert report.accepted_accuracy() == pytest.approx(
        np.mean([r.t_err_cm <= 5.0 for r in accepted])
    )
    assert report.to_dict()["coverage_curve_5cm_5deg"] == curve


def test_reliability_and_calibration_error_against_scikit_learn():
    from sklearn.calibration import calibration_curve

    rng = np.random.default_rng(1)
    rows = []
    for i in range(200):
        conf = float(rng.uniform())
        right = rng.uniform() < conf**2  # over-confident where conf < 1
        err = 1.0 if right else 30.0
        rows.append(
            FrameResult(f"q{i}", math.inf, math.inf, 0, confidence=conf,
                        estimated_t_err_cm=err if i % 9 else math.inf, estimated_r_err_deg=1.0)
        )  # fmt: skip
    report = Report(rows)
    scored = [r for r in rows if r.estimated_t_err_cm < math.inf]
    y_true = np.array([r.estimated_t_err_cm <= 5.0 for r in scored])
    y_prob = np.array([r.confidence for r in scored])
    share_right, mean_conf = calibration_curve(y_true, y_prob, n_bins=10, strategy="uniform")
    bins = report.reliability()
    assert [b["share_right"] for b in bins] == pytest.approx(share_right)
    assert [b["mean_confidence"] for b in bins] == pytest.approx(mean_conf)
    assert sum(b["poses"] for b in bins) == len(scored)
    counts = np.histogram(y_prob, bins=10, range=(0, 1))[0]
    want = np.sum(counts[counts > 0] * np.abs(mean_conf - share_right)) / len(scored)
    assert report.calibration_error() == pytest.approx(want)
    # Confidence conf**2 would be calibrated here: the error is the gap to it, about
    # E|c - c**2| = 1/6 for c uniform.
    assert 0.1 < report.calibration_error() < 0.25
    assert report.to_dict()["reliability_5cm_5deg"] == bins
