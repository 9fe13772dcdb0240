"""Type stub of the Rust extension ``srcloc._core`` (crates/srcloc_py)."""

import numpy as np
import numpy.typing as npt

__version__: str

def project_points(
    points_N3: npt.ArrayLike, K_33: npt.ArrayLike, cam_from_world: npt.ArrayLike
) -> npt.NDArray[np.float64]:
    """(N, 2) pixels of world points; NaN rows for points behind the camera."""

def raise_core_error(core: str, variant: str) -> None:
    """Raise the Python exception that a core error variant maps to (for tests)."""
