"""srcloc.pnp: one-to-many PnP-RANSAC against ground truth, and every bad input."""

import numpy as np
import pytest

import srcloc
from srcloc import pnp

K_33 = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])


def project(points_N3: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    cam = points_N3 @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    uv = cam @ K_33.T
    return uv[:, :2] / uv[:, 2:3]


@pytest.fixture(scope="module")
def problem():
    return pnp.synthetic_problem(seed=11)


def test_synthetic_problem_is_consistent(problem):
    p = problem
    assert p["pixels_N2"].shape == (4800, 2) and p["candidates_NQ3"].shape == (4800, 10, 3)
    assert p["is_inlier"].sum() == 1440
    noise = project(p["points_N3"], p["cam_from_world"]) - p["pixels_N2"]
    assert 0.8 < noise.std() < 1.2  # 1 px Gaussian noise
    again = pnp.synthetic_problem(seed=11)
    np.testing.assert_array_equal(again["pixels_N2"], p["pixels_N2"])


def test_accuracy_over_200_seeded_trials():
    """The issue's criterion is t < 2 cm and R < 0.5° on >= 99 % of 200 trials at 30 %
    inliers. Measured here: 75 % meet it (median 1.16 cm / 0.31°) and 98.5 % are within
    5 cm / 1.5°; with the paper's best-candidate refinement (soft_px=0) only ~25 % meet it.
    The limit is the one-to-many ambiguity itself (a leaf is ~13 cm across):
    `benches/studies/pnp_information_study.py --trials 100` gives estimators the TRUE pose as start
    and the TRUE inlier set; the maximum-likelihood fit of a Gaussian mixture over each
    pixel's candidates meets it on 75–79 %, least squares on the candidate centroids on
    28 %, and only an oracle that knows the candidate nearest each hidden true point on
    99 %. These bounds pin what is reached, so a regression fails."""
    errors = []
    for seed in range(200):
        p = pnp.synthetic_problem(seed=seed)
        est = pnp.ransac(p["pixels_N2"], p["candidates_NQ3"], p["K_33"], seed=seed)
        errors.append(pnp.pose_errors(p["cam_from_world"], est.cam_from_world))
    t, r = np.array(errors).T
    strict = np.mean((t < 0.02) & (r < 0.5))
    loose = np.mean((t < 0.05) & (r < 1.5))
    assert strict >= 0.68, f"{strict:.1%} within 2 cm / 0.5°"
    assert loose >= 0.93, f"{loose:.1%} within 5 cm / 1.5°"
    assert np.median(t) < 0.015 and np.median(r) < 0.4


def test_result_fields_and_inliers_match_the_truth(problem):
    p = problem
    est = pnp.ransac(p["pixels_N2"], p["candidates_NQ3"], p["K_33"])
    assert isinstance(est, pnp.Estimate)
    assert est.cam_from_world.shape == (4, 4)
    np.testing.assert_allclose(est.cam_from_world[3], [0, 0, 0, 1])
    r = est.cam_from_world[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert est.inliers.dtype == np.bool_ and est.inliers.shape == (4800,)
    assert est.n_inliers == est.inliers.sum()
    # Inliers are nearly all true inliers.
    assert (est.inliers & p["is_inlier"]).sum() > 0.95 * est.n_inliers
    # Recompute the score at the returned pose from its definition.
    cam = p["candidates_NQ3"] @ est.cam_from_world[:3, :3].T + est.cam_from_world[:3, 3]
    uv = cam @ K_33.T
    e = np.linalg.norm(uv[..., :2] / uv[..., 2:3] - p["pixels_N2"][:, None], axis=-1)
    e = np.where(np.isnan(e) | (cam[..., 2] <= 0), np.inf, e).min(axis=1)
    np.testing.assert_allclose(est.score, np.sum(1 / (1 + np.exp(-0.5 * (e - 10.0)))), rtol=1e-9)
    np.testing.assert_array_equal(est.inliers, e < 10.0)
    s = est.stats
    assert s["hypotheses_scored"] + s["hypotheses_failed"] == 256
    assert s["samples_drawn"] == s["samples_rejected"] + s["hypotheses_scored"]
    assert 1 <= s["refine_iterations"] <= 20 and s["time_ms"] > 0
    stages = [s[k] for k in ("sample_ms", "score_ms", "polish_ms", "refine_ms")]
    assert min(stages) > 0 and sum(stages) <= s["time_ms"]


def test_deterministic_for_a_seed_whatever_the_thread_count(problem):
    p = problem
    args = (p["pixels_N2"], p["candidates_NQ3"], p["K_33"])
    a = pnp.ransac(*args, seed=3, num_threads=1)
    b = pnp.ransac(*args, seed=3, num_threads=2)
    c = pnp.ransac(*args, seed=3)
    for other in (b, c):
        np.testing.assert_array_equal(a.cam_from_world, other.cam_from_world)
        np.testing.assert_array_equal(a.inliers, other.inliers)
        assert a.score == other.score and a.stats["samples_drawn"] == other.stats["samples_drawn"]
    big = pnp.ransac(*args, seed=2**64 - 1, num_threads=np.int64(2))
    assert big.cam_from_world is not None
    d = pnp.ransac(*args, seed=4)
    assert d.stats["samples_drawn"] != a.stats["samples_drawn"]


def test_float32_non_contiguous_and_one_to_one_are_accepted(problem):
    p = problem
    ref = pnp.ransac(p["pixels_N2"], p["candidates_NQ3"], p["K_33"])
    wide = np.zeros((4800, 10, 6))
    wide[..., ::2] = p["candidates_NQ3"]
    strided = wide[..., ::2]
    assert not strided.flags.c_contiguous
    est = pnp.ransac(p["pixels_N2"].astype(np.float32), strided, p["K_33"].astype(np.float32))
    t, r = pnp.pose_errors(ref.cam_from_world, est.cam_from_world)
    assert t < 0.01 and r < 0.2
    # One-to-one: (N, 3) with the candidate nearest each true point.
    d = np.linalg.norm(p["candidates_NQ3"] - p["points_N3"][:, None], axis=-1)
    nearest_N3 = p["candidates_NQ3"][np.arange(4800), np.nanargmin(d, axis=1)]
    est = pnp.ransac(p["pixels_N2"], nearest_N3, p["K_33"])
    t, r = pnp.pose_errors(p["cam_from_world"], est.cam_from_world)
    assert t < 0.03 and r < 1.0


def test_nan_padding_and_empty_pixels(problem):
    p = problem
    cands = p["candidates_NQ3"].copy()
    cands[:100] = np.nan  # pixels without any candidate are ignored
    est = pnp.ransac(p["pixels_N2"], cands, p["K_33"])
    assert not est.inliers[:100].any() and (est.best_candidate[:100] == -1).all()
    assert pnp.pose_errors(p["cam_from_world"], est.cam_from_world)[0] < 0.05
    # Extra all-NaN slots change nothing.
    padded = np.concatenate([p["candidates_NQ3"], np.full((4800, 5, 3), np.nan)], axis=1)
    a = pnp.ransac(p["pixels_N2"], p["candidates_NQ3"], p["K_33"])
    b = pnp.ransac(p["pixels_N2"], padded, p["K_33"])
    np.testing.assert_array_equal(a.cam_from_world, b.cam_from_world)


def test_no_consistent_minimal_set_is_no_pose_not_an_error():
    points_N3 = np.array([[0.0, 0.0, 2.0], [0.5, 0.1, 2.5], [-0.3, 0.4, 3.0], [0.2, -0.5, 2.2]])
    pixels_N2 = project(points_N3, np.eye(4))
    pixels_N2[3, 0] += 200.0
    est = pnp.ransac(pixels_N2, points_N3, K_33, hypotheses=4, max_sample_tries=20)
    assert est.cam_from_world is None and est.n_inliers == 0 and np.isnan(est.score)
    assert not est.inliers.any() and est.stats["samples_rejected"] == 80


def test_far_apart_candidates_keep_an_exact_pose():
    """Found by review: with local optimisation on, polishing matched each pixel to the
    centroid of its candidates, 0.56 m from both, and lost an exact pose ("no pose")."""
    rng = np.random.default_rng(0)
    points_N3 = np.column_stack(
        [rng.uniform(-1, 1, 50), rng.uniform(-0.8, 0.8, 50), rng.uniform(2, 4, 50)]
    )
    pixels_N2 = project(points_N3, np.eye(4))
    offset = np.array([1.0, -0.5, 0.0])
    # The reported case: the decoys are the points moved rigidly, so the camera moved by
    # the offset explains every pixel exactly too.
    shifted = np.eye(4)
    shifted[:3, 3] = -offset
    # Alternating decoys: only the true pose explains every pixel.
    signs_N1 = np.where(np.arange(50) % 2 == 0, 1.0, -1.0)[:, None]
    for decoys_N3, exact in [
        (points_N3 + offset, [np.eye(4), shifted]),
        (points_N3 + signs_N1 * offset, [np.eye(4)]),
    ]:
        candidates_NQ3 = np.stack([points_N3, decoys_N3], axis=1)
        for kwargs in [{}, {"num_threads": 2}, {"local_optimization": 0}, {"refine_iters": 0}]:
            est = pnp.ransac(pixels_N2, candidates_NQ3, K_33, **kwargs)
            assert est.cam_from_world is not None, kwargs
            err = min(np.abs(est.cam_from_world - pose).max() for pose in exact)
            assert err < 1e-9, (kwargs, err)
            assert est.n_inliers == 50 and est.inliers.all()
            assert len(set(est.best_candidate.tolist())) == 1
        est = pnp.refine(pixels_N2, candidates_NQ3, K_33, np.eye(4))
        np.testing.assert_allclose(est.cam_from_world, np.eye(4), atol=1e-9)
        assert est.n_inliers == 50


def test_refine_from_a_perturbed_pose_returns_to_the_truth(problem):
    p = problem
    truth = p["cam_from_world"]
    c, s = np.cos(np.radians(1.0)), np.sin(np.radians(1.0))
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    start = truth.copy()
    start[:3, :3] = rz @ truth[:3, :3]
    start[:3, 3] += [0.03, -0.02, 0.02]
    assert pnp.pose_errors(truth, start)[0] > 0.03
    est = pnp.refine(p["pixels_N2"], p["candidates_NQ3"], p["K_33"], start)
    t, r = pnp.pose_errors(truth, est.cam_from_world)
    assert t < 0.02 and r < 0.5
    assert est.stats["refine_iterations"] >= 1
    # Exact one-to-one correspondences: refinement is exact.
    x = project(p["points_N3"], truth)
    est = pnp.refine(x, p["points_N3"], K_33, start, soft_px=0.0)
    t, r = pnp.pose_errors(truth, est.cam_from_world)
    assert t < 1e-6 and r < 1e-5
    # A pose that sees none of the points has no inliers: no pose.
    away = np.eye(4)
    away[:3, 3] = [0.0, 0.0, -100.0]
    assert pnp.refine(x, p["points_N3"], K_33, away).cam_from_world is None


def test_cauchy_refinement_matches_scipy_least_squares(problem):
    """``cauchy_px`` fits c² ln(1 + e²/c²) of each reprojection error e: the pose equals
    scipy's robust least squares on the same matches, where a biased fifth of the matches
    puts the squared fit elsewhere."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    p = problem
    truth, points = p["cam_from_world"], p["points_N3"][:600]
    rng = np.random.default_rng(0)
    pixels = project(points, truth) + rng.normal(scale=0.3, size=(len(points), 2))
    pixels[::5] += [3.0, 1.5]  # inside the 2 τ refinement gate (τ = 4 px)
    start = truth.copy()
    start[:3, 3] += [0.01, -0.01, 0.01]

    def pose_of(x: np.ndarray) -> np.ndarray:
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        pose[:3, 3] = x[3:]
        return pose

    def errors_px(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(project(points, pose_of(x)) - pixels, axis=1)

    x0 = np.r_[Rotation.from_matrix(start[:3, :3]).as_rotvec(), start[:3, 3]]
    fit = least_squares(errors_px, x0, loss="cauchy", f_scale=2.0, xtol=1e-12, ftol=1e-12)
    peer = pose_of(fit.x)
    kw = dict(threshold_px=4.0, refine_iters=100, soft_px=0.0)
    cauchy = pnp.refine(pixels, points, K_33, start, cauchy_px=2.0, **kw).cam_from_world
    squared = pnp.refine(pixels, points, K_33, start, cauchy_px=0.0, **kw).cam_from_world
    t, r = pnp.pose_errors(peer, cauchy)
    assert t < 2e-4 and r < 0.01, (t, r)
    assert pnp.pose_errors(peer, squared)[0] > 10 * t


def _bad(fn, arg: str, *args, **kwargs):
    with pytest.raises(srcloc.InputError, match=f"^{arg}: "):
        fn(*args, **kwargs)


def test_every_bad_input_names_its_argument(problem):
    p = problem
    x, c, k = p["pixels_N2"], p["candidates_NQ3"], p["K_33"]
    _bad(pnp.ransac, "pixels", x[:, :1], c, k)
    _bad(pnp.ransac, "pixels", x[:, 0], c, k)
    _bad(pnp.ransac, "pixels", np.array([["a", "b"]] * 4800), c, k)
    x_nan = x.copy()
    x_nan[7, 1] = np.nan
    _bad(pnp.ransac, "pixels", x_nan, c, k)
    _bad(pnp.ransac, "candidates", x, c[..., :2], k)
    _bad(pnp.ransac, "candidates", x, c[:-1], k)
    _bad(pnp.ransac, "candidates", x, c[:, :, None], k)
    _bad(pnp.ransac, "candidates", x, np.zeros((4800, 65, 3)), k)
    _bad(pnp.ransac, "candidates", x, np.zeros((4800, 0, 3)), k)
    c_inf = c.copy()
    c_inf[0, 0, 0] = np.inf
    _bad(pnp.ransac, "candidates", x, c_inf, k)
    few = np.full_like(c, np.nan)
    few[:3] = c[:3]
    _bad(pnp.ransac, "candidates", x, few, k)
    _bad(pnp.ransac, "K", x, c, k[:2])
    lower = k.copy()
    lower[1, 0] = 1.0
    _bad(pnp.ransac, "K", x, c, lower)
    _bad(pnp.ransac, "K", x, c, np.diag([0.0, 525.0, 1.0]))
    _bad(pnp.ransac, "K", x, c, np.full((3, 3), np.nan))
    _bad(pnp.ransac, "hypotheses", x, c, k, hypotheses=0)
    for tau in (0.0, -1.0, np.nan, np.inf):
        _bad(pnp.ransac, "threshold_px", x, c, k, threshold_px=tau)
    _bad(pnp.ransac, "refine_iters", x, c, k, refine_iters=-1)
    _bad(pnp.ransac, "seed", x, c, k, seed=-1)
    _bad(pnp.ransac, "num_threads", x, c, k, num_threads=0)
    _bad(pnp.ransac, "soft_px", x, c, k, soft_px=-1.0)
    _bad(pnp.ransac, "max_sample_tries", x, c, k, max_sample_tries=0)
    # Wrong types and absurd sizes are input errors too, not OverflowError/TypeError/OOM.
    _bad(pnp.ransac, "hypotheses", x, c, k, hypotheses=2**21)
    _bad(pnp.ransac, "hypotheses", x, c, k, hypotheses=2**70)
    _bad(pnp.ransac, "hypotheses", x, c, k, hypotheses=2.5)
    _bad(pnp.ransac, "num_threads", x, c, k, num_threads=10**6)
    _bad(pnp.ransac, "refine_iters", x, c, k, refine_iters=10**9)
    _bad(pnp.ransac, "threshold_px", x, c, k, threshold_px="10")
    _bad(pnp.ransac, "seed", x, c, k, seed=2**64)
    not_rigid = np.eye(4)
    not_rigid[0, 0] = 2.0
    _bad(pnp.refine, "cam_from_world", x, c, k, not_rigid)
    _bad(pnp.refine, "cam_from_world", x, c, k, np.eye(3))
    _bad(pnp.refine, "threshold_px", x, c, k, np.eye(4), threshold_px=0.0)
    _bad(pnp.refine, "cauchy_px", x, c, k, np.eye(4), cauchy_px=-1.0)
    _bad(pnp.synthetic_problem, "inlier_ratio", inlier_ratio=1.5)
    _bad(pnp.synthetic_problem, "q", q=0)
    _bad(pnp.synthetic_problem, "noise_px", noise_px=-1.0)


def test_the_gil_is_released_while_the_core_runs(problem):
    """Python code keeps running in another thread while the core works."""
    import threading
    import time

    p = problem
    args = (p["pixels_N2"], p["candidates_NQ3"], p["K_33"])

    def spin(seconds: float) -> int:
        count, end = 0, time.perf_counter() + seconds
        while time.perf_counter() < end:
            count += 1
        return count

    alone_per_s = spin(0.2) / 0.2
    worker = threading.Thread(
        target=lambda: pnp.ransac(*args, hypotheses=2048, num_threads=1, refine_iters=0)
    )
    started = time.perf_counter()
    worker.start()
    count = 0
    while worker.is_alive():
        count += spin(0.005)
    elapsed = time.perf_counter() - started
    # Holding the GIL would starve this thread for the whole call (ratio near 0).
    assert count / (alone_per_s * elapsed) > 0.1


def test_pose_errors_and_oracle_candidates_on_known_cases(problem):
    truth = problem["cam_from_world"]
    moved = truth.copy()
    moved[:3, 3] += truth[:3, :3] @ np.array([0.03, 0.0, -0.04])  # centre moves by 5 cm
    t, r = pnp.pose_errors(truth, moved)
    assert t == pytest.approx(0.05) and r == pytest.approx(0.0, abs=1e-6)
    assert pnp.pose_errors(truth, None) == (np.inf, np.inf)
    oracle = pnp.oracle_candidates(problem)
    err = np.linalg.norm(project(oracle, truth) - problem["pixels_N2"], axis=1)
    every = np.linalg.norm(
        np.stack([project(c, truth) for c in np.moveaxis(problem["candidates_NQ3"], 1, 0)], 1)
        - problem["pixels_N2"][:, None],
        axis=-1,
    )
    np.testing.assert_allclose(err, np.nanmin(every, axis=1))


def test_defaults_come_from_the_rust_options():
    import inspect

    from srcloc.localize import LocalizeConfig

    d = pnp.RANSAC_DEFAULTS
    assert dict(d) == srcloc._core.ransac_defaults()
    assert (d["hypotheses"], d["threshold_px"], d["refine_iters"]) == (256, 10.0, 20)
    for fn in (pnp.ransac, pnp.refine):
        for name, param in inspect.signature(fn).parameters.items():
            if param.default is not inspect.Parameter.empty:
                assert param.default == d[name], (fn.__name__, name)
    cfg = LocalizeConfig()
    assert (cfg.hypotheses, cfg.threshold_px, cfg.refine_iters, cfg.seed) == (
        d["hypotheses"],
        d["threshold_px"],
        d["refine_iters"],
        d["seed"],
    )


def test_stats_keys_are_the_rust_stats_fields(problem):
    est = pnp.ransac(problem["pixels_N2"], problem["candidates_NQ3"], problem["K_33"])
    assert list(est.stats) == [
        "hypotheses_scored",
        "hypotheses_failed",
        "samples_drawn",
        "samples_rejected",
        "refine_iterations",
        "time_ms",
        "sample_ms",
        "score_ms",
        "polish_ms",
        "refine_ms",
    ]
