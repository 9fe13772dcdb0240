"""Epipolar study: do a folder's ground-truth poses agree with its images? (no depth involved)

`ground_truth_study.py` checks the poses against the depth; this checks them against the
colour images alone. Each query frame (the demo's split: every 5th frame maps, the others
query; or with ``--split temporal`` the split of ``srcloc bench temporal``: every 3rd frame
of the first half maps, the second half queries) is matched to its three nearest mapping
frames with ALIKED + LightGlue (the HLoc baseline's matcher). Under the ground-truth
relative pose a correct match lies on its epipolar line, up to the keypoints' own noise; the
Sampson distance measures how far off it is, in pixels, without any depth. The study reports
that distance at the ground-truth poses, then moves the query pose (the mapping frames'
ground-truth poses held fixed) to the pose that minimises it — the pose the images
themselves support — and reports how far that is from the query's ground truth.
`--synthetic` runs the same on a rendered room with exact poses, as the control: there the
distance is the matcher's noise and the move is close to 0.

With ``--model`` (mapped from the same split) and ``--peer`` (the HLoc-style baseline on the
same split), each method's poses are judged against both the ground truth and the
image-consistent pose. That pose uses the mapping frames' poses but not the query's, so it
judges the methods where the queries' ground truth drifts from the map.

    python benches/studies/epipolar_study.py \\
        tests/data/sun3d-office/fragment-1-rgbd-frames [--model scene.srcloc] [--peer]
    python benches/studies/epipolar_study.py FOLDER --split temporal --map --model M --peer
    python benches/studies/epipolar_study.py --synthetic 0
"""

from __future__ import annotations

import argparse
import json

from study_tools import error_summary  # first: it sets OMP_WAIT_POLICY

# isort: split

NEAREST_MAPPING = 3
MAX_KEYPOINTS = 2048
RANSAC_PX = 1.0
# Robust loss scale (px): matches farther than this from their epipolar line count less.
LOSS_SCALE_PX = 0.5
# The image-consistent pose is looked for within this of the ground truth, per axis
# (defaults of --max-move-cm / --max-turn-deg).
MAX_MOVE_CM = 10.0
MAX_TURN_DEG = 2.0
# The synthetic control: 50 views over 8 % of the room's loop, ~1.2 cm apart like SUN3D's.
SYNTHETIC_FRAMES = 50
SYNTHETIC_PHASE_SPAN = 0.08


def skew(t_3):
    import numpy as np

    return np.array([[0, -t_3[2], t_3[1]], [t_3[2], 0, -t_3[0]], [-t_3[1], t_3[0], 0]])


def sampson_px(F_33, x1_N2, x2_N2):
    """Signed Sampson distances (N,) of matches x1 ↔ x2 under x2ᵀ F x1 = 0."""
    import numpy as np

    h1 = np.c_[x1_N2, np.ones(len(x1_N2))]
    h2 = np.c_[x2_N2, np.ones(len(x2_N2))]
    Fx1, Ftx2 = h1 @ F_33.T, h2 @ F_33
    norm = np.sqrt(Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2)
    return np.sum(h2 * Fx1, 1) / norm


def fundamental(K_33, query_from_world, mapping_cam_to_world):
    """F of (mapping pixel → query pixel) for two posed cameras sharing K."""
    import numpy as np

    query_from_mapping = query_from_world @ mapping_cam_to_world
    K_inv = np.linalg.inv(K_33)
    R, t = query_from_mapping[:3, :3], query_from_mapping[:3, 3]
    return K_inv.T @ skew(t) @ R @ K_inv


class Matcher:
    """ALIKED keypoints of every frame, computed once, and LightGlue between any two."""

    def __init__(self, frames) -> None:
        from srcloc import baselines

        self.lightglue = baselines.load_lightglue()
        self.features = [
            baselines.extract_features(f.image, max_keypoints=MAX_KEYPOINTS) for f in frames
        ]

    def __call__(self, a: int, b: int):
        """Matched pixels (S, 2) in frame a and (S, 2) in frame b."""
        import numpy as np

        from srcloc.baselines import match_features

        fa, fb = self.features[a], self.features[b]
        pairs = match_features(self.lightglue, fa, fb)
        return (
            fa.keypoints_N2.numpy()[pairs[:, 0]].astype(np.float64),
            fb.keypoints_N2.numpy()[pairs[:, 1]].astype(np.float64),
        )


def image_consistent_pose(K_33, query_cam_to_world, views, max_move_m, max_turn_rad):
    """The query cam_to_world nearest the given one that minimises the robust Sampson
    distances to ``views`` [(mapping cam_to_world, mapping pixels, query pixels)], searched
    within ``max_move_m`` (m) and ``max_turn_rad`` (rad) of it per axis; the
    distances before and after, whether the search ended at its bounds, and the largest
    standard deviation (m) of its centre."""
    import cv2
    import numpy as np
    from scipy.optimize import least_squares

    rotation0 = query_cam_to_world[:3, :3]
    centre0 = query_cam_to_world[:3, 3]

    def pose(x_6):
        cam_to_world = np.eye(4)
        cam_to_world[:3, :3] = cv2.Rodrigues(x_6[:3].reshape(3, 1))[0] @ rotation0
        cam_to_world[:3, 3] = centre0 + x_6[3:]
        return cam_to_world

    def residuals(x_6):
        query_from_world = np.linalg.inv(pose(x_6))
        return np.concatenate(
            [sampson_px(fundamental(K_33, query_from_world, c2w), xm, xq) for c2w, xm, xq in views]
        )

    # x_scale: a milliradian and a centimetre move the residuals by similar amounts. The
    # bounds keep the search local: epipolar distances alone also shrink for a camera
    # sliding off to infinity, which is no pose of this query.
    bound = np.array([max_turn_rad] * 3 + [max_move_m] * 3)
    sol = least_squares(
        residuals,
        np.zeros(6),
        loss="soft_l1",
        f_scale=LOSS_SCALE_PX,
        x_scale=[1e-3] * 3 + [1e-2] * 3,
        bounds=(-bound, bound),
    )
    at_bound = bool(np.any(np.abs(sol.x) > 0.99 * bound))
    # How well the images pin the centre down: the largest standard deviation of the
    # centre from the Gauss–Newton covariance, with the residuals' robust spread as noise.
    r = residuals(sol.x)
    noise_px = 1.4826 * np.median(np.abs(r - np.median(r)))
    covariance = noise_px**2 * np.linalg.pinv(sol.jac.T @ sol.jac)
    centre_std_m = float(np.sqrt(np.linalg.eigvalsh(covariance[3:, 3:]).max()))
    return pose(sol.x), np.abs(residuals(np.zeros(6))), np.abs(r), at_bound, centre_std_m


def median_or_none(values, digits: int):
    """The median rounded to ``digits``; None when every query ended at the search bounds."""
    import numpy as np

    return round(float(np.median(values)), digits) if len(values) else None


def load_frames(a):
    import numpy as np

    from srcloc.data import read_frames, synthetic

    if a.synthetic is None:
        return [f.loaded() for f in read_frames(a.folder)]
    room = synthetic.scene(a.synthetic)
    phases = np.linspace(0.0, SYNTHETIC_PHASE_SPAN, SYNTHETIC_FRAMES)
    return [
        room.render(room.pose_at(t, a.synthetic), None, (480, 640), name=f"synthetic-{i:02d}")
        for i, t in enumerate(phases)
    ]


def main() -> None:
    import cv2
    import numpy as np

    from srcloc.bench import temporal_split
    from srcloc.demo import REAL_MAPPING_STRIDE
    from srcloc.evaluation import pose_errors_cm_deg

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder", nargs="?", help="a frames folder (SUN3D sample)")
    p.add_argument("--synthetic", type=int, metavar="SEED", help="the rendered control instead")
    p.add_argument(
        "--model",
        help="a model mapped from the same split (the demo split: srcloc demo --data; or --map)",
    )
    p.add_argument(
        "--map",
        action="store_true",
        help="first map the split (MapConfig defaults, 2 threads, as srcloc bench temporal "
        "--threads 2 does) and save that model to --model",
    )
    p.add_argument(
        "--split",
        choices=("demo", "temporal"),
        default="demo",
        help="demo: every 5th frame maps (srcloc demo); temporal: as srcloc bench temporal",
    )
    p.add_argument("--peer", action="store_true", help="also judge the HLoc-style baseline")
    bound = "the image-consistent pose's search bound, per axis"
    p.add_argument("--max-move-cm", type=float, default=MAX_MOVE_CM, help=bound)
    p.add_argument("--max-turn-deg", type=float, default=MAX_TURN_DEG, help=bound)
    a = p.parse_args()
    if (a.folder is None) == (a.synthetic is None):
        p.error("give a folder or --synthetic SEED")
    if a.map and not a.model:
        p.error("--map needs --model PATH to save the model to")

    frames = load_frames(a)
    matcher = Matcher(frames)
    if a.split == "temporal":
        mapping, queries = (list(ix) for ix in temporal_split(range(len(frames))))
    else:
        mapping = list(range(0, len(frames), REAL_MAPPING_STRIDE))
        queries = [i for i in range(len(frames)) if i not in mapping]
    methods = {}
    if a.map:
        from srcloc.mapping import MapConfig, map_scene

        map_scene([frames[m] for m in mapping], MapConfig(num_threads=2)).save(a.model)
    if a.model:
        from srcloc.scene_model import SceneModel

        model = SceneModel.load(a.model)
        methods["model"] = [
            model.localize(frames[q].image, frames[q].K).cam_to_world for q in queries
        ]
    if a.peer:
        from srcloc.baselines import hloc_baseline

        peer = hloc_baseline([frames[m] for m in mapping], [frames[q] for q in queries])
        methods["peer"] = [r.cam_to_world for r in peer]
    vs_truth = {name: [] for name in methods}
    vs_consistent = {name: [] for name in methods}

    at_truth, at_consistent, fitted_E, moves = [], [], [], []
    unbounded, spread_cm = [], []
    for qi, q in enumerate(queries):
        truth = frames[q].cam_to_world
        K = frames[q].K
        K_inv = np.linalg.inv(K)
        by_distance = sorted(
            mapping, key=lambda m: np.linalg.norm(frames[m].cam_to_world[:3, 3] - truth[:3, 3])
        )
        views = []
        for m in by_distance[:NEAREST_MAPPING]:
            xm, xq = matcher(m, q)
            # The pair's own essential matrix decides which matches are correct, so the
            # ground truth is not used to choose the matches it is judged on.
            E, mask = cv2.findEssentialMat(xm, xq, K, cv2.RANSAC, 0.999, RANSAC_PX)
            keep = mask.ravel() > 0
            fitted_E.append(np.median(np.abs(sampson_px(K_inv.T @ E @ K_inv, xm[keep], xq[keep]))))
            views.append((frames[m].cam_to_world, xm[keep], xq[keep]))
        consistent, r_truth, r_consistent, at_bound, std_m = image_consistent_pose(
            K, truth, views, a.max_move_cm / 100, np.radians(a.max_turn_deg)
        )
        # The distances at the ground truth need no search: every query counts.
        at_truth.append(np.median(r_truth))
        found = {name: poses[qi] for name, poses in methods.items() if poses[qi] is not None}
        for name, pose in found.items():
            vs_truth[name].append(pose_errors_cm_deg(pose, truth))
        if at_bound:
            # No minimum near the ground truth: named, not averaged in.
            unbounded.append(frames[q].name)
            continue
        spread_cm.append(100 * std_m)
        at_consistent.append(np.median(r_consistent))
        moves.append(pose_errors_cm_deg(consistent, truth))
        for name, pose in found.items():
            vs_consistent[name].append(pose_errors_cm_deg(pose, consistent))

    out = {
        "data": a.folder or f"synthetic room {a.synthetic}",
        "split": a.split,
        "search_bounds": f"{a.max_move_cm:g} cm, {a.max_turn_deg:g} deg per axis",
        "queries": len(queries),
        "queries_without_a_minimum_within_bounds": unbounded,
        "sampson_px_median": {
            "at_ground_truth": round(float(np.median(at_truth)), 3),
            "pair_own_essential_matrix": round(float(np.median(fitted_E)), 3),
            "at_image_consistent_pose": median_or_none(at_consistent, 3),
        },
        "image_consistent_pose_vs_ground_truth": error_summary(moves),
        "image_consistent_centre_std_cm_median": median_or_none(spread_cm, 2),
    }
    for name in methods:
        out[f"{name}_vs_ground_truth"] = error_summary(vs_truth[name])
        out[f"{name}_vs_image_consistent_pose"] = error_summary(vs_consistent[name])
        out[f"{name}_found"] = f"{len(vs_truth[name])}/{len(queries)}"
        out[f"{name}_vs_image_consistent_pose_over"] = len(vs_consistent[name])
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
