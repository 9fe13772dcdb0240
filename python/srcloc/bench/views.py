"""`srcloc bench viewpoints` and `srcloc bench temporal`: srcloc beside its peers on queries
away from the mapping views, off the synthetic walk or later in a real sequence."""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from pathlib import Path

from srcloc.bench.tables import (
    OUTDOOR_RECALLS,
    ROOM_RECALLS,
    accuracy_cells,
    baseline_reports,
    median_residual_cm,
    recall_header,
    report_of,
)
from srcloc.threads import torch_threads

VIEWPOINT_SHIFTS_M = (0.0, 0.25, 0.5)
VIEWPOINT_YAWS_DEG = (0.0, 15.0, 30.0)
# (shift m, yaw °) cells beyond the grid above: the hardest displacement asked for.
FAR_VIEWPOINT_CELLS = ((1.0, 45.0),)
# The outdoor courtyard's shifts: the rooms' times 4, as its surfaces are about 4 times as
# far (a median depth of ~12 m against ~3 m), so a shift moves the view as much; the same
# turns.
OUTDOOR_SHIFT_SCALE = 4.0
# `srcloc bench viewpoints`'s scenes per kind: the rooms it always ran on; the courtyard of
# seed 1, as seed 0's chose its settings (benches/studies/outdoor_study.py: the defaults).
VIEWPOINT_SEEDS = {"room": (0, 3), "outdoor": (1,)}
# Per scene kind: (shifts m, yaws °, far cells, the recalls of the table's columns).
VIEWPOINT_CELLS = {
    "room": (VIEWPOINT_SHIFTS_M, VIEWPOINT_YAWS_DEG, FAR_VIEWPOINT_CELLS, ROOM_RECALLS),
    "outdoor": (
        tuple(OUTDOOR_SHIFT_SCALE * s for s in VIEWPOINT_SHIFTS_M),
        VIEWPOINT_YAWS_DEG,
        tuple((OUTDOOR_SHIFT_SCALE * s, y) for s, y in FAR_VIEWPOINT_CELLS),
        OUTDOOR_RECALLS,
    ),
}
# --degrade's conditions: (the mapping frames degraded, the queries degraded), and the label.
DEGRADE_CONDITIONS = {
    "none": (False, False, "clean"),
    "queries": (False, True, "degraded queries"),
    "mapping": (True, False, "degraded mapping"),
    "both": (True, True, "degraded both"),
}


def run_viewpoints_bench(
    seeds: Sequence[int] = (0, 3),
    queries: int = 20,
    shifts_m: Sequence[float] | None = None,
    yaws_deg: Sequence[float] | None = None,
    far_cells: Sequence[tuple[float, float]] | None = None,
    degrade: Sequence[str] = ("none",),
    map_config=None,
    localize_config=None,
    progress: bool = True,
    peer: bool = True,
    scene: str = "room",
) -> list[str]:
    """`srcloc bench viewpoints`: each synthetic scene of kind ``scene`` ("room" or
    "outdoor") and seed in ``seeds`` mapped from its demo's 20 views on the walk, then
    localizing ``queries`` views per (shift, yaw) displaced from the walk
    (:func:`srcloc.data.synthetic.off_path_frames`): the ``shifts_m`` × ``yaws_deg`` grid,
    then ``far_cells`` (None: the scene's, :data:`VIEWPOINT_CELLS`). Per displacement:
    median error, the scene's two recalls (rooms: 2 cm/2° and 5 cm/5°; outdoors 5 cm/5° and
    25 cm/2°), no-pose count, median time and the classifier's leaf accuracy, and the
    HLoc-style peer's row on the same queries, judged by the same exact poses (its mapping
    features extracted once per mapping, at ``localize_config.num_threads``).

    ``degrade``: the conditions of :data:`DEGRADE_CONDITIONS` to run, each a table block —
    "none" (clean renders), "queries", "mapping" or "both" degraded as a real RGB-D camera
    would (:func:`srcloc.data.degrade.degrade_frames`, default :class:`Degradation`; the
    mapping frames drawn from the room's seed, the queries from another). The leaf accuracy
    of degraded queries is judged on their clean depth (exact labels); the outdoor scene's
    mapping frames are not degraded, as a Kinect's depth is not what it stands for.
    ``map_config`` (default: the defaults, outdoors too) maps every scene with its seed.
    ``peer=False`` leaves the HLoc-style rows out (srcloc's alone, in a fraction of the
    time)."""
    from srcloc.baselines import HlocBaseline
    from srcloc.data import Frame, synthetic
    from srcloc.data.degrade import degrade_frames
    from srcloc.demo import demo_frames
    from srcloc.errors import InputError
    from srcloc.evaluation import evaluate, query_leaf_accuracy
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig, map_scene

    synthetic.check_kind(scene)
    unknown = [d for d in degrade if d not in DEGRADE_CONDITIONS]
    if unknown or not degrade:
        raise InputError(f"degrade: choose from {list(DEGRADE_CONDITIONS)}, got {list(degrade)}")
    conditions = [DEGRADE_CONDITIONS[d] for d in dict.fromkeys(degrade)]
    if scene == "outdoor" and any(c[0] for c in conditions):
        raise InputError(
            "degrade: the outdoor scene's depth is rendered, like Cambridge's: degrade its "
            "queries only (none or queries)"
        )
    default_shifts, default_yaws, default_far, recalls = VIEWPOINT_CELLS[scene]
    shifts_m = default_shifts if shifts_m is None else shifts_m
    yaws_deg = default_yaws if yaws_deg is None else yaws_deg
    far_cells = default_far if far_cells is None else far_cells
    cells = [(s, y) for s in shifts_m for y in yaws_deg] + [tuple(c) for c in far_cells]
    localize_config = localize_config or LocalizeConfig()
    threads = localize_config.num_threads
    noun = "rooms" if scene == "room" else "outdoor scenes"
    lines = [
        f"srcloc bench viewpoints: {noun} {list(seeds)}, {queries} queries per displacement, "
        f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}",
        f"| {'room' if scene == 'room' else 'scene'} | shift | yaw | frames | method | median | "
        f"{recall_header(recalls)} | no pose | ms/query | leaf accuracy |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for seed in seeds:
        clean, _ = demo_frames(None, seed, scene=scene)
        mapped = {}
        for degraded_map in sorted({c[0] for c in conditions}):
            mapping = degrade_frames(clean, seed=seed) if degraded_map else clean
            t0 = time.perf_counter()
            config = dataclasses.replace(map_config or MapConfig(progress=progress), seed=seed)
            model = map_scene(mapping, config)
            label = "degraded" if degraded_map else "clean"
            lines.append(
                f"| {seed} | mapping | | {label} | srcloc | {time.perf_counter() - t0:.0f} s, "
                f"{len(model.info['frame_names'])} views | | | | | "
                f"held-out {model.info['holdout_leaf_accuracy']:.2f} |"
            )
            mapped[degraded_map] = (
                model,
                HlocBaseline(mapping, num_threads=threads) if peer else None,
            )
        for shift, yaw in cells:
            exact = synthetic.off_path_frames(queries, seed, shift_m=shift, yaw_deg=yaw, kind=scene)
            degraded = degrade_frames(exact, seed=1000 + seed)
            for degraded_map, degraded_queries, label in conditions:
                model, baseline = mapped[degraded_map]
                frames = degraded if degraded_queries else exact
                judged = [
                    Frame(f.image, e.depth, e.K, e.cam_to_world, f.name)
                    for f, e in zip(frames, exact, strict=True)
                ]
                report = evaluate(model, frames, localize_config, progress=False)
                cell = f"| {seed} | {shift:g} m | {yaw:g} deg | {label}"
                lines.append(
                    f"{cell} | srcloc | {accuracy_cells(report, recalls)} | "
                    f"{report.median_timings_ms()['total']:.0f} | "
                    f"{query_leaf_accuracy(model, judged, localize_config):.2f} |"
                )
                if baseline is None:
                    continue
                results = [baseline.localize(f.image, f.K, f.name) for f in frames]
                base = report_of(
                    [f.name for f in frames], [f.cam_to_world for f in frames], results
                )
                lines.append(
                    f"{cell} | HLoc-style | {accuracy_cells(base, recalls)} | "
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
                f"{median_residual_cm(cloud, query_frames, truths):.2f} cm |"
            )
            lines.append(
                f"| {scene} | srcloc | {accuracy_cells(report)} | "
                f"{report.median_timings_ms()['total']:.0f} | "
                f"{query_leaf_accuracy(model, query_frames, cfg):.2f} | "
                f"{median_residual_cm(cloud, query_frames, poses):.2f} cm |"
            )
            for name, base, total, residual in baseline_reports(
                mapping, query_frames, threads, cloud
            ):
                lines.append(
                    f"| {scene} | {name} | {accuracy_cells(base)} | {total:.0f} | | "
                    f"{residual:.2f} cm |"
                )
    return lines
