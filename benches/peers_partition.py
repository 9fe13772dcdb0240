"""The scene partition (64×64 tree + q=10 candidates per leaf) of a real fused cloud: srcloc
vs scikit-learn ``KMeans`` per node vs ``MiniBatchKMeans`` per node, at 1 and 2 threads.

    python benches/peers_partition.py [--points 300000] [--quick]

Prints one table: build wall time, CPU time of all threads (the host is shared: wall time
includes waiting for a core), and the inertia of every level (sum of squared distances of
the points to their node centre; for "leaf q" to the nearest candidate of their leaf), with
the ratio to scikit-learn's ``KMeans`` at the same thread count.
"""

from __future__ import annotations

from common import (
    SUN3D,
    fused_sun3d,
)  # first: it sets OMP_WAIT_POLICY before an OpenMP runtime loads

# isort: split
import argparse
import time

import numpy as np
from sklearn.cluster import KMeans, MiniBatchKMeans
from threadpoolctl import threadpool_limits

from srcloc.partition import PartitionTree


def tree_inertia(
    points: np.ndarray, labels: list[np.ndarray], centres: list[np.ndarray]
) -> list[float]:
    """Per level the inertia of points labelled with a flat node id per level."""
    return [float(((points - c[lab]) ** 2).sum()) for lab, c in zip(labels, centres, strict=True)]


def candidate_inertia(points: np.ndarray, leaf: np.ndarray, cand_LQ3: np.ndarray) -> float:
    total = 0.0
    order = np.argsort(leaf, kind="stable")
    bounds = np.searchsorted(leaf[order], np.arange(len(cand_LQ3) + 1))
    for lf in range(len(cand_LQ3)):
        sub = points[order[bounds[lf] : bounds[lf + 1]]]
        c = cand_LQ3[lf][~np.isnan(cand_LQ3[lf, :, 0])]
        total += ((sub[:, None, :] - c[None]) ** 2).sum(-1).min(1).sum()
    return total


def srcloc_tree(points, branching, q, threads):
    t0, c0 = time.perf_counter(), time.process_time()
    tree = PartitionTree.build(points, branching, q, seed=0, num_threads=threads)
    seconds = (time.perf_counter() - t0, time.process_time() - c0)
    path = tree.path_of(points)
    labels, centres, flat = [], [], np.zeros(len(points), np.int64)
    for level, m in enumerate(branching):
        flat = flat * m + path[:, level]
        labels.append(flat.copy())
        centres.append(tree.level_centers(level).reshape(-1, 3))
    inertia = tree_inertia(points, labels, centres)
    inertia.append(candidate_inertia(points, tree.leaf_of(points), tree.leaf_candidates))
    return seconds, inertia


def sklearn_tree(points, branching, q, make):
    """The per-node recursion with a scikit-learn estimator ``make(k, seed)``."""
    t0, c0 = time.perf_counter(), time.process_time()
    nodes = [np.arange(len(points))]
    labels, centres = [], []
    for m in branching:
        level_label = np.zeros(len(points), np.int64)
        level_centres, children = [], []
        for members in nodes:
            sub = points[members]
            k = min(m, len(sub))
            est = make(k, len(level_centres)).fit(sub)
            lab = est.predict(sub)
            for c in range(k):
                if (lab == c).any():
                    level_label[members[lab == c]] = len(level_centres)
                    level_centres.append(est.cluster_centers_[c])
                    children.append(members[lab == c])
        labels.append(level_label)
        centres.append(np.array(level_centres))
        nodes = children
    cand = np.full((len(nodes), q, 3), np.nan)
    for lf, members in enumerate(nodes):
        sub = points[members]
        k = min(q, len(np.unique(sub, axis=0)))
        cand[lf, :k] = make(k, lf).fit(sub).cluster_centers_
    seconds = (time.perf_counter() - t0, time.process_time() - c0)
    inertia = tree_inertia(points, labels, centres)
    inertia.append(candidate_inertia(points, labels[-1], cand))
    return seconds, inertia


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=300_000)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--branching", type=int, nargs="+", default=[64, 64])
    ap.add_argument("--q", type=int, default=10)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--quick", action="store_true", help="skip MiniBatchKMeans")
    args = ap.parse_args()

    cloud = fused_sun3d(
        SUN3D / "fragment-1-rgbd-frames", n_frames=args.frames, voxel_m=0.01, stride_px=2
    )
    rng = np.random.default_rng(0)
    points = cloud[np.sort(rng.choice(len(cloud), min(args.points, len(cloud)), replace=False))]
    branching = tuple(args.branching)
    peers = {
        "sklearn KMeans/node": lambda k, s: KMeans(k, n_init=1, random_state=s),
        "sklearn MiniBatchKMeans/node": lambda k, s: MiniBatchKMeans(
            k, n_init=1, random_state=s, batch_size=1024
        ),
    }
    if args.quick:
        del peers["sklearn MiniBatchKMeans/node"]
    PartitionTree.build(points[:20_000], branching, args.q)  # warm the pool and caches

    rows = []
    for threads in args.threads:
        with threadpool_limits(threads):
            ref = None
            for name, make in peers.items():
                secs, inertia = sklearn_tree(points, branching, args.q, make)
                ref = ref or (secs, inertia)
                rows.append((name, threads, secs, inertia, ref))
            secs, inertia = srcloc_tree(points, branching, args.q, threads)
            rows.append(("srcloc (Rust)", threads, secs, inertia, ref))

    levels = [f"L{i + 1}" for i in range(len(branching))] + ["leaf q"]
    print(
        f"\n{len(points)} points (SUN3D office, {args.frames} frames fused at 1 cm), "
        f"tree {'x'.join(map(str, branching))} + q={args.q}\n"
    )
    head = "| method | threads | wall s | CPU s | speed-up (wall) | " + " | ".join(
        f"inertia {lv} (ratio)" for lv in levels
    )
    print(head + " |")
    print("|" + "---|" * (5 + len(levels)))
    for name, threads, (wall, cpu), inertia, ((ref_wall, _), ref_in) in rows:
        cells = " | ".join(f"{v:.1f} ({v / r:.3f})" for v, r in zip(inertia, ref_in, strict=True))
        print(f"| {name} | {threads} | {wall:.2f} | {cpu:.2f} | {ref_wall / wall:.1f}x | {cells} |")


if __name__ == "__main__":
    main()
