"""Localization: query image → dense features → leaf per grid pixel → pose.

This module runs the two torch networks; everything after them — the pixel choice, the
one-to-many RANSAC, the descriptor match and its refinements, the evidence, the confidence
and the rejection — is the Rust query core (``crates/query_core``), called once per query
through ``srcloc._core.localize_grid``: the same code the native and C paths run.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from srcloc import _core
from srcloc.errors import InputError
from srcloc.geometry import MIN_QUERY_SIDE_PX, scale_intrinsics

# The defaults of every LocalizeConfig field but bf16, from the Rust LocalizeOptions, their
# one source (crates/query_core/src/options.rs).
_D = _core.localize_defaults()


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
    moves each matched pixel to the sub-cell peak of its similarity first (a parabola
    through the similarity at the cell and its neighbours, ``query_core::subcell``), which
    is what makes a gate tighter than the 8 px grid pay. ``match_cauchy_px``: both match
    refinements fit a Cauchy loss of this scale (px) to the reprojection errors, not their
    squares (0: the squares), because the
    sub-cell positions' errors are correlated over image regions and a robust fit lets the
    regions that disagree pull the pose less (docs/measurements.md, "Cauchy loss").

    ``match_projected``: match every grid pixel once more, whatever its leaf, to the most
    similar bank cell whose point the refined pose projects within ``projected_radius_cells``
    cells of it and that no nearer bank point hides
    (``descriptor_bank::best_projected_cells``), and refine on those matches
    with inliers within ``projected_threshold_px`` (px). It recovers the pixels whose leaf
    was wrong, the common case on views far from the mapping frames, and its evidence judges
    the pose it refines (:func:`srcloc.confidence.projected_confidence_of`); the
    :attr:`Localization.confidence` is then the larger of the two stages'. None (the
    default) runs it only to rescue a pose whose match-refinement confidence is below
    ``min_confidence``; True on every pose; False never. It is not on every pose by default
    because it costs a second search and refinement and did not help on every scene
    (docs/measurements.md, "New viewpoints").

    ``featuremetric``: last, move the pose so that the query's fine feature map (the
    extractor's half-resolution level), sampled bilinearly where each visible bank point
    projects, agrees with that point's fine descriptor from its mapping frame
    (``query_core::featuremetric``: Levenberg–Marquardt on a Cauchy loss; the points are the
    bank's whose projection the query's grid descriptor agrees with). It uses every such
    point at a sub-pixel position where the match stages pair 8 px cells, so it is what
    makes poses precise to the millimetre on exact synthetic poses (docs/measurements.md,
    "Feature-metric refinement"); models mapped before it have no fine descriptors and
    skip it.

    ``check_intrinsics``: fit the focal length and principal point to the descriptor matches
    together with the pose (``query_core::intrinsics``); where the fit disagrees with K (focal
    length > 10 % off, or principal point > 5 % of the image diagonal) and explains at least
    5 % more matches, the pose is taken as wrong: its confidence is 0 and
    :attr:`Localization.intrinsics_suspect` is True, with the fitted values in the evidence
    (``focal_ratio``, ``principal_offset``). It catches an image resized without its K, which
    otherwise gives a confident pose tens of centimetres off.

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

    hypotheses: int = _D["hypotheses"]
    threshold_px: float = _D["threshold_px"]
    refine_iters: int = _D["refine_iters"]
    max_pixels: int | None = _D["max_pixels"]
    match_refine: bool = _D["match_refine"]
    match_threshold_px: float = _D["match_threshold_px"]
    match_subcell: bool = _D["match_subcell"]
    match_cauchy_px: float = _D["match_cauchy_px"]
    match_projected: bool | None = _D["match_projected"]
    projected_radius_cells: int = _D["projected_radius_cells"]
    projected_threshold_px: float = _D["projected_threshold_px"]
    featuremetric: bool = _D["featuremetric"]
    check_intrinsics: bool = _D["check_intrinsics"]
    bf16: bool | None = None
    min_confidence: float = _D["min_confidence"]
    seed: int = _D["seed"]
    num_threads: int | None = _D["num_threads"]

    def validate(self) -> LocalizeConfig:
        """Return self, or raise :class:`InputError` naming the first bad field. The bounds
        are the Rust options' (``LocalizeOptions::validate``); ``bf16``, the torch
        classifier's precision, is checked here."""
        if not (self.bf16 is None or isinstance(self.bf16, bool)):
            raise InputError(f"LocalizeConfig.bf16: True, False or None, got {self.bf16!r}")
        _core.check_localize_config(self)
        return self


@dataclass
class Localization:
    """The pose of one query, or `cam_to_world is None` when none was found or accepted.

    `confidence`: probability in [0, 1] that the estimated pose is within 5 cm / 5° (0 when
    no pose was found); `estimated_cam_to_world`: the pose found, whether accepted or not
    (for debugging a rejection); `evidence`: what the confidence was computed from;
    `scene`: the name of the scene it was localized in, set by :class:`srcloc.SceneSet`;
    `intrinsics_suspect`: the matches fit another focal length or principal point than the
    K given (``LocalizeConfig.check_intrinsics``), so the confidence is 0 and the evidence's
    ``focal_ratio`` (fitted over given) and ``principal_offset`` (over the image diagonal)
    say by how much. `tracked`: the pose was found from the previous frames' by
    :meth:`Localizer.track`, not by a relocalization of this frame alone.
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
    intrinsics_suspect: bool = False
    tracked: bool = False

    @property
    def found(self) -> bool:
        return self.cam_to_world is not None

    @property
    def rejected(self) -> bool:
        """A pose was found but its confidence was below `LocalizeConfig.min_confidence`."""
        return self.estimated_cam_to_world is not None and self.cam_to_world is None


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

    interpolation = cv2.INTER_AREA if size_hw[1] < w else cv2.INTER_LINEAR
    resized = cv2.resize(image, (size_hw[1], size_hw[0]), interpolation=interpolation)
    return resized, scale_intrinsics(K, (h, w), size_hw)


class Localizer:
    """The networks of one SceneModel, built once and reused for every query, and the
    arrays the Rust query core localizes against (``_core.QueryScene``)."""

    def __init__(self, model) -> None:
        self.extractor = model.extractor()
        # Scenes whose models share this key share the query's features (srcloc.SceneSet).
        self.extractor_key = (model.extractor_name, model.extractor_digest)
        self.classifier = model.classifier()
        self._fast_classifier = None
        self.leaf_id_table = model.leaf_id_table
        self.image_size = tuple(int(v) for v in model.info["image_size"])
        bank = model.bank
        self.can_track = False
        arrays = {}
        if bank is not None:
            arrays = dict(
                bank_codes_MK=bank.codes_MK.numpy(),
                bank_basis_CK=bank.basis_CK.float().numpy(),
                bank_points_M3=bank.points_M3,
                bank_leaf_starts=bank.leaf_starts,
            )
            # The tracked step reads the fine map alone, so it needs the bank's fine rows.
            self.can_track = bank.fine_codes_MC is not None and self.extractor.fine_stride_px > 0
            if bank.fine_codes_MC is not None:
                arrays.update(
                    bank_fine_MC=bank.fine_codes_MC.numpy(), fine_stride_px=bank.fine_stride_px
                )
        self.scene = _core.QueryScene(np.asarray(model.leaf_candidates, np.float64), **arrays)

    def localize(
        self, image_HW3: np.ndarray, K_33: np.ndarray, config: LocalizeConfig | None = None
    ) -> Localization:
        """Pose of one query image (see docs/design.md §1 "Localization")."""
        from srcloc.threads import torch_threads

        cfg = (config or LocalizeConfig()).validate()
        with torch_threads(cfg.num_threads):
            t0 = time.perf_counter()
            image, K = to_working_size(image_HW3, K_33, self.image_size)
            features, fine = self.extractor.extract_levels(image)
            extractor_ms = 1e3 * (time.perf_counter() - t0)
            return self.localize_features(features, K, cfg, extractor_ms, fine)

    def track(
        self, frames: Iterable, config: LocalizeConfig | None = None
    ) -> Iterator[Localization]:
        """Poses of the frames of a video, in order, each from the previous ones' where it can
        be: one :class:`Localization` per frame, as it is found (a generator, so a stream
        works). ``frames`` yields ``(image_HW3, K_33)`` pairs or objects with ``.image`` and
        ``.K`` (:class:`srcloc.data.Frame`).

        A frame is first *tracked*: the extractor computes its fine map alone, and the pose
        the accepted poses of the last two frames predict (constant velocity; the last one's
        alone after a frame without a pose) is the prior of ``query_core::track``, the
        feature-metric refinement from it, coarse to fine, judged by the tracked step's
        calibrated confidence. Where there is no prior or the tracked pose's confidence is
        below ``min_confidence``, the extractor finishes the frame's descriptor maps and the
        frame is *relocalized* (:meth:`localize`). A cut to another part of the scene costs
        two: the frame after the cut is predicted from the motion across it, and only the
        next from two poses on its side. The model needs a descriptor bank with fine
        descriptors (:class:`InputError` otherwise). :attr:`Localization.tracked` says which;
        ``timings_ms["tracking"]`` holds the time of a tracking attempt that fell back (it is
        in ``total``).
        """
        from srcloc.threads import torch_threads

        cfg = (config or LocalizeConfig()).validate()
        if not self.can_track:
            raise InputError(
                "model: has no descriptor bank with fine descriptors to track with; "
                "localize each frame"
            )
        accepted: list[np.ndarray] = []  # the accepted poses of the last consecutive frames
        for i, frame in enumerate(frames):
            image_HW3, K_33 = _image_and_K(frame, i)
            with torch_threads(cfg.num_threads):
                t0 = time.perf_counter()
                image, K = to_working_size(image_HW3, K_33, self.image_size)
                fine, state = self.extractor.extract_fine(image)
                fine_ms = 1e3 * (time.perf_counter() - t0)
                loc, tracking_ms = None, 0.0
                if accepted:
                    loc = self.track_fine(fine, K, cfg, fine_ms, predicted_cam_to_world(accepted))
                    tracking_ms = loc.timings_ms["total"] - fine_ms
                if loc is None or not loc.found:
                    t1 = time.perf_counter()
                    features = self.extractor.extract_rest(state)
                    extractor_ms = fine_ms + 1e3 * (time.perf_counter() - t1)
                    loc = self.localize_features(features, K, cfg, extractor_ms, fine)
                    if tracking_ms:
                        loc.timings_ms["tracking"] = tracking_ms
                        loc.timings_ms["total"] += tracking_ms
            accepted = [*accepted, loc.cam_to_world][-2:] if loc.found else []
            yield loc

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
        self,
        features,
        K: np.ndarray,
        cfg: LocalizeConfig,
        extractor_ms: float,
        fine=None,
    ) -> Localization:
        """:meth:`localize` from the query's (C, H/8, W/8) float32 features at the working
        size and the extractor's ``(H/s, W/s, c)`` fine map (None: no feature-metric
        refinement), K scaled to it; torch runs on the threads the caller set."""
        t1 = time.perf_counter()
        leaf, prob = self.leaves(features, cfg)
        classifier_ms = 1e3 * (time.perf_counter() - t1)
        found = _core.localize_grid(
            self.scene,
            features.float().numpy(),
            leaf,
            prob,
            K,
            cfg,
            None if fine is None else _fine_array(fine),
            self.extractor.fine_stride_px,
        )
        timings = {"extractor": extractor_ms, "classifier": classifier_ms}
        return _localization(found, timings, extractor_ms + 1e3 * (time.perf_counter() - t1))

    def track_fine(
        self, fine, K: np.ndarray, cfg: LocalizeConfig, extractor_ms: float, prior_cam_to_world
    ) -> Localization:
        """:meth:`track`'s step from ``prior_cam_to_world`` (4, 4) on the frame's
        ``(H/s, W/s, c)`` fine map alone (``query_core::track``), K at the working size."""
        t1 = time.perf_counter()
        found = _core.track_fine(
            self.scene,
            _fine_array(fine),
            self.extractor.fine_stride_px,
            K,
            cfg,
            prior_cam_to_world,
        )
        timings = {"extractor": extractor_ms, "classifier": 0.0}
        loc = _localization(found, timings, extractor_ms + 1e3 * (time.perf_counter() - t1))
        loc.tracked = loc.found
        return loc


def _fine_array(fine) -> np.ndarray:
    # float() is free for the float32 the extractors return, and reads any other dtype.
    return fine.float().numpy()


def _localization(found: dict, timings: dict, total_ms: float) -> Localization:
    """A :class:`Localization` of ``_core``'s result dict, the networks' ``timings`` (ms)
    first and ``total_ms`` the whole query's."""
    timings = {**timings, **found["timings_ms"], "total": total_ms}
    return Localization(
        found["cam_to_world"],
        found["inliers"],
        found["n_inliers"],
        found["score"],
        timings,
        confidence=found["confidence"],
        estimated_cam_to_world=found["estimated_cam_to_world"],
        evidence=found["evidence"],
        intrinsics_suspect=found["intrinsics_suspect"],
    )


def predicted_cam_to_world(accepted: list[np.ndarray]) -> np.ndarray:
    """The next frame's cam_to_world (4, 4) from the last (at most two) accepted ones: at
    constant velocity, the last motion (in the camera's frame) once more."""
    if len(accepted) == 1:
        return accepted[0]
    before, last = accepted
    return last @ np.linalg.inv(before) @ last


def _image_and_K(frame, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame `i` of :meth:`Localizer.track`'s ``frames``: a Frame's or a pair's image and K."""
    if hasattr(frame, "image") and hasattr(frame, "K"):
        return frame.image, frame.K
    try:
        image_HW3, K_33 = frame
    except (TypeError, ValueError):
        raise InputError(
            f"frames[{i}]: expected an (image, K) pair or a Frame, got {type(frame).__name__}"
        ) from None
    return image_HW3, K_33
