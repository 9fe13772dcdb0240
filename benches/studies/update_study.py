"""A map that grows (issue #33): a model mapped from the first part of a walk, updated with
5 frames of its later part, against the model mapped from all those frames at once.

    python benches/studies/update_study.py --data tests/data/sun3d-office/fragment-1-rgbd-frames
    python benches/studies/update_study.py --synthetic 0
    python benches/studies/update_study.py --small-room

SUN3D (a "frames" folder): the old part is frames 0..29, mapped from every 5th; the 5 new
frames are spread over 30..49. The synthetic room: its 20 demo views, the old part views
0..11 (phases < 0.6), the new frames 5 of views 12..19; its queries are the demo's 60 views
between them, near the old part below phase 0.55 and near the new part above 0.6. Each
query set is localized by the old model, the updated ones (one per ``--steps``) and the
model of all frames; the table gives median cm / deg, recall 5 cm / 5 deg, and the seconds
of each mapping and update, with the update's share of the all-at-once mapping's time.

``--small-room``: the small room of tests/test_update.py (tests/_update_room.py), mapped
from half its loop and updated with 5 views of the other half, once keeping the tree and
growing its leaves' candidates (``max_outside=1``) and once building it again
(``max_outside=0``), and the share of seen cells (the other-scene test) of each frame of
the update, of two views between old ones and of 5 views of rooms 1 and 2: the numbers
behind docs/design.md §1 "Updating a map".
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import study_tools  # noqa: F401  (sets OMP_WAIT_POLICY first)


def _split(args):
    """(old mapping frames, new frames, queries near old, queries near new)."""
    if args.data:
        from srcloc.data import read_frames

        frames = [f.loaded() for f in read_frames(args.data)]
        old = frames[0:30:5]
        new_idx = [int(i) for i in np.round(np.linspace(30, len(frames) - 1, 5))]
        new = [frames[i] for i in new_idx]
        near_old = [f for i, f in enumerate(frames[:30]) if i % 5]
        near_new = [f for i, f in enumerate(frames) if i >= 30 and i not in new_idx]
        return old, new, near_old, near_new
    from srcloc.demo import demo_frames

    mapping, queries = demo_frames(None, args.synthetic)
    n = len(mapping)
    cut = int(0.6 * n)
    old = mapping[:cut]
    new = [mapping[int(i)] for i in np.round(np.linspace(cut, n - 1, 5))]
    n_q = len(queries)
    near_old = [q for i, q in enumerate(queries) if (i + 0.37) / n_q < 0.55]
    near_new = [q for i, q in enumerate(queries) if (i + 0.37) / n_q > 0.6]
    return old, new, near_old, near_new


def _scores(model, queries, threads: int) -> dict:
    from srcloc import evaluate
    from srcloc.localize import LocalizeConfig

    report = evaluate(
        model,
        queries,
        LocalizeConfig(num_threads=threads),
        progress=False,
        skip_mapping_frames=False,
    )
    return {
        "median_cm": round(float(report.median_t_cm), 2),
        "median_deg": round(float(report.median_r_deg), 2),
        "recall_5cm_5deg": round(float(report.recall(5, 5)), 3),
    }


def _small_room(threads: int) -> None:
    import dataclasses
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
    import _update_room as room
    from srcloc.data import synthetic
    from srcloc.data.labels import grid_world_points
    from srcloc.mapping import map_scene, update_scene
    from srcloc.mapping.update import seen_shares

    frames = room.loop_frames()
    old = map_scene(frames[:12], room.MAP_CONFIG)
    new = frames[13:22:2]
    near_new, near_old = room.between(range(13, 21)), room.between([1, 4, 7, 10])
    for name, max_outside in (("grow the leaves", 1.0), ("build the tree again", 0.0)):
        cfg = dataclasses.replace(room.UPDATE_CONFIG, max_outside=max_outside, num_threads=threads)
        updated = update_scene(old, new, cfg)
        record = updated.info["updates"][-1]
        for where, queries in (("near new", near_new), ("near old", near_old)):
            errors = room.errors_cm_deg(updated, queries)
            cm = ", ".join(f"{e:.1f}" for e in errors[:, 0])
            print(f"{name}: {where}: {room.recall(errors):.3f} within 5 cm / 5 deg; cm {cm}")
        print(f"{name}: outside {record['outside_share']:.3f}, grown {record['grown_leaves']}")
    errors = room.errors_cm_deg(old, near_new)
    print(f"before the update: near new {room.recall(errors):.3f} within 5 cm / 5 deg")
    extractor, tree = old.extractor(), old.tree()
    sets = {
        "the update": new,
        "between old views": room.between([2, 8]),
        "room 1": synthetic.make_frames(5, seed=1, size=room.SIZE, K=room.K_HALF),
        "room 2": synthetic.make_frames(5, seed=2, size=room.SIZE, K=room.K_HALF),
    }
    for name, views in sets.items():
        feats = [extractor.extract(f.image) for f in views]
        shares = seen_shares(
            old.bank, tree, feats, [grid_world_points(f) for f in views], room.UPDATE_CONFIG
        )
        print(f"seen shares, {name}: " + ", ".join(f"{x:.3f}" for x in shares))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--data", help="a frames folder of at least 35 frames")
    where.add_argument("--synthetic", type=int, metavar="SEED", help="the synthetic room")
    where.add_argument("--small-room", action="store_true", help="the test's small room")
    parser.add_argument("--steps", type=int, nargs="+", default=[300], help="update steps")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", help="write the rows to this file too")
    args = parser.parse_args()
    if args.small_room:
        _small_room(args.threads)
        return

    from srcloc.bench.tables import cpu_name
    from srcloc.mapping import MapConfig, UpdateConfig, map_scene, update_scene

    old, new, near_old, near_new = _split(args)
    config = MapConfig(num_threads=args.threads, progress=False)
    rows = []
    old_model = map_scene(old, config)
    all_model = map_scene(old + new, config)
    full_s = all_model.info["timings"]["total_s"]
    models = [("old part only", old_model, old_model.info["timings"]["total_s"], None)]
    for steps in args.steps:
        updated = update_scene(
            old_model,
            new,
            UpdateConfig(steps=steps, num_threads=args.threads, progress=False),
        )
        record = updated.info["updates"][-1]
        models.append(
            (f"old + update ({steps} steps)", updated, record["timings"]["total_s"], record)
        )
    models.append(("all frames at once", all_model, full_s, None))
    for name, model, seconds, record in models:
        row = {
            "model": name,
            "seconds": round(seconds, 1),
            "share_of_full_mapping": round(seconds / full_s, 3),
            "near_old": _scores(model, near_old, args.threads),
            "near_new": _scores(model, near_new, args.threads),
        }
        if record is not None:
            row["update"] = {
                k: record[k]
                for k in ("outside_share", "reach_m", "grown_leaves", "seen_shares", "timings")
            }
        rows.append(row)
        print(json.dumps(row), flush=True)
    summary = {
        "scene": args.data or f"synthetic:{args.synthetic}",
        "cpu": cpu_name(),
        "threads": args.threads,
        "frames": {
            "old": len(old),
            "new": len(new),
            "near_old": len(near_old),
            "near_new": len(near_new),
        },
        "rows": rows,
    }
    print(f"{summary['scene']} on {summary['cpu']}, {args.threads} threads")
    print("| model | s | share of full | near old cm / deg / recall | near new cm / deg / recall |")
    for r in rows:
        o, n = r["near_old"], r["near_new"]
        print(
            f"| {r['model']} | {r['seconds']} | {r['share_of_full_mapping']:.2f} | "
            f"{o['median_cm']} / {o['median_deg']} / {o['recall_5cm_5deg']:.3f} | "
            f"{n['median_cm']} / {n['median_deg']} / {n['recall_5cm_5deg']:.3f} |"
        )
    if args.json:
        from srcloc.fileio import atomic_write

        with atomic_write(args.json, "w") as f:
            json.dump(summary, f, indent=2)


if __name__ == "__main__":
    main()
