"""evaluate's metrics on hand-made poses whose errors are known in closed form."""

import csv
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from srcloc.errors import InputError
from srcloc.evaluation import Report, camera_centres_plot, pose_errors_cm_deg, rows_from_estimates
from srcloc.fileio import atomic_write


def _rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return pose


def _shifted(pose: np.ndarray, dx_m: float) -> np.ndarray:
    out = pose.copy()
    out[0, 3] += dx_m
    return out


def test_pose_errors_cm_deg_known_translation_and_rotation():
    gt = _rot_z(10.0)
    gt[:3, 3] = [1.0, 2.0, 3.0]
    est = _rot_z(13.0)
    est[:3, 3] = [1.03, 2.04, 3.0]
    t_cm, r_deg = pose_errors_cm_deg(est, gt)
    assert t_cm == pytest.approx(5.0, abs=1e-9)
    assert r_deg == pytest.approx(3.0, abs=1e-6)
    assert pose_errors_cm_deg(None, gt) == (math.inf, math.inf)  # no pose: infinitely wrong


def test_pose_errors_cm_deg_rejects_bad_shapes():
    with pytest.raises(InputError, match=r"cam_to_world_est: must have shape \(4, 4\)"):
        pose_errors_cm_deg(np.eye(3), np.eye(4))


def _report() -> Report:
    gt = [np.eye(4)] * 5
    est = [
        _shifted(np.eye(4), 0.01),
        _shifted(np.eye(4), 0.04),
        _rot_z(7.0),
        _shifted(np.eye(4), 0.5),
        None,
    ]
    timings = [{"ransac": float(i)} for i in range(5)]
    return Report(rows_from_estimates([f"q{i}" for i in range(5)], est, gt, [10] * 5, timings))


def test_recalls_medians_and_failures_count_misses():
    report = _report()
    # errors (cm, deg): (1,0) (4,0) (0,7) (50,0) (inf,inf)
    assert report.median_t_cm == pytest.approx(4.0)
    assert report.median_r_deg == pytest.approx(0.0, abs=1e-6)
    assert report.recall(2, 2) == pytest.approx(1 / 5)
    assert report.recall(5, 5) == pytest.approx(2 / 5)
    assert report.recall(10, 10) == pytest.approx(3 / 5)
    assert report.failures == 1
    assert report.median_timings_ms() == {"ransac": 2.0}


def test_json_csv_and_plot_are_written(tmp_path):
    report = _report()
    report.to_json(tmp_path / "r.json")
    payload = json.loads((tmp_path / "r.json").read_text())
    assert payload["summary"]["failures"] == 1
    assert payload["frames"][4]["t_err_cm"] is None
    report.to_csv(tmp_path / "r.csv")
    rows = list(csv.DictReader((tmp_path / "r.csv").open()))
    assert [r["name"] for r in rows] == [f"q{i}" for i in range(5)]
    assert float(rows[1]["t_err_cm"]) == pytest.approx(4.0)
    camera_centres_plot(tmp_path / "p.png", [np.eye(4)] * 2, [np.eye(4), None], [np.eye(4)])
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
    assert "recall 5 cm/5 deg" in report.table()
    frames = [SimpleNamespace(name=f"q{i}", cam_to_world=np.eye(4)) for i in range(5)]
    report.plot_cameras(tmp_path / "rows.png", frames, frames[:1])
    assert (tmp_path / "rows.png").read_bytes()[:4] == b"\x89PNG"


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_write(target) as out:
        out.write(b"half")
        raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_map_cloud_residual_is_least_at_the_true_pose(synthetic_frames, synthetic_scene):
    # Exact depth and poses: at the true pose only the cloud's 4 px sampling remains; moving
    # the camera sideways moves its depth off the room's walls, more the farther it moves.
    from srcloc.evaluation import MapCloud

    cloud = MapCloud(synthetic_frames)
    query = synthetic_scene.render(synthetic_scene.pose_at(0.5 / 8), name="between")
    at_truth = cloud.residual_cm(query, query.cam_to_world)
    assert at_truth < 1.0
    moved = []
    for shift_m in (0.01, 0.02, 0.05):
        pose = query.cam_to_world.copy()
        pose[:3, 3] += shift_m * pose[:3, 0]
        moved.append(cloud.residual_cm(query, pose))
    assert at_truth < moved[0] < moved[1] < moved[2] and moved[2] > 2.5, (at_truth, moved)
    assert math.isnan(cloud.residual_cm(query, None))
    with pytest.raises(InputError, match="^cam_to_world: must have shape"):
        cloud.residual_cm(query, np.eye(3))
