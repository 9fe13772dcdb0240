"""`srcloc bench mapping`: map_scene's wall time, the model file's size and the accuracy the
model then reaches, per scene, thread count and precision."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

from srcloc.bench.tables import accuracy_summary, cpu_name, map_variants, saved_bytes, spread
from srcloc.threads import torch_threads


def run_mapping_bench(
    datas: Sequence[str | None] = (None,),
    n_frames: int = 20,
    queries: int = 20,
    threads: Sequence[int] = (2,),
    map_config=None,
    progress: bool = True,
) -> list[str]:
    """`srcloc bench mapping`: wall time of map_scene on ``n_frames`` frames of each scene
    (None = the synthetic room) at each thread count and in each of :func:`map_variants`,
    the model file's size and the accuracy the model then reaches on other frames, over
    ``map_config`` (default: the defaults)."""
    from srcloc.demo import demo_frames
    from srcloc.evaluation import evaluate
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig, map_scene

    lines = [
        f"srcloc bench mapping: {n_frames} mapping frames per scene, {os.cpu_count()} CPUs "
        f"({cpu_name()}), load {os.getloadavg()[0]:.1f}",
        "| scene | classifier | threads | mapping frames | wall time (training) | steps | "
        "held-out leaf accuracy | model file | localization |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    # Real folders are read first, so a bad one fails before any rendering or mapping.
    order = sorted(datas, key=lambda d: d is None)
    splits = {data: demo_frames(data, n_mapping=n_frames) for data in order}
    for n in threads:
        # map_config may leave num_threads unset: torch then runs on `n` all the same.
        base = map_config or MapConfig(num_threads=n, progress=progress)
        with torch_threads(n):
            for data in datas:
                mapping, query_frames = splits[data]
                query_frames = spread(query_frames, queries)
                for label, config in map_variants(base):
                    t0 = time.perf_counter()
                    model = map_scene(mapping, config)
                    wall_s = time.perf_counter() - t0
                    report = evaluate(
                        model,
                        query_frames,
                        LocalizeConfig(num_threads=n, bf16=config.bf16),
                        progress=False,
                    )
                    lines.append(
                        f"| {data or 'synthetic room'} | {label} | {n} | {len(mapping)} | "
                        f"{wall_s:.0f} s ({model.info['timings']['train_s']:.0f} s) | "
                        f"{model.info['steps_run']} | "
                        f"{model.info['holdout_leaf_accuracy']:.2f} | "
                        f"{saved_bytes(model.to_dict()) / 1e6:.1f} MB | {len(query_frames)} "
                        f"queries: {accuracy_summary(report)}, "
                        f"{report.median_timings_ms()['total']:.0f} ms/query |"
                    )
    return lines
