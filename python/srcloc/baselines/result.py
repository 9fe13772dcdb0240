"""`BaselineResult`: one query's outcome of a baseline, read by :mod:`srcloc.evaluation` like
srcloc's own localizations."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class BaselineResult:
    """One query's outcome: ``cam_to_world`` (4, 4) or None, and per-stage times (ms)."""

    name: str
    cam_to_world: np.ndarray | None
    retrieved: list[int]
    n_matches: int = 0
    n_inliers: int = 0
    timings_ms: dict[str, float] = field(default_factory=dict)


__all__ = ["BaselineResult"]
