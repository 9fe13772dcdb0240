"""The arguments of every ``srcloc`` subcommand: one function a subcommand adds them to a
parser, and :data:`SUBCOMMANDS`, the table :func:`srcloc.cli.build_parser` builds from.
Running them is :mod:`srcloc.cli.commands` (one scene) and :mod:`srcloc.cli.many` (many
scenes)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

# Subcommand name -> (one-line help, function adding its arguments).
Builder = Callable[[argparse.ArgumentParser], None]


def _seed_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


def _threads_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=int, help="CPU threads (default: all)")


def _steps_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, help="classifier training steps (default: MapConfig)")


def _common_args(p: argparse.ArgumentParser) -> None:
    _seed_arg(p)
    _threads_arg(p)


def _map_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="dataset spec: frames:DIR, 7scenes:ROOT/SCENE, ace:DIR, ...")
    p.add_argument("--shots", type=int, default=20, help="number of mapping frames (default 20)")
    p.add_argument("-o", "--output", required=True, help="scene model file to write")
    _steps_arg(p)
    p.add_argument("--init", help="classifier initialisation file from `srcloc pretrain`")
    _common_args(p)


def _update_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="scene model file (.srcloc) to add frames to")
    p.add_argument("dataset", help="dataset spec of the frames to add: frames:DIR, ace:DIR, ...")
    p.add_argument("-o", "--output", required=True, help="updated scene model file to write")
    p.add_argument(
        "--shots", type=int, help="add this many frames spread over the spec (default: all)"
    )
    p.add_argument(
        "--steps", type=int, help="classifier fine-tuning steps (default: UpdateConfig's)"
    )
    p.add_argument("--force", action="store_true", help="add frames that look like another scene's")
    _common_args(p)


def _localize_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "paths",
        nargs="+",
        metavar="PATH",
        help="a scene model file (.srcloc) then query images; with --images: model files",
    )
    p.add_argument(
        "--images", nargs="+", help="query images, localized in whichever model accepts them"
    )
    p.add_argument(
        "--sequence",
        action="store_true",
        help="the images are a video's frames, in order: each is tracked from the previous "
        "ones' poses and relocalized only where tracking fails (one model)",
    )
    p.add_argument(
        "--min-confidence",
        type=float,
        help="reject poses below this confidence (default: LocalizeConfig's)",
    )
    p.add_argument(
        "--intrinsics",
        required=True,
        help="the query camera's intrinsics file: a 3x3 K or one focal length",
    )
    _common_args(p)


def _eval_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="scene model file (.srcloc)")
    p.add_argument("dataset", help="dataset spec of the query frames (its test split)")
    p.add_argument(
        "-o", "--output", help="folder for report.json, report.csv, cameras.png, coverage.png"
    )
    _common_args(p)


def _pretrain_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("datasets", nargs="+", help="dataset specs of the pre-training scenes")
    p.add_argument("-o", "--output", required=True, help="initialisation file to write")
    p.add_argument("--shots", type=int, default=20, help="frames per scene (default 20)")
    p.add_argument("--outer-steps", type=int, default=300, help="Reptile outer steps")
    _common_args(p)


def _scene_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--scene",
        choices=["room", "outdoor"],
        default="room",
        help=f"{what}: room (the synthetic room, the default) or outdoor (a courtyard of "
        "buildings seen from 5 to 60 m)",
    )


def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", help='a real "frames" folder instead of the synthetic scene')
    _scene_arg(p, "the synthetic scene")
    p.add_argument("-o", "--output", default="srcloc-demo", help="output folder (srcloc-demo)")
    _common_args(p)


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "what",
        nargs="?",
        choices=["all", "mapping", "viewpoints", "temporal", "sequence"],
        default="all",
        help="all: every stage beside the baselines (default); mapping: map_scene wall time "
        "on --frames frames of the synthetic room and of --data, with the accuracy reached; "
        "viewpoints: synthetic rooms (--seeds) queried from views displaced off the mapping "
        "walk; temporal: each --data folder mapped from its first half, queried on its "
        "second, beside the baselines; sequence: videos (a synthetic walk at 30 fps with a "
        "cut, each --data folder) localized frame by frame alone and tracked",
    )
    p.add_argument(
        "--data",
        nargs="+",
        help='a real "frames" folder instead of the synthetic scene (`bench mapping`: '
        "one or more, mapped beside the synthetic room)",
    )
    p.add_argument("--frames", type=int, default=20, help="mapping frames of `bench mapping`")
    p.add_argument(
        "--queries",
        type=int,
        help="query frames (default 20; `bench viewpoints`: per displacement; `bench "
        "sequence`: the synthetic video's, default 40)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        help="scenes of `bench viewpoints` (rooms: 0 3; outdoor: 1, as 0 chose its settings)",
    )
    _scene_arg(p, "`bench viewpoints`'s scenes")
    p.add_argument(
        "--degrade",
        nargs="+",
        choices=["none", "queries", "mapping", "both"],
        default=["none"],
        help="`bench viewpoints`: which frames look like a real RGB-D camera's (depth noise and "
        "holes, RGB/depth time offset, blur, exposure, JPEG), one table block each: none "
        "(clean renders, the default), queries, mapping or both",
    )
    p.add_argument(
        "--no-peer",
        action="store_true",
        help="`bench viewpoints`: srcloc's rows only, without the HLoc-style peer's",
    )
    p.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2], help="thread counts to time (default 1 2)"
    )


def _export_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="scene model file (.srcloc)")
    p.add_argument("-o", "--output", required=True, help="export folder to write (.srcnative)")


def _extractor_study_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("folders", nargs="+", help='"frames" folders with posed RGB-D sequences')
    p.add_argument(
        "--extractors",
        nargs="+",
        default=["aliked-n16", "aliked-n16-random"],
        help="registry names, aliked-n16-random (the floor), aliked-n16-fullres (slow peer)",
    )
    p.add_argument("--gaps", nargs="+", type=int, default=[10, 25], help="frame gaps (10 25)")
    p.add_argument("--pairs", type=int, default=8, help="frame pairs per gap (default 8)")
    p.add_argument("--radius-m", type=float, default=0.1, help="match radius (default 0.1 m)")
    _threads_arg(p)


def _cluster_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--address",
        help="Ray cluster to join: auto, HOST:PORT or ray://HOST:PORT "
        "(default: start a local Ray on this machine)",
    )
    p.add_argument(
        "--cpus-per-scene", type=int, default=2, help="CPUs (threads) of each scene's task (2)"
    )


def _map_many_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "datasets",
        nargs="+",
        metavar="SPEC",
        help="dataset specs, one scene each; 7scenes:ROOT and 12scenes:ROOT mean every scene",
    )
    p.add_argument("-o", "--output", required=True, help="folder of <scene>.srcloc and summary")
    p.add_argument("--shots", type=int, help="mapping frames per scene (default: paper's, 20)")
    _steps_arg(p)
    p.add_argument("--force", action="store_true", help="map again scenes that have a model")
    _seed_arg(p)
    _cluster_args(p)


def _eval_many_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("models", help="folder of <scene>.srcloc files from `srcloc map-many`")
    p.add_argument("datasets", nargs="+", metavar="SPEC", help="dataset specs, as for map-many")
    p.add_argument("-o", "--output", required=True, help="folder for reports and summary")
    _seed_arg(p)
    _cluster_args(p)


SUBCOMMANDS: dict[str, tuple[str, Builder]] = {
    "map": ("build a scene model from a few posed RGB-D frames", _map_args),
    "update": ("add posed RGB-D frames to a mapped scene (a map that grows)", _update_args),
    "localize": ("estimate the pose of query images in a mapped scene", _localize_args),
    "eval": ("localize a dataset's query frames and report errors and recalls", _eval_args),
    "pretrain": ("meta-learn a classifier initialisation over several scenes", _pretrain_args),
    "demo": ("map and localize a synthetic scene (no arguments, no network)", _demo_args),
    "bench": ("time each stage against its peers, as a table", _bench_args),
    "extractor-study": (
        "nearest-neighbour precision of grid descriptors between frames (docs/design.md §5)",
        _extractor_study_args,
    ),
    "export": (
        "write a model's networks (ONNX) and arrays for the native query path",
        _export_args,
    ),
    "map-many": ("map many scenes, one Ray task each (local or on a cluster)", _map_many_args),
    "eval-many": ("evaluate the models of `map-many`, one Ray task per scene", _eval_many_args),
}
