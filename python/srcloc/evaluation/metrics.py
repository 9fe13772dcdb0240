"""The numbers of an evaluation: one query's errors (:class:`FrameResult`); their medians,
recalls, accepted fraction and accuracy, accuracy-coverage curve and timings (:class:`Report`);
and a judge of a pose without ground truth (:class:`MapCloud`)."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from srcloc.data.frame import camera_points
from srcloc.errors import InputError
from srcloc.evaluation.files import (
    camera_centres_plot,
    coverage_plot,
    reliability_plot,
    write_csv,
    write_json,
)

# (translation cm, rotation degrees) thresholds of the recalls the field reports.
RECALL_THRESHOLDS = ((2.0, 2.0), (5.0, 5.0), (10.0, 10.0))
# Equal-width confidence bins of the reliability diagram and the calibration error.
RELIABILITY_BINS = 10


@dataclass
class FrameResult:
    """One query: the errors of the pose returned (inf when none was found or it was
    rejected), per-stage times (ms), its confidence, and the pose estimated before the
    accept decision with its errors (None / inf when none was found)."""

    name: str
    t_err_cm: float
    r_err_deg: float
    n_inliers: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    cam_to_world: list[list[float]] | None = None  # the estimate, None when no pose
    confidence: float = math.nan  # NaN for estimators that give none (the baselines)
    estimated_t_err_cm: float = math.inf
    estimated_r_err_deg: float = math.inf
    estimated_cam_to_world: list[list[float]] | None = None

    @property
    def found(self) -> bool:
        return math.isfinite(self.t_err_cm)


@dataclass
class Report:
    rows: list[FrameResult]

    def _errors(self) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.array([r.t_err_cm for r in self.rows], dtype=np.float64),
            np.array([r.r_err_deg for r in self.rows], dtype=np.float64),
        )

    @property
    def median_t_cm(self) -> float:
        # Misses count as infinite error, so they raise the median instead of vanishing.
        return float(np.median(self._errors()[0])) if self.rows else math.nan

    @property
    def median_r_deg(self) -> float:
        return float(np.median(self._errors()[1])) if self.rows else math.nan

    def recall(self, t_cm: float, r_deg: float) -> float:
        """Fraction of ALL queries (misses included) within both thresholds."""
        if not self.rows:
            return math.nan
        t, r = self._errors()
        return float(np.mean((t <= t_cm) & (r <= r_deg)))

    @property
    def failures(self) -> int:
        return sum(not r.found for r in self.rows)

    @property
    def accepted_fraction(self) -> float:
        """Fraction of the queries whose pose was returned (found and accepted)."""
        return float(np.mean([r.found for r in self.rows])) if self.rows else math.nan

    def accepted_accuracy(self, t_cm: float = 5.0, r_deg: float = 5.0) -> float:
        """Fraction of the returned poses within both thresholds (NaN if none returned)."""
        accepted = [r for r in self.rows if r.found]
        if not accepted:
            return math.nan
        return float(np.mean([r.t_err_cm <= t_cm and r.r_err_deg <= r_deg for r in accepted]))

    def coverage_curve(self, t_cm: float = 5.0, r_deg: float = 5.0) -> list[dict]:
        """Accuracy against coverage as the confidence threshold rises: one point per
        distinct confidence of an estimated pose, from the most permissive threshold."""
        scored = [r for r in self.rows if math.isfinite(r.confidence)]
        if not scored:
            return []
        conf, good = _confidence_and_right(scored, t_cm, r_deg)
        points = []
        for threshold in np.unique(conf):
            kept = conf >= threshold
            points.append(
                {
                    "min_confidence": float(threshold),
                    "coverage": float(kept.sum() / len(self.rows)),
                    "accuracy": float(good[kept].mean()),
                }
            )
        return points

    def reliability(self, t_cm: float = 5.0, r_deg: float = 5.0) -> list[dict]:
        """The reliability diagram's bins: the estimated poses (accepted or not) with a
        confidence, in `RELIABILITY_BINS` equal-width confidence bins, each non-empty one
        with its range, count, mean confidence and share within both thresholds."""
        scored = [
            r for r in self.rows if math.isfinite(r.confidence) and r.estimated_t_err_cm < math.inf
        ]
        conf, good = _confidence_and_right(scored, t_cm, r_deg)
        which = np.minimum((conf * RELIABILITY_BINS).astype(int), RELIABILITY_BINS - 1)
        bins = []
        for b in range(RELIABILITY_BINS):
            inside = which == b
            if inside.any():
                bins.append(
                    {
                        "confidence_from": b / RELIABILITY_BINS,
                        "confidence_to": (b + 1) / RELIABILITY_BINS,
                        "poses": int(inside.sum()),
                        "mean_confidence": float(conf[inside].mean()),
                        "share_right": float(good[inside].mean()),
                    }
                )
        return bins

    def calibration_error(self, t_cm: float = 5.0, r_deg: float = 5.0) -> float:
        """Expected calibration error of the confidence: over the :meth:`reliability`
        bins, the pose-weighted mean of |mean confidence − share right| (NaN without an
        estimated pose)."""
        bins = self.reliability(t_cm, r_deg)
        total = sum(b["poses"] for b in bins)
        if not total:
            return math.nan
        return float(
            sum(b["poses"] * abs(b["mean_confidence"] - b["share_right"]) for b in bins) / total
        )

    def median_timings_ms(self) -> dict[str, float]:
        stages = sorted({s for r in self.rows for s in r.timings_ms})
        return {
            s: float(np.median([r.timings_ms[s] for r in self.rows if s in r.timings_ms]))
            for s in stages
        }

    def summary(self) -> dict:
        return {
            "queries": len(self.rows),
            "median_t_cm": self.median_t_cm,
            "median_r_deg": self.median_r_deg,
            **{f"recall_{t:g}cm_{r:g}deg": self.recall(t, r) for t, r in RECALL_THRESHOLDS},
            "failures": self.failures,
            "accepted_fraction": self.accepted_fraction,
            "accepted_accuracy_5cm_5deg": self.accepted_accuracy(5.0, 5.0),
            "calibration_error_5cm_5deg": self.calibration_error(5.0, 5.0),
            "median_timings_ms": self.median_timings_ms(),
        }

    def to_dict(self) -> dict:
        """Summary, the accuracy-coverage curve and every frame, JSON-ready."""
        return _finite_or_none(
            {
                "summary": self.summary(),
                "coverage_curve_5cm_5deg": self.coverage_curve(5.0, 5.0),
                "reliability_5cm_5deg": self.reliability(5.0, 5.0),
                "frames": [asdict(r) for r in self.rows],
            }
        )

    def to_json(self, path: str | os.PathLike) -> None:
        write_json(path, self.to_dict())

    def to_csv(self, path: str | os.PathLike) -> None:
        write_csv(path, self.rows)

    def plot_cameras(
        self,
        path: str | os.PathLike,
        frames: Sequence,
        mapping_frames: Sequence = (),
        title: str = "",
    ) -> None:
        """:func:`camera_centres_plot` of these rows; `frames` gives their true poses."""
        truth = {f.name: f.cam_to_world for f in frames}
        camera_centres_plot(
            path,
            [truth[r.name] for r in self.rows],
            [None if r.cam_to_world is None else np.asarray(r.cam_to_world) for r in self.rows],
            [m.cam_to_world for m in mapping_frames],
            title=title,
        )

    def plot_coverage(self, path: str | os.PathLike, title: str = "") -> None:
        """Accuracy (within 5 cm / 5°) against coverage as min_confidence rises, PNG."""
        coverage_plot(path, self.coverage_curve(5.0, 5.0), title)

    def plot_reliability(self, path: str | os.PathLike, title: str = "") -> None:
        """The reliability diagram (share within 5 cm / 5° against mean confidence per
        bin) with the calibration error, PNG."""
        reliability_plot(path, self.reliability(5.0, 5.0), self.calibration_error(5.0, 5.0), title)

    def table(self) -> str:
        """The summary as a fixed-width text table for terminals."""
        s = self.summary()
        lines = [
            f"queries             {s['queries']}",
            f"median error        {s['median_t_cm']:.2f} cm / {s['median_r_deg']:.2f} deg",
        ]
        lines += [
            f"recall {t:g} cm/{r:g} deg".ljust(20) + f"{100 * self.recall(t, r):.1f} %"
            for t, r in RECALL_THRESHOLDS
        ]
        lines.append(f"no pose             {s['failures']}")
        lines.append(f"accepted            {100 * s['accepted_fraction']:.1f} %")
        lines.append(f"calibration error   {s['calibration_error_5cm_5deg']:.3f}")
        lines += [
            f"{stage} ms".ljust(20) + f"{ms:.1f} (median)"
            for stage, ms in s["median_timings_ms"].items()
        ]
        return "\n".join(lines)


def _confidence_and_right(
    rows: Sequence[FrameResult], t_cm: float, r_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each row's confidence, and whether its estimated pose (accepted or not) is within
    both thresholds."""
    conf = np.array([r.confidence for r in rows], dtype=float)
    good = np.array(
        [r.estimated_t_err_cm <= t_cm and r.estimated_r_err_deg <= r_deg for r in rows], dtype=bool
    )
    return conf, good


def _finite_or_none(value):
    """JSON has no inf/NaN: a miss's error is written as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(v) for v in value]
    return value


# Query depth points farther than this from every mapping point are surfaces the map never
# saw; they say nothing about the pose and are left out of the residual.
RESIDUAL_RANGE_M = 0.2


class MapCloud:
    """The mapping frames' depth as one world point cloud, to judge a pose without ground
    truth: :meth:`residual_cm` places a query's own depth with a pose and measures how far it
    lies from the map. A real sequence's ground-truth poses can disagree with its own depth
    by centimetres; this judge sees only the images, the depth and the mapping poses.

    ``step``: every ``step``-th pixel of each depth map, in both directions."""

    def __init__(self, mapping_frames: Sequence, step: int = 4) -> None:
        from sklearn.neighbors import KDTree

        self.step = int(step)
        world = [
            self._camera_points(f) @ f.cam_to_world[:3, :3].T + f.cam_to_world[:3, 3]
            for f in mapping_frames
        ]
        points = np.concatenate(world) if world else np.zeros((0, 3))
        if len(points) == 0:
            raise InputError("mapping_frames: no depth to build a map cloud from")
        self._tree = KDTree(points)

    def _camera_points(self, frame) -> np.ndarray:
        depth = frame.depth
        if depth is None:
            raise InputError(f"frame {frame.name!r} has no depth")
        ys, xs = np.mgrid[0 : depth.shape[0] : self.step, 0 : depth.shape[1] : self.step]
        z = depth[ys, xs].astype(np.float64)
        ok = z > 0
        return camera_points(frame.K, xs[ok], ys[ok], z[ok])

    def residual_cm(self, frame, cam_to_world: np.ndarray | None) -> float:
        """Median distance (cm) from ``frame``'s depth points, placed by ``cam_to_world``
        (4, 4), to their nearest map point, over those within ``RESIDUAL_RANGE_M``; NaN
        without a pose or without such points."""
        if cam_to_world is None:
            return math.nan
        pose = np.asarray(cam_to_world, dtype=np.float64)
        if pose.shape != (4, 4):
            raise InputError(f"cam_to_world: must have shape (4, 4), got {pose.shape}")
        placed = self._camera_points(frame) @ pose[:3, :3].T + pose[:3, 3]
        if len(placed) == 0:
            return math.nan
        distance, _ = self._tree.query(placed, k=1)
        near = distance[:, 0][distance[:, 0] <= RESIDUAL_RANGE_M]
        return 100.0 * float(np.median(near)) if len(near) else math.nan


__all__ = ["RECALL_THRESHOLDS", "RESIDUAL_RANGE_M", "FrameResult", "MapCloud", "Report"]
