"""Accuracy and speed of the two baselines on the SUN3D sample, and the choices behind them.

    OMP_WAIT_POLICY=PASSIVE python benches/baselines_study.py [--threads 1 2] [--study]

Split (issue 7): per fragment, every 5th frame maps (10 frames), the other 40 are queries.
Errors: distance between camera centres (cm) and the angle of R_est^T R_gt (degrees).
``--study`` also compares global-descriptor poolings (retrieval) and HLoc keypoint budgets.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from srcloc import baselines  # noqa: E402
from srcloc.data.readers import read_frames  # noqa: E402
from srcloc.evaluate import pose_errors  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "sun3d-office"
FRAGMENTS = ("fragment-1-rgbd-frames", "fragment-2-rgbd-frames")


def split(folder: Path) -> tuple[list, list]:
    frames = [f.loaded() for f in read_frames(folder)]
    return frames[::5], [f for i, f in enumerate(frames) if i % 5]


def summarise(results, queries) -> dict:
    errs = [
        pose_errors(r.cam_to_world, q.cam_to_world)
        if r.cam_to_world is not None
        else (np.inf, np.inf)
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
    t = [min(pose_errors(m.cam_to_world, q.cam_to_world)[0] for m in mapping) for q in queries]
    return {"median_cm": float(np.median(t))}


def pooling_study(mapping, queries) -> dict:
    """Nearest-frame error per pooling, from one ALIKED pass per frame (full resolution)."""
    out = {}
    with torch.inference_mode():
        net = baselines._aliked(1024)

        def fmap(img):
            x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255
            return net.extract_dense_map(x, channels_last=True)[0][0]

        maps_m = [fmap(f.image) for f in mapping]
        maps_q = [fmap(f.image) for f in queries]
        for pooling in baselines.GLOBAL_POOLINGS:
            gm = np.stack([baselines._pool(m, pooling) for m in maps_m])
            errs = []
            for q, fq in zip(maps_q, queries, strict=True):
                best = baselines._retrieve(baselines._pool(q, pooling), gm, 1)[0]
                errs.append(pose_errors(mapping[best].cam_to_world, fq.cam_to_world))
            t, r = np.array(errs).T
            out[pooling] = {"median_cm": float(np.median(t)), "median_deg": float(np.median(r))}
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    ap.add_argument("--study", action="store_true")
    ap.add_argument("--max-keypoints", type=int, nargs="+", default=[1024])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    report: dict = {}
    for frag in FRAGMENTS:
        mapping, queries = split(DATA / frag)
        rep = report[frag] = {"oracle_nearest": oracle_nearest(mapping, queries)}
        if args.study:
            rep["pooling"] = pooling_study(mapping, queries)
        for nt in args.threads:
            t0 = time.perf_counter()
            rep[f"nearest_frame@{nt}t"] = summarise(
                baselines.nearest_frame_baseline(mapping, queries, num_threads=nt), queries
            )
            for kp in args.max_keypoints:
                cfg = baselines.HlocConfig(max_keypoints=kp)
                rep[f"hloc_kp{kp}@{nt}t"] = summarise(
                    baselines.hloc_baseline(
                        mapping, queries, cfg.top_k, config=cfg, num_threads=nt
                    ),
                    queries,
                )
            print(f"{frag} {nt} threads: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        print(json.dumps({frag: rep}, indent=1), flush=True)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
