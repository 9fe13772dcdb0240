"""Localization accuracy over a set of posed query frames: :func:`evaluate` localizes them
and returns a :class:`Report`. The loop is :mod:`srcloc.evaluation.loop`, the numbers
:mod:`srcloc.evaluation.metrics`, the files and plots :mod:`srcloc.evaluation.files`;
``pose_errors_cm_deg`` is :mod:`srcloc.geometry`'s. Their public names are re-exported here."""

from srcloc.evaluation.files import camera_centres_plot
from srcloc.evaluation.loop import evaluate, query_leaf_accuracy, rows_from_estimates
from srcloc.evaluation.metrics import (
    RECALL_THRESHOLDS,
    RELIABILITY_BINS,
    RESIDUAL_RANGE_M,
    FrameResult,
    MapCloud,
    Report,
)
from srcloc.geometry import pose_errors_cm_deg

__all__ = [
    "RECALL_THRESHOLDS",
    "RELIABILITY_BINS",
    "RESIDUAL_RANGE_M",
    "FrameResult",
    "MapCloud",
    "Report",
    "camera_centres_plot",
    "evaluate",
    "pose_errors_cm_deg",
    "query_leaf_accuracy",
    "rows_from_estimates",
]
