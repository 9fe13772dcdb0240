"""Descriptor matching inside predicted leaves: sub-leaf 3D points for the final refinement.

A leaf is ~10 cm across and holds only its q K-Means centres, so the one-to-many RANSAC
knows where a pixel's 3D point is only to within a leaf; its refinement cannot do better
than the leaf boundaries allow (DESIGN.md §1). The mapping frames know more: every grid
cell with depth has an exact 3D point and a descriptor. The bank keeps those cells grouped
by leaf; a query pixel is matched to the most similar cell (cosine) of the leaf the
classifier predicted for it, which gives one 3D point per pixel at grid precision.
Measured with `srcloc demo --data ../shared/data/sun3d-office/fragment-1-rgbd-frames`
(map every 5th frame, 40 queries): refining the RANSAC pose on these one-to-one matches
takes the median from 2.09 cm / 0.51° to 1.44 cm / 0.33° and recall at 5 cm / 5° from 90 %
to 100 %.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
import torch.nn.functional as F

from srcloc import _core
from srcloc.errors import InputError


@dataclass
class DescriptorBank:
    """Mapping-frame grid cells sorted by leaf: cells ``leaf_starts[l]:leaf_starts[l + 1]``
    lie in leaf ``l``. Descriptors are unit length."""

    descriptors_MC: torch.Tensor  # bf16
    points_M3: np.ndarray  # float32 world points
    leaf_starts: np.ndarray  # (n_leaves + 1,) int64

    @classmethod
    def build(
        cls, feats: Sequence[torch.Tensor], points: Sequence[np.ndarray], tree, n_leaves: int
    ) -> DescriptorBank:
        """Bank of the cells with depth of views given as ``(C, h, w)`` descriptor maps and
        their ``(h, w, 3)`` grid world points (NaN = no depth)."""
        descs, pts = [], []
        for f, p in zip(feats, points, strict=True):
            if tuple(f.shape[1:]) != tuple(p.shape[:2]):
                raise InputError(f"feats {tuple(f.shape)} and points {p.shape} grids differ")
            p = p.reshape(-1, 3)
            ok = np.isfinite(p).all(axis=1)
            descs.append(f.reshape(f.shape[0], -1).T[torch.from_numpy(ok)].float())
            pts.append(p[ok])
        points_M3 = np.concatenate(pts) if pts else np.zeros((0, 3))
        descriptors = torch.cat(descs) if descs else torch.zeros(0, 0)
        leaf = np.asarray(tree.leaf_of(points_M3), dtype=np.int64) if len(points_M3) else []
        order = np.argsort(leaf, kind="stable")
        return cls(
            descriptors_MC=F.normalize(descriptors[torch.from_numpy(order)], dim=1).to(
                torch.bfloat16
            ),
            points_M3=points_M3[order].astype(np.float32),
            leaf_starts=np.searchsorted(np.asarray(leaf)[order], np.arange(n_leaves + 1)),
        )

    def __len__(self) -> int:
        return len(self.points_M3)

    def to_dict(self) -> dict:
        return {
            "descriptors": self.descriptors_MC.contiguous(),
            "points": torch.from_numpy(np.ascontiguousarray(self.points_M3)),
            "leaf_starts": torch.from_numpy(np.ascontiguousarray(self.leaf_starts, np.int64)),
        }

    @classmethod
    def from_dict(cls, d: dict) -> DescriptorBank:
        return cls(d["descriptors"], d["points"].numpy(), d["leaf_starts"].numpy())

    def check(self, n_leaves: int, channels: int) -> str | None:
        """What is inconsistent about the bank, or None."""
        m = len(self.points_M3)
        if self.points_M3.shape != (m, 3) or tuple(self.descriptors_MC.shape) != (m, channels):
            return (
                f"bank points {self.points_M3.shape} / descriptors "
                f"{tuple(self.descriptors_MC.shape)} do not match {channels} channels"
            )
        starts = self.leaf_starts
        if starts.shape != (n_leaves + 1,) or starts[0] != 0 or starts[-1] != m:
            return f"bank leaf_starts {starts.shape} does not cover {m} cells of {n_leaves} leaves"
        if np.any(np.diff(starts) < 0):
            return "bank leaf_starts is not sorted"
        return None

    @cached_property
    def _rows_MC(self) -> np.ndarray:
        """The descriptors as float32, converted once: the Rust search reads them in place."""
        return self.descriptors_MC.float().numpy()

    def match(self, query_CN: torch.Tensor, leaf_N: np.ndarray) -> np.ndarray:
        """(N, 3) world point of the most similar bank cell in each pixel's leaf; NaN where
        the leaf has no cell. ``query_CN``: descriptors of the N pixels (any scale)."""
        query = np.ascontiguousarray(query_CN.float().T.numpy())
        best = _core.match_in_leaves(query, leaf_N, self._rows_MC, self.leaf_starts)
        out = np.full((len(best), 3), np.nan)
        out[best >= 0] = self.points_M3[best[best >= 0]]
        return out
