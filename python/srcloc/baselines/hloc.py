"""The HLoc-style baseline: the pipeline a user would pick instead of srcloc.

ALIKED-n16 keypoints and descriptors on every frame, the top-k mapping frames by the global
descriptor, LightGlue matches to each, the matched mapping keypoints lifted to 3D with the
mapping depth and pose, and PoseLib's LO-RANSAC PnP on the pooled 2D–3D matches.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from srcloc.baselines.features import (
    GLOBAL_POOLINGS,
    ImageFeatures,
    extract_features,
    load_lightglue,
    match_features,
    retrieve,
)
from srcloc.baselines.pnp_peers import poselib_pnp
from srcloc.baselines.result import BaselineResult
from srcloc.data.frame import check_frames
from srcloc.errors import InputError
from srcloc.threads import torch_threads


def _lift(feats: ImageFeatures, depth_HW: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """World points (N, 3) of the keypoints, NaN where the depth is missing."""
    kp = feats.keypoints_N2.numpy().astype(np.float64)
    h, w = depth_HW.shape
    # Nearest pixel: bilinear depth would invent points between a foreground edge and the wall.
    col = np.clip(np.rint(kp[:, 0]).astype(int), 0, w - 1)
    row = np.clip(np.rint(kp[:, 1]).astype(int), 0, h - 1)
    z = depth_HW[row, col].astype(np.float64)
    z[~np.isfinite(z) | (z <= 0)] = np.nan
    x_cam = (kp[:, 0] - K[0, 2]) / K[0, 0] * z
    y_cam = (kp[:, 1] - K[1, 2]) / K[1, 1] * z
    pts_cam = np.stack([x_cam, y_cam, z], axis=1)
    return pts_cam @ c2w[:3, :3].T + c2w[:3, 3]


@dataclass
class HlocConfig:
    """Options of the HLoc-style baseline (defaults from ``benches/studies/baselines_study.py``).

    ``top_k`` mapping frames are matched; ``threshold_px`` is PoseLib's RANSAC threshold
    (px); a pose needs ``min_inliers`` inliers; ``filter_threshold`` is LightGlue's match
    confidence threshold; ``image_scale`` and ``pooling`` as :func:`extract_features`.
    """

    top_k: int = 3
    max_keypoints: int = 1024
    image_scale: float = 1.0
    pooling: str = "grid4"
    threshold_px: float = 10.0
    filter_threshold: float = 0.1
    min_inliers: int = 12
    ransac_seed: int = 0

    def validate(self) -> None:
        for name in ("top_k", "max_keypoints", "min_inliers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"{name}: must be a positive integer, got {value!r}")
        if not (math.isfinite(self.threshold_px) and self.threshold_px > 0):
            raise InputError(f"threshold_px: must be a positive number, got {self.threshold_px!r}")
        if not (0.0 <= self.filter_threshold < 1.0):
            raise InputError(f"filter_threshold: must be in [0, 1), got {self.filter_threshold!r}")
        if self.pooling not in GLOBAL_POOLINGS:
            raise InputError(f"pooling: must be one of {GLOBAL_POOLINGS}, got {self.pooling!r}")
        if not (0.0 < self.image_scale <= 1.0):
            raise InputError(f"image_scale: must be in (0, 1], got {self.image_scale!r}")


class HlocBaseline:
    """HLoc-style localizer over a fixed set of mapping frames, their features cached once."""

    def __init__(
        self,
        mapping_frames: Sequence,
        config: HlocConfig | None = None,
        *,
        num_threads: int | None = None,
    ) -> None:
        self.config = config or HlocConfig()
        self.config.validate()
        check_frames(mapping_frames, "mapping_frames", depth_for="the HLoc baseline")
        self.num_threads = num_threads
        self.mapping_cam_to_world = [np.asarray(f.cam_to_world, np.float64) for f in mapping_frames]
        self._matcher = load_lightglue(self.config.filter_threshold)
        self._feats: list[ImageFeatures] = []
        self._points: list[np.ndarray] = []
        with torch_threads(num_threads):
            for i, f in enumerate(mapping_frames):
                feats = self._extract(f.image, f"mapping_frames[{i}] ({f.name!r})")
                self._feats.append(feats)
                self._points.append(_lift(feats, f.depth, f.K, self.mapping_cam_to_world[i]))
        self._global_FD = np.stack([f.global_D for f in self._feats])

    def _extract(self, image: np.ndarray, what: str) -> ImageFeatures:
        c = self.config
        return extract_features(
            image,
            max_keypoints=c.max_keypoints,
            image_scale=c.image_scale,
            pooling=c.pooling,
            what=what,
        )

    def _match(self, q: ImageFeatures, m: ImageFeatures) -> np.ndarray:
        """(S, 2) index pairs (query keypoint, mapping keypoint)."""
        return match_features(self._matcher, q, m)

    def retrieve(self, q: ImageFeatures) -> list[int]:
        """Indices of the top-k mapping frames by global-descriptor similarity, best first."""
        return retrieve(q.global_D, self._global_FD, min(self.config.top_k, len(self._feats)))

    def correspondences(
        self, q: ImageFeatures, retrieved: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """The 2D–3D matches to the ``retrieved`` frames, pooled: (pixels_N2, points_N3)."""
        pix, pts = [np.zeros((0, 2))], [np.zeros((0, 3))]
        for i in retrieved:
            pairs = self._match(q, self._feats[i])
            xyz = self._points[i][pairs[:, 1]]
            ok = np.isfinite(xyz[:, 0])
            pix.append(q.keypoints_N2.numpy()[pairs[ok, 0]].astype(np.float64))
            pts.append(xyz[ok])
        return np.concatenate(pix), np.concatenate(pts)

    def solve(
        self, pixels_N2: np.ndarray, points_N3: np.ndarray, K: np.ndarray, size_wh: tuple[int, int]
    ) -> tuple[np.ndarray | None, int]:
        """PoseLib LO-RANSAC PnP: (cam_to_world or None, inlier count)."""
        c = self.config
        if len(pixels_N2) < max(4, c.min_inliers):
            return None, 0
        ransac = {"max_reproj_error": float(c.threshold_px), "seed": int(c.ransac_seed)}
        cam_from_world, n_inliers = poselib_pnp(pixels_N2, points_N3, K, size_wh, ransac)
        if n_inliers < c.min_inliers:
            return None, n_inliers
        return np.linalg.inv(cam_from_world), n_inliers

    def localize(self, image: np.ndarray, K: np.ndarray, name: str = "") -> BaselineResult:
        """Pose of one query image with intrinsics ``K`` (3, 3)."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(f"K: must be a finite 3x3 pinhole matrix, got shape {K.shape}")
        with torch_threads(self.num_threads):
            t0 = time.perf_counter()
            q = self._extract(image, f"query {name!r}")
            t1 = time.perf_counter()
            top = self.retrieve(q)
            t2 = time.perf_counter()
            pixels_N2, points_N3 = self.correspondences(q, top)
            t3 = time.perf_counter()
        cam_to_world, n_inliers = self.solve(pixels_N2, points_N3, K, q.size_wh)
        t4 = time.perf_counter()
        times = {
            "extract": 1e3 * (t1 - t0),
            "retrieve": 1e3 * (t2 - t1),
            "match": 1e3 * (t3 - t2),
            "pnp": 1e3 * (t4 - t3),
            "total": 1e3 * (t4 - t0),
        }
        return BaselineResult(name, cam_to_world, top, len(pixels_N2), n_inliers, times)


def hloc_baseline(
    mapping_frames: Sequence,
    query_frames: Sequence,
    *,
    config: HlocConfig | None = None,
    num_threads: int | None = None,
) -> list[BaselineResult]:
    """HLoc-style poses of ``query_frames`` against ``mapping_frames`` (posed, with depth).

    Returns one :class:`BaselineResult` per query, with ``cam_to_world`` None where fewer
    than ``config.min_inliers`` matches agree on a pose.
    """
    check_frames(query_frames, "query_frames")
    loc = HlocBaseline(mapping_frames, config, num_threads=num_threads)
    return [loc.localize(f.image, f.K, f.name) for f in query_frames]


__all__ = ["HlocBaseline", "HlocConfig", "hloc_baseline"]
