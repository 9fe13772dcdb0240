"""`srcloc bench`: time every stage beside the baselines a user would pick instead.

One run, one table: mapping time and model size; per-stage localization time at each thread
count (extractor, classifier, RANSAC, end to end); the RANSAC alone against PoseLib on the
same correspondences; and the HLoc-style and nearest-frame baselines on the same split.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

import numpy as np

from srcloc.bench.tables import (
    BEFORE_31,
    accuracy_summary,
    baseline_reports,
    before_31,
    cpu_name,
    precisions,
    report_of,
    saved_bytes,
    spread,
)

# Image size (width, height) of srcloc.pnp.synthetic_problem's camera, for PoseLib's camera.
SYNTHETIC_PROBLEM_SIZE_WH = (640, 480)
# PoseLib runs as many RANSAC iterations as srcloc draws hypotheses, at srcloc's threshold.
POSELIB_RANSAC = {"max_reproj_error": 10.0, "min_iterations": 256, "max_iterations": 256}


def _format_2_bytes(model) -> int:
    """Size of ``model`` as srcloc wrote it before format 3 (float32 weights, bf16 bank
    descriptors in all channels, leaf candidates and centres beside the tree)."""
    import torch

    d = model.to_dict()
    d["format_version"] = 2
    d["classifier_state"] = {k: v.float() for k, v in d["classifier_state"].items()}
    d["leaf_candidates"] = torch.from_numpy(np.asarray(model.leaf_candidates, np.float64))
    d["leaf_centers"] = torch.from_numpy(np.asarray(model.leaf_centers, np.float64))
    if model.bank is not None:
        rows = model.bank.descriptors_of(np.arange(len(model.bank)))
        d["bank"] = {
            "descriptors": torch.from_numpy(rows).bfloat16(),
            "points": d["bank"]["points"],
            "leaf_starts": d["bank"]["leaf_starts"],
        }
    return saved_bytes(d)


def _model_size_row(model) -> str:
    """Table row: the model file in the current format and as format 2 wrote it, with the
    split."""
    import torch

    d = model.to_dict()
    state = sum(v.numel() * v.element_size() for v in d["classifier_state"].values())
    bank = d["bank"] or {}
    # The bank's dict also holds plain values (its fine map's stride, the grid's size).
    bank_bytes = sum(
        v.numel() * v.element_size() for v in bank.values() if isinstance(v, torch.Tensor)
    )
    return (
        f"| model file | - | {saved_bytes(d) / 1e6:.1f} MB (format 2, before #17: "
        f"{_format_2_bytes(model) / 1e6:.1f} MB): classifier {state / 1e6:.1f} MB, tree "
        f"{len(model.tree_bytes) / 1e6:.1f} MB, descriptor bank {bank_bytes / 1e6:.1f} MB "
        f"({len(model.bank) if model.bank is not None else 0} cells); {model.n_leaves} leaves |"
    )


def _ransac_q10_ms(trials: int, threads: int) -> float:
    """Median ms of the one-to-many RANSAC with its refinement, q = 10 candidates, on
    srcloc.pnp.synthetic_problem's N = 4800 pixels and the default 256 hypotheses."""
    from srcloc import pnp

    times = []
    for seed in range(trials):
        p = pnp.synthetic_problem(seed=seed, q=10)
        t0 = time.perf_counter()
        pnp.ransac(p["pixels_N2"], p["candidates_NQ3"], p["K_33"], seed=seed, num_threads=threads)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def _ransac_vs_poselib(trials: int, threads: int) -> tuple[float, float]:
    """Median ms of srcloc.pnp.ransac and of PoseLib on the same one-to-one problems."""
    from srcloc import pnp
    from srcloc.baselines.pnp_peers import import_poselib, poselib_pnp

    import_poselib()  # fails before any timing when PoseLib is missing

    ours, theirs = [], []
    for seed in range(trials):
        p = pnp.synthetic_problem(seed=seed, q=1)
        pixels, points, K = p["pixels_N2"], p["candidates_NQ3"][:, 0], p["K_33"]
        t0 = time.perf_counter()
        pnp.ransac(pixels, points, K, seed=seed, num_threads=threads)
        t1 = time.perf_counter()
        poselib_pnp(pixels, points, K, SYNTHETIC_PROBLEM_SIZE_WH, POSELIB_RANSAC)
        t2 = time.perf_counter()
        ours.append(t1 - t0)
        theirs.append(t2 - t1)
    return 1e3 * float(np.median(ours)), 1e3 * float(np.median(theirs))


def run_bench(
    data: str | None = None,
    threads: Sequence[int] = (1, 2),
    queries: int = 20,
    map_config=None,
    ransac_trials: int = 20,
    progress: bool = True,
) -> list[str]:
    """Run every measurement and return the table's lines. The scene is mapped at the
    CPU's default precision over ``map_config`` (default: the defaults), and as
    :func:`~srcloc.bench.tables.before_31` where that differs; the first model localizes
    the same queries in each of :func:`precisions`, the second in float32."""
    import torch

    from srcloc.demo import demo_frames
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig, map_scene

    mapping, query_frames = demo_frames(data)
    query_frames = spread(query_frames, queries)
    lines = [
        f"srcloc bench on {data or 'the synthetic room'}: {len(mapping)} mapping frames, "
        f"{len(query_frames)} queries, {os.cpu_count()} CPUs ({cpu_name()}), "
        f"load {os.getloadavg()[0]:.1f}",
        "| what | threads | result |",
        "|---|---|---|",
    ]
    base = map_config or MapConfig(progress=progress)
    before = before_31(base)
    # (model, the precisions it localizes in): the model of `base`, then the A/B.
    models = []
    for config in [base] + ([before] if before is not None else []):
        t0 = time.perf_counter()
        model = map_scene(mapping, config)
        label = BEFORE_31 if config is before else "bf16" if model.map_config["bf16"] else "float32"
        lines.append(
            f"| mapping ({label}) | {torch.get_num_threads()} | "
            f"{time.perf_counter() - t0:.1f} s, {model.info['steps_run']} steps, held-out leaf "
            f"accuracy {model.info['holdout_leaf_accuracy']:.2f} |"
        )
        models.append((model, [(BEFORE_31, False)] if config is before else precisions()))
    lines.append(_model_size_row(models[0][0]))
    truths = [q.cam_to_world for q in query_frames]
    names = [q.name for q in query_frames]
    for n in threads:
        for model, model_precisions in models:
            for label, bf16 in model_precisions:
                cfg = LocalizeConfig(num_threads=n, bf16=bf16)
                results = [model.localize(q.image, q.K, cfg) for q in query_frames]
                report = report_of(names, truths, results)
                stages = report.median_timings_ms()
                lines.append(
                    f"| srcloc localize ({label} classifier) | {n} | "
                    + ", ".join(f"{s} {ms:.0f} ms" for s, ms in stages.items())
                    + f"; {accuracy_summary(report)} |"
                )
        lines.append(
            f"| RANSAC q=10, N=4800, 256 hypotheses, with refinement | {n} | "
            f"{_ransac_q10_ms(ransac_trials, n):.1f} ms |"
        )
        ours, theirs = _ransac_vs_poselib(ransac_trials, n)
        lines.append(
            f"| RANSAC q=1, N=4800 | {n} | srcloc {ours:.1f} ms, PoseLib "
            f"{theirs:.1f} ms ({theirs / ours:.2f}x) |"
        )
        for name, peer, total, _ in baseline_reports(mapping, query_frames, n):
            lines.append(
                f"| {name} baseline | {n} | {total:.0f} ms/query; {accuracy_summary(peer)} |"
            )
    return lines


__all__ = ["POSELIB_RANSAC", "SYNTHETIC_PROBLEM_SIZE_WH", "run_bench"]
