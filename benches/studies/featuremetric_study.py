"""Would a feature-metric refinement after srcloc's pose close the precision gap to feature
matching (issue #32)? A prototype, in numpy, of the PixLoc-style last stage:

    python benches/studies/featuremetric_study.py MODEL [--seed 0] [--queries 20]
        [--shift 0.5] [--yaw 30] [--scales 4 2]

MODEL: a model of synthetic room ``--seed`` mapped from its demo's 20 views (degraded with
``--degrade both``). For each of
``--queries`` views off the walk (``synthetic.off_path_frames``) srcloc localizes; then the
pose is refined so that the query's fine ALIKED feature maps (the extractor's own levels 1
and 2, at 1/2 and 1/4 of the image, before they are pooled onto the 1/8 grid), sampled
bilinearly where each mapping grid point projects, agree with that point's fine descriptor
in its own mapping frame: Levenberg–Marquardt over the pose on a Cauchy loss, coarse to fine
(``--scales``). Points are kept where the pose projects them inside the image and the
query's 1/8-grid descriptor there agrees with the point's (cosine ≥ ``--min-cosine``): the
projected match's visibility test, no query depth. Prints srcloc's and the refined errors
against the exact poses.
"""

from __future__ import annotations

import argparse
import math

import study_tools  # noqa: F401  (first: it sets OMP_WAIT_POLICY)


def fine_maps(extractor, image):
    """{stride: (C, H/stride, W/stride) float32 L2-normalised} of ALIKED's levels 1 and 2
    (strides 2 and 4 in image pixels), and the (C, H/8, W/8) grid map, for one image."""
    import numpy as np
    import torch
    import torch.nn.functional as F

    net = extractor.net
    x = torch.from_numpy(image[None]).permute(0, 3, 1, 2).float().div(255.0)
    with torch.inference_mode():
        half = F.interpolate(x, scale_factor=0.5, mode="bilinear", antialias=True)
        x1 = net.block1(half)
        x2 = net.block2(net.pool2(x1))
        f1 = F.normalize(net.gate(net.conv1(x1)), dim=1)[0].numpy()
        f2 = F.normalize(net.gate(net.conv2(x2)), dim=1)[0].numpy()
        grid = extractor.extract(image).numpy()
    return {2: np.ascontiguousarray(f1), 4: np.ascontiguousarray(f2)}, grid


def sample(fmap, u, v, stride):
    """Bilinear samples (N, C) of ``fmap`` (C, h, w) at full-resolution pixel centres
    ``(u, v)`` and their derivatives d/du, d/dv (N, C); pixel k of a map of ``stride``
    covers image pixels [k·stride, (k+1)·stride): its centre is image pixel
    stride·(k + 0.5) − 0.5."""
    import numpy as np

    c, h, w = fmap.shape
    x = (u + 0.5) / stride - 0.5
    y = (v + 0.5) / stride - 0.5
    x0 = np.clip(np.floor(x).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, h - 2)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    f = fmap.transpose(1, 2, 0)
    f00, f01 = f[y0, x0], f[y0, x0 + 1]
    f10, f11 = f[y0 + 1, x0], f[y0 + 1, x0 + 1]
    val = (1 - ay) * ((1 - ax) * f00 + ax * f01) + ay * ((1 - ax) * f10 + ax * f11)
    du = ((1 - ay) * (f01 - f00) + ay * (f11 - f10)) / stride
    dv = ((1 - ax) * (f10 - f00) + ax * (f11 - f01)) / stride
    return val, du, dv


def project(K, cam_from_world, X):

    p = X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = p[:, 2]
    u = K[0, 0] * p[:, 0] / z + K[0, 2]
    v = K[1, 1] * p[:, 1] / z + K[1, 2]
    return u, v, p


def refine(K, cam_from_world, X, desc_by_stride, maps, scales, cauchy, iterations=15):
    """LM over the left perturbation of ``cam_from_world`` on Σ ρ(|F(π(T X)) − d|²)."""
    import cv2
    import numpy as np

    T = cam_from_world.copy()
    h, w = maps[2].shape[1] * 2, maps[2].shape[2] * 2

    def cost_and_terms(T, stride, want_jacobian):
        u, v, p = project(K, T, X)
        ok = (p[:, 2] > 0.1) & (u > 2) & (u < w - 3) & (v > 2) & (v < h - 3)
        val, du, dv = sample(maps[stride], u[ok], v[ok], stride)
        r = val - desc_by_stride[stride][ok]
        e2 = np.einsum("nc,nc->n", r, r)
        c2 = cauchy * cauchy
        cost = float(np.sum(c2 * np.log1p(e2 / c2))) / max(1, ok.sum())
        if not want_jacobian:
            return cost, None
        weight = 1.0 / (1.0 + e2 / c2)
        q = p[ok]
        iz = 1.0 / q[:, 2]
        fx, fy = K[0, 0], K[1, 1]
        # d(u, v)/d(delta) with delta = (omega, v): p -> R(omega) p + v.
        J_uv = np.zeros((len(q), 2, 6))
        du_dp = np.stack([fx * iz, np.zeros_like(iz), -fx * q[:, 0] * iz * iz], 1)
        dv_dp = np.stack([np.zeros_like(iz), fy * iz, -fy * q[:, 1] * iz * iz], 1)
        for row, d in ((0, du_dp), (1, dv_dp)):
            J_uv[:, row, :3] = np.cross(q, d)  # d · (−[p]× ω) = (p × d) · ω
            J_uv[:, row, 3:] = d
        J = du[:, :, None] * J_uv[:, None, 0, :] + dv[:, :, None] * J_uv[:, None, 1, :]
        H = np.einsum("n,nci,ncj->ij", weight, J, J)
        g = np.einsum("n,nci,nc->i", weight, J, r)
        return cost, (H, g)

    for stride in scales:
        lam = 1e-3
        cost, (H, g) = cost_and_terms(T, stride, True)
        for _ in range(iterations):
            delta = -np.linalg.solve(H + lam * np.diag(np.diag(H)) + 1e-9 * np.eye(6), g)
            R, _ = cv2.Rodrigues(delta[:3])
            step = np.eye(4)
            step[:3, :3] = R
            step[:3, 3] = delta[3:]
            T_new = step @ T
            new_cost, _ = cost_and_terms(T_new, stride, False)
            if new_cost < cost:
                T, lam = T_new, lam / 10
                cost, (H, g) = cost_and_terms(T, stride, True)
                if np.abs(delta).max() < 1e-7:
                    break
            else:
                lam *= 10
                if lam > 1e6:
                    break
    return T


def main() -> None:
    import numpy as np

    from srcloc import SceneModel
    from srcloc.bench.tables import median_residual_cm
    from srcloc.data import synthetic
    from srcloc.data.degrade import degrade_frames
    from srcloc.data.labels import grid_world_points
    from srcloc.demo import demo_frames
    from srcloc.evaluation import MapCloud, pose_errors_cm_deg

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--shift", type=float, default=0.5)
    parser.add_argument("--yaw", type=float, default=30.0)
    parser.add_argument("--scales", type=int, nargs="+", default=[4, 2])
    parser.add_argument("--min-cosine", type=float, default=0.8)
    parser.add_argument("--cauchy", type=float, default=0.5)
    parser.add_argument(
        "--degrade",
        choices=["none", "queries", "both"],
        default="none",
        help="queries or both (then MODEL must be mapped from the degraded mapping frames) "
        "degraded by srcloc.data.degrade, as `srcloc bench viewpoints --degrade`",
    )
    parser.add_argument(
        "--on-walk", action="store_true", help="the demo's queries between the mapping views"
    )
    parser.add_argument(
        "--data",
        help="a real frames folder instead (MODEL mapped by `srcloc demo --data`): its demo "
        "split, judged also by the depth residual (srcloc bench temporal's)",
    )
    args = parser.parse_args()

    model = SceneModel.load(args.model)
    extractor = model.localizer().extractor
    if args.data:
        mapping, on_walk = study_tools.demo_split(args.data)
        on_walk = on_walk[:: max(1, len(on_walk) // args.queries)][: args.queries]
    else:
        mapping, on_walk = demo_frames(None, args.seed)
    if args.degrade == "both":
        mapping = degrade_frames(mapping, seed=args.seed)
    points, fine, coarse = [], {2: [], 4: []}, []
    for f in mapping:
        maps, grid = fine_maps(extractor, f.image)
        X = grid_world_points(f)  # (H8, W8, 3), NaN without depth
        ok = np.isfinite(X[..., 0])
        i, j = np.nonzero(ok)
        u, v = 4.0 + 8 * j, 4.0 + 8 * i
        points.append(X[ok])
        coarse.append(grid[:, i, j].T)
        for stride in (2, 4):
            fine[stride].append(sample(maps[stride], u, v, stride)[0])
    X_all = np.concatenate(points)
    coarse_all = np.concatenate(coarse)
    fine_all = {s: np.concatenate(v) for s, v in fine.items()}
    print(f"{len(X_all)} mapping grid points")

    if args.on_walk or args.data:
        frames = on_walk[: args.queries]
    else:
        frames = synthetic.off_path_frames(
            args.queries, args.seed, shift_m=args.shift, yaw_deg=args.yaw
        )
    if args.degrade != "none":
        frames = degrade_frames(frames, seed=1000 + args.seed)
    names = []
    before, after, poses = [], [], {"srcloc": [], "refined": []}
    for f in frames:
        loc = model.localize(f.image, f.K)
        est = loc.estimated_cam_to_world
        if est is None:
            continue
        names.append(f.name)
        cam_from_world = np.linalg.inv(est)
        maps, grid = fine_maps(extractor, f.image)
        u, v, p = project(f.K, cam_from_world, X_all)
        h, w = f.size
        inside = (p[:, 2] > 0.1) & (u > 4) & (u < w - 5) & (v > 4) & (v < h - 5)
        idx = np.flatnonzero(inside)
        q = sample(grid, u[idx], v[idx], 8)[0]
        cos = np.einsum("nc,nc->n", q, coarse_all[idx]) / np.maximum(
            np.linalg.norm(q, axis=1), 1e-9
        )
        keep = idx[cos >= args.min_cosine]
        T = refine(
            f.K,
            cam_from_world,
            X_all[keep],
            {s: d[keep] for s, d in fine_all.items()},
            maps,
            args.scales,
            args.cauchy,
        )
        e0 = pose_errors_cm_deg(est, f.cam_to_world)
        e1 = pose_errors_cm_deg(np.linalg.inv(T), f.cam_to_world)
        before.append(e0)
        after.append(e1)
        poses["srcloc"].append(est)
        poses["refined"].append(np.linalg.inv(T))
        print(
            f"{f.name}: {len(keep)} points, srcloc {e0[0]:.3f} cm / {e0[1]:.3f} deg -> "
            f"refined {e1[0]:.3f} cm / {e1[1]:.3f} deg"
        )
    cloud = MapCloud(mapping) if args.data else None
    judged = [f for f in frames if f.name in set(names)]
    for label, errs in (("srcloc", before), ("refined", after)):
        if cloud is not None:
            residual = median_residual_cm(cloud, judged, poses[label])
            print(f"{label}: median depth residual {residual:.3f} cm")
        cm = np.array([e[0] for e in errs])
        print(
            f"{label}: median {np.median(cm):.3f} cm, mean {np.mean(cm):.3f}, "
            f"p90 {np.quantile(cm, 0.9):.3f}, median deg "
            f"{np.median([e[1] for e in errs]):.3f}; {math.fsum(cm < 5) / len(cm):.2f} within 5 cm"
        )


if __name__ == "__main__":
    main()
