"""`Localizer.track`: a video localized from its previous poses, against the ground truth and
against each frame localized alone (docs/design.md §1 "Sequences")."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import srcloc  # noqa: F401  (sets OMP_WAIT_POLICY before torch loads)
from conftest import SUN3D, run_cli
from srcloc.data import synthetic
from srcloc.errors import InputError
from srcloc.evaluation import pose_errors_cm_deg
from srcloc.localize import LocalizeConfig, Localizer

CFG = LocalizeConfig(num_threads=2)


def _right(loc, frame, cm: float = 5.0, deg: float = 5.0) -> bool:
    if not loc.found:
        return False
    t_cm, r_deg = pose_errors_cm_deg(loc.cam_to_world, frame.cam_to_world)
    return t_cm < cm and r_deg < deg


def test_a_real_video_is_tracked_as_well_as_frames_are_localized_alone(sun3d_mapped):
    # All 50 consecutive frames of fragment 1 (30 fps), 10 of them the mapping frames.
    frames, model = sun3d_mapped
    tracked = list(model.track(frames, CFG))
    # The first frame has no prior; after it, nearly every frame is tracked, on the fine
    # map alone (no classifier).
    flags = [loc.tracked for loc in tracked]
    assert not flags[0] and np.mean(flags[1:]) >= 0.9
    assert all(loc.timings_ms["classifier"] == 0.0 for loc in tracked if loc.tracked)
    assert tracked[0].timings_ms["classifier"] > 0.0
    errors = np.array(
        [
            pose_errors_cm_deg(loc.cam_to_world, f.cam_to_world)
            for loc, f in zip(tracked, frames, strict=True)
        ]
    )
    # The bounds test_end_to_end sets each frame localized alone (SUN3D's poses are good to
    # ~1-2 cm): tracking is no less accurate.
    assert np.all(np.median(errors, axis=0) < [2.0, 0.75])
    assert np.mean((errors[:, 0] < 5) & (errors[:, 1] < 5)) >= 0.95


def test_a_cut_to_another_part_of_the_room_is_relocalized_at_once(synthetic_mapped):
    _, _, model = synthetic_mapped
    before = synthetic.walk_frames(6, 0, start=0.1)
    after = synthetic.walk_frames(5, 0, start=0.6)  # the other side of the room
    video = before + after
    locs = list(model.track(video, CFG))
    tracked = [loc.tracked for loc in locs]
    assert tracked[: len(before)] == [False] + [True] * (len(before) - 1)
    # The cut frame is relocalized, and so is the next (its prior is the motion across the
    # cut); from then on the frames are tracked again.
    assert tracked[len(before) :] == [False, False] + [True] * (len(after) - 2)
    assert all(_right(loc, f, cm=1.0, deg=1.0) for loc, f in zip(locs, video, strict=True))
    # The tracking attempt from the prior across the cut failed and was timed.
    cut = locs[len(before)]
    assert cut.timings_ms["tracking"] > 0.0
    assert cut.timings_ms["total"] > cut.timings_ms["tracking"] + cut.timings_ms["classifier"]


def test_a_wrong_prior_is_not_accepted(synthetic_mapped):
    # From a pose 30 cm and 10 degrees off the refinement on the fine map finds no pose whose
    # points agree with it: the tracked step's calibrated confidence rejects it, which is
    # what sends track() to relocalize. From the true pose it stays there.
    _, queries, model = synthetic_mapped
    localizer = model.localizer()
    query = queries[3]
    off = query.cam_to_world.copy()
    a = np.radians(10.0)
    off[:3, :3] = off[:3, :3] @ np.array(
        [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    )
    off[:3, 3] += [0.3, 0.0, 0.0]
    fine, _ = localizer.extractor.extract_fine(query.image)
    for prior, accepted in ((query.cam_to_world, True), (off, False)):
        loc = localizer.track_fine(fine, query.K, CFG, 0.0, prior)
        assert loc.found is accepted and loc.tracked is accepted
        assert _right(loc, query, cm=1.0, deg=1.0) is accepted
        assert loc.evidence["track_points"] > 1000
        assert (loc.evidence["track_agreement"] > 0.5) is accepted


def test_bad_input(synthetic_mapped):
    mapping, _, model = synthetic_mapped
    with pytest.raises(InputError, match=r"frames\[1\]: expected an \(image, K\) pair"):
        list(model.track([mapping[0], "frame"], CFG))
    without_bank = Localizer(dataclasses.replace(model, bank=None))
    with pytest.raises(InputError, match="no descriptor bank with fine descriptors to track"):
        list(without_bank.track(mapping[:1], CFG))


def test_cli_localizes_a_sequence(sun3d_mapped, tmp_path):
    frames, model = sun3d_mapped
    path = tmp_path / "fragment-1.srcloc"
    model.save(path)
    video = frames[11:15]
    folder = SUN3D / "fragment-1-rgbd-frames"
    images = [str(folder / f"{f.name}.color.webp") for f in video]
    intrinsics = str(SUN3D / "camera-intrinsics.txt")
    args = ("--json", "localize", str(path), *images, "--intrinsics", intrinsics)
    result = run_cli(*args, "--sequence", timeout=600)
    assert result.returncode == 0, result.stderr
    results = json.loads(result.stdout)["results"]
    assert [r["tracked"] for r in results] == [False, True, True, True]
    for r, f in zip(results, video, strict=True):
        t_cm, r_deg = pose_errors_cm_deg(np.array(r["cam_to_world"]), f.cam_to_world)
        assert t_cm < 5.0 and r_deg < 2.0
    two_models = (str(path), str(path))
    refused = run_cli(
        "localize", *two_models, "--images", *images, "--intrinsics", intrinsics, "--sequence"
    )
    assert refused.returncode != 0
    assert "--sequence: a video is tracked in one scene model" in refused.stderr
