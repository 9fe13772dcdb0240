"""What the one-off studies in ``benches/studies/`` share. Import it before anything else:
it sets ``OMP_WAIT_POLICY`` before numpy or torch load an OpenMP runtime (see
``srcloc/__init__.py`` for why)."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def demo_split(folder) -> tuple[list, list]:
    """(mapping, query) frames of a real frames folder as ``srcloc demo --data`` splits it
    (every ``REAL_MAPPING_STRIDE``-th frame maps, the others query), pixels loaded."""
    from srcloc.demo import demo_frames

    mapping, queries = demo_frames(str(folder))
    return [f.loaded() for f in mapping], [f.loaded() for f in queries]


def error_summary(errs):
    """Median and p90 centre error (cm), median rotation error (°) and the share within
    5 cm / 5° of (cm, °) pairs; None for no pairs."""
    import numpy as np

    if len(errs) == 0:
        return None
    cm, deg = np.array(errs).T
    return {
        "median_cm": round(float(np.median(cm)), 2),
        "p90_cm": round(float(np.quantile(cm, 0.9)), 2),
        "median_deg": round(float(np.median(deg)), 3),
        "within_5cm_5deg": round(float(np.mean((cm < 5) & (deg < 5))), 2),
    }
