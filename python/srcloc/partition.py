"""The scene partition tree (SRC §3.2–3.3): hierarchical K-Means over the scene's points.

``PartitionTree.build(points_P3, branching=(64, 64), leaf_centers=10, seed=0)`` clusters the
world points into ``branching[0]`` nodes, each node's points again into ``branching[1]``
nodes, and so on; each leaf's points are then clustered into at most ``leaf_centers`` (``q``)
centres: the leaf's candidate 3D points for one-to-many PnP.

Identifiers, for a point ``p``:

- ``path_of(p)[:, l]`` is the *child index* chosen at level ``l`` (``0 <= c < branching[l]``):
  the classifier's label at that level.
- ``leaf_of(p)`` is the dense leaf id ``0 <= id < n_leaves``, and
  ``leaf_of(p) == leaf_id_table[tuple(path_of(p).T)]``.

A node with fewer (distinct) points than ``branching[l]`` gets fewer children; they are
always the child indices ``0..count`` and ``leaf_id_table`` holds -1 for the missing ones.
A leaf with fewer than ``q`` distinct points has fewer candidates: the rest of its row in
``leaf_candidates`` is NaN (never a fake point). The build is deterministic for a seed,
whatever the thread count. The Rust core is ``crates/kmeans_tree``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from srcloc import _core
from srcloc.errors import InputError

__all__ = ["PartitionTree"]


class PartitionTree:
    """A built (or loaded) partition tree; construct with :meth:`build` or :meth:`load`."""

    def __init__(self, core: _core.PartitionTree) -> None:
        self._core = core

    @classmethod
    def build(
        cls,
        points_P3: npt.ArrayLike,
        branching: Sequence[int] = (64, 64),
        leaf_centers: int = 10,
        seed: int = 0,
        weights: npt.ArrayLike | None = None,
        voxel_m: float | None = None,
        num_threads: int | None = None,
    ) -> PartitionTree:
        """Clusters world points (metres) into the tree.

        ``weights`` (P,) are positive per-point weights. ``voxel_m`` first replaces the points
        of each voxel by their (weighted) mean; without weights every voxel then counts once.
        K-Means: greedy k-means++ seeding, Lloyd iterations until the inertia changes by less
        than 1e-4 (relative) or 100 iterations. ``num_threads`` (default: all cores) does not
        change the result.
        """
        branching = tuple(int(m) for m in np.atleast_1d(np.asarray(branching)))
        for name, value in (("leaf_centers", leaf_centers), ("seed", seed)):
            if int(value) < 0:
                raise InputError(f"{name}: must be >= 0, got {value}")
        if any(m < 0 for m in branching):
            raise InputError(f"branching: must be positive, got {branching}")
        if num_threads is not None and int(num_threads) < 1:
            raise InputError(f"num_threads: must be >= 1, got {num_threads}")
        core = _core.PartitionTree.build(
            points_P3,
            list(branching),
            int(leaf_centers),
            int(seed),
            weights=weights,
            voxel_m=None if voxel_m is None else float(voxel_m),
            num_threads=None if num_threads is None else int(num_threads),
        )
        return cls(core)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PartitionTree:
        """Reads a file written by :meth:`save`; a corrupt, truncated, foreign or newer file
        raises :class:`srcloc.ModelFileError` saying why."""
        return cls(_core.PartitionTree.load(os.fspath(path)))

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes the tree (versioned little-endian binary with a checksum) atomically."""
        self._core.save(os.fspath(path))

    def to_bytes(self) -> bytes:
        """The bytes :meth:`save` writes, for containers that embed the tree (a model file)."""
        return self._core.to_bytes()

    @classmethod
    def from_bytes(cls, data: bytes) -> PartitionTree:
        """Parses :meth:`to_bytes` output or a tree file's contents; bad bytes raise
        :class:`srcloc.ModelFileError` saying why."""
        return cls(_core.PartitionTree.from_bytes(bytes(data)))

    @property
    def branching(self) -> tuple[int, ...]:
        return tuple(self._core.branching)

    @property
    def n_levels(self) -> int:
        return len(self._core.branching)

    @property
    def n_leaves(self) -> int:
        return self._core.n_leaves

    @property
    def q(self) -> int:
        """Candidate slots per leaf (the ``leaf_centers`` it was built with)."""
        return self._core.q

    @property
    def seed(self) -> int:
        return self._core.seed

    def leaf_of(self, points_P3: npt.ArrayLike, exact: bool = False) -> npt.NDArray[np.int64]:
        """(P,) dense leaf ids: by descending the tree (nearest child at each level), or with
        ``exact=True`` the leaf with the nearest centre over all leaves (a k-d tree query)."""
        return self._core.leaf_of(points_P3, exact=bool(exact))

    def path_of(self, points_P3: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """(P, n_levels) child index chosen at every level while descending."""
        return self._core.path_of(points_P3)

    @property
    def leaf_id_table(self) -> npt.NDArray[np.int64]:
        """Dense leaf id for every child path, shape ``branching``; -1 for absent children."""
        return self._core.leaf_id_table

    @property
    def leaf_candidates(self) -> npt.NDArray[np.float64]:
        """(n_leaves, q, 3) candidate points of every leaf, NaN rows after the real ones."""
        return self._core.leaf_candidates

    @property
    def candidate_counts(self) -> npt.NDArray[np.int64]:
        """(n_leaves,) number of real (non-NaN) candidates per leaf."""
        return self._core.candidate_counts

    @property
    def leaf_centers(self) -> npt.NDArray[np.float64]:
        """(n_leaves, 3) the last-level K-Means centre of every leaf."""
        return self._core.leaf_centers

    @property
    def leaf_point_counts(self) -> npt.NDArray[np.int64]:
        """(n_leaves,) build points (after voxel down-sampling) that fell in each leaf."""
        return self._core.leaf_point_counts

    @property
    def level_inertia(self) -> tuple[float, ...]:
        """Per level, the (weighted) sum of squared distances of the build points to the
        centre of their node at that level."""
        return tuple(self._core.level_inertia)

    def level_centers(self, level: int) -> npt.NDArray[np.float64]:
        """Centres of the nodes of ``level``, shape ``branching[:level + 1] + (3,)``, NaN
        for absent children."""
        if not 0 <= int(level) < self.n_levels:
            raise InputError(f"level: must be in [0, {self.n_levels}), got {level}")
        flat = self._core.level_centers(int(level))
        return flat.reshape(self.branching[: int(level) + 1] + (3,))

    def __repr__(self) -> str:
        return f"PartitionTree(branching={self.branching}, n_leaves={self.n_leaves}, q={self.q})"
