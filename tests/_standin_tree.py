"""A scikit-learn stand-in for `srcloc.partition.PartitionTree`, for tests only.

Same interface as the Rust tree (branching, n_levels, n_leaves, path_of, leaf_of,
leaf_id_table, leaf_centers): level 1 is a K-Means of all points, level 2 a K-Means of each
level-1 cluster; a point's path is its nearest centre at every level (greedy descent).
"""

from __future__ import annotations

import numpy as np
from sklearn.cluster import KMeans


class StandinTree:
    def __init__(self, centers_1: np.ndarray, centers_2: list[np.ndarray], branching):
        self.branching = tuple(branching)
        self.n_levels = 2
        self.centers_1 = centers_1
        self.centers_2 = centers_2
        table = np.full(self.branching, -1, dtype=np.int64)
        leaf = 0
        for i, c2 in enumerate(centers_2):
            for j in range(len(c2)):
                table[i, j] = leaf
                leaf += 1
        self.leaf_id_table = table
        self.n_leaves = leaf
        self.leaf_centers = np.concatenate(centers_2)

    @classmethod
    def build(cls, points_P3, branching=(8, 8), seed=0):
        pts = np.asarray(points_P3, dtype=np.float64)
        km1 = KMeans(branching[0], n_init=1, random_state=seed).fit(pts)
        centers_2 = []
        for i in range(branching[0]):
            sub = pts[km1.labels_ == i]
            k = min(branching[1], len(sub))
            centers_2.append(KMeans(k, n_init=1, random_state=seed).fit(sub).cluster_centers_)
        return cls(km1.cluster_centers_, centers_2, branching)

    def path_of(self, points_P3):
        pts = np.asarray(points_P3, dtype=np.float64)
        l1 = np.argmin(((pts[:, None] - self.centers_1[None]) ** 2).sum(-1), axis=1)
        l2 = np.empty(len(pts), dtype=np.int64)
        for i in np.unique(l1):
            sel = l1 == i
            c2 = self.centers_2[i]
            l2[sel] = np.argmin(((pts[sel][:, None] - c2[None]) ** 2).sum(-1), axis=1)
        return np.stack([l1, l2], axis=1).astype(np.int64)

    def leaf_of(self, points_P3, exact=False):
        return self.leaf_id_table[tuple(self.path_of(points_P3).T)]
