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
over that stage's evidence (:data:`PROJECTED_FEATURES`), judges the pose it refines. A
third, over the tracked step's (:data:`TRACK_FEATURES`: how many bank points the pose
brings into the image and how many of them agree with the query's fine map), judges a video
frame's pose tracked from a prior.

Both sets of coefficients are fitted by ``benches/fit_confidence.py`` on scenes that the
checks in ``tests/test_confidence.py`` never see; docs/design.md §1 "Confidence" says how.
The features, the coefficients and the evidence are computed in the Rust query core
(``crates/query_core/src/confidence.rs``), their one place; this module reads them.
"""

from __future__ import annotations

import numpy as np

from srcloc import _core

_CALIBRATION = _core.confidence_calibration()
# Image blocks (rows, columns) whose coverage by inliers is the spread.
SPREAD_BLOCKS: tuple[int, int] = tuple(_CALIBRATION["spread_blocks"])
FEATURES: tuple[str, ...] = tuple(_CALIBRATION["features"])
# A logistic regression over FEATURES (and "intercept"), fitted by benches/fit_confidence.py.
COEFFICIENTS: dict[str, float] = dict(_CALIBRATION["coefficients"])
PROJECTED_FEATURES: tuple[str, ...] = tuple(_CALIBRATION["projected_features"])
# A logistic regression over PROJECTED_FEATURES, fitted the same way.
PROJECTED_COEFFICIENTS: dict[str, float] = dict(_CALIBRATION["projected_coefficients"])
TRACK_FEATURES: tuple[str, ...] = tuple(_CALIBRATION["track_features"])
# A logistic regression over TRACK_FEATURES, fitted by benches/fit_confidence.py --track.
TRACK_COEFFICIENTS: dict[str, float] = dict(_CALIBRATION["track_coefficients"])
# LocalizeConfig.min_confidence's default, chosen on the fit scenes (benches/fit_confidence.py).
DEFAULT_MIN_CONFIDENCE: float = _core.localize_defaults()["min_confidence"]


def feature_vector(ev: dict) -> np.ndarray:
    """FEATURES of an evidence dict (``Localization.evidence``), in order."""
    return np.array(_core.confidence_features(ev)[0])


def projected_feature_vector(ev: dict) -> np.ndarray:
    """PROJECTED_FEATURES of an evidence dict, in order."""
    return np.array(_core.confidence_features(ev)[1])


def track_feature_vector(ev: dict) -> np.ndarray:
    """TRACK_FEATURES of an evidence dict, in order."""
    return np.array(_core.confidence_features(ev)[2])


def confidence_of(ev: dict) -> float:
    """Probability in [0, 1] that the pose behind evidence ``ev`` is within 5 cm / 5°,
    judged by the match refinement (before any projected match)."""
    return _core.confidence_of(ev)[0]


def projected_confidence_of(ev: dict) -> float:
    """The same probability for the pose the projected match refined, judged by that
    stage's evidence (0 where it did not run)."""
    return _core.confidence_of(ev)[1]


def track_confidence_of(ev: dict) -> float:
    """The same probability for a tracked pose (:meth:`srcloc.localize.Localizer.track`),
    judged by the tracked step's evidence (0 where the frame was not tracked)."""
    return _core.confidence_of(ev)[2]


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
