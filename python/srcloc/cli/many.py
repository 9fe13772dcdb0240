"""`srcloc map-many` and `srcloc eval-many`: the many-scene commands of :mod:`srcloc.cli`,
parsed by :mod:`srcloc.cli.args` and run by :mod:`srcloc.distributed` (Ray)."""

from __future__ import annotations

import argparse
import sys

from srcloc.cli.output import EXIT_ERROR, emit


def _many_result(args: argparse.Namespace, rows: list) -> int:
    from dataclasses import asdict

    from srcloc.distributed import table

    emit(args, {"scenes": [asdict(r) for r in rows]}, table(rows))
    failed = [r.scene for r in rows if r.status == "failed"]
    if failed:
        print(
            f"srcloc {args.command}: {len(failed)} scene(s) failed: {', '.join(failed)}",
            file=sys.stderr,
        )
    return EXIT_ERROR if failed else 0


def cmd_map_many(args: argparse.Namespace) -> int:
    from srcloc.distributed import map_scenes
    from srcloc.mapping import MapConfig

    overrides = {"steps": args.steps} if args.steps is not None else {}
    rows = map_scenes(
        args.datasets,
        MapConfig(seed=args.seed, **overrides),
        args.output,
        address=args.address,
        cpus_per_scene=args.cpus_per_scene,
        shots=args.shots,
        force=args.force,
        progress=not args.json,
    )
    return _many_result(args, rows)


def cmd_eval_many(args: argparse.Namespace) -> int:
    from srcloc.distributed import evaluate_scenes

    rows = evaluate_scenes(
        args.models,
        args.datasets,
        args.output,
        address=args.address,
        cpus_per_scene=args.cpus_per_scene,
        seed=args.seed,
        progress=not args.json,
    )
    return _many_result(args, rows)
