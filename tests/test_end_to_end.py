"""Map the real SUN3D sample from every 5th frame and localize the other 40 (docs/design.md §4).

The bounds are what this configuration measured on fragment 1 (docs/measurements.md, "End to
end") with a margin; they fail for a classifier that has not learned the scene, since the
queries sit only centimetres from the nearest mapping camera at the median ("Baselines") and
a wrong leaf per pixel gives no consistent pose at all.
"""

import json

import numpy as np
import pytest

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from conftest import SUN3D, assert_localizes, run_cli
from srcloc.evaluation import evaluate, pose_errors_cm_deg
from srcloc.localize import LocalizeConfig
from srcloc.scene_model import SceneModel

FRAGMENT = SUN3D / "fragment-1-rgbd-frames"


@pytest.fixture(scope="module")
def mapped(sun3d_mapped, tmp_path_factory):
    frames, model = sun3d_mapped
    path = tmp_path_factory.mktemp("e2e") / "fragment-1.srcloc"
    model.save(path)
    return frames, SceneModel.load(path), path


def test_localizes_the_other_forty_frames(mapped):
    frames, model, _ = mapped
    report = evaluate(model, frames, LocalizeConfig(num_threads=2), progress=False)
    assert_localizes(report, 40, median_t_cm=2.0, median_r_deg=0.75, recall_5cm_5deg=0.95)
    # The descriptor matches are what brings the median under the leaf-limited RANSAC's.
    # Every RANSAC pose is kept (its confidence, without match evidence, would reject it)
    # and no projected match or feature-metric refinement refines it.
    ransac_only = LocalizeConfig(
        num_threads=2,
        match_refine=False,
        match_projected=False,
        featuremetric=False,
        min_confidence=0.0,
    )
    leaf_only = evaluate(model, frames, ransac_only, progress=False)
    assert leaf_only.failures == 0
    assert report.median_t_cm < 0.85 * leaf_only.median_t_cm


def test_the_bf16_classifier_localizes_as_the_float32_one(mapped):
    # LocalizeConfig.bf16 runs the classifier in bf16, the default where the CPU has bf16
    # kernels; the float32 path is the one srcloc ran before. Same model, same queries: same
    # poses up to SUN3D's ground-truth floor, and no query lost.
    frames, model, _ = mapped
    queries = [f for i, f in enumerate(frames) if i % 5][::4]
    for f in queries:
        fast = model.localize(f.image, f.K, LocalizeConfig(num_threads=2, bf16=True))
        slow = model.localize(f.image, f.K, LocalizeConfig(num_threads=2, bf16=False))
        assert fast.found and slow.found, f.name
        apart_cm, apart_deg = pose_errors_cm_deg(fast.cam_to_world, slow.cam_to_world)
        assert apart_cm < 1.0 and apart_deg < 0.5, (f.name, apart_cm, apart_deg)


def test_cli_eval_matches_the_library(mapped, tmp_path):
    frames, model, path = mapped
    result = run_cli(
        "--json",
        "eval",
        str(path),
        f"frames:{FRAGMENT}",
        "--threads",
        "2",
        "-o",
        str(tmp_path / "out"),
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    library = evaluate(model, frames, LocalizeConfig(num_threads=2), progress=False)
    assert summary["queries"] == 40
    # Same model, same queries, same seed: the same poses up to float noise across processes.
    assert summary["failures"] == library.failures
    assert summary["median_t_cm"] == pytest.approx(library.median_t_cm, abs=0.01)
    assert summary["median_r_deg"] == pytest.approx(library.median_r_deg, abs=0.01)
    assert summary["calibration_error_5cm_5deg"] == pytest.approx(
        library.calibration_error(), abs=0.01
    )
    assert {p.name for p in (tmp_path / "out").iterdir()} == {
        "report.json",
        "report.csv",
        "cameras.png",
        "coverage.png",
        "reliability.png",
    }


def test_cli_localize_one_image(mapped, tmp_path):
    frames, _, path = mapped
    query = frames[12]  # not a mapping frame (every 5th)
    result = run_cli(
        "--json",
        "localize",
        str(path),
        str(FRAGMENT / f"{query.name}.color.webp"),
        "--intrinsics",
        str(SUN3D / "camera-intrinsics.txt"),
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    (only,) = json.loads(result.stdout)["results"]
    t_cm, r_deg = pose_errors_cm_deg(np.array(only["cam_to_world"]), query.cam_to_world)
    assert t_cm < 5.0 and r_deg < 2.0
