"""The evaluation loop: :func:`evaluate` localizes a set of posed query frames and returns a
:class:`~srcloc.evaluation.metrics.Report`; :func:`query_leaf_accuracy` scores the classifier
alone on them."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from srcloc.errors import InputError
from srcloc.evaluation.metrics import FrameResult, Report
from srcloc.geometry import pose_errors_cm_deg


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


__all__ = ["evaluate", "query_leaf_accuracy", "rows_from_estimates"]
