"""`update_scene`: more posed RGB-D frames added to a mapped scene (issue #33).

Where the new points lie inside the tree's regions, the tree stays: every new point goes to
the leaf its descent reaches (the labeller's rule), and a leaf that new points reach beyond
its candidates (farther from all of them than the ``reach_quantile`` of the model's own
cells are from theirs) gets more candidates, K-Means centres of those points. Where more
than ``max_outside`` of the new points are beyond that reach (a new part of the scene), the
tree is built again over the model's cells and the new points. The new frames' cells join
the descriptor bank, coded in its basis. The classifier is fine-tuned from its weights for
``steps`` steps on the new frames' views (augmented and novel, as mapping makes them) and
on the old mapping views rehearsed from the bank: each bank row is a mapping cell's
descriptor at its place on its view's grid, so the bank rebuilds those feature maps (zero
where the cell had no depth) without the old images. Frames none of which has enough cells
that look like the model's cells at the same place are refused as another scene's unless
forced. docs/design.md §1 ("Updating a map") says why.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from srcloc import _core
from srcloc.errors import InputError
from srcloc.mapping.config import MapConfig
from srcloc.mapping.prepare import ScenePool, extract_views, training_views
from srcloc.mapping.train import train_classifier
from srcloc.models.extractors import GRID_STRIDE, Extractor
from srcloc.threads import torch_threads


@dataclass
class UpdateConfig:
    """Options of :func:`update_scene`; every other option is the model's own
    :class:`MapConfig` (extractor, augmentation, novel views, batch, crop).

    ``steps`` fine-tuning steps at learning rate ``lr``, a ``new_share`` of the crops from the
    new frames' views and the rest from the rehearsed old ones. A new cell is *seen* when
    the most similar model cell in its leaf lies within ``seen_radius_m`` of it with a
    cosine of at least ``seen_similarity``; frames of which none has ``min_seen`` of its
    cells seen are refused (unless forced): a map grows from what it has seen. A leaf grows
    candidates for new points farther from all of its candidates than the
    ``reach_quantile`` of the model's own cells' distances to theirs. Where more than
    ``max_outside`` of the new points are beyond that reach, the tree is built again over
    the model's cells and the new points, and the fine-tune learns the new labels.
    """

    steps: int = 300
    max_outside: float = 0.25
    lr: float = 1e-3
    new_share: float = 0.5
    min_seen: float = 0.1
    seen_radius_m: float = 0.05
    seen_similarity: float = 0.8
    reach_quantile: float = 0.95
    seed: int = 0
    num_threads: int | None = None
    progress: bool = True

    def validate(self) -> UpdateConfig:
        """Return self, or raise :class:`InputError` naming the first bad field."""

        def need(cond: bool, name: str, what: str) -> None:
            if not cond:
                raise InputError(f"UpdateConfig.{name}: {what}, got {getattr(self, name)!r}")

        need(self.steps >= 0, "steps", "must be >= 0")
        need(0 <= self.max_outside <= 1, "max_outside", "must be in [0, 1]")
        need(self.lr > 0, "lr", "must be > 0")
        need(0 < self.new_share <= 1, "new_share", "must be in (0, 1]")
        need(0 <= self.min_seen <= 1, "min_seen", "must be in [0, 1]")
        need(self.seen_radius_m > 0, "seen_radius_m", "must be > 0")
        need(-1 <= self.seen_similarity <= 1, "seen_similarity", "must be in [-1, 1]")
        need(0 < self.reach_quantile <= 1, "reach_quantile", "must be in (0, 1]")
        need(self.num_threads is None or self.num_threads >= 1, "num_threads", "must be >= 1")
        return self


def candidate_distance_m(
    points_P3: np.ndarray, leaf_P: np.ndarray, candidates_LQ3: np.ndarray
) -> np.ndarray:
    """(P,) distance of each point to the nearest candidate of its leaf (inf: none)."""
    if len(points_P3) == 0:
        return np.zeros(0)
    d = np.linalg.norm(candidates_LQ3[leaf_P] - points_P3[:, None, :], axis=-1)
    return np.min(np.where(np.isnan(d), np.inf, d), axis=1)


def grow_candidates(
    candidates_LQ3: np.ndarray,
    points_P3: np.ndarray,
    leaf_P: np.ndarray,
    outside_P: np.ndarray,
    points_per_candidate: float,
    max_new: int,
    seed: int,
) -> tuple[np.ndarray, int]:
    """(candidates, number of leaves grown): each leaf's ``outside_P`` points clustered into
    one new candidate per ``points_per_candidate`` of them (at most ``max_new``) and added
    after its own, NaN-padded to the widest leaf."""
    from srcloc.partition import PartitionTree

    counts = np.sum(np.isfinite(candidates_LQ3[..., 0]), axis=1)
    added: dict[int, np.ndarray] = {}
    for leaf in np.unique(leaf_P[outside_P]):
        pts = points_P3[outside_P & (leaf_P == leaf)]
        room = min(max_new, _core.MAX_CANDIDATES - int(counts[leaf]))
        k = min(room, math.ceil(len(pts) / points_per_candidate))
        if k < 1:
            continue
        node = PartitionTree.build(pts, branching=(1,), leaf_centers=k, seed=seed)
        centres = node.leaf_candidates[0]
        added[int(leaf)] = centres[np.isfinite(centres[:, 0])]
    width = max([candidates_LQ3.shape[1]] + [counts[k] + len(v) for k, v in added.items()])
    out = np.full((len(candidates_LQ3), width, 3), np.nan)
    out[:, : candidates_LQ3.shape[1]] = candidates_LQ3
    for leaf, centres in added.items():
        out[leaf, counts[leaf] : counts[leaf] + len(centres)] = centres
    return out, len(added)


def seen_shares(
    bank, tree, feats: Sequence[torch.Tensor], points: Sequence[np.ndarray], ucfg: UpdateConfig
) -> list[float]:
    """Per view, the share of its cells with depth whose most similar ``bank`` cell in their
    leaf lies within ``ucfg.seen_radius_m`` with a cosine of at least ``ucfg.seen_similarity``:
    how much of each new frame the model has seen (0 for a view without depth)."""
    shares = []
    for f, p in zip(feats, points, strict=True):
        p = p.reshape(-1, 3)
        ok = np.isfinite(p).all(axis=1)
        if not ok.any():
            shares.append(0.0)
            continue
        query_CN = torch.nn.functional.normalize(
            f.float().reshape(f.shape[0], -1)[:, torch.from_numpy(ok)], dim=0
        )
        best = bank.best_cells(query_CN, np.asarray(tree.leaf_of(p[ok]), np.int64))
        has = best >= 0
        rows = bank.descriptors_of(best[has])
        similarity = np.sum(rows * query_CN.T.numpy()[has], axis=1)
        distance_m = np.linalg.norm(bank.points_M3[best[has]] - p[ok][has], axis=1)
        close = (similarity >= ucfg.seen_similarity) & (distance_m <= ucfg.seen_radius_m)
        shares.append(float(np.sum(close)) / int(ok.sum()))
    return shares


def update_scene(
    model,
    frames: Sequence,
    config: UpdateConfig | None = None,
    *,
    force: bool = False,
    extractor: Extractor | None = None,
):
    """``model`` (a :class:`srcloc.SceneModel`, unchanged) with posed RGB-D ``frames`` added:
    a new :class:`srcloc.SceneModel` (module docstring). Raises :class:`InputError` for frames
    without depth, of another size than the model's, a model whose bank holds no cell
    positions (mapped before issue #33), and, unless ``force``, frames none of which has
    ``config.min_seen`` of its cells seen by the model (another scene). ``info["updates"]``
    of the result records each update: its frames, shares and timings (seconds).
    """
    from tqdm.auto import tqdm

    from srcloc.data.frame import check_frames
    from srcloc.data.fusion import fuse
    from srcloc.data.labels import grid_world_points

    ucfg = (config or UpdateConfig()).validate()
    check_frames(frames, "frames", depth_for="updating", grid_stride=GRID_STRIDE)
    size = tuple(int(n) for n in model.info.get("image_size", frames[0].size))
    if tuple(frames[0].size) != size:
        raise InputError(
            f"frames: {frames[0].size[0]}x{frames[0].size[1]} images, the model was mapped "
            f"at {size[0]}x{size[1]}"
        )
    bank = model.bank
    if bank is None or bank.cells_M is None:
        raise InputError(
            "model: its descriptor bank holds no cell positions (mapped before issue #33, "
            "model format < 4); map the scene again to update it"
        )
    # The model's own mapping options, with the fine-tune's schedule; bf16 resolved for
    # this CPU, as map_scene does.
    mcfg = dataclasses.replace(
        MapConfig.from_dict(model.map_config),
        steps=ucfg.steps,
        lr=ucfg.lr,
        seed=ucfg.seed,
        num_threads=ucfg.num_threads,
        progress=ucfg.progress,
        holdout_frames=0,
        time_budget_s=None,
        target_accuracy=None,
        init_path=None,
        bf16=None,
    )
    mcfg = dataclasses.replace(mcfg, bf16=mcfg.use_bf16)
    if extractor is None:
        extractor = model.extractor(mcfg.extractor_weights)
    tree = model.tree()
    timings: dict[str, float] = {}
    with torch_threads(ucfg.num_threads):
        t_start = t0 = time.perf_counter()
        frames = [f.loaded() if hasattr(f, "loaded") else f for f in frames]
        points_P3, _ = fuse(frames, voxel_m=mcfg.voxel_m)
        leaf_P = np.asarray(tree.leaf_of(points_P3), np.int64)
        reach_m = float(
            np.quantile(
                candidate_distance_m(
                    bank.points_M3.astype(np.float64), bank.row_leaves, model.leaf_candidates
                ),
                ucfg.reach_quantile,
            )
        )
        outside_P = candidate_distance_m(points_P3, leaf_P, model.leaf_candidates) > reach_m
        outside_share = float(np.mean(outside_P)) if len(outside_P) else 0.0
        timings["fuse_s"] = time.perf_counter() - t0
        # Most new points beyond the leaves' reach: a new part of the scene, which the old
        # leaves would cover only as a few huge ones (docs/design.md, "Updating a map").
        repartition = outside_share > ucfg.max_outside
        old_tree, t0 = tree, time.perf_counter()
        if repartition:
            from srcloc.partition import PartitionTree

            tree = PartitionTree.build(
                np.concatenate([bank.points_M3.astype(np.float64), points_P3]),
                branching=tuple(mcfg.branching),
                leaf_centers=mcfg.leaf_centers,
                seed=mcfg.seed,
                voxel_m=mcfg.voxel_m,
                num_threads=ucfg.num_threads,
            )
        timings["partition_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        train_views, _, originals, timings["novel_views_s"] = training_views(frames, mcfg, ())
        store_dtype = torch.bfloat16 if mcfg.use_bf16 else torch.float32
        with tqdm(
            total=len(train_views), disable=not ucfg.progress, desc="features", unit="view"
        ) as bar:
            feats, paths, fine = extract_views(
                train_views, set(originals), extractor, tree, store_dtype, bar
            )
        timings["features_s"] = time.perf_counter() - t0 - timings["novel_views_s"]

        frame_points = [grid_world_points(train_views[i]) for i in originals]
        shares = seen_shares(bank, old_tree, [feats[i] for i in originals], frame_points, ucfg)
        seen = max(shares)
        if seen < ucfg.min_seen and not force:
            raise InputError(
                f"frames: none looks like the model's scene: at most {100 * seen:.1f} % of a "
                f"frame's cells match a model cell at the same place (within "
                f"{ucfg.seen_radius_m} m, cosine >= {ucfg.seen_similarity}; min_seen "
                f"{100 * ucfg.min_seen:.0f} %); frames of another scene? force=True "
                f"(srcloc update --force) adds them anyway"
            )

        t0 = time.perf_counter()
        if repartition:
            candidates, grown = tree.leaf_candidates, 0
        else:
            tree_counts = tree.candidate_counts
            per_candidate = float(np.median(tree.leaf_point_counts / np.maximum(tree_counts, 1)))
            candidates, grown = grow_candidates(
                model.leaf_candidates,
                points_P3,
                leaf_P,
                outside_P,
                max(per_candidate, 1.0),
                int(tree.q),
                ucfg.seed,
            )
        if grown:
            # What the file stores (float32), so that this model and its file localize alike.
            candidates = candidates.astype(np.float32).astype(np.float64)
        new_bank = bank.extended(
            [feats[i] for i in originals],
            frame_points,
            tree,
            [fine[i] for i in originals] if bank.fine_codes_MC is not None else None,
            relabel=repartition,
        )
        old_feats, old_points = bank.view_maps()
        # The rehearsed views' labels: the tree's paths of their cells' points, as
        # label_frame gives a frame's.
        flat = old_points.reshape(-1, 3)
        ok = np.isfinite(flat[:, 0])
        old_paths = np.full((len(flat), tree.n_levels), -1, np.int64)
        old_paths[ok] = np.asarray(tree.path_of(flat[ok]), np.int64)
        old_paths = old_paths.reshape(old_points.shape[:3] + (tree.n_levels,))
        old_paths = torch.from_numpy(np.ascontiguousarray(old_paths.transpose(0, 3, 1, 2)))
        n_old, n_new = len(old_feats), len(feats)
        weights = np.concatenate(
            [
                np.full(n_old, (1 - ucfg.new_share) / max(n_old, 1)),
                np.full(n_new, ucfg.new_share / n_new),
            ]
        )
        pool = ScenePool(
            tree=tree,
            leaf_id_table=np.asarray(tree.leaf_id_table, np.int64),
            feats_VCHW=torch.cat([old_feats.to(store_dtype), feats]),
            paths_VLHW=torch.cat([old_paths, paths]),
            holdout_feats=torch.zeros(0),
            holdout_paths=torch.zeros(0, dtype=torch.int64),
            extractor_name=model.extractor_name,
            extractor_digest=model.extractor_digest,
            in_channels=model.classifier_config.in_channels,
            view_weights=weights / weights.sum(),
        )
        timings["bank_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        net, log = train_classifier(pool, mcfg, model.classifier_state)
        timings["train_s"] = time.perf_counter() - t0
        timings["total_s"] = time.perf_counter() - t_start
    record = {
        "frame_names": [f.name for f in frames],
        "n_points": int(len(points_P3)),
        "outside_share": outside_share,
        "repartitioned": bool(repartition),
        "reach_m": reach_m,
        "grown_leaves": int(grown),
        "seen_shares": shares,
        "forced": bool(force and seen < ucfg.min_seen),
        "rehearsed_views": int(n_old),
        "new_views": int(n_new),
        "config": asdict(ucfg),
        "final_loss": log["loss"][-1] if log["loss"] else None,
        "timings": timings,
    }
    info = dict(model.info)
    info["frame_names"] = list(info.get("frame_names", [])) + record["frame_names"]
    info["n_frames"] = len(info["frame_names"])
    info["updates"] = list(info.get("updates", [])) + [record]
    from srcloc.scene_model import FORMAT_VERSION, _srcloc_version

    return dataclasses.replace(
        model,
        format_version=FORMAT_VERSION,
        srcloc_version=_srcloc_version(),
        classifier_state={k: v.detach().clone() for k, v in net.state_dict().items()},
        tree_bytes=tree.to_bytes() if repartition else model.tree_bytes,
        leaf_id_table=np.asarray(tree.leaf_id_table, np.int64),
        leaf_candidates=np.asarray(candidates, np.float64),
        leaf_centers=np.asarray(tree.leaf_centers, np.float64),
        bank=new_bank,
        info=info,
    )


__all__ = ["UpdateConfig", "candidate_distance_m", "grow_candidates", "seen_shares", "update_scene"]
