"""Descriptor matching inside predicted leaves: sub-leaf 3D points for the final refinement.

A leaf is ~10 cm across and holds only its q K-Means centres, so the one-to-many RANSAC
knows where a pixel's 3D point is only to within a leaf; its refinement cannot do better
than the leaf boundaries allow (docs/design.md §1). The mapping frames know more: every grid
cell with depth has an exact 3D point and a descriptor. The bank keeps those cells grouped
by leaf; a query pixel is matched to the most similar cell (cosine) of the leaf the
classifier predicted for it, which gives one 3D point per pixel at grid precision, and the
final refinement of the query (the Rust query core) runs on these one-to-one matches
(``docs/measurements.md``, "Descriptor matching", has what it gains).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
import torch.nn.functional as F

from srcloc import _core
from srcloc.data.labels import grid_pixels
from srcloc.errors import InputError, ModelFileError
from srcloc.geometry import GRID_STRIDE

# The bank stores each descriptor as int8 codes of its coordinates in a basis of
# BANK_DIMENSIONS directions, the scene's principal ones: ALIKED's 128 channels are nearly
# that low-rank, so a row decodes to within a cosine of ~0.998 of the descriptor at a
# quarter of the bf16 size, and poses do not change (docs/measurements.md, "Model size").
# A row's direction, all the cosine search reads, comes back as basis @ codes, normalised.
BANK_DIMENSIONS = 64
CODE_MAX = 127


def quantize_rows(rows_MK: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(M, K) int8 codes of rows of any scale: each row scaled so that its largest entry is
    ``CODE_MAX``, then rounded (rows of zeros stay zero)."""
    x = torch.as_tensor(rows_MK).float()
    peak = x.abs().amax(dim=1, keepdim=True).clamp(min=1e-12)
    return torch.round(x * (CODE_MAX / peak)).clamp(-CODE_MAX, CODE_MAX).to(torch.int8)


def principal_basis(descriptors_MC: torch.Tensor, dimensions: int) -> torch.Tensor:
    """(C, K) float32 orthonormal columns spanning the ``K = min(dimensions, C)`` directions
    that best approximate the rows (the top eigenvectors of their uncentred Gram matrix;
    uncentred, so that decoding needs no per-row scale)."""
    x = descriptors_MC.double()
    channels = x.shape[1]
    k = min(dimensions, channels)
    if len(x) == 0:
        return torch.eye(channels, k)
    _, vectors = torch.linalg.eigh(x.T @ x)  # ascending eigenvalues
    return vectors[:, -k:].flip(1).float().contiguous()


def fine_rows_at_grid(fine_HWC: torch.Tensor, stride_px: int) -> np.ndarray:
    """``(h, w, c)`` float32: a view's fine map (``(H/s, W/s, c)`` unit vectors) sampled at
    its grid pixels (cell ``(i, j)`` at image pixel ``(GRID_OFFSET + 8 j, GRID_OFFSET + 8 i)``,
    the pixel whose depth gives the cell's world point), by the Rust query core's sampler of
    the query's map."""
    fh, fw, c = fine_HWC.shape
    uv_HW2 = grid_pixels((fh * stride_px, fw * stride_px))
    pixels = uv_HW2.reshape(-1, 2).astype(np.float64)
    fine = np.ascontiguousarray(fine_HWC.float().numpy())
    return _core.sample_fine_map(fine, stride_px, pixels).reshape(*uv_HW2.shape[:2], c)


@dataclass
class DescriptorBank:
    """Mapping-frame grid cells sorted by leaf: cells ``leaf_starts[l]:leaf_starts[l + 1]``
    lie in leaf ``l``. Row ``i``'s unit descriptor is ``basis_CK @ codes_MK[i]`` normalised
    (:meth:`from_descriptors`). ``fine_codes_MC``: each row's direction on the extractor's
    fine map of ``fine_stride_px`` (int8, :func:`quantize_rows`), for the feature-metric
    refinement; None in models mapped before it or with an extractor without one.
    ``cells_M``: where each row was seen, the flat index ``view · h · w + i · w + j`` of its
    cell (i, j) on the ``grid_hw`` = (h, w) grid of the bank's ``view``-th view (int32), so
    that an update can rehearse the mapping views (:meth:`view_maps`); None in models mapped
    before issue #33."""

    codes_MK: torch.Tensor  # int8
    basis_CK: torch.Tensor  # float32, orthonormal columns
    points_M3: np.ndarray  # float32 world points
    leaf_starts: np.ndarray  # (n_leaves + 1,) int64
    fine_codes_MC: torch.Tensor | None = None  # int8
    fine_stride_px: int = 0
    cells_M: np.ndarray | None = None  # int32
    grid_hw: tuple[int, int] = (0, 0)

    @classmethod
    def from_descriptors(
        cls, descriptors_MC: torch.Tensor, points_M3: np.ndarray, leaf_starts: np.ndarray
    ) -> DescriptorBank:
        """The bank of descriptors (any scale) already sorted by leaf."""
        descriptors = F.normalize(torch.as_tensor(descriptors_MC).float(), dim=1)
        basis = principal_basis(descriptors, BANK_DIMENSIONS)
        return cls(quantize_rows(descriptors @ basis), basis, points_M3, leaf_starts)

    @staticmethod
    def _cells_of(
        feats: Sequence[torch.Tensor],
        points: Sequence[np.ndarray],
        fine: Sequence[np.ndarray] | None,
        first_view: int,
    ) -> tuple[torch.Tensor, np.ndarray, np.ndarray | None, np.ndarray]:
        """The cells with depth of views given as ``(C, h, w)`` descriptor maps and their
        ``(h, w, 3)`` grid world points: descriptors (M, C) float32, points (M, 3), fine rows
        (M, c) or None, flat cell indices (M,) of views numbered from ``first_view``."""
        descs, pts, fines, cells = [], [], [], []
        for i, (f, p) in enumerate(zip(feats, points, strict=True)):
            if tuple(f.shape[1:]) != tuple(p.shape[:2]):
                raise InputError(f"feats {tuple(f.shape)} and points {p.shape} grids differ")
            p = p.reshape(-1, 3)
            ok = np.isfinite(p).all(axis=1)
            descs.append(f.reshape(f.shape[0], -1).T[torch.from_numpy(ok)].float())
            pts.append(p[ok])
            cells.append((first_view + i) * len(p) + np.flatnonzero(ok))
            if fine is not None:
                fines.append(fine[i].reshape(-1, fine[i].shape[-1])[ok])
        channels = feats[0].shape[0] if len(feats) else 0
        return (
            torch.cat(descs) if descs else torch.zeros(0, channels),
            np.concatenate(pts) if pts else np.zeros((0, 3)),
            np.concatenate(fines) if fines else None,
            np.concatenate(cells).astype(np.int32) if cells else np.zeros(0, np.int32),
        )

    @classmethod
    def build(
        cls,
        feats: Sequence[torch.Tensor],
        points: Sequence[np.ndarray],
        tree,
        n_leaves: int,
        fine: Sequence[np.ndarray] | None = None,
        fine_stride_px: int = 0,
    ) -> DescriptorBank:
        """Bank of the cells with depth of views given as ``(C, h, w)`` descriptor maps and
        their ``(h, w, 3)`` grid world points (NaN = no depth); ``fine``: each view's
        ``(h, w, c)`` fine descriptors at its grid pixels (:func:`fine_rows_at_grid`)."""
        descriptors, points_M3, fine_Mc, cells = cls._cells_of(feats, points, fine, 0)
        leaf = np.asarray(tree.leaf_of(points_M3), dtype=np.int64) if len(points_M3) else []
        order = np.argsort(leaf, kind="stable")
        bank = cls.from_descriptors(
            descriptors[torch.from_numpy(order)],
            points_M3[order].astype(np.float32),
            np.searchsorted(np.asarray(leaf)[order], np.arange(n_leaves + 1)),
        )
        if fine_Mc is not None:
            bank.fine_codes_MC = quantize_rows(fine_Mc[order])
            bank.fine_stride_px = int(fine_stride_px)
        if len(feats):
            bank.cells_M, bank.grid_hw = cells[order], tuple(int(n) for n in feats[0].shape[1:])
        return bank

    @property
    def row_leaves(self) -> np.ndarray:
        """(M,) int64 the leaf of each row (the rows are sorted by leaf)."""
        n_leaves = len(self.leaf_starts) - 1
        return np.repeat(np.arange(n_leaves), np.diff(self.leaf_starts))

    @property
    def n_views(self) -> int:
        """How many views the bank's rows come from (0 without ``cells_M``)."""
        if self.cells_M is None or len(self.cells_M) == 0:
            return 0
        return int(self.cells_M.max()) // (self.grid_hw[0] * self.grid_hw[1]) + 1

    def extended(
        self,
        feats: Sequence[torch.Tensor],
        points: Sequence[np.ndarray],
        tree,
        fine: Sequence[np.ndarray] | None = None,
        relabel: bool = False,
    ) -> DescriptorBank:
        """This bank with the cells of more views (as :meth:`build` takes them, on the same
        grid) added after its own, coded in this bank's basis, all rows sorted by their
        ``tree`` leaf (a row's place within its leaf: old rows first, as they were).
        ``relabel``: ``tree`` is another tree than the bank's, so its own rows are sorted
        anew by their leaves in it."""
        if self.cells_M is None:
            raise InputError("bank: it holds no cell positions (mapped before issue #33)")
        if len(feats) and tuple(feats[0].shape[1:]) != tuple(self.grid_hw):
            grid = tuple(feats[0].shape[1:])
            raise InputError(f"feats: grid {grid} is not the bank's {tuple(self.grid_hw)}")
        if (fine is None) != (self.fine_codes_MC is None):
            raise InputError("fine: give fine rows exactly when the bank has them")
        descriptors, points_M3, fine_Mc, cells = self._cells_of(feats, points, fine, self.n_views)
        if relabel:
            n_leaves = int(tree.n_leaves)
            old_leaf = np.asarray(tree.leaf_of(self.points_M3.astype(np.float64)), np.int64)
        else:
            n_leaves, old_leaf = len(self.leaf_starts) - 1, self.row_leaves
        new_leaf = np.asarray(tree.leaf_of(points_M3), np.int64) if len(points_M3) else []
        leaf = np.concatenate([old_leaf, np.asarray(new_leaf, np.int64)])
        order = np.argsort(leaf, kind="stable")
        new_codes = quantize_rows(F.normalize(descriptors, dim=1) @ self.basis_CK.float())
        codes = torch.cat([self.codes_MK, new_codes])[torch.from_numpy(order)]
        all_points = np.concatenate([self.points_M3, points_M3.astype(np.float32)])[order]
        bank = DescriptorBank(
            codes.contiguous(),
            self.basis_CK,
            all_points,
            np.searchsorted(leaf[order], np.arange(n_leaves + 1)),
            cells_M=np.concatenate([self.cells_M, cells])[order].astype(np.int32),
            grid_hw=self.grid_hw,
        )
        if fine_Mc is not None:
            fine_codes = torch.cat([self.fine_codes_MC, quantize_rows(fine_Mc)])
            bank.fine_codes_MC = fine_codes[torch.from_numpy(order)].contiguous()
            bank.fine_stride_px = self.fine_stride_px
        return bank

    def view_maps(self) -> tuple[torch.Tensor, np.ndarray]:
        """The bank's views as the classifier saw them, as far as the bank knows them:
        ``(V, C, h, w)`` float32 maps of the decoded unit rows at their cells, zero at the
        cells without a row (no depth), and the ``(V, h, w, 3)`` world points of the cells
        (NaN where no row)."""
        if self.cells_M is None:
            raise InputError("bank: it holds no cell positions (mapped before issue #33)")
        h, w = self.grid_hw
        n_views, channels = self.n_views, self.basis_CK.shape[0]
        maps = np.zeros((n_views * h * w, channels), np.float32)
        maps[self.cells_M] = self._rows_MC
        points = np.full((n_views * h * w, 3), np.nan)
        points[self.cells_M] = self.points_M3
        feats = torch.from_numpy(maps.reshape(n_views, h, w, channels)).permute(0, 3, 1, 2)
        return feats.contiguous(), points.reshape(n_views, h, w, 3)

    def __len__(self) -> int:
        return len(self.points_M3)

    def to_dict(self) -> dict:
        d = {
            "codes": self.codes_MK.contiguous(),
            "basis": self.basis_CK.contiguous(),
            "points": torch.from_numpy(np.ascontiguousarray(self.points_M3)),
            "leaf_starts": torch.from_numpy(np.ascontiguousarray(self.leaf_starts, np.int64)),
        }
        if self.fine_codes_MC is not None:
            d["fine_codes"] = self.fine_codes_MC.contiguous()
            d["fine_stride_px"] = int(self.fine_stride_px)
        if self.cells_M is not None:
            d["cells"] = torch.from_numpy(np.ascontiguousarray(self.cells_M, np.int32))
            d["grid_hw"] = [int(n) for n in self.grid_hw]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> DescriptorBank:
        """A bank from :meth:`to_dict`; a format-2 file's bf16 ``descriptors`` are coded on
        load, as a format-3 file would store them."""
        points, starts = d["points"].numpy(), d["leaf_starts"].numpy()
        if "codes" not in d:
            return cls.from_descriptors(d["descriptors"], points, starts)
        fine = d.get("fine_codes")
        cells = d["cells"].numpy() if d.get("cells") is not None else None
        return cls(
            d["codes"],
            d["basis"],
            points,
            starts,
            fine,
            int(d.get("fine_stride_px", 0)),
            cells,
            tuple(int(n) for n in d.get("grid_hw", (0, 0))),
        )

    def check(self, n_leaves: int, channels: int, where: str = "descriptor bank") -> None:
        """Raise :class:`ModelFileError` (prefixed with ``where``, e.g. the model file) unless
        the bank holds ``channels``-channel descriptors sorted over ``n_leaves`` leaves."""
        m, k = len(self.points_M3), self.basis_CK.shape[-1]
        if (
            self.points_M3.shape != (m, 3)
            or tuple(self.basis_CK.shape) != (channels, k)
            or tuple(self.codes_MK.shape) != (m, k)
        ):
            raise ModelFileError(
                f"{where}: bank points {self.points_M3.shape} / basis "
                f"{tuple(self.basis_CK.shape)} / codes {tuple(self.codes_MK.shape)} do not "
                f"match {channels} channels"
            )
        if self.codes_MK.dtype != torch.int8 or not self.basis_CK.is_floating_point():
            raise ModelFileError(
                f"{where}: bank codes {self.codes_MK.dtype} / basis {self.basis_CK.dtype} "
                "are not int8 / float"
            )
        starts = self.leaf_starts
        if starts.shape != (n_leaves + 1,) or starts[0] != 0 or starts[-1] != m:
            raise ModelFileError(
                f"{where}: bank leaf_starts {starts.shape} does not cover {m} cells of "
                f"{n_leaves} leaves"
            )
        if np.any(np.diff(starts) < 0):
            raise ModelFileError(f"{where}: bank leaf_starts is not sorted")
        fine = self.fine_codes_MC
        if fine is not None and (
            fine.dtype != torch.int8 or fine.ndim != 2 or len(fine) != m or self.fine_stride_px < 1
        ):
            raise ModelFileError(
                f"{where}: bank fine codes {tuple(fine.shape)} {fine.dtype} at stride "
                f"{self.fine_stride_px} px are not int8 rows of its {m} cells"
            )
        cells = self.cells_M
        if cells is not None and (
            cells.shape != (m,)
            or min(self.grid_hw) < 1
            or (m and (cells.min() < 0 or len(np.unique(cells)) != m))
        ):
            raise ModelFileError(
                f"{where}: bank cells {cells.shape} on grid {self.grid_hw} are not distinct "
                f"cells of its {m} rows"
            )

    @cached_property
    def _rows_MC(self) -> np.ndarray:
        """The unit descriptors as float32, decoded once by the Rust query core (the
        decoding every query uses): the Rust search reads them in place."""
        return _core.decode_bank_rows(self.codes_MK.numpy(), self.basis_CK.float().numpy())

    @cached_property
    def _rows_MK(self) -> np.ndarray:
        """The unit rows in the basis' coordinates (the codes, normalised): a query's
        ``basisᵀ q`` dotted with one is its dot with the row of ``_rows_MC`` (the basis is
        orthonormal), so the projected search runs at half the channels."""
        return F.normalize(self.codes_MK.float(), dim=1).numpy()

    def descriptors_of(self, rows_N: np.ndarray) -> np.ndarray:
        """(N, C) float32 unit descriptors of bank rows ``rows_N``, decoded as ``_rows_MC``
        decodes every row (each row on its own, so only the rows asked for: a SceneSet's
        codebook needs 1024 of a bank's tens of thousands)."""
        codes = self.codes_MK.numpy()[np.asarray(rows_N)]
        return _core.decode_bank_rows(codes, self.basis_CK.float().numpy())

    def best_cells(self, query_CN: torch.Tensor, leaf_N: np.ndarray) -> np.ndarray:
        """(N,) int64 bank row of the most similar cell in each pixel's leaf, −1 where the
        leaf has no cell. ``query_CN``: descriptors of the N pixels (any scale)."""
        query = np.ascontiguousarray(query_CN.float().T.numpy())
        return _core.match_in_leaves(query, leaf_N, self._rows_MC, self.leaf_starts)

    def projected_cells(
        self,
        features_CHW: torch.Tensor,
        K_33: np.ndarray,
        cam_from_world: np.ndarray,
        radius_cells: int,
    ) -> np.ndarray:
        """(H · W,) int64 bank row matched to each cell of a query's (C, H, W) descriptor
        map (row-major), −1 where none: the most similar among the rows whose point
        ``cam_from_world`` (4, 4) and ``K_33`` (of the working size) put within
        ``radius_cells`` grid cells of it, whatever their leaf. A row whose point lies
        deeper than the nearest bank point of its grid cell by more than 10 % of that depth
        plus 5 cm is hidden (a z-buffer of the bank's own points,
        ``descriptor_bank::ProjectedOptions``), so that a wall behind a nearer surface is
        not matched through it."""
        channels, h, w = features_CHW.shape
        query_NC = features_CHW.float().reshape(channels, -1).T
        query_HWK = (query_NC @ self.basis_CK.float()).reshape(h, w, -1).contiguous().numpy()
        return _core.match_projected(
            query_HWK,
            self._rows_MK,
            self.points_M3,
            K_33,
            cam_from_world,
            float(GRID_STRIDE),
            int(radius_cells),
        )

    def match(self, query_CN: torch.Tensor, leaf_N: np.ndarray) -> np.ndarray:
        """(N, 3) world point of the most similar bank cell in each pixel's leaf; NaN where
        the leaf has no cell (see :meth:`best_cells`)."""
        best = self.best_cells(query_CN, leaf_N)
        out = np.full((len(best), 3), np.nan)
        out[best >= 0] = self.points_M3[best[best >= 0]]
        return out
