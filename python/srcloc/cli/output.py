"""What every `srcloc` subcommand shares when it answers: the exit codes and the one way to
print a result (JSON with `--json`, text otherwise). `commands` and `many` both import it."""

from __future__ import annotations

import argparse
import json

EXIT_ERROR = 1
EXIT_INTERRUPTED = 130


def emit(args: argparse.Namespace, payload: dict, text: str) -> None:
    """Print ``payload`` as JSON when ``args.json``, else ``text``."""
    print(json.dumps(payload, indent=2) if args.json else text)


__all__ = ["EXIT_ERROR", "EXIT_INTERRUPTED", "emit"]
