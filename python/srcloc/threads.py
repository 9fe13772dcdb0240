"""`torch_threads`: the one way srcloc sets torch's intra-op thread count, restored after."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from srcloc.errors import InputError


@contextlib.contextmanager
def torch_threads(num_threads: int | None) -> Iterator[None]:
    """Run the block with torch on ``num_threads`` intra-op threads, then restore the count.

    ``None`` leaves torch's setting as it is. The count is process-global in torch, so a
    library call that set it without restoring would change the caller's later torch work.
    """
    if num_threads is None:
        yield
        return
    if isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1:
        raise InputError(f"num_threads: must be a positive integer or None, got {num_threads!r}")
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


__all__ = ["torch_threads"]
