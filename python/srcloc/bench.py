"""`srcloc bench`: time every stage beside the baselines a user would pick instead.

One run, one table: mapping time and model size; per-stage localization time at each thread
count (extractor, classifier, RANSAC, end to end); the RANSAC alone against PoseLib on the
same correspondences; and the HLoc-style and nearest-frame baselines on the same split.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from srcloc.evaluation import RECALL_THRESHOLDS, Report, rows_from_estimates
from srcloc.threads import torch_threads

# Image size (width, height) of srcloc.pnp.synthetic_problem's camera, for PoseLib's camera.
SYNTHETIC_PROBLEM_SIZE_WH = (640, 480)
# PoseLib runs as many RANSAC iterations as srcloc draws hypotheses, at srcloc's threshold.
POSELIB_RANSAC = {"max_reproj_error": 10.0, "min_iterations": 256, "max_iterations": 256}


def cpu_name() -> str:
    """The CPU's model name and whether it has bf16 instructions, for the tables' headers."""
    from srcloc.models.classifier import cpuinfo_field, native_bf16

    model = cpuinfo_field("model name") or platform.processor() or platform.machine()
    return f"{model}, {'with' if native_bf16() else 'no'} bf16 instructions"


def _accuracy(report: Report) -> str:
    t, r = RECALL_THRESHOLDS[1]
    return (
        f"{report.median_t_cm:.2f} cm / {report.median_r_deg:.2f} deg, "
        f"recall {t:g}cm{r:g}deg {100 * report.recall(t, r):.0f} %, "
        f"no pose {report.failures}"
    )


def _report(names: Sequence[str], truths: Sequence[np.ndarray], results: Sequence) -> Report:
    """Report of srcloc Localizations or baseline results (both carry these fields)."""
    return Report(
        rows_from_estimates(
            names,
            [r.cam_to_world for r in results],
            truths,
            [r.n_inliers for r in results],
            [r.timings_ms for r in results],
        )
    )


def _baseline_reports(mapping: Sequence, query_frames: Sequence, threads: int, cloud=None) -> list:
    """(name, Report, median ms/query, median depth residual cm) of the HLoc-style and
    nearest-frame baselines on one split, at ``threads`` threads; the residual
    (:meth:`srcloc.evaluation.MapCloud.residual_cm`) is NaN without ``cloud``."""
    from srcloc.baselines import hloc_baseline, nearest_frame_baseline

    truths = [q.cam_to_world for q in query_frames]
    names = [q.name for q in query_frames]
    out = []
    for name, run in (("HLoc-style", hloc_baseline), ("nearest-frame", nearest_frame_baseline)):
        results = run(mapping, query_frames, num_threads=threads)
        report = _report(names, truths, results)
        poses = [r.cam_to_world for r in results]
        out.append(
            (
                name,
                report,
                report.median_timings_ms().get("total", float("nan")),
                _median_residual_cm(cloud, query_frames, poses),
            )
        )
    return out


def _median_residual_cm(cloud, frames: Sequence, poses: Sequence) -> float:
    """Median over the frames of :meth:`MapCloud.residual_cm` (NaN without ``cloud``)."""
    if cloud is None:
        return float("nan")
    residuals = [cloud.residual_cm(f, p) for f, p in zip(frames, poses, strict=True)]
    finite = [r for r in residuals if math.isfinite(r)]
    return float(np.median(finite)) if finite else float("nan")


def _spread(frames: Sequence, n: int) -> list:
    """At most ``n`` frames, every k-th from the first."""
    return list(frames[:: max(1, len(frames) // n)][:n])


def _saved_bytes(d: dict) -> int:
    """Size in bytes of the model file holding ``d`` (a SceneModel's to_dict())."""
    import torch

    buf = io.BytesIO()
    torch.save(d, buf)
    return buf.tell()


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
    return _saved_bytes(d)


def _model_size_row(model) -> str:
    """Table row: the model file now (format 3) and as format 2 wrote it, with the split."""
    d = model.to_dict()
    state = sum(v.numel() * v.element_size() for v in d["classifier_state"].values())
    bank = d["bank"] or {}
    bank_bytes = sum(v.numel() * v.element_size() for v in bank.values())
    return (
        f"| model file | - | {_saved_bytes(d) / 1e6:.1f} MB (format 2, before #17: "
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
    """Run every measurement and return the table's lines. The scene is mapped once (at
    the CPU's default precision, over ``map_config``); the model localizes the same queries
    in each of :func:`precisions`."""
    import torch

    from srcloc.demo import demo_frames
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig, map_scene

    mapping, query_frames = demo_frames(data)
    query_frames = _spread(query_frames, queries)
    lines = [
        f"srcloc bench on {data or 'the synthetic room'}: {len(mapping)} mapping frames, "
        f"{len(query_frames)} queries, {os.cpu_count()} CPUs ({cpu_name()}), "
        f"load {os.getloadavg()[0]:.1f}",
        "| what | threads | result |",
        "|---|---|---|",
    ]
    t0 = time.perf_counter()
    model = map_scene(mapping, map_config or MapConfig(progress=progress))
    lines.append(
        f"| mapping ({'bf16' if model.map_config['bf16'] else 'float32'}) | "
        f"{torch.get_num_threads()} | {time.perf_counter() - t0:.1f} s, "
        f"{model.info['steps_run']} steps, held-out leaf accuracy "
        f"{model.info['holdout_leaf_accuracy']:.2f} |"
    )
    lines.append(_model_size_row(model))
    truths = [q.cam_to_world for q in query_frames]
    names = [q.name for q in query_frames]
    for n in threads:
        for label, bf16 in precisions():
            cfg = LocalizeConfig(num_threads=n, bf16=bf16)
            report = _report(
                names, truths, [model.localize(q.image, q.K, cfg) for q in query_frames]
            )
            stages = report.median_timings_ms()
            lines.append(
                f"| srcloc localize ({label} classifier) | {n} | "
                + ", ".join(f"{s} {ms:.0f} ms" for s, ms in stages.items())
                + f"; {_accuracy(report)} |"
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
        for name, base, total, _ in _baseline_reports(mapping, query_frames, n):
            lines.append(f"| {name} baseline | {n} | {total:.0f} ms/query; {_accuracy(base)} |")
    return lines


def precisions() -> list[tuple[str, bool]]:
    """(label, bf16) of the precisions the benches map and localize in: float32 always;
    bf16 where the CPU has bf16 instructions (:func:`~srcloc.models.classifier.native_bf16`),
    and also where oneDNN only emulates it but the default before issue #31 picked it
    (AVX-512 without bf16), as that A/B."""
    from srcloc.models.classifier import native_bf16, onednn_runs_bf16

    if native_bf16():
        return [("float32", False), ("bf16", True)]
    if onednn_runs_bf16():
        return [("float32", False), ("bf16 emulated, the default before #31", True)]
    return [("float32", False)]


def run_mapping_bench(
    datas: Sequence[str | None] = (None,),
    n_frames: int = 20,
    queries: int = 20,
    threads: Sequence[int] = (2,),
    map_config=None,
    progress: bool = True,
) -> list[str]:
    """`srcloc bench mapping`: wall time of map_scene on ``n_frames`` frames of each scene
    (None = the synthetic room) at each thread count and in each of :func:`precisions`,
    the model file's size and the accuracy the model then reaches on other frames, over
    ``map_config`` (default: the defaults)."""
    from srcloc.demo import demo_frames
    from srcloc.evaluation import evaluate
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig, map_scene

    lines = [
        f"srcloc bench mapping: {n_frames} mapping frames per scene, {os.cpu_count()} CPUs "
        f"({cpu_name()}), load {os.getloadavg()[0]:.1f}",
        "| scene | precision | threads | mapping frames | wall time (training) | steps | "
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
                query_frames = _spread(query_frames, queries)
                for label, bf16 in precisions():
                    config = dataclasses.replace(base, bf16=bf16)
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
                        f"{_saved_bytes(model.to_dict()) / 1e6:.1f} MB | {len(query_frames)} "
                        f"queries: {_accuracy(report)}, "
                        f"{report.median_timings_ms()['total']:.0f} ms/query |"
                    )
    return lines


VIEWPOINT_SHIFTS_M = (0.0, 0.25, 0.5)
VIEWPOINT_YAWS_DEG = (0.0, 15.0, 30.0)


def _accuracy_cells(report: Report) -> str:
    """Median, recalls at 2 cm/2° and 5 cm/5°, no-pose count: the viewpoint tables' cells.

    No pose counts the poses the confidence rejected too; how many, and how many of those
    were within 5 cm / 5°, follow in brackets."""
    rejected = [r for r in report.rows if not r.found and math.isfinite(r.estimated_t_err_cm)]
    right = sum(r.estimated_t_err_cm <= 5 and r.estimated_r_err_deg <= 5 for r in rejected)
    why = f" ({len(rejected)} rejected, {right} of them right)" if rejected else ""
    return (
        f"{report.median_t_cm:.2f} cm / {report.median_r_deg:.2f} deg | "
        f"{100 * report.recall(2, 2):.0f} % | {100 * report.recall(5, 5):.0f} % | "
        f"{report.failures}/{len(report.rows)}{why}"
    )


def run_viewpoints_bench(
    seeds: Sequence[int] = (0, 3),
    queries: int = 20,
    shifts_m: Sequence[float] = VIEWPOINT_SHIFTS_M,
    yaws_deg: Sequence[float] = VIEWPOINT_YAWS_DEG,
    map_config=None,
    localize_config=None,
    progress: bool = True,
) -> list[str]:
    """`srcloc bench viewpoints`: each synthetic room mapped from its demo's 20 views on the
    walk, then localizing ``queries`` views per (shift, yaw) displaced from the walk
    (:func:`srcloc.data.synthetic.off_path_frames`). Per displacement: median error, recalls
    at 2 cm/2° and 5 cm/5°, no-pose count, median time and the classifier's leaf accuracy,
    and the HLoc-style peer's row on the same queries, judged by the same exact poses (its
    mapping features extracted once per room, at ``localize_config.num_threads``).
    ``map_config`` (default: the defaults) maps every room with the room's seed."""
    from srcloc.baselines import HlocBaseline
    from srcloc.data import synthetic
    from srcloc.demo import demo_frames
    from srcloc.evaluation import evaluate, query_leaf_accuracy
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig, map_scene

    threads = (localize_config or LocalizeConfig()).num_threads
    lines = [
        f"srcloc bench viewpoints: rooms {list(seeds)}, {queries} queries per displacement, "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}",
        "| room | shift | yaw | method | median | recall 2cm2deg | recall 5cm5deg | no pose | "
        "ms/query | leaf accuracy |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for seed in seeds:
        mapping, _ = demo_frames(None, seed)
        t0 = time.perf_counter()
        config = dataclasses.replace(map_config or MapConfig(progress=progress), seed=seed)
        model = map_scene(mapping, config)
        lines.append(
            f"| {seed} | mapping | | srcloc | {time.perf_counter() - t0:.0f} s, "
            f"{len(model.info['frame_names'])} views | | | | | "
            f"held-out {model.info['holdout_leaf_accuracy']:.2f} |"
        )
        peer = HlocBaseline(mapping, num_threads=threads)
        for shift in shifts_m:
            for yaw in yaws_deg:
                frames = synthetic.off_path_frames(queries, seed, shift_m=shift, yaw_deg=yaw)
                report = evaluate(model, frames, localize_config, progress=False)
                cell = f"| {seed} | {shift:g} m | {yaw:g} deg"
                lines.append(
                    f"{cell} | srcloc | {_accuracy_cells(report)} | "
                    f"{report.median_timings_ms()['total']:.0f} | "
                    f"{query_leaf_accuracy(model, frames, localize_config):.2f} |"
                )
                results = [peer.localize(f.image, f.K, f.name) for f in frames]
                base = _report([f.name for f in frames], [f.cam_to_world for f in frames], results)
                lines.append(
                    f"{cell} | HLoc-style | {_accuracy_cells(base)} | "
                    f"{base.median_timings_ms()['total']:.0f} | |"
                )
    return lines


def temporal_split(frames: Sequence, stride: int = 3) -> tuple[list, list]:
    """(mapping, queries) of a sequence split in time: every ``stride``-th frame of its first
    half maps, its whole second half queries (views from further along the walk)."""
    half = len(frames) // 2
    return list(frames[:half:stride]), list(frames[half:])


def run_temporal_bench(
    datas: Sequence[str],
    stride: int = 3,
    threads: int = 2,
    map_config=None,
    progress: bool = True,
) -> list[str]:
    """`srcloc bench temporal`: srcloc beside the HLoc-style and nearest-frame baselines on
    :func:`temporal_split` of each real frames folder, all at ``threads`` threads.

    Besides the errors to the ground truth, each method's median depth residual
    (:class:`srcloc.evaluation.MapCloud`: the query's own depth, placed by the pose, against
    the mapping frames' depth), and a "ground truth" row with the residual of the true
    poses: where the ground truth's residual is the larger, the sequence's poses disagree
    with its depth more than the method does, and its errors are the ground truth's."""
    from srcloc.data import read_frames
    from srcloc.evaluation import MapCloud, evaluate, query_leaf_accuracy
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig, map_scene

    lines = [
        f"srcloc bench temporal: one frame in {stride} of the first half maps, the second half "
        f"queries; {threads} threads, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}",
        "| scene | method | median | recall 2cm2deg | recall 5cm5deg | no pose | ms/query | "
        "leaf accuracy | depth residual |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    splits = {data: temporal_split(read_frames(data), stride) for data in datas}
    with torch_threads(threads):
        for data, (mapping, query_frames) in splits.items():
            scene = f"{Path(data).name} ({len(mapping)} maps, {len(query_frames)} queries)"
            config = map_config or MapConfig(num_threads=threads, progress=progress)
            model = map_scene(mapping, config)
            cfg = LocalizeConfig(num_threads=threads)
            report = evaluate(model, query_frames, cfg, progress=False)
            cloud = MapCloud(mapping)
            estimated = {r.name: r.estimated_cam_to_world for r in report.rows}
            poses = [estimated[q.name] for q in query_frames]
            truths = [q.cam_to_world for q in query_frames]
            lines.append(
                f"| {scene} | ground truth | | | | | | | "
                f"{_median_residual_cm(cloud, query_frames, truths):.2f} cm |"
            )
            lines.append(
                f"| {scene} | srcloc | {_accuracy_cells(report)} | "
                f"{report.median_timings_ms()['total']:.0f} | "
                f"{query_leaf_accuracy(model, query_frames, cfg):.2f} | "
                f"{_median_residual_cm(cloud, query_frames, poses):.2f} cm |"
            )
            for name, base, total, residual in _baseline_reports(
                mapping, query_frames, threads, cloud
            ):
                lines.append(
                    f"| {scene} | {name} | {_accuracy_cells(base)} | {total:.0f} | | "
                    f"{residual:.2f} cm |"
                )
    return lines
