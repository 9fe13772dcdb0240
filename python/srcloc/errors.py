"""The srcloc error hierarchy.

Every error srcloc raises on purpose is a :class:`SrclocError`. Errors caused by bad input
(a wrong shape, a missing file, a bad option) also subclass :class:`ValueError`, so callers
that already catch ``ValueError`` keep working. The Rust glue (``srcloc._core``) raises these
same classes: each core error variant maps to one of them.
"""


class SrclocError(Exception):
    """Base class of every error srcloc raises on purpose."""


class InputError(SrclocError, ValueError):
    """An argument has the wrong shape, dtype, value or range; the message names it."""


class DataError(InputError):
    """A dataset file is missing, unreadable or inconsistent; the message names the file."""


class ModelFileError(SrclocError):
    """A model or tree file is corrupt, truncated, of another format or of a newer version."""


__all__ = ["SrclocError", "InputError", "DataError", "ModelFileError"]
