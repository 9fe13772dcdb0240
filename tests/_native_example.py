"""The native example ``localize_images`` (crates/srcloc_native) built for
tests/test_native.py and benches/native_localize.py (through benches/common.py). It imports
no pytest or conftest, so that the bench can import it too."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

from srcloc.export import onnxruntime_library

ROOT = Path(__file__).resolve().parent.parent


def localize_images() -> tuple[Path, dict[str, str]]:
    """Build the example (cargo, release) and return its path and the environment to run it
    in: this one, with ``ORT_DYLIB_PATH`` naming the onnxruntime wheel's library."""
    subprocess.run(
        [
            "cargo",
            "build",
            "--release",
            "-q",
            "-p",
            "srcloc_native",
            "--example",
            "localize_images",
        ],
        cwd=ROOT,
        check=True,
    )
    meta = subprocess.run(
        ["cargo", "metadata", "--format-version", "1", "--no-deps"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    binary = Path(json.loads(meta.stdout)["target_directory"]) / "release/examples/localize_images"
    return binary, {**os.environ, "ORT_DYLIB_PATH": str(onnxruntime_library())}
