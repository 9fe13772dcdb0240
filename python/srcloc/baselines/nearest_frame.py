"""`nearest_frame_baseline`: the pose of the mapping frame that looks the most like the query.

Only a method that really localizes beats it: it is as good as retrieval can be without
geometry (``docs/measurements.md``, "Baselines", has how far the sample's queries lie from
the nearest mapping camera).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from srcloc.baselines.features import extract_features, retrieve
from srcloc.baselines.result import BaselineResult
from srcloc.data.frame import check_frames
from srcloc.threads import torch_threads


def nearest_frame_baseline(
    mapping_frames: Sequence,
    query_frames: Sequence,
    *,
    pooling: str = "grid4",
    image_scale: float = 1.0,
    num_threads: int | None = None,
) -> list[BaselineResult]:
    """For each query, the pose of the mapping frame with the most similar global descriptor.

    ``cam_to_world`` is that mapping frame's pose (a copy) and ``retrieved`` its index.
    """
    check_frames(mapping_frames, "mapping_frames")
    check_frames(query_frames, "query_frames")

    def describe(image: np.ndarray, what: str) -> np.ndarray:
        return extract_features(
            image, image_scale=image_scale, pooling=pooling, keypoints=False, what=what
        ).global_D

    results = []
    with torch_threads(num_threads):
        mapping_FD = np.stack(
            [
                describe(f.image, f"mapping_frames[{i}] ({f.name!r})")
                for i, f in enumerate(mapping_frames)
            ]
        )
        for f in query_frames:
            t0 = time.perf_counter()
            q = describe(f.image, f"query {f.name!r}")
            t1 = time.perf_counter()
            best = retrieve(q, mapping_FD, 1)
            t2 = time.perf_counter()
            pose = np.array(mapping_frames[best[0]].cam_to_world, dtype=np.float64)
            times = {
                "extract": 1e3 * (t1 - t0),
                "retrieve": 1e3 * (t2 - t1),
                "total": 1e3 * (t2 - t0),
            }
            results.append(BaselineResult(f.name, pose, best, timings_ms=times))
    return results


__all__ = ["nearest_frame_baseline"]
