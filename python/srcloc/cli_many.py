"""`srcloc map-many` and `srcloc eval-many`: the many-scene commands of :mod:`srcloc.cli`,
parsed here and run by :mod:`srcloc.distributed` (Ray)."""

from __future__ import annotations

import argparse
import sys

from srcloc.cli_output import EXIT_ERROR, emit


def _cluster_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--address",
        help="Ray cluster to join: auto, HOST:PORT or ray://HOST:PORT "
        "(default: start a local Ray on this machine)",
    )
    p.add_argument(
        "--cpus-per-scene", type=int, default=2, help="CPUs (threads) of each scene's task (2)"
    )


def map_many_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "datasets",
        nargs="+",
        metavar="SPEC",
        help="dataset specs, one scene each; 7scenes:ROOT and 12scenes:ROOT mean every scene",
    )
    p.add_argument("-o", "--output", required=True, help="folder of <scene>.srcloc and summary")
    p.add_argument("--shots", type=int, help="mapping frames per scene (default: paper's, 20)")
    p.add_argument("--steps", type=int, help="classifier training steps (default: MapConfig)")
    p.add_argument("--force", action="store_true", help="map again scenes that have a model")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    _cluster_args(p)


def eval_many_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("models", help="folder of <scene>.srcloc files from `srcloc map-many`")
    p.add_argument("datasets", nargs="+", metavar="SPEC", help="dataset specs, as for map-many")
    p.add_argument("-o", "--output", required=True, help="folder for reports and summary")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    _cluster_args(p)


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
