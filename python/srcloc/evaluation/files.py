"""An evaluation's files: the CSV and JSON of its rows and its PNG plots (camera centres,
accuracy against coverage), each written atomically so a failure leaves no half-written file."""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Sequence

import numpy as np

from srcloc.fileio import atomic_write


def write_json(path: str | os.PathLike, data: dict) -> None:
    """`data` (JSON-ready: no inf/NaN) as indented JSON."""
    text = json.dumps(data, indent=2)
    with atomic_write(path, "w", newline="") as out:
        out.write(text)


def write_csv(path: str | os.PathLike, rows: Sequence) -> None:
    """One line per :class:`~srcloc.evaluation.metrics.FrameResult`: its errors, inliers, confidence
    and one column per timed stage (empty where a row lacks it)."""
    stages = sorted({s for r in rows for s in r.timings_ms})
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
        for r in rows:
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


def _unit_square_axes(xlabel: str, ylabel: str, title: str):
    """(figure, axes) of a 5 × 4 in plot of two fractions, both axes [0, 1.02], gridded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.set_title(title)
    return fig, ax


def coverage_plot(path: str | os.PathLike, curve: Sequence[dict], title: str = "") -> None:
    """Accuracy (within 5 cm / 5°) against coverage, one point per entry of `curve`
    (:meth:`~srcloc.evaluation.metrics.Report.coverage_curve`), PNG."""
    fig, ax = _unit_square_axes(
        "coverage (fraction of queries given a pose)",
        "accuracy (fraction within 5 cm / 5 deg)",
        title,
    )
    ax.plot([p["coverage"] for p in curve], [p["accuracy"] for p in curve], "-o", ms=2)
    _save_png(fig, path)


def reliability_plot(
    path: str | os.PathLike, bins: Sequence[dict], calibration_error: float, title: str = ""
) -> None:
    """The reliability diagram of `bins` (:meth:`~srcloc.evaluation.metrics.Report.
    reliability`): share right against mean confidence per bin, the diagonal a perfect
    calibration, each bin's pose count beside it; PNG."""
    fig, ax = _unit_square_axes(
        "confidence (mean in each bin)",
        "share within 5 cm / 5 deg",
        f"{title} calibration error {calibration_error:.3f}".strip(),
    )
    ax.plot([0, 1], [0, 1], "--", color="grey", lw=1)
    x = [b["mean_confidence"] for b in bins]
    y = [b["share_right"] for b in bins]
    ax.plot(x, y, "-o", ms=4)
    for b, xi, yi in zip(bins, x, y, strict=True):
        ax.annotate(
            str(b["poses"]), (xi, yi), fontsize=7, xytext=(3, -9), textcoords="offset points"
        )
    _save_png(fig, path)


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


__all__ = ["camera_centres_plot", "coverage_plot", "write_csv", "write_json"]
