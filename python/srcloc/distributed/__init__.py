"""Map and evaluate many scenes on a Ray cluster: one Ray task per scene (issue #19).

The tasks and drivers are :mod:`srcloc.distributed.scenes`; starting or joining the Ray and
running the tasks is :mod:`srcloc.distributed.cluster` (``address=None`` starts a local Ray,
loopback only; ``"auto"``, ``"HOST:PORT"`` or ``"ray://HOST:PORT"`` join a cluster started
with ``ray start``); the summary rows and files are :mod:`srcloc.distributed.rows`. Their
public names are re-exported here.
"""

from srcloc.distributed.cluster import MAX_RETRIES, WAIT_POLL_S
from srcloc.distributed.rows import SUMMARY_STEM, EvalRow, MapRow, table
from srcloc.distributed.scenes import MODEL_SUFFIX, evaluate_scenes, map_scenes, scene_name

__all__ = [
    "MAX_RETRIES",
    "MODEL_SUFFIX",
    "SUMMARY_STEM",
    "WAIT_POLL_S",
    "EvalRow",
    "MapRow",
    "evaluate_scenes",
    "map_scenes",
    "scene_name",
    "table",
]
