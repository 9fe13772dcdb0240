"""srcloc.pnp against OpenCV and PoseLib on the same synthetic problems.

The peers are one-to-one solvers, so each one-to-many problem is reduced per pixel to one
candidate in two ways: ``oracle`` takes the candidate that reprojects best under the TRUE
pose (an upper bound no real system has), ``mean`` the mean of the pixel's candidates (what
a one-to-one pipeline could do). srcloc runs on the very same one-to-one inputs, and also
on the one-to-many input it is built for.
"""

import cv2
import numpy as np
import pytest

from srcloc import pnp
from srcloc.baselines.pnp_peers import opencv_pnp, poselib_pnp
from srcloc.bench import SYNTHETIC_PROBLEM_SIZE_WH

TRIALS = 30
THRESHOLD_PX = 10.0


def one_to_one(p, how):
    return np.nanmean(p["candidates_NQ3"], axis=1) if how == "mean" else pnp.oracle_candidates(p)


SOLVERS = {
    "srcloc": lambda x, p: pnp.ransac(p["pixels_N2"], x, p["K_33"]).cam_from_world,
    "poselib": lambda x, p: poselib_pnp(
        p["pixels_N2"],
        x,
        p["K_33"],
        SYNTHETIC_PROBLEM_SIZE_WH,
        {"max_reproj_error": THRESHOLD_PX, "max_iterations": 1000},
    )[0],
    "cv2_ap3p": lambda x, p: opencv_pnp(
        p["pixels_N2"], x, p["K_33"], cv2.SOLVEPNP_AP3P, iterations=256, threshold_px=THRESHOLD_PX
    ),
    "cv2_usac": lambda x, p: opencv_pnp(
        p["pixels_N2"], x, p["K_33"], cv2.USAC_DEFAULT, iterations=256, threshold_px=THRESHOLD_PX
    ),
}


@pytest.fixture(scope="module")
def results():
    """errors[input][solver] = (TRIALS, 2) array of (metres, degrees)."""
    errors = {"oracle": {}, "mean": {}, "one_to_many": {"srcloc": []}}
    for seed in range(TRIALS):
        p = pnp.synthetic_problem(seed=seed)
        est = pnp.ransac(p["pixels_N2"], p["candidates_NQ3"], p["K_33"])
        errors["one_to_many"]["srcloc"].append(
            pnp.pose_errors(p["cam_from_world"], est.cam_from_world)
        )
        for how in ("oracle", "mean"):
            x = one_to_one(p, how)
            for name, solve in SOLVERS.items():
                found = solve(x, p)
                errors[how].setdefault(name, []).append(pnp.pose_errors(p["cam_from_world"], found))
    return {k: {s: np.array(v) for s, v in d.items()} for k, d in errors.items()}


def success(e, t_m, r_deg):
    return float(np.mean((e[:, 0] < t_m) & (e[:, 1] < r_deg)))


@pytest.mark.parametrize("peer", ["poselib", "cv2_ap3p", "cv2_usac"])
def test_srcloc_is_at_least_as_accurate_on_the_same_one_to_one_input(results, peer):
    """On the noisy ``mean`` reduction (most pixels' point is not within τ) nobody meets
    2 cm / 0.5°, so it is compared at 10 cm / 2° (measured shares: docs/measurements.md,
    "PnP peers")."""
    ours, theirs = results["oracle"]["srcloc"], results["oracle"][peer]
    # One trial of slack: 1/TRIALS is the resolution of a success rate.
    assert success(ours, 0.02, 0.5) >= success(theirs, 0.02, 0.5) - 1.0 / TRIALS
    assert np.median(ours[:, 0]) <= 1.1 * np.median(theirs[:, 0]) + 1e-3
    ours, theirs = results["mean"]["srcloc"], results["mean"][peer]
    assert success(ours, 0.10, 2.0) >= success(theirs, 0.10, 2.0) - 1.0 / TRIALS


@pytest.mark.parametrize("peer", ["poselib", "cv2_ap3p", "cv2_usac"])
def test_one_to_many_beats_peers_on_the_one_to_one_reduction(results, peer):
    ours = results["one_to_many"]["srcloc"]
    theirs = results["mean"][peer]
    assert success(ours, 0.02, 0.5) > success(theirs, 0.02, 0.5)
    assert np.median(ours[:, 0]) < np.median(theirs[:, 0])
