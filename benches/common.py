"""What the Python peer benchmarks in ``benches/`` share. Import it before anything else:
it sets ``OMP_WAIT_POLICY`` before numpy, torch or scikit-learn load an OpenMP runtime (see
``srcloc/__init__.py`` for why)."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

TESTS = Path(__file__).resolve().parents[1] / "tests"
# The real SUN3D sample kept in the repository (docs/design.md §4).
SUN3D = TESTS / "data" / "sun3d-office"

# What the benches share with the tests (tests/ helper modules, imported from here): the
# point clouds of peers_partition.py and the native example of native_localize.py.
sys.path.insert(0, str(TESTS))
from _native_example import localize_images  # noqa: E402, F401
from _point_clouds import fused_sun3d  # noqa: E402, F401


def timed(fn, *args, **kwargs):
    """Result, wall ms and process CPU ms (all threads): on a shared, loaded machine the
    single-thread CPU time is the better estimate of the wall time on an idle one."""
    start, cpu = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, ((time.perf_counter() - start) * 1e3, (time.process_time() - cpu) * 1e3)
