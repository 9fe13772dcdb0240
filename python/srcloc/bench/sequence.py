"""`srcloc bench sequence`: videos localized frame by frame alone and tracked
(:meth:`srcloc.localize.Localizer.track`), timed in the same run: a synthetic walk at 30 fps
with a cut to the other side of the room, and real sequences."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from srcloc.bench.tables import accuracy_cells, cpu_name, report_of
from srcloc.threads import torch_threads

# Where the synthetic video starts and where it cuts to: the other side of the room's loop.
WALK_START = 0.1
WALK_CUT_TO = 0.6


def run_sequence_bench(
    datas: Sequence[str] = (),
    seed: int = 0,
    frames: int = 40,
    threads: Sequence[int] = (1, 2),
    rounds: int = 2,
    map_config=None,
    progress: bool = True,
) -> list[str]:
    """`srcloc bench sequence`: per video, srcloc's rows with each frame localized alone and
    tracked, at each of ``threads``: median error, recalls, no-pose count, mean milliseconds a
    frame (a relocalization's spike included; the best of ``rounds`` alternated rounds, so a
    busy host slows both alike), the share tracked, and for the synthetic video the frames
    until the poses are right (5 cm / 5°) again after its cut.

    The synthetic video is ``frames`` frames of room ``seed``'s walk at 30 fps
    (:func:`srcloc.data.synthetic.walk_frames`), half from phase :data:`WALK_START`, half
    from :data:`WALK_CUT_TO`, mapped from the demo's 20 views; each of ``datas`` (real
    "frames" folders of consecutive frames) is its whole sequence, mapped from every 5th
    frame as `srcloc demo --data` does (those frames are in the video too)."""
    from srcloc.data import read_frames, synthetic
    from srcloc.demo import demo_frames
    from srcloc.errors import InputError
    from srcloc.localize import LocalizeConfig
    from srcloc.mapping import MapConfig, map_scene

    if frames < 4:
        raise InputError(f"frames: the synthetic video needs at least 4, got {frames}")
    half = frames // 2
    videos = [
        (
            f"synthetic room {seed}, cut at frame {half}",
            demo_frames(None, seed)[0],
            synthetic.walk_frames(half, seed, start=WALK_START)
            + synthetic.walk_frames(frames - half, seed, start=WALK_CUT_TO),
            half,
        )
    ]
    for data in datas:
        videos.append((Path(data).name, demo_frames(data)[0], read_frames(data), None))
    lines = [
        f"srcloc bench sequence: {cpu_name()}, {os.cpu_count()} CPUs, load "
        f"{os.getloadavg()[0]:.1f}; each video localized alone and tracked, alternately, "
        f"{rounds} rounds (the faster kept)",
        "| video | threads | method | median | recall 2cm2deg | recall 5cm5deg | no pose | "
        "ms/frame | tracked | frames to recover from the cut |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, mapping, video, cut in videos:
        model = map_scene(mapping, map_config or MapConfig(seed=seed, progress=progress))
        names = [f.name for f in video]
        truths = [f.cam_to_world for f in video]
        cell = f"| {name} ({len(video)} frames)"
        for n in threads:
            cfg = LocalizeConfig(num_threads=n)
            runs = {"alone": [], "tracked": []}
            with torch_threads(n):
                for _ in range(rounds):
                    runs["alone"].append([model.localize(f.image, f.K, cfg) for f in video])
                    runs["tracked"].append(list(model.track(video, cfg)))
            for method, results in runs.items():
                ms = [sum(r.timings_ms["total"] for r in run) / len(run) for run in results]
                best = results[ms.index(min(ms))]
                report = report_of(names, truths, best)
                right = [row.t_err_cm < 5.0 and row.r_err_deg < 5.0 for row in report.rows]
                lines.append(
                    f"{cell} | {n} | {method} | {accuracy_cells(report)} | {min(ms):.0f} | "
                    f"{sum(r.tracked for r in best)}/{len(best)} | "
                    f"{_frames_to_recover(right, cut)} |"
                )
    return lines


def _frames_to_recover(right: list[bool], cut: int | None) -> str:
    """How many frames from the ``cut`` (it included) are not right before all the rest are:
    0 when the cut frame is right already; blank for a video without a cut."""
    if cut is None:
        return ""
    after = right[cut:]
    wrong = [i for i, ok in enumerate(after) if not ok]
    if wrong and wrong[-1] == len(after) - 1:
        return f"not recovered in {len(after)}"
    return str(wrong[-1] + 1 if wrong else 0)
