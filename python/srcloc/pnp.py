"""One-to-many PnP-RANSAC (Rust core ``ransac_core``), the geometric step of SRC localization.

Poses are ``cam_from_world`` (world → camera, OpenCV convention): a pixel is
``x ≃ K (R X + t)``. Each pixel carries 1..q candidate world points (``(N, q, 3)``, NaN rows
are padding, or ``(N, 3)`` for one-to-one); a pixel without a finite candidate is ignored.
Float32 and non-contiguous arrays are accepted. Bad input raises :class:`srcloc.InputError`
naming the argument; "no pose" is ``Estimate.cam_from_world is None``, not an error.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt

from srcloc import _core
from srcloc.geometry import pose_errors_cm_deg

__all__ = [
    "RANSAC_DEFAULTS",
    "Estimate",
    "oracle_candidates",
    "pose_errors",
    "ransac",
    "refine",
    "synthetic_problem",
]

#: The keyword defaults of :func:`ransac` and :func:`refine`, read from the Rust
#: ``RansacOptions::default()`` (crates/ransac_core/src/options.rs), their one source.
RANSAC_DEFAULTS: Mapping[str, Any] = MappingProxyType(_core.ransac_defaults())
_D = RANSAC_DEFAULTS


@dataclass(frozen=True)
class Estimate:
    """A pose estimate.

    ``cam_from_world`` is (4, 4) float64 world→camera, or None when no pose has 4 inliers.
    ``inliers`` (N,) bool: the pixel's best candidate reprojects within ``threshold_px``.
    ``score`` is Σ sigmoid(0.5 (e_j − τ)) at the returned pose (lower is better; NaN without
    a pose). ``best_candidate`` (N,) int64: slot of each pixel's best candidate (−1 if none).
    ``stats``: the fields of the Rust ``ransac_core::Stats`` by name — hypotheses_scored,
    hypotheses_failed, samples_drawn, samples_rejected, refine_iterations, time_ms and its
    stages sample_ms (minimal sets + P3P), score_ms, polish_ms (local optimisation),
    refine_ms.
    """

    cam_from_world: npt.NDArray[np.float64] | None
    inliers: npt.NDArray[np.bool_]
    n_inliers: int
    score: float
    best_candidate: npt.NDArray[np.int64]
    stats: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def _from_core(cls, d: dict[str, Any]) -> Estimate:
        return cls(
            cam_from_world=d["cam_from_world"],
            inliers=d["inliers"],
            n_inliers=int(d["n_inliers"]),
            score=float(d["score"]),
            best_candidate=d["best_candidate"],
            stats=dict(d["stats"]),
        )


def _options(arguments: dict[str, Any]) -> dict[str, Any]:
    """The RANSAC options among a function's arguments (its ``locals()`` before any other
    name is bound): those that :data:`RANSAC_DEFAULTS` names, which the Rust core reads by
    name."""
    return {name: value for name, value in arguments.items() if name in RANSAC_DEFAULTS}


def ransac(
    pixels_N2: npt.ArrayLike,
    candidates_NQ3: npt.ArrayLike,
    K_33: npt.ArrayLike,
    *,
    hypotheses: int = _D["hypotheses"],
    threshold_px: float = _D["threshold_px"],
    refine_iters: int = _D["refine_iters"],
    seed: int = _D["seed"],
    num_threads: int | None = _D["num_threads"],
    soft_px: float = _D["soft_px"],
    max_sample_tries: int = _D["max_sample_tries"],
    local_optimization: int = _D["local_optimization"],
    cauchy_px: float = _D["cauchy_px"],
) -> Estimate:
    """Robust pose from one-to-many 2D–3D correspondences (paper §3.3).

    ``hypotheses`` minimal sets of 4 distinct pixels must all reproject within
    ``threshold_px`` (up to ``max_sample_tries`` draws per hypothesis): P3P on a random
    candidate of each of the first three, the fourth checked through its best candidate;
    the lowest soft outlier count wins after the ``local_optimization`` best are briefly
    polished; then up to ``refine_iters`` rounds of inlier selection + Levenberg–Marquardt
    (``soft_px`` = 0 matches each inlier to its best candidate as in the paper; the default
    matches it to a soft candidate average, which does not drift; ``cauchy_px`` > 0 fits a
    Cauchy loss c² ln(1 + e²/c²) of that scale c (px) to the reprojection errors e instead
    of their squares, 0 the squares). Deterministic for a ``seed`` whatever
    ``num_threads`` (None: all cores). The GIL is released. The defaults are
    :data:`RANSAC_DEFAULTS`; bad options raise :class:`srcloc.InputError` naming them.
    """
    options = _options(locals())
    return Estimate._from_core(_core.pnp_estimate(pixels_N2, candidates_NQ3, K_33, options))


def refine(
    pixels_N2: npt.ArrayLike,
    candidates_NQ3: npt.ArrayLike,
    K_33: npt.ArrayLike,
    cam_from_world: npt.ArrayLike,
    *,
    threshold_px: float = _D["threshold_px"],
    refine_iters: int = _D["refine_iters"],
    soft_px: float = _D["soft_px"],
    num_threads: int | None = _D["num_threads"],
    cauchy_px: float = _D["cauchy_px"],
) -> Estimate:
    """Refines ``cam_from_world`` (4, 4) as :func:`ransac` refines its winner.

    ``Estimate.cam_from_world`` is None when fewer than 4 pixels are inliers of it.
    """
    options = _options(locals())
    return Estimate._from_core(
        _core.pnp_estimate(pixels_N2, candidates_NQ3, K_33, options, cam_from_world)
    )


def synthetic_problem(
    seed: int = 0,
    inlier_ratio: float = 0.3,
    q: int = 10,
    *,
    scene_seed: int = 0,
    noise_px: float = 1.0,
) -> dict[str, np.ndarray]:
    """A realistic one-to-many problem, for tests, benchmarks and examples.

    A 4 × 3 × 3 m room with furniture, split by a 64 × 64 K-Means into 4096 compact leaves
    of ``q`` centres each (cached per ``scene_seed``, q); a 640 × 480 camera (f = 525) at a
    random pose sees the 60 × 80 grid. Inlier pixels (``inlier_ratio``) get their true
    leaf's centres as candidates, outliers a random other leaf's; pixels carry
    ``noise_px`` Gaussian noise. Returns ``pixels_N2``, ``candidates_NQ3`` (NaN-padded),
    ``K_33``, ``cam_from_world`` (ground truth), ``is_inlier`` and ``points_N3`` (the true
    surface point of each pixel).
    """
    options = dict(
        seed=seed, inlier_ratio=inlier_ratio, q=q, scene_seed=scene_seed, noise_px=noise_px
    )
    return dict(_core.pnp_synthetic_problem(options))


def oracle_candidates(problem: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 3): each pixel's candidate that reprojects best under the TRUE pose of a
    :func:`synthetic_problem` — the one-to-one input a perfect candidate choice would give a
    one-to-one solver (an upper bound for peers such as OpenCV or PoseLib)."""
    cands, pixels, t = problem["candidates_NQ3"], problem["pixels_N2"], problem["cam_from_world"]
    cam = cands @ t[:3, :3].T + t[:3, 3]
    uv = cam @ problem["K_33"].T
    err = np.linalg.norm(uv[..., :2] / uv[..., 2:3] - pixels[:, None], axis=-1)
    err = np.where(np.isnan(err), np.inf, err)
    return cands[np.arange(len(pixels)), np.argmin(err, axis=1)]


def pose_errors(
    truth_cam_from_world: npt.ArrayLike, found_cam_from_world: npt.ArrayLike | None
) -> tuple[float, float]:
    """Camera-centre distance (scene units) and rotation angle (degrees) between two
    ``cam_from_world`` poses; (inf, inf) when ``found`` is None (no pose)."""
    if found_cam_from_world is None:
        return np.inf, np.inf
    t_cm, r_deg = pose_errors_cm_deg(
        np.linalg.inv(np.asarray(found_cam_from_world, dtype=np.float64)),
        np.linalg.inv(np.asarray(truth_cam_from_world, dtype=np.float64)),
    )
    return t_cm / 100.0, r_deg
