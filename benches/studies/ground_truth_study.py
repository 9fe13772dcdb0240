"""Ground-truth study: how well do a real folder's poses and depth agree with each other?

A localization error is measured against the folder's ground-truth poses, so errors below
the poses' own inconsistency cannot be told apart. This aligns each query frame's depth
(lifted with its ground-truth pose) to the cloud of the mapping frames (the demo's split,
every 5th frame) by point-to-plane ICP, and reports the correction ICP applies to the
ground-truth camera centre and rotation. The same is done for each mapping frame against
the other mapping frames. With ``--model`` (a model mapped on the same split), the model's
estimates are also compared with both the ground truth and the ICP-corrected poses: when
two independent estimates, one from colour and one from depth, agree with each other more
than either agrees with the ground truth, the ground truth is the noisier party.

    python benches/studies/ground_truth_study.py \\
        tests/data/sun3d-office/fragment-1-rgbd-frames [--model scene.srcloc]
"""

from __future__ import annotations

import argparse
import json

from study_tools import demo_split, error_summary  # first: it sets OMP_WAIT_POLICY

ICP_ITERATIONS = 30
# Pairs farther apart than this at the ground-truth pose are not the same surface.
ICP_MAX_DISTANCE_M = 0.05
NORMAL_NEIGHBOURS = 16
SUBSAMPLE = 4  # every 4th depth pixel in each direction: ~19k points per 480×640 frame


def lifted_points(frame, stride: int):
    """World points (P, 3) of a frame's valid depth pixels at its ground-truth pose."""
    import numpy as np

    from srcloc.data.registration import lift, transform

    depth = frame.depth
    rows, cols = np.nonzero(depth[::stride, ::stride] > 0.1)
    pixels = np.stack([cols * stride, rows * stride], 1)
    return transform(frame.cam_to_world, lift(depth, frame.K, pixels))


def cloud_with_normals(frames, stride: int):
    """Points (P, 3), unit normals (P, 3) and a KD-tree of the frames' lifted depth."""
    import numpy as np
    from scipy.spatial import cKDTree

    points = np.concatenate([lifted_points(f, stride) for f in frames])
    tree = cKDTree(points)
    _, nn = tree.query(points, NORMAL_NEIGHBOURS)
    nbrs = points[nn] - points[nn].mean(1, keepdims=True)
    # The normal is the direction of least spread of each point's neighbourhood.
    _, vecs = np.linalg.eigh(np.einsum("pki,pkj->pij", nbrs, nbrs))
    return points, vecs[:, :, 0], tree


def icp_correction(source_P3, points, normals, tree, start=None):
    """world←world rigid 4×4 that point-to-plane ICP moves ``source_P3`` by (from
    ``start``, identity by default), and the number of pairs used in its last iteration."""
    import numpy as np

    from srcloc.data.registration import transform

    T = np.eye(4) if start is None else start.copy()
    used = 0
    for _ in range(ICP_ITERATIONS):
        moved = transform(T, source_P3)
        dist, idx = tree.query(moved, distance_upper_bound=ICP_MAX_DISTANCE_M)
        ok = np.isfinite(dist)
        used = int(ok.sum())
        if used < 100:
            break
        p, q, n = moved[ok], points[idx[ok]], normals[idx[ok]]
        # Linearised: minimise Σ ((R p + t − q)·n)², R ≈ I + [ω]×.
        A = np.concatenate([np.cross(p, n), n], 1)
        b = np.einsum("ij,ij->i", q - p, n)
        x = np.linalg.lstsq(A, b, rcond=None)[0]
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = _rodrigues(x[:3]), x[3:]
        T = step @ T
        if np.linalg.norm(x) < 1e-7:
            break
    return T, used


def _rodrigues(w):
    import cv2
    import numpy as np

    return cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))[0]


def main() -> None:
    import numpy as np

    from srcloc.evaluation import pose_errors_cm_deg

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder")
    p.add_argument("--model", help="a model mapped from the same split (srcloc demo --data)")
    p.add_argument("--stride", type=int, default=SUBSAMPLE)
    a = p.parse_args()

    mapping, queries = demo_split(a.folder)
    cloud = cloud_with_normals(mapping, a.stride)

    def corrected(frame, target, start=None):
        T, _ = icp_correction(lifted_points(frame, a.stride), *target, start=start)
        return T @ frame.cam_to_world

    rng = np.random.default_rng(0)
    rows = {"query": [], "mapping": []}
    repeat = []
    icp_poses = {}
    for f in queries:
        icp_poses[f.name] = corrected(f, cloud)
        rows["query"].append(pose_errors_cm_deg(icp_poses[f.name], f.cam_to_world))
        # ICP's own repeatability: from the ground truth moved by 2 cm and 0.5° about the
        # camera, it should land where it landed from the ground truth.
        shift = np.eye(4)
        axis = rng.normal(size=3)
        shift[:3, :3] = _rodrigues(np.radians(0.5) * axis / np.linalg.norm(axis))
        direction = rng.normal(size=3)
        shift[:3, 3] = 0.02 * direction / np.linalg.norm(direction)
        start = f.cam_to_world @ shift @ np.linalg.inv(f.cam_to_world)
        repeat.append(pose_errors_cm_deg(corrected(f, cloud, start), icp_poses[f.name]))
    for i, f in enumerate(mapping):
        others = cloud_with_normals(mapping[:i] + mapping[i + 1 :], a.stride)
        rows["mapping"].append(pose_errors_cm_deg(corrected(f, others), f.cam_to_world))

    out = {
        "folder": a.folder,
        "icp_correction_of_ground_truth": {k: error_summary(v) for k, v in rows.items()},
        "icp_repeatability_from_2cm_05deg_off": error_summary(repeat),
    }
    if a.model:
        from srcloc.scene_model import SceneModel

        model = SceneModel.load(a.model)
        vs_truth, vs_icp = [], []
        for f in queries:
            loc = model.localize(f.image, f.K)
            if loc.cam_to_world is None:
                continue
            vs_truth.append(pose_errors_cm_deg(loc.cam_to_world, f.cam_to_world))
            vs_icp.append(pose_errors_cm_deg(loc.cam_to_world, icp_poses[f.name]))
        out["model_vs_ground_truth"] = error_summary(vs_truth)
        out["model_vs_icp"] = error_summary(vs_icp)
        out["model_found"] = f"{len(vs_truth)}/{len(queries)}"
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
