"""srcloc: few-shot visual localization by scene region classification."""

import os

# On hosts that time-slice their vCPUs, OpenMP's default spin-waiting makes 2-thread
# torch/sklearn several times slower than 1 thread (docs/measurements.md, "Threads"); this
# must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from srcloc import _core, partition, pnp  # noqa: E402
from srcloc.errors import (  # noqa: E402
    DataError,
    InputError,
    ModelFileError,
    SrclocError,
)

__version__ = _core.__version__

__all__ = [
    "DataError",
    "InputError",
    "ModelFileError",
    "SrclocError",
    "__version__",
    "partition",
    "pnp",
]

# The pipeline entry points load torch; import them on first use so `import srcloc` stays fast.
_LAZY = {
    "MapConfig": "srcloc.mapping",
    "map_scene": "srcloc.mapping",
    "UpdateConfig": "srcloc.mapping",
    "update_scene": "srcloc.mapping",
    "SceneModel": "srcloc.scene_model",
    "evaluate": "srcloc.evaluation",
    "Localization": "srcloc.localize",
    "LocalizeConfig": "srcloc.localize",
    "SceneSet": "srcloc.scene_set",
}
_LAZY_MODULES = {"data", "localize", "mapping", "models", "evaluation", "baselines"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _LAZY_MODULES:
        import importlib

        return importlib.import_module(f"srcloc.{name}")
    raise AttributeError(f"module 'srcloc' has no attribute {name!r}")
