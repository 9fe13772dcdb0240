"""Localization: query image → dense features → leaf per grid pixel → one-to-many RANSAC pose."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from srcloc.confidence import (
    DEFAULT_MIN_CONFIDENCE,
    confidence_of,
    evidence,
    projected_confidence_of,
    projected_evidence,
)
from srcloc.errors import InputError
from srcloc.geometry import GRID_STRIDE
from srcloc.pnp import RANSAC_DEFAULTS


@dataclass
class LocalizeConfig:
    """Options of one query.

    The one-to-many RANSAC (:func:`srcloc.pnp.ransac`) draws ``hypotheses`` minimal sets,
    counts inliers within ``threshold_px`` (px) and refines its winner for up to
    ``refine_iters`` rounds; it sees only the ``max_pixels`` most confident grid pixels
    (None: all), since the match refinement afterwards uses every pixel.

    ``match_refine``: refine the RANSAC pose on one-to-one matches of each pixel to the most
    similar mapping cell of its predicted leaf (:mod:`srcloc.matching`), with inliers within
    ``match_threshold_px`` (px); models without a descriptor bank skip it. ``match_subcell``
    moves each matched pixel to the sub-cell peak of its similarity first
    (:func:`srcloc.matching.subcell_shift_cells`), which is what makes a gate tighter than
    the 8 px grid pay. ``match_cauchy_px``: both match refinements fit a Cauchy loss of this
    scale (px) to the reprojection errors, not their squares (0: the squares), because the
    sub-cell positions' errors are correlated over image regions and a robust fit lets the
    regions that disagree pull the pose less (docs/measurements.md, "Cauchy loss").

    ``match_projected``: match every grid pixel once more, whatever its leaf, to the most
    similar bank cell whose point the refined pose projects within ``projected_radius_cells``
    cells of it and that no nearer bank point hides
    (:meth:`srcloc.matching.DescriptorBank.projected_cells`), and refine on those matches
    with inliers within ``projected_threshold_px`` (px). It recovers the pixels whose leaf
    was wrong, the common case on views far from the mapping frames, and its evidence judges
    the pose it refines (:func:`srcloc.confidence.projected_confidence_of`); the
    :attr:`Localization.confidence` is then the larger of the two stages'. None (the
    default) runs it only to rescue a pose whose match-refinement confidence is below
    ``min_confidence``; True on every pose; False never. It is not on every pose by default
    because it costs a second search and refinement and did not help on every scene
    (docs/measurements.md, "New viewpoints").

    ``seed`` makes the RANSAC deterministic; ``num_threads`` (None: torch's and rayon's
    defaults) applies to this query only. The measurements behind ``max_pixels`` and
    ``match_threshold_px`` are in ``docs/measurements.md`` ("Localization").

    ``bf16``: run the classifier with bf16 weights, channels-last
    (:meth:`srcloc.models.classifier.HierarchicalClassifier.fast_copy`); False runs it in
    float32 as srcloc did before (docs/measurements.md, "Localization", has what each costs
    and gives); None (the default): bf16 where
    :func:`srcloc.models.classifier.native_bf16` says the CPU runs it natively, since
    elsewhere bf16 is emulated and slower than float32.

    ``min_confidence``: a pose whose :attr:`Localization.confidence` (the calibrated
    probability that it is within 5 cm / 5°, :mod:`srcloc.confidence`) is below this is
    rejected: ``cam_to_world`` is None and ``rejected`` is True. 0 returns every pose found.
    """

    hypotheses: int = RANSAC_DEFAULTS["hypotheses"]
    threshold_px: float = RANSAC_DEFAULTS["threshold_px"]
    refine_iters: int = RANSAC_DEFAULTS["refine_iters"]
    max_pixels: int | None = 2000
    match_refine: bool = True
    match_threshold_px: float = 4.0
    match_subcell: bool = True
    match_cauchy_px: float = 2.0
    match_projected: bool | None = None
    projected_radius_cells: int = 1
    projected_threshold_px: float = 2.0
    bf16: bool | None = None
    min_confidence: float = DEFAULT_MIN_CONFIDENCE
    seed: int = RANSAC_DEFAULTS["seed"]
    num_threads: int | None = None

    def validate(self) -> LocalizeConfig:
        """Return self, or raise :class:`InputError` naming the first bad field."""

        def integer(value: object) -> bool:
            return isinstance(value, int | np.integer) and not isinstance(value, bool)

        def number(value: object) -> bool:
            return isinstance(value, int | float | np.number) and not isinstance(value, bool)

        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise InputError(f"LocalizeConfig.{name}: {what}, got {getattr(self, name)!r}")

        need(integer(self.hypotheses) and self.hypotheses >= 1, "hypotheses", "an int >= 1")
        for name in ("threshold_px", "match_threshold_px", "projected_threshold_px"):
            value = getattr(self, name)
            need(number(value) and math.isfinite(value) and value > 0, name, "a number > 0")
        need(
            number(self.match_cauchy_px)
            and math.isfinite(self.match_cauchy_px)
            and self.match_cauchy_px >= 0,
            "match_cauchy_px",
            "a number >= 0",
        )
        need(integer(self.refine_iters) and self.refine_iters >= 0, "refine_iters", "an int >= 0")
        need(
            self.max_pixels is None or (integer(self.max_pixels) and self.max_pixels >= 4),
            "max_pixels",
            "an int >= 4 or None",
        )
        need(
            integer(self.projected_radius_cells) and 0 <= self.projected_radius_cells <= 4,
            "projected_radius_cells",
            "an int in [0, 4]",
        )
        for name in ("match_refine", "match_subcell"):
            need(isinstance(getattr(self, name), bool), name, "True or False")
        need(
            self.match_projected is None or isinstance(self.match_projected, bool),
            "match_projected",
            "True, False or None",
        )
        need(self.bf16 is None or isinstance(self.bf16, bool), "bf16", "True, False or None")
        need(
            number(self.min_confidence) and 0.0 <= self.min_confidence <= 1.0,
            "min_confidence",
            "a number in [0, 1]",
        )
        need(integer(self.seed) and self.seed >= 0, "seed", "an int >= 0")
        need(
            self.num_threads is None or (integer(self.num_threads) and self.num_threads >= 1),
            "num_threads",
            "an int >= 1 or None",
        )
        return self


@dataclass
class Localization:
    """The pose of one query, or `cam_to_world is None` when none was found or accepted.

    `confidence`: probability in [0, 1] that the estimated pose is within 5 cm / 5° (0 when
    no pose was found); `estimated_cam_to_world`: the pose found, whether accepted or not
    (for debugging a rejection); `evidence`: what the confidence was computed from;
    `scene`: the name of the scene it was localized in, set by :class:`srcloc.SceneSet`.
    """

    cam_to_world: np.ndarray | None
    inliers: np.ndarray  # (H/8 · W/8,) bool over the grid pixels, row-major
    n_inliers: int
    score: float
    timings_ms: dict[str, float] = field(default_factory=dict)
    confidence: float = 0.0
    estimated_cam_to_world: np.ndarray | None = None
    evidence: dict[str, float] = field(default_factory=dict)
    scene: str | None = None

    @property
    def found(self) -> bool:
        return self.cam_to_world is not None

    @property
    def rejected(self) -> bool:
        """A pose was found but its confidence was below `LocalizeConfig.min_confidence`."""
        return self.estimated_cam_to_world is not None and self.cam_to_world is None


def grid_pixels(height: int, width: int) -> np.ndarray:
    """(H/8 · W/8, 2) pixel centres of the 1/8 grid, x = 4 + 8j, y = 4 + 8i, row-major."""
    ys, xs = np.meshgrid(
        np.arange(height // GRID_STRIDE) * GRID_STRIDE + GRID_STRIDE / 2,
        np.arange(width // GRID_STRIDE) * GRID_STRIDE + GRID_STRIDE / 2,
        indexing="ij",
    )
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


MIN_QUERY_SIDE_PX = 32


def to_working_size(
    image_HW3: np.ndarray, K_33: np.ndarray, size_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Resize the query to the model's working size; K is scaled with the image."""
    image = np.asarray(image_HW3)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"image: expected (H, W, 3) uint8, got {image.dtype} {image.shape}")
    h, w = image.shape[:2]
    if min(h, w) < MIN_QUERY_SIDE_PX:
        # Up-sampling a thumbnail to the working size invents the detail the networks read.
        raise InputError(
            f"image: {h}x{w} px is too small to localize (each side must be at least "
            f"{MIN_QUERY_SIDE_PX} px)"
        )
    K = np.asarray(K_33, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"K: must have shape (3, 3), got {K.shape}")
    if (h, w) == tuple(size_hw):
        return image, K
    import cv2

    from srcloc.data.readers.build import scale_intrinsics

    interpolation = cv2.INTER_AREA if size_hw[1] < w else cv2.INTER_LINEAR
    resized = cv2.resize(image, (size_hw[1], size_hw[0]), interpolation=interpolation)
    return resized, scale_intrinsics(K, (h, w), size_hw)


class Localizer:
    """The networks of one SceneModel, built once and reused for every query."""

    def __init__(self, model) -> None:
        self.extractor = model.extractor()
        # Scenes whose models share this key share the query's features (srcloc.SceneSet).
        self.extractor_key = (model.extractor_name, model.extractor_digest)
        self.classifier = model.classifier()
        self._fast_classifier = None
        self.leaf_id_table = model.leaf_id_table
        self.leaf_candidates = model.leaf_candidates
        self.bank = model.bank
        self.image_size = tuple(int(v) for v in model.info["image_size"])

    def localize(
        self, image_HW3: np.ndarray, K_33: np.ndarray, config: LocalizeConfig | None = None
    ) -> Localization:
        """Pose of one query image (see docs/design.md §1 "Localization")."""
        from srcloc.threads import torch_threads

        cfg = (config or LocalizeConfig()).validate()
        t0 = time.perf_counter()
        image, K = to_working_size(image_HW3, K_33, self.image_size)
        with torch_threads(cfg.num_threads):
            features = self.extractor.extract(image)
            return self.localize_features(features, K, cfg, 1e3 * (time.perf_counter() - t0))

    def leaves(self, features, cfg: LocalizeConfig) -> tuple[np.ndarray, np.ndarray]:
        """The classifier's leaf (int64, -1: none) and its probability (float32) for each
        cell of the query's (C, H/8, W/8) features, both (H/8 · W/8,) row-major."""
        from srcloc.models.classifier import native_bf16

        classifier = self.classifier
        if native_bf16() if cfg.bf16 is None else cfg.bf16:
            if self._fast_classifier is None:
                self._fast_classifier = classifier.fast_copy(bf16=True)
            classifier = self._fast_classifier
        leaf_BHW, prob_BHW, _ = classifier.predict(features[None], self.leaf_id_table)
        return leaf_BHW[0].numpy().ravel(), prob_BHW[0].numpy().ravel()

    def localize_features(
        self, features, K: np.ndarray, cfg: LocalizeConfig, extractor_ms: float
    ) -> Localization:
        """:meth:`localize` from the query's (C, H/8, W/8) features at the working size, K
        scaled to it; torch runs on the threads the caller set."""
        import torch

        from srcloc import pnp

        t1 = time.perf_counter()
        leaf, prob = self.leaves(features, cfg)
        t2 = time.perf_counter()
        grid_hw = tuple(features.shape[1:])
        pixels = grid_pixels(GRID_STRIDE * grid_hw[0], GRID_STRIDE * grid_hw[1])
        valid = np.flatnonzero(leaf >= 0)
        keep = valid
        if cfg.max_pixels is not None and keep.size > cfg.max_pixels:
            keep = np.sort(keep[np.argsort(-prob[keep], kind="stable")[: cfg.max_pixels]])
        estimate = pnp.ransac(
            pixels[keep],
            self.leaf_candidates[leaf[keep]],
            K,
            hypotheses=cfg.hypotheses,
            threshold_px=cfg.threshold_px,
            refine_iters=cfg.refine_iters,
            seed=cfg.seed,
            num_threads=cfg.num_threads,
        )
        t3 = time.perf_counter()
        cam_from_world = estimate.cam_from_world
        inliers = np.zeros(len(pixels), dtype=bool)
        inliers[keep] = estimate.inliers
        match_inliers = match_pixels = 0
        inlier_pairs = None  # (grid cells, bank rows) of the match inliers, for the confidence
        query_CM = features.reshape(features.shape[0], -1)
        if cfg.match_refine and self.bank is not None and cam_from_world is not None:
            # Every pixel with a leaf: a wrong leaf gives a far match, which the gate drops.
            best = self.bank.best_cells(query_CM[:, torch.from_numpy(valid)], leaf[valid])
            have = best >= 0
            refined = self._refine_on_matches(
                features, K, cam_from_world, valid[have], best[have], cfg.match_threshold_px, cfg
            )
            if refined is not None:
                cam_from_world, cells, rows, matched_inliers = refined
                inliers[:] = False
                inliers[cells] = matched_inliers
                match_pixels, match_inliers = len(cells), int(matched_inliers.sum())
                inlier_pairs = (cells[matched_inliers], rows[matched_inliers])
        # The confidence is calibrated on the evidence up to here (docs/design.md §1 step 6).
        t_evidence = time.perf_counter()
        ev = evidence(
            ransac_inliers=estimate.n_inliers if cam_from_world is not None else 0,
            ransac_pixels=len(keep),
            match_inliers=match_inliers,
            match_pixels=match_pixels,
            match_similarity=(
                0.0 if inlier_pairs is None else self._mean_similarity(query_CM, *inlier_pairs)
            ),
            inliers_HW=inliers.reshape(grid_hw),
        )
        confidence = confidence_of(ev) if cam_from_world is not None else 0.0
        confidence_s = time.perf_counter() - t_evidence
        projected = (
            confidence < cfg.min_confidence if cfg.match_projected is None else cfg.match_projected
        )
        if projected and self.bank is not None and cam_from_world is not None:
            best = self.bank.projected_cells(
                features, K, cam_from_world, cfg.projected_radius_cells
            )
            cells = np.flatnonzero(best >= 0)
            refined = self._refine_on_matches(
                features, K, cam_from_world, cells, best[cells], cfg.projected_threshold_px, cfg
            )
            if refined is not None:
                cam_from_world, cells, rows, matched_inliers = refined
                inliers[:] = False
                inliers[cells] = matched_inliers
                t_evidence = time.perf_counter()
                ev |= projected_evidence(
                    inliers=int(matched_inliers.sum()),
                    pixels=len(cells),
                    similarity=self._mean_similarity(
                        query_CM, cells[matched_inliers], rows[matched_inliers]
                    ),
                    inliers_HW=inliers.reshape(grid_hw),
                )
                confidence = max(confidence, projected_confidence_of(ev))
                confidence_s += time.perf_counter() - t_evidence
        t4 = time.perf_counter()
        estimated = None if cam_from_world is None else np.linalg.inv(cam_from_world)
        accepted = estimated is not None and confidence >= cfg.min_confidence
        t5 = time.perf_counter()
        timings = {
            "extractor": extractor_ms,
            "classifier": 1e3 * (t2 - t1),
            "ransac": 1e3 * (t3 - t2),
            "match": 1e3 * (t4 - t3 - confidence_s),
            "confidence": 1e3 * (t5 - t4 + confidence_s),
            "total": extractor_ms + 1e3 * (time.perf_counter() - t1),
        }
        return Localization(
            estimated if accepted else None,
            inliers,
            int(inliers.sum()),
            float(estimate.score),
            timings,
            confidence=confidence,
            estimated_cam_to_world=estimated,
            evidence=ev,
        )

    def _refine_on_matches(
        self,
        features,
        K: np.ndarray,
        cam_from_world: np.ndarray,
        cells: np.ndarray,
        rows: np.ndarray,
        threshold_px: float,
        cfg: LocalizeConfig,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """Refine ``cam_from_world`` on one-to-one matches of grid ``cells`` to bank
        ``rows`` (each pixel moved to its sub-cell peak first with ``cfg.match_subcell``):
        (pose, cells, rows, inliers), or None with fewer than 4 matches or inliers."""
        from srcloc import pnp
        from srcloc.matching import subcell_shift_cells

        if len(cells) < 4:
            return None
        pixels = grid_pixels(GRID_STRIDE * features.shape[1], GRID_STRIDE * features.shape[2])
        matched_pixels = pixels[cells]
        if cfg.match_subcell:
            shift = subcell_shift_cells(features, cells, self.bank.descriptors_of(rows))
            matched_pixels = matched_pixels + GRID_STRIDE * shift
        refined = pnp.refine(
            matched_pixels,
            self.bank.points_M3[rows, None],
            K,
            cam_from_world,
            threshold_px=threshold_px,
            refine_iters=cfg.refine_iters,
            num_threads=cfg.num_threads,
            cauchy_px=cfg.match_cauchy_px,
        )
        if refined.cam_from_world is None:
            return None
        return refined.cam_from_world, cells, rows, refined.inliers

    def _mean_similarity(self, query_CM, cells: np.ndarray, rows: np.ndarray) -> float:
        """Mean cosine similarity of the query descriptors (columns of ``query_CM``, any
        scale) of grid ``cells`` to their matched unit bank ``rows``; 0 without any."""
        import torch

        if len(cells) == 0:
            return 0.0
        query_NC = query_CM[:, torch.from_numpy(cells)].float().T.numpy()
        bank_NC = self.bank.descriptors_of(rows)
        norms = np.maximum(np.linalg.norm(query_NC, axis=1), 1e-12)
        return float(np.mean(np.einsum("nc,nc->n", query_NC, bank_NC) / norms))
