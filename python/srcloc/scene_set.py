"""Several mapped scenes queried as one: which of them an image shows, and where.

The extractor runs once per query for all scenes that share it (same weights and working
size). A cheap first pass ranks the scenes by how closely the query's descriptors resemble
each scene's descriptor bank; the full localization (classifier, RANSAC, match refinement)
then runs scene by scene in that order and stops at the first pose whose confidence
reaches `LocalizeConfig.min_confidence`. The ranking costs one small matrix product per
scene; a query of a mapped scene usually needs one full pass, an image of no scene at most
`max_tried` of them, so the cost of many scenes grows with the ranking, not the networks.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from srcloc.errors import InputError
from srcloc.localize import Localization, LocalizeConfig, to_working_size

# Bank rows per scene and query cells per image that the ranking compares.
RANKING_BANK_ROWS = 1024
RANKING_QUERY_CELLS = 256


class SceneSet:
    """Scenes to localize in together; `names` default to "scene0", "scene1", …

    `max_tried`: at most this many scenes get the full localization per query (None: all).
    """

    def __init__(
        self, models: Sequence, names: Sequence[str] | None = None, max_tried: int | None = 3
    ) -> None:
        models = list(models)
        if not models:
            raise InputError("models: a SceneSet needs at least one scene model")
        names = [f"scene{i}" for i in range(len(models))] if names is None else list(names)
        if len(names) != len(models):
            raise InputError(f"names: {len(names)} names for {len(models)} models")
        if len(set(names)) != len(names):
            raise InputError(f"names: must be distinct, got {names}")
        if max_tried is not None and max_tried < 1:
            raise InputError(f"max_tried: must be >= 1 or None, got {max_tried}")
        self.names = names
        self.max_tried = max_tried
        self._localizers = [m.localizer() for m in models]
        self._codebooks = [_codebook(m.bank, seed=i) for i, m in enumerate(models)]

    @classmethod
    def load(cls, paths: Sequence[str | Path], names: Sequence[str] | None = None, **kw):
        """Scene models from files; names default to the file names without extension."""
        from srcloc.scene_model import SceneModel

        paths = [Path(p) for p in paths]
        models = [SceneModel.load(p) for p in paths]
        return cls(models, names if names is not None else [p.stem for p in paths], **kw)

    def __len__(self) -> int:
        return len(self.names)

    def localize(
        self, image_HW3: np.ndarray, K_33: np.ndarray, config: LocalizeConfig | None = None
    ) -> Localization:
        """The pose in the first scene, in ranking order, that accepts the query, with
        ``.scene`` set; else the most confident rejected (or empty) result, ``.scene`` None."""
        from srcloc.threads import torch_threads

        cfg = (config or LocalizeConfig()).validate()
        t0 = time.perf_counter()
        with torch_threads(cfg.num_threads):
            shared, extractor_ms = {}, 0.0
            inputs = []
            for localizer in self._localizers:
                key = (localizer.extractor_key, localizer.image_size)
                if key not in shared:
                    t = time.perf_counter()
                    image, K = to_working_size(image_HW3, K_33, localizer.image_size)
                    shared[key] = (*localizer.extractor.extract_levels(image), K)
                    extractor_ms += 1e3 * (time.perf_counter() - t)
                inputs.append(shared[key])
            t1 = time.perf_counter()
            scores = [
                _ranking_score(f, book)
                for (f, _, _), book in zip(inputs, self._codebooks, strict=True)
            ]
            order = np.argsort(-np.array(scores), kind="stable")[: self.max_tried]
            ranking_ms = 1e3 * (time.perf_counter() - t1)
            best = None
            for i in order:
                feats, fine, K = inputs[i]
                loc = self._localizers[i].localize_features(feats, K, cfg, extractor_ms, fine)
                if loc.found:
                    loc.scene = self.names[i]
                    best = loc
                    break
                if best is None or loc.confidence > best.confidence:
                    best = loc
        best.timings_ms["scene_ranking"] = ranking_ms
        best.timings_ms["total"] = 1e3 * (time.perf_counter() - t0)
        return best


def _codebook(bank, seed: int):
    """A fixed random subset of a scene's unit bank descriptors, a (≤ RANKING_BANK_ROWS, C)
    float32 tensor; None for a model without a bank."""
    import torch

    if bank is None or len(bank) == 0:
        return None
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.permutation(len(bank))[:RANKING_BANK_ROWS])
    return torch.from_numpy(np.ascontiguousarray(bank.descriptors_of(rows)))


def _ranking_score(features_CHW, codebook) -> float:
    """Mean over a fixed spread of query cells of their best cosine similarity in the
    codebook; -inf for a scene without a bank (it is tried last). In torch: its matrix
    product measured several times faster here than numpy's for these shapes."""
    import torch.nn.functional as F

    if codebook is None:
        return -np.inf
    cells_CN = features_CHW.float().reshape(features_CHW.shape[0], -1)
    cells_CN = cells_CN[:, :: max(1, cells_CN.shape[1] // RANKING_QUERY_CELLS)]
    return float((codebook @ F.normalize(cells_CN, dim=0)).amax(dim=0).mean())
