"""`map_scene`: posed RGB-D frames → a :class:`srcloc.SceneModel`, end to end."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np

from srcloc.mapping.config import MapConfig
from srcloc.mapping.init_file import load_init
from srcloc.mapping.prepare import holdout_indices, prepare_scene
from srcloc.mapping.train import train_classifier
from srcloc.models.extractors import Extractor
from srcloc.threads import torch_threads


def map_scene(
    frames: Sequence, config: MapConfig | None = None, extractor: Extractor | None = None
):
    """Map a scene from posed RGB-D ``frames``; returns a :class:`srcloc.SceneModel`.

    Runs :func:`prepare_scene` (fuse, partition, label, extract) then
    :func:`train_classifier`, from ``config.init_path``'s weights when set. ``info`` of the
    model records the frames, the held-out leaf accuracy and per-stage timings (seconds).
    """
    from tqdm.auto import tqdm

    cfg = (config or MapConfig()).validate(len(frames))
    # The model file records the precision this CPU trained in, not "whatever it had".
    cfg = dataclasses.replace(cfg, bf16=cfg.use_bf16)
    init_state = load_init(cfg.init_path) if cfg.init_path else None
    with torch_threads(cfg.num_threads):
        t0 = time.perf_counter()
        n_held = len(holdout_indices(len(frames), cfg.holdout_frames))
        n_views = (len(frames) - n_held) * (1 + cfg.aug_views + cfg.novel_views) + n_held
        with tqdm(total=n_views, disable=not cfg.progress, desc="features", unit="view") as bar:
            pool = prepare_scene(frames, cfg, extractor, progress=bar)
        t1 = time.perf_counter()
        net, log = train_classifier(pool, cfg, init_state)
        t2 = time.perf_counter()
    timings = dict(pool.timings)
    timings["prepare_s"] = t1 - t0
    timings["train_s"] = t2 - t1
    timings["total_s"] = t2 - t0
    return scene_model(frames, cfg, pool, net, log, timings)


def scene_model(frames: Sequence, cfg: MapConfig, pool, net, log: dict, timings: dict):
    """The :class:`srcloc.SceneModel` of a prepared ``pool`` and its trained ``net``
    (``log`` from :func:`train_classifier`, ``timings`` in seconds)."""
    from srcloc.scene_model import SceneModel

    return SceneModel(
        extractor_name=pool.extractor_name,
        extractor_digest=pool.extractor_digest,
        classifier_config=net.cfg,
        classifier_state={k: v.detach().clone() for k, v in net.state_dict().items()},
        tree_bytes=pool.tree.to_bytes(),
        leaf_id_table=pool.leaf_id_table,
        leaf_candidates=np.asarray(pool.tree.leaf_candidates, dtype=np.float64),
        leaf_centers=np.asarray(pool.tree.leaf_centers, dtype=np.float64),
        bank=pool.bank,
        map_config=cfg.to_dict(),
        training_log=log,
        info={
            "n_frames": len(frames),
            "frame_names": [f.name for f in frames],
            "image_size": list(frames[0].size),
            "n_points": pool.n_points,
            "n_train_views": len(pool.feats_VCHW),
            "steps_run": len(log["step"]),
            "holdout_leaf_accuracy": (log["best_eval_acc"] or [float("nan")])[0],
            "timings": timings,
        },
    )


__all__ = ["map_scene", "scene_model"]
