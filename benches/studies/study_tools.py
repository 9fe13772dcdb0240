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


def room_study_args(description: str, seed: int = 0, queries: int = 20):
    """The arguments of a study on one synthetic room's model: MODEL (``srcloc demo -o DIR
    --seed S``'s ``scene.srcloc``), ``--seed``, ``--queries`` per set, ``--threads``."""
    import argparse

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("model")
    parser.add_argument("--seed", type=int, default=seed)
    parser.add_argument("--queries", type=int, default=queries)
    parser.add_argument("--threads", type=int, default=2)
    return parser.parse_args()


def room_query_sets(seed: int, n: int, *, far: bool = True) -> dict:
    """{name: frames} of ``n`` queries each of the room of ``seed``: the demo's views between
    the mapping views, views 0.5 m / 30° off the walk and, with ``far``, 1 m / 45°."""
    from srcloc.data import synthetic
    from srcloc.demo import demo_frames

    _, between = demo_frames(None, seed)
    sets = {
        "between mapping views": between[:n],
        "0.5 m / 30 deg off the walk": synthetic.off_path_frames(
            n, seed, shift_m=0.5, yaw_deg=30.0
        ),
    }
    if far:
        sets["1 m / 45 deg off the walk"] = synthetic.off_path_frames(
            n, seed, shift_m=1.0, yaw_deg=45.0
        )
    return sets
