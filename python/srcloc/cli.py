"""The ``srcloc`` command line. It only parses arguments and calls the pipeline modules."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

import srcloc
from srcloc.errors import NotImplementedYetError, SrclocError

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

# Subcommand name -> (one-line help, function adding its arguments).
Builder = Callable[[argparse.ArgumentParser], None]


def _map_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="dataset spec: frames:DIR, 7scenes:ROOT/SCENE, ace:DIR, ...")
    p.add_argument("--shots", type=int, default=20, help="number of mapping frames (default 20)")
    p.add_argument("-o", "--output", required=True, help="scene model file to write")


def _localize_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="scene model file (.srcloc)")
    p.add_argument("images", nargs="+", help="query images")
    p.add_argument("--intrinsics", help="camera-intrinsics.txt (3x3) of the query camera")


def _eval_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="scene model file (.srcloc)")
    p.add_argument("dataset", help="dataset spec of the query frames")


def _pretrain_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("datasets", nargs="+", help="dataset specs of the pre-training scenes")
    p.add_argument("-o", "--output", required=True, help="initialisation file to write")


def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", help='a real "frames" folder instead of the synthetic scene')


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", nargs="?", default="all", help="ransac | partition | mapping | all")


SUBCOMMANDS: dict[str, tuple[str, Builder]] = {
    "map": ("build a scene model from a few posed RGB-D frames", _map_args),
    "localize": ("estimate the pose of query images in a mapped scene", _localize_args),
    "eval": ("localize a dataset's query frames and report errors and recalls", _eval_args),
    "pretrain": ("meta-learn a classifier initialisation over several scenes", _pretrain_args),
    "demo": ("map and localize a synthetic scene (no arguments, no network)", _demo_args),
    "bench": ("time each stage against its peers, as a table", _bench_args),
}


def _not_implemented(name: str) -> Callable[[argparse.Namespace], int]:
    def run(_args: argparse.Namespace) -> int:
        raise NotImplementedYetError(f"srcloc {name}: not implemented yet")

    return run


def _commands() -> dict[str, Callable[[argparse.Namespace], int]]:
    """The implemented subcommands; the rest say so instead of pretending."""
    return {name: _not_implemented(name) for name in SUBCOMMANDS}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="srcloc",
        description="Few-shot visual localization by scene region classification.",
    )
    parser.add_argument("--version", action="version", version=f"srcloc {srcloc.__version__}")
    parser.add_argument("--json", action="store_true", help="print results as JSON")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (help_text, add_args) in SUBCOMMANDS.items():
        add_args(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _commands()[args.command](args)
    except NotImplementedYetError as e:
        print(f"srcloc: {e}", file=sys.stderr)
        return EXIT_USAGE
    except SrclocError as e:
        print(f"srcloc {args.command}: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"srcloc {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
