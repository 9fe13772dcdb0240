"""Accuracy and speed of the two baselines on the SUN3D sample, and the choices behind them.

    python benches/studies/baselines_study.py [--threads 1 2] [--study]

Split (issue 7): per fragment, every 5th frame maps (10 frames), the other 40 are queries.
Errors: distance between camera centres (cm) and the angle of R_est^T R_gt (degrees).
``--study`` also compares global-descriptor poolings (retrieval) and HLoc keypoint budgets.
"""

from __future__ import annotations

from study_tools import demo_split  # first: it sets OMP_WAIT_POLICY

# isort: split
import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from srcloc import baselines
from srcloc.evaluation import pose_errors_cm_deg

DATA = Path(__file__).resolve().parents[2] / "tests" / "data" / "sun3d-office"
FRAGMENTS = ("fragment-1-rgbd-frames", "fragment-2-rgbd-frames")


def summarise(results, queries) -> dict:
    errs = [
        pose_errors_cm_deg(r.cam_to_world, q.cam_to_world)
        for r, q in zip(results, queries, strict=True)
    ]
    t, r = np.array(errs).T
    ms = {
        k: float(np.median([res.timings_ms[k] for res in results])) for k in results[0].timings_ms
    }
    return {
        "median_cm": float(np.median(t)),
        "median_deg": float(np.median(r)),
        "recall_5cm5deg": float(np.mean((t <= 5) & (r <= 5))),
        "failures": int(np.sum(~np.isfinite(t))),
        "ms": ms,
    }


def oracle_nearest(mapping, queries) -> dict:
    """The best any retrieval could do: the mapping camera nearest to the query's."""
    t = [
        min(pose_errors_cm_deg(m.cam_to_world, q.cam_to_world)[0] for m in mapping) for q in queries
    ]
    return {"median_cm": float(np.median(t))}


def pooling_study(mapping, queries, image_scale: float) -> dict:
    """Nearest-frame error per pooling, from one ALIKED pass per frame at ``image_scale``."""
    out = {}
    with torch.inference_mode():
        net = baselines.load_aliked(1024)

        def fmap(img):
            x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255
            if image_scale != 1.0:
                x = F.interpolate(x, scale_factor=image_scale, mode="bilinear", antialias=True)
            return net.extract_dense_map(x, channels_last=True)[0][0]

        # Pool at once: a full-resolution map is 157 MB.
        pooled_m = [
            {p: baselines.pool_global(m, p) for p in baselines.GLOBAL_POOLINGS}
            for m in map(fmap, (f.image for f in mapping))
        ]
        pooled_q = [
            {p: baselines.pool_global(m, p) for p in baselines.GLOBAL_POOLINGS}
            for m in map(fmap, (f.image for f in queries))
        ]
        for pooling in baselines.GLOBAL_POOLINGS:
            gm = np.stack([d[pooling] for d in pooled_m])
            errs = []
            for dq, fq in zip(pooled_q, queries, strict=True):
                best = baselines.retrieve(dq[pooling], gm, 1)[0]
                errs.append(pose_errors_cm_deg(mapping[best].cam_to_world, fq.cam_to_world))
            t, r = np.array(errs).T
            out[pooling] = {"median_cm": float(np.median(t)), "median_deg": float(np.median(r))}
    return out


def hloc_study(mapping, queries) -> dict:
    """HLoc errors by keypoint budget, top-k and PnP threshold, from one extraction per frame.

    ALIKED's top-k keypoints come sorted by score, so the first 512 of 1024 are the 512 budget.
    """
    full = baselines.HlocBaseline(mapping, baselines.HlocConfig(max_keypoints=1024))
    out: dict = {}
    for kp in (512, 1024):
        loc = copy.copy(full)
        loc._feats = [_head(f, kp) for f in full._feats]
        loc._points = [p[:kp] for p in full._points]
        errs: dict = {}
        for q in queries:
            fq = _head(full._extract(q.image, q.name), kp)
            top = loc.retrieve(fq)
            per_frame = [loc.correspondences(fq, [i]) for i in top]
            for k in (1, 2, 3):
                pix = np.concatenate([p for p, _ in per_frame[:k]])
                pts = np.concatenate([x for _, x in per_frame[:k]])
                for thr in (4.0, 8.0, 12.0):
                    loc.config = baselines.HlocConfig(max_keypoints=kp, threshold_px=thr)
                    pose, _ = loc.solve(pix, pts, q.K, fq.size_wh)
                    e = pose_errors_cm_deg(pose, q.cam_to_world)
                    errs.setdefault(f"kp{kp}_top{k}_thr{thr:g}", []).append(e)
        for key, e in errs.items():
            t, r = np.array(e).T
            out[key] = {
                "median_cm": float(np.median(t)),
                "median_deg": float(np.median(r)),
                "recall_5cm5deg": float(np.mean((t <= 5) & (r <= 5))),
            }
    return out


def _head(f: baselines.ImageFeatures, n: int) -> baselines.ImageFeatures:
    return baselines.ImageFeatures(f.global_D, f.keypoints_N2[:n], f.descriptors_ND[:n], f.size_wh)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, nargs="*", default=[2, 1])
    ap.add_argument("--study", action="store_true")
    ap.add_argument("--max-keypoints", type=int, nargs="+", default=[1024])
    ap.add_argument("--limit", type=int, help="time only the first N queries of each fragment")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    report: dict = {}
    for frag in FRAGMENTS:
        mapping, queries = demo_split(DATA / frag)
        queries = queries[: args.limit]
        rep = report[frag] = {"oracle_nearest": oracle_nearest(mapping, queries)}
        if args.study:
            rep["hloc_study"] = hloc_study(mapping, queries)
            for scale in (1.0,):
                rep[f"pooling@scale{scale}"] = pooling_study(mapping, queries, scale)
        for nt in args.threads:
            t0 = time.perf_counter()
            rep[f"nearest_frame@{nt}t"] = summarise(
                baselines.nearest_frame_baseline(mapping, queries, num_threads=nt), queries
            )
            for kp in args.max_keypoints:
                cfg = baselines.HlocConfig(max_keypoints=kp)
                rep[f"hloc_kp{kp}@{nt}t"] = summarise(
                    baselines.hloc_baseline(mapping, queries, config=cfg, num_threads=nt),
                    queries,
                )
            print(f"{frag} {nt} threads: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        print(json.dumps({frag: rep}, indent=1), flush=True)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
