"""Localization accuracy over a set of posed query frames: errors, recalls, timings, plot."""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from srcloc.data.frame import camera_points
from srcloc.errors import InputError
from srcloc.fileio import atomic_write
from srcloc.geometry import pose_errors_cm_deg

# (translation cm, rotation degrees) thresholds of the recalls the field reports.
RECALL_THRESHOLDS = ((2.0, 2.0), (5.0, 5.0), (10.0, 10.0))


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
        conf = np.array([r.confidence for r in scored])
        good = np.array(
            [r.estimated_t_err_cm <= t_cm and r.estimated_r_err_deg <= r_deg for r in scored]
        )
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
            "median_timings_ms": self.median_timings_ms(),
        }

    def to_dict(self) -> dict:
        """Summary, the accuracy-coverage curve and every frame, JSON-ready."""
        return _finite_or_none(
            {
                "summary": self.summary(),
                "coverage_curve_5cm_5deg": self.coverage_curve(5.0, 5.0),
                "frames": [asdict(r) for r in self.rows],
            }
        )

    def to_json(self, path: str | os.PathLike) -> None:
        _write_atomic(path, json.dumps(self.to_dict(), indent=2))

    def to_csv(self, path: str | os.PathLike) -> None:
        stages = sorted({s for r in self.rows for s in r.timings_ms})
        with atomic_write(path, "w", newline="") as out:
            writer = csv.writer(out)
            writer.writerow(
                [
                    "name",
                    "t_err_cm",
                    "r_err_deg",
                    "n_inliers",
                    "confidence",
                    *[f"{s}_ms" for s in stages],
                ]
            )
            for r in self.rows:
                writer.writerow(
                    [
                        r.name,
                        r.t_err_cm,
                        r.r_err_deg,
                        r.n_inliers,
                        r.confidence,
                        *[r.timings_ms.get(s, "") for s in stages],
                    ]
                )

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
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        curve = self.coverage_curve(5.0, 5.0)
        fig, ax = plt.subplots(figsize=(5, 4))
        ax.plot([p["coverage"] for p in curve], [p["accuracy"] for p in curve], "-o", ms=2)
        ax.set_xlabel("coverage (fraction of queries given a pose)")
        ax.set_ylabel("accuracy (fraction within 5 cm / 5 deg)")
        ax.set_xlim(0, 1.02)
        ax.set_ylim(0, 1.02)
        ax.grid(True, alpha=0.3)
        ax.set_title(title)
        _save_png(fig, path)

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
        lines += [
            f"{stage} ms".ljust(20) + f"{ms:.1f} (median)"
            for stage, ms in s["median_timings_ms"].items()
        ]
        return "\n".join(lines)


def camera_centres_plot(
    path: str | os.PathLike,
    gt_cam_to_world: Sequence[np.ndarray],
    est_cam_to_world: Sequence[np.ndarray | None],
    mapping_cam_to_world: Sequence[np.ndarray] = (),
    title: str = "",
) -> None:
    """Top view of camera centres (the two axes of largest spread), as in the paper's Fig. 1."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gt = np.array([p[:3, 3] for p in gt_cam_to_world]).reshape(-1, 3)
    axes = np.argsort(-np.ptp(gt, axis=0) if len(gt) else np.zeros(3))[:2]
    fig, ax = plt.subplots(figsize=(6, 6))
    if mapping_cam_to_world:
        mapping = np.array([p[:3, 3] for p in mapping_cam_to_world])
        ax.scatter(
            mapping[:, axes[0]],
            mapping[:, axes[1]],
            marker="^",
            s=60,
            c="tab:green",
            label="mapping frames",
        )
    ax.plot(gt[:, axes[0]], gt[:, axes[1]], ".", c="tab:blue", label="ground truth")
    for g, e in zip(gt, est_cam_to_world, strict=True):
        if e is not None:
            ax.plot(
                [g[axes[0]], e[axes[0], 3]], [g[axes[1]], e[axes[1], 3]], "-", c="tab:red", lw=0.8
            )
    found = np.array([e[:3, 3] for e in est_cam_to_world if e is not None]).reshape(-1, 3)
    ax.plot(found[:, axes[0]], found[:, axes[1]], "x", c="tab:red", label="estimated")
    ax.set_xlabel(f"{'xyz'[axes[0]]} (m)")
    ax.set_ylabel(f"{'xyz'[axes[1]]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    ax.set_title(title)
    _save_png(fig, path)


def _save_png(fig, path: str | os.PathLike) -> None:
    """Write a matplotlib figure as PNG atomically, and free it whatever happens."""
    import matplotlib.pyplot as plt

    try:
        with atomic_write(path, "wb") as out:
            fig.savefig(out, format="png", dpi=100, bbox_inches="tight")
    finally:
        plt.close(fig)


def _finite_or_none(value):
    """JSON has no inf/NaN: a miss's error is written as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(v) for v in value]
    return value


def _write_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_write(path, "w", newline="") as out:
        out.write(text)


def rows_from_estimates(
    names: Iterable[str],
    cam_to_world_est: Iterable[np.ndarray | None],
    cam_to_world_gt: Iterable[np.ndarray],
    n_inliers: Iterable[int],
    timings_ms: Iterable[dict[str, float]],
) -> list[FrameResult]:
    """One :class:`FrameResult` per query from its estimate (None: no pose) and its truth."""
    rows = []
    for name, est, gt, n, times in zip(
        names, cam_to_world_est, cam_to_world_gt, n_inliers, timings_ms, strict=True
    ):
        t_cm, r_deg = pose_errors_cm_deg(est, gt)
        estimate = None if est is None else np.asarray(est, dtype=np.float64).tolist()
        rows.append(FrameResult(name, t_cm, r_deg, int(n), dict(times), estimate))
    return rows


def evaluate(
    model, frames: Sequence, config=None, *, progress: bool = True, skip_mapping_frames: bool = True
) -> Report:
    """Localize every query frame with `model` and compare with its ground-truth pose.

    Frames the model was mapped from are left out (by name) unless `skip_mapping_frames`
    is False, so a sequence can be both the mapping source and the query set.
    """
    from tqdm.auto import tqdm

    mapped = set(model.info.get("frame_names", ())) if skip_mapping_frames else set()
    queries = [f for f in frames if f.name not in mapped]
    if not queries:
        raise InputError("frames: no query frames left after leaving out the mapping frames")
    locs = [
        model.localize(frame.image, frame.K, config)
        for frame in tqdm(queries, desc="localize", unit="query", disable=not progress)
    ]
    rows = rows_from_estimates(
        [f.name for f in queries],
        [loc.cam_to_world for loc in locs],
        [f.cam_to_world for f in queries],
        [loc.n_inliers for loc in locs],
        [loc.timings_ms for loc in locs],
    )
    for row, loc, frame in zip(rows, locs, queries, strict=True):
        row.confidence = loc.confidence
        row.estimated_t_err_cm, row.estimated_r_err_deg = pose_errors_cm_deg(
            loc.estimated_cam_to_world, frame.cam_to_world
        )
        if loc.estimated_cam_to_world is not None:
            row.estimated_cam_to_world = np.asarray(loc.estimated_cam_to_world).tolist()
    return Report(rows)


def query_leaf_accuracy(model, frames: Sequence, config=None) -> float:
    """Fraction of the frames' grid pixels with depth whose leaf, as the query path predicts
    it (`config`'s classifier precision), is the leaf the partition tree gives their 3D
    point: the classifier's accuracy on views it was not trained on."""
    from srcloc.data.labels import label_frames, leaf_labels
    from srcloc.localize import LocalizeConfig, to_working_size
    from srcloc.threads import torch_threads

    cfg = (config or LocalizeConfig()).validate()
    localizer = model.localizer()
    tree = model.tree()
    for frame in frames:
        if tuple(frame.size) != localizer.image_size:
            raise InputError(
                f"frames: {frame.name!r} is {frame.size}, not the model's working size "
                f"{localizer.image_size}"
            )
    truth = leaf_labels(label_frames(frames, tree, use_cache=False), tree)
    hits = total = 0
    with torch_threads(cfg.num_threads):
        for frame, true_HW in zip(frames, truth, strict=True):
            image, _ = to_working_size(frame.image, frame.K, localizer.image_size)
            leaf, _ = localizer.leaves(localizer.extractor.extract(image), cfg)
            labelled = true_HW.ravel() >= 0
            hits += int(np.sum(leaf[labelled] == true_HW.ravel()[labelled]))
            total += int(labelled.sum())
    return hits / total if total else math.nan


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
