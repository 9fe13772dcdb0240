"""`prepare_scene`: fuse, partition, label and extract the features of one scene's views."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from srcloc.errors import InputError
from srcloc.mapping.augment import augment_frame
from srcloc.mapping.config import MapConfig
from srcloc.mapping.novel_views import novel_views
from srcloc.matching import DescriptorBank, fine_rows_at_grid
from srcloc.models.extractors import GRID_STRIDE, Extractor, get_extractor


@dataclass
class ScenePool:
    """A scene prepared for training: cached features and labels of all views.

    Features are computed once per view (every training frame plus its augmented copies), so
    a training step costs only the classifier.
    """

    tree: Any
    leaf_id_table: np.ndarray
    feats_VCHW: torch.Tensor  # training views (originals + augmented), bf16 or float32
    paths_VLHW: torch.Tensor  # int64, child index per level, -1 = unlabelled
    holdout_feats: torch.Tensor
    holdout_paths: torch.Tensor
    extractor_name: str
    extractor_digest: str
    in_channels: int
    timings: dict[str, float] = field(default_factory=dict)
    n_points: int = 0
    bank: DescriptorBank | None = None  # the unaugmented views' cells, for matching
    # (V,) probabilities of drawing each training view; None: uniform (mapping). An update
    # (srcloc.mapping.update) weighs its few rehearsed old views against the many new ones.
    view_weights: np.ndarray | None = None


def holdout_indices(n: int, k: int) -> list[int]:
    """Indices of the ``k`` held-out frames of ``n``: evenly inside the sequence, never the
    ends, so held-out views lie between mapping views."""
    if k == 0:
        return []
    return sorted({int(round((i + 1) * (n - 1) / (k + 1))) for i in range(k)})


def training_views(
    frames: Sequence, cfg: MapConfig, held: Sequence[int]
) -> tuple[list, list, list[int], float]:
    """(training views, held-out frames, indices of the frames themselves among the training
    views, seconds spent on novel views): every frame not in ``held`` with its
    ``cfg.aug_views`` augmented copies, then ``cfg.novel_views`` novel views per frame, all
    drawn from generators of ``cfg.seed``."""
    held = set(held)
    rng = np.random.default_rng(cfg.seed)
    train_views, held_views, originals = [], [], []
    for i, f in enumerate(frames):
        if i in held:
            held_views.append(f)
            continue
        originals.append(len(train_views))
        train_views.append(f)
        for a in range(cfg.aug_views):
            train_views.append(augment_frame(f, rng, cfg, f"{f.name}#aug{a}"))
    # Its own generator: the augmented views stay those of a run without novel views.
    novel_rng = np.random.default_rng([cfg.seed, 0x40E1])
    t0 = time.perf_counter()
    train_views += novel_views([train_views[i] for i in originals], novel_rng, cfg)
    return train_views, held_views, originals, time.perf_counter() - t0


def extract_views(
    views: list,
    bank_views: set[int],
    extractor: Extractor,
    tree,
    store_dtype: torch.dtype,
    progress=None,
) -> tuple[torch.Tensor, torch.Tensor, dict[int, np.ndarray]]:
    """The views' features (V, C, h, w) in ``store_dtype`` and tree paths (V, L, h, w), and
    the fine descriptors at the grid pixels of the views in ``bank_views`` (the frames
    themselves, whose cells the bank holds), by view index; ``progress``: a tqdm-like bar
    advanced once per view."""
    from srcloc.data.labels import label_frames

    if not views:
        return torch.zeros(0), torch.zeros(0, dtype=torch.int64), {}
    feats, fine = [], {}
    for i, v in enumerate(views):
        grid, fine_map = extractor.extract_levels(v.image)
        feats.append(grid.to(store_dtype))
        if i in bank_views and fine_map is not None:
            fine[i] = fine_rows_at_grid(fine_map, extractor.fine_stride_px)
        if progress is not None:
            progress.update(1)
    paths = torch.from_numpy(np.asarray(label_frames(views, tree), dtype=np.int64))
    return torch.stack(feats), paths, fine


def prepare_scene(
    frames: Sequence, cfg: MapConfig, extractor: Extractor | None = None, progress=None
) -> ScenePool:
    """Fuse, partition, label and extract features of all (augmented) views of one scene.

    ``frames``: posed RGB-D frames of one size (multiples of the 8 px grid); ``progress``: a
    tqdm-like bar advanced once per extracted view.
    """
    from srcloc.data.frame import check_frames
    from srcloc.data.fusion import fuse
    from srcloc.data.labels import grid_world_points
    from srcloc.partition import PartitionTree

    cfg.validate(len(frames))
    check_frames(frames, "frames", depth_for="mapping", grid_stride=GRID_STRIDE)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    frames = [f.loaded() if hasattr(f, "loaded") else f for f in frames]
    points_P3, _ = fuse(frames, voxel_m=cfg.voxel_m)
    timings["fuse_s"] = time.perf_counter() - t0
    if len(points_P3) < int(np.prod(cfg.branching)):
        # The tree refuses too few points too; this message says which knob to turn.
        raise InputError(
            f"frames: the fused cloud has {len(points_P3)} points, fewer than the "
            f"{int(np.prod(cfg.branching))} leaves of branching={tuple(cfg.branching)}; "
            f"use a smaller branching or voxel_m"
        )
    t0 = time.perf_counter()
    tree = PartitionTree.build(
        points_P3,
        branching=tuple(cfg.branching),
        leaf_centers=cfg.leaf_centers,
        seed=cfg.seed,
        num_threads=cfg.num_threads,
    )
    timings["partition_s"] = time.perf_counter() - t0

    if extractor is None:
        extractor = get_extractor(cfg.extractor, cfg.extractor_weights)
    train_views, held_views, originals, timings["novel_views_s"] = training_views(
        frames, cfg, holdout_indices(len(frames), cfg.holdout_frames)
    )

    t0 = time.perf_counter()
    store_dtype = torch.bfloat16 if cfg.use_bf16 else torch.float32
    feats, paths, fine = extract_views(
        train_views, set(originals), extractor, tree, store_dtype, progress
    )
    hfeats, hpaths, hfine = extract_views(
        held_views, set(range(len(held_views))), extractor, tree, store_dtype, progress
    )
    timings["features_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    has_fine = extractor.fine_stride_px > 0
    bank = DescriptorBank.build(
        [feats[i] for i in originals] + list(hfeats),
        [grid_world_points(train_views[i]) for i in originals]
        + [grid_world_points(f) for f in held_views],
        tree,
        len(tree.leaf_candidates),
        [fine[i] for i in originals] + [hfine[i] for i in range(len(held_views))]
        if has_fine
        else None,
        extractor.fine_stride_px,
    )
    timings["bank_s"] = time.perf_counter() - t0
    return ScenePool(
        tree=tree,
        leaf_id_table=np.asarray(tree.leaf_id_table, dtype=np.int64),
        feats_VCHW=feats,
        paths_VLHW=paths,
        holdout_feats=hfeats,
        holdout_paths=hpaths,
        extractor_name=extractor.name,
        extractor_digest=extractor.weights_digest,
        in_channels=extractor.out_channels,
        timings=timings,
        n_points=len(points_P3),
        bank=bank,
    )


__all__ = ["ScenePool", "extract_views", "holdout_indices", "prepare_scene", "training_views"]
