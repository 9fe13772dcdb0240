"""The ``srcloc`` command line (the ``srcloc`` script, ``python -m srcloc`` and
``python -m srcloc.cli``): :mod:`srcloc.cli.commands` builds the parser from
:mod:`srcloc.cli.args` and runs the one-scene commands, :mod:`srcloc.cli.many` the
many-scene ones; both answer through :mod:`srcloc.cli.output`."""

from srcloc.cli.commands import build_parser, main

__all__ = ["build_parser", "main"]
