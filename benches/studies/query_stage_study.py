"""Per-stage query times and poses of one checkout, for an A/B of two checkouts of srcloc
run back to back on an idle host (issue #30: the Python query after the networks moved to
the Rust query core). Each run writes the median milliseconds per stage at each thread count
and every pose found, so that a second run can be compared with the first::

    PYTHONPATH=<checkout>/python python benches/studies/query_stage_study.py MODEL \\
        --frames FOLDER|synthetic:SEED --out OUT.json [--threads 1 2] [--rounds 3]

MODEL is a SceneModel file; the queries are every frame of FOLDER not used for mapping
(as ``srcloc demo --data`` splits it) or the demo's unseen views of the synthetic room of
SEED. The classifier runs in float32 (``bf16=False``), the path every CPU has. With
``--compare BEFORE.json`` it prints the stage split of both and the largest pose difference.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

import numpy as np
import study_tools  # noqa: F401  (OMP_WAIT_POLICY first)

STAGES = ("extractor", "classifier", "ransac", "match", "confidence", "total")


def queries_of(spec: str) -> list:
    if spec.startswith("synthetic:"):
        from srcloc.data import synthetic
        from srcloc.demo import SYNTHETIC_QUERY_OFFSET

        seed = int(spec.split(":", 1)[1])
        return synthetic.make_frames(20, seed=seed, offset=SYNTHETIC_QUERY_OFFSET)
    return study_tools.demo_split(spec)[1]


def run(model_path: str, spec: str, threads: list[int], rounds: int) -> dict:
    from srcloc.localize import LocalizeConfig
    from srcloc.scene_model import SceneModel

    model = SceneModel.load(model_path)
    queries = queries_of(spec)
    out = {"srcloc": sys.modules["srcloc"].__file__, "times_ms": {}, "poses": []}
    for n in threads:
        cfg = LocalizeConfig(num_threads=n, bf16=False)
        model.localize(queries[0].image, queries[0].K, cfg)  # warm-up
        times = {s: [] for s in STAGES}
        for _ in range(rounds):
            for q in queries:
                loc = model.localize(q.image, q.K, cfg)
                for s in STAGES:
                    times[s].append(loc.timings_ms[s])
                if n == threads[0] and len(out["poses"]) < len(queries):
                    pose = loc.estimated_cam_to_world
                    out["poses"].append(None if pose is None else pose.tolist())
        out["times_ms"][str(n)] = {s: round(statistics.median(v), 2) for s, v in times.items()}
    return out


def compare(before: dict, after: dict) -> None:
    for n, stages in after["times_ms"].items():
        old = before["times_ms"].get(n, {})
        row = "  ".join(f"{s} {old.get(s, float('nan')):.1f} → {stages[s]:.1f}" for s in STAGES)
        print(f"{n} thread(s): {row}")
    diffs = [
        float(np.abs(np.array(a) - np.array(b)).max())
        for a, b in zip(before["poses"], after["poses"], strict=True)
        if a is not None and b is not None
    ]
    pairs = list(zip(before["poses"], after["poses"], strict=True))
    same = sum((a is None) == (b is None) for a, b in pairs)
    print(
        f"poses: {same}/{len(after['poses'])} found alike; largest entry difference "
        f"{max(diffs, default=0.0):.1e}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--frames", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--compare", help="an earlier run's OUT.json")
    args = parser.parse_args()
    result = run(args.model, args.frames, args.threads, args.rounds)
    with open(args.out, "w") as f:
        json.dump(result, f)
    if args.compare:
        with open(args.compare) as f:
            compare(json.load(f), result)


if __name__ == "__main__":
    main()
