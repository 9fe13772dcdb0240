"""Atomic file writes: a failure or Ctrl-C never leaves a half-written file behind."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from srcloc.errors import InputError


def writable_parent(path: str | os.PathLike, what: str) -> Path:
    """`path` as a Path whose folder exists, else an InputError naming `what`: checked
    before the work whose result goes there, so that a mistyped folder does not cost the
    minutes of a mapping and end in a traceback."""
    target = Path(path)
    if not target.parent.is_dir():
        raise InputError(f"{what}: the folder {target.parent} does not exist")
    return target


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", **open_kwargs) -> Iterator[IO]:
    """Open a temp file beside `path`; rename it over `path` only if the block succeeds."""
    target = writable_parent(path, str(path))
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode, **open_kwargs) as out:
            yield out
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
