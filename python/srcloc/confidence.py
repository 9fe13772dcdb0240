"""How likely a localization is right: a calibrated probability from the pipeline's evidence.

A pose is "right" when it lies within 5 cm / 5° of the truth. The evidence is what the
pipeline computes anyway — how many pixels agree with the pose after the RANSAC and after
the descriptor-match refinement, how alike the matched descriptors are, and how widely the
agreeing pixels cover the image — and a logistic model turns it into a probability. An image
of another place can still give a pose with many RANSAC inliers (a blank frame predicts the
same leaves everywhere); what it cannot give is many pixels that match their mapping cells
closely, spread over the image, under one pose.

A view far from every mapping frame can be right and still have few such pixels, because
its leaves are mostly wrong. The projected match (:attr:`srcloc.localize.LocalizeConfig.
match_projected`) then gathers, for every pixel, the bank cell the pose itself projects
there; a right pose finds many that agree with it, a wrong one few. A second logistic model,
over that stage's evidence (:data:`PROJECTED_FEATURES`), judges the pose it refines.

Both sets of coefficients are fitted by ``benches/fit_confidence.py`` on scenes that the
checks in ``tests/test_confidence.py`` never see; docs/design.md §1 "Confidence" says how.
"""

from __future__ import annotations

import math

import numpy as np

# Image blocks (rows, columns) whose coverage by inliers is the spread: 6 x 8 of the grid.
SPREAD_BLOCKS = (6, 8)

FEATURES = (
    "log_match_inliers",
    "match_inlier_fraction",
    "match_similarity",
    "inlier_spread",
    "log_ransac_inliers",
    "ransac_inlier_fraction",
)
# Fitted by benches/fit_confidence.py (a logistic regression over FEATURES).
COEFFICIENTS = {
    "log_match_inliers": 0.2091,
    "match_inlier_fraction": 2.0332,
    "match_similarity": 1.0102,
    "inlier_spread": 1.5996,
    "log_ransac_inliers": 0.3720,
    "ransac_inlier_fraction": 1.4486,
    "intercept": -6.6409,
}
PROJECTED_FEATURES = (
    "log_projected_inliers",
    "projected_inlier_fraction",
    "projected_similarity",
    "projected_spread",
)
# Fitted by benches/fit_confidence.py (a logistic regression over PROJECTED_FEATURES).
PROJECTED_COEFFICIENTS = {
    "log_projected_inliers": 0.5683,
    "projected_inlier_fraction": 3.3718,
    "projected_similarity": 9.3249,
    "projected_spread": 3.1621,
    "intercept": -15.3075,
}
# LocalizeConfig.min_confidence's default, chosen on the fit scenes (benches/fit_confidence.py).
DEFAULT_MIN_CONFIDENCE = 0.5


def evidence(
    *,
    ransac_inliers: int,
    ransac_pixels: int,
    match_inliers: int,
    match_pixels: int,
    match_similarity: float,
    inliers_HW: np.ndarray,
) -> dict[str, float]:
    """The evidence of one localization, as plain numbers (kept in ``Localization.evidence``).

    ``match_similarity``: mean cosine similarity of the match-refinement inliers to their
    bank cells (0 without a refinement); ``inliers_HW``: its inliers (the RANSAC's without
    one) on the 1/8 grid. The projected match's keys are 0 until
    :func:`projected_evidence` fills them.
    """
    return {
        "ransac_inliers": int(ransac_inliers),
        "ransac_pixels": int(ransac_pixels),
        "match_inliers": int(match_inliers),
        "match_pixels": int(match_pixels),
        "match_similarity": float(match_similarity),
        "inlier_spread": spread(inliers_HW),
        **projected_evidence(
            inliers=0, pixels=0, similarity=0.0, inliers_HW=np.zeros((0, 0), dtype=bool)
        ),
    }


def projected_evidence(
    *, inliers: int, pixels: int, similarity: float, inliers_HW: np.ndarray
) -> dict[str, float]:
    """The projected match's evidence: its refinement's inliers among the ``pixels`` it
    matched, their mean cosine similarity to their bank cells, and the spread of its
    ``inliers_HW`` on the 1/8 grid."""
    return {
        "projected_inliers": int(inliers),
        "projected_pixels": int(pixels),
        "projected_similarity": float(similarity),
        "projected_spread": spread(inliers_HW),
    }


def spread(inliers_HW: np.ndarray) -> float:
    """Fraction of the SPREAD_BLOCKS image blocks that hold at least one inlier."""
    h, w = inliers_HW.shape
    rows = np.minimum(np.arange(h) * SPREAD_BLOCKS[0] // max(h, 1), SPREAD_BLOCKS[0] - 1)
    cols = np.minimum(np.arange(w) * SPREAD_BLOCKS[1] // max(w, 1), SPREAD_BLOCKS[1] - 1)
    ii, jj = np.nonzero(inliers_HW)
    occupied = np.zeros(SPREAD_BLOCKS, dtype=bool)
    occupied[rows[ii], cols[jj]] = True
    return float(occupied.mean())


def feature_vector(ev: dict) -> np.ndarray:
    """FEATURES of an evidence dict, in order."""
    return np.array(
        [
            math.log1p(ev["match_inliers"]),
            ev["match_inliers"] / max(ev["match_pixels"], 1),
            ev["match_similarity"],
            ev["inlier_spread"],
            math.log1p(ev["ransac_inliers"]),
            ev["ransac_inliers"] / max(ev["ransac_pixels"], 1),
        ]
    )


def projected_feature_vector(ev: dict) -> np.ndarray:
    """PROJECTED_FEATURES of an evidence dict, in order."""
    return np.array(
        [
            math.log1p(ev["projected_inliers"]),
            ev["projected_inliers"] / max(ev["projected_pixels"], 1),
            ev["projected_similarity"],
            ev["projected_spread"],
        ]
    )


def _logistic(x: np.ndarray, names: tuple[str, ...], coefficients: dict) -> float:
    weights = np.array([coefficients[name] for name in names])
    z = float(x @ weights) + coefficients["intercept"]
    return 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0


def confidence_of(ev: dict) -> float:
    """Probability in [0, 1] that the pose behind evidence ``ev`` is within 5 cm / 5°,
    judged by the match refinement (before any projected match)."""
    return _logistic(feature_vector(ev), FEATURES, COEFFICIENTS)


def projected_confidence_of(ev: dict) -> float:
    """The same probability for the pose the projected match refined, judged by that
    stage's evidence (0 where it did not run)."""
    if ev["projected_pixels"] == 0:
        return 0.0
    return _logistic(projected_feature_vector(ev), PROJECTED_FEATURES, PROJECTED_COEFFICIENTS)


def unrelated_images(height: int = 480, width: int = 640, seed: int = 0) -> list[np.ndarray]:
    """Eight (H, W, 3) uint8 images of no scene — black, grey, white, one random colour,
    three of uniform noise, one of Gaussian noise — that a localizer must reject; the
    calibration's negatives besides images of other places."""
    rng = np.random.default_rng(seed)
    shape = (height, width, 3)
    colour = rng.integers(0, 256, 3).astype(np.uint8)
    return [
        *(np.full(shape, v, np.uint8) for v in (0, 128, 255)),
        np.broadcast_to(colour, shape).copy(),
        *(rng.integers(0, 256, shape).astype(np.uint8) for _ in range(3)),
        np.clip(rng.normal(128, 40, shape), 0, 255).astype(np.uint8),
    ]
