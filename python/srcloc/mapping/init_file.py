"""Classifier initialisation files (written by :func:`srcloc.mapping.reptile`, read through
``MapConfig.init_path``): a torch archive holding a magic string, a format version, the
state dict and free-form info."""

from __future__ import annotations

import io
import os
from pathlib import Path

import torch

from srcloc.errors import ModelFileError

INIT_MAGIC = "srcloc-classifier-init"
INIT_FORMAT_VERSION = 1


def load_init(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The state dict of an initialisation file; :class:`ModelFileError` if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such initialisation file")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for damaged archives
        raise ModelFileError(f"{path}: corrupt or truncated initialisation file ({exc})") from exc
    if not isinstance(d, dict) or d.get("magic") != INIT_MAGIC:
        raise ModelFileError(f"{path}: not a srcloc classifier initialisation file")
    if int(d.get("format_version", 0)) > INIT_FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: initialisation format {d.get('format_version')} is newer than this "
            f"srcloc reads ({INIT_FORMAT_VERSION})"
        )
    return dict(d["state"])


def save_init(state: dict[str, torch.Tensor], path: str | os.PathLike, info: dict | None = None):
    """Write a classifier initialisation (e.g. from :func:`reptile`) atomically."""
    from srcloc.fileio import atomic_write

    buf = io.BytesIO()
    torch.save(
        {
            "magic": INIT_MAGIC,
            "format_version": INIT_FORMAT_VERSION,
            "state": {k: v.detach().cpu() for k, v in state.items()},
            "info": dict(info or {}),
        },
        buf,
    )
    with atomic_write(path, "wb") as f:
        f.write(buf.getbuffer())


__all__ = ["INIT_FORMAT_VERSION", "INIT_MAGIC", "load_init", "save_init"]
