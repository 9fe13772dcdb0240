"""`srcloc bench`: srcloc's times and accuracy beside the baselines a user would pick instead.

Each table is a module: :mod:`srcloc.bench.stages` (per-stage times, `srcloc bench`),
:mod:`srcloc.bench.mapping` (`srcloc bench mapping`), :mod:`srcloc.bench.views`
(`viewpoints`, `temporal`) and :mod:`srcloc.bench.sequence` (`sequence`);
:mod:`srcloc.bench.tables` holds what they share. Their public
names are re-exported here.
"""

from srcloc.bench.mapping import run_mapping_bench
from srcloc.bench.sequence import run_sequence_bench
from srcloc.bench.stages import POSELIB_RANSAC, SYNTHETIC_PROBLEM_SIZE_WH, run_bench
from srcloc.bench.tables import cpu_name, precisions
from srcloc.bench.views import (
    DEGRADE_CONDITIONS,
    FAR_VIEWPOINT_CELLS,
    VIEWPOINT_CELLS,
    VIEWPOINT_SEEDS,
    VIEWPOINT_SHIFTS_M,
    VIEWPOINT_YAWS_DEG,
    run_temporal_bench,
    run_viewpoints_bench,
    temporal_split,
)

__all__ = [
    "DEGRADE_CONDITIONS",
    "FAR_VIEWPOINT_CELLS",
    "POSELIB_RANSAC",
    "SYNTHETIC_PROBLEM_SIZE_WH",
    "VIEWPOINT_CELLS",
    "VIEWPOINT_SEEDS",
    "VIEWPOINT_SHIFTS_M",
    "VIEWPOINT_YAWS_DEG",
    "cpu_name",
    "precisions",
    "run_bench",
    "run_mapping_bench",
    "run_sequence_bench",
    "run_temporal_bench",
    "run_viewpoints_bench",
    "temporal_split",
]
