"""Extractor study: nearest-neighbour precision of 1/8-grid descriptors (docs/design.md §5).

For frame pairs ``gap`` frames apart, every grid cell of frame A with depth whose world point
has a grid cell of frame B within ``radius_m`` (i.e. it is visible in both) is matched to its
nearest descriptor (cosine) among all B cells with depth; the match is right when the two
cells' world points are within ``radius_m``. Precision = right / such cells. Also the CPU time
per image. A scene-agnostic descriptor that scores high here is what lets the classifier
generalise from a few mapping views.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from srcloc.errors import InputError
from srcloc.models.extractors import AlikedExtractor, Extractor, aliked_weights_path, get_extractor
from srcloc.threads import torch_threads


def nn_precision(
    feats_a: torch.Tensor,
    points_a: np.ndarray,
    feats_b: torch.Tensor,
    points_b: np.ndarray,
    radius_m: float = 0.1,
) -> tuple[int, int]:
    """(right, total) for descriptors ``(C, h, w)`` and world points ``(h, w, 3)`` (NaN = none)."""
    pa, pb = points_a.reshape(-1, 3), points_b.reshape(-1, 3)
    va, vb = np.isfinite(pa[:, 0]), np.isfinite(pb[:, 0])
    if not va.any() or not vb.any():
        return 0, 0
    pa, pb = pa[va], pb[vb]
    da = feats_a.reshape(feats_a.shape[0], -1)[:, torch.from_numpy(va)].T.float()
    db = feats_b.reshape(feats_b.shape[0], -1)[:, torch.from_numpy(vb)].T.float()
    dist = torch.cdist(torch.from_numpy(pa), torch.from_numpy(pb))  # (Na, Nb) metres
    visible = (dist < radius_m).any(1)
    nn = (F.normalize(da, dim=1) @ F.normalize(db, dim=1).T).argmax(1)
    right = dist[torch.arange(len(pa)), nn] < radius_m
    return int((right & visible).sum()), int(visible.sum())


class _FullResAliked(Extractor):
    """Peer: kornia's full-resolution ALIKED dense map, average-pooled onto the grid."""

    name = "aliked-n16-fullres"
    out_channels = 128

    def __init__(self) -> None:
        from kornia.feature import ALIKED

        super().__init__(aliked_weights_path())
        self.net = ALIKED(model_name="aliked-n16")
        self.net.load_state_dict(torch.load(self.weights_path, weights_only=True), strict=True)
        self.eval()

    def forward_batch(self, images_B3HW: torch.Tensor) -> torch.Tensor:
        fmap, _ = self.net.extract_dense_map(images_B3HW)
        return F.normalize(F.avg_pool2d(fmap, 8), dim=1)


def _random_aliked(seed: int = 0) -> Extractor:
    ex = AlikedExtractor(aliked_weights_path())
    torch.manual_seed(seed)
    for m in ex.modules():
        if m is not ex and hasattr(m, "reset_parameters"):
            m.reset_parameters()
    ex.name = "aliked-n16-random"
    return ex


def extractor_study(
    folders: Sequence[str | Path],
    extractors: Sequence[str] = ("aliked-n16", "aliked-n16-random"),
    gaps: Sequence[int] = (10, 25),
    pairs_per_gap: int = 8,
    radius_m: float = 0.1,
    num_threads: int | None = None,
) -> list[dict]:
    """One row per (extractor, gap): precision, cells counted, ms per 480x640 image.

    ``extractors``: registry names, plus ``aliked-n16-random`` (the floor) and
    ``aliked-n16-fullres`` (the full-resolution peer; slow).
    """
    from srcloc.data.labels import grid_world_points
    from srcloc.data.readers import read_frames

    sequences = [read_frames(f) for f in folders]
    pairs: dict[int, list] = {}
    for gap in gaps:
        cand = [(s, i, i + gap) for s, seq in enumerate(sequences) for i in range(len(seq) - gap)]
        pick = np.linspace(0, len(cand) - 1, min(pairs_per_gap, len(cand))).round().astype(int)
        pairs[gap] = [cand[k] for k in sorted(set(pick.tolist()))] if cand else []
    needed = sorted({(s, i) for ps in pairs.values() for s, a, b in ps for i in (a, b)})
    if not needed:
        longest = max(len(seq) for seq in sequences)
        raise InputError(f"gaps: no two frames are {min(gaps)} apart (longest folder: {longest})")
    frames = {key: sequences[key[0]][key[1]].loaded() for key in needed}
    points = {key: grid_world_points(f) for key, f in frames.items()}
    rows = []
    with torch_threads(num_threads):
        for name in extractors:
            if name == "aliked-n16-random":
                ex = _random_aliked()
            elif name == "aliked-n16-fullres":
                ex = _FullResAliked()
            else:
                ex = get_extractor(name)
            ex.extract(frames[needed[0]].image)  # warm-up
            feats, t0 = {}, time.perf_counter()
            for key, f in frames.items():
                feats[key] = ex.extract(f.image)
            ms = 1000 * (time.perf_counter() - t0) / len(frames)
            for gap, ps in pairs.items():
                right = total = 0
                for s, a, b in ps:
                    r, t = nn_precision(
                        feats[(s, a)], points[(s, a)], feats[(s, b)], points[(s, b)], radius_m
                    )
                    right, total = right + r, total + t
                rows.append(
                    {
                        "extractor": name,
                        "gap": gap,
                        "pairs": len(ps),
                        "precision": right / total if total else float("nan"),
                        "cells": total,
                        "ms_per_image": ms,
                        "threads": torch.get_num_threads(),
                    }
                )
    return rows
