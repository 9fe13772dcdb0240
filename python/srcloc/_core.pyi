"""Type stub of the Rust extension ``srcloc._core`` (crates/srcloc_py)."""

import numpy as np
import numpy.typing as npt

__version__: str

def project_points(
    points_N3: npt.ArrayLike, K_33: npt.ArrayLike, cam_from_world: npt.ArrayLike
) -> npt.NDArray[np.float64]:
    """(N, 2) pixels of world points; NaN rows for points behind the camera."""

# --- partition (crates/srcloc_py/src/partition.rs over crates/kmeans_tree) ---------------------

class PartitionTree:
    """Hierarchical K-Means scene partition; wrapped by ``srcloc.partition.PartitionTree``."""

    @staticmethod
    def build(
        points_P3: npt.ArrayLike,
        branching: list[int],
        leaf_centers: int,
        seed: int,
        weights: npt.ArrayLike | None = None,
        voxel_m: float | None = None,
        num_threads: int | None = None,
    ) -> PartitionTree: ...
    @staticmethod
    def load(path: str) -> PartitionTree: ...
    def save(self, path: str) -> None: ...
    def to_bytes(self) -> bytes: ...
    @staticmethod
    def from_bytes(data: bytes) -> PartitionTree: ...
    @property
    def branching(self) -> list[int]: ...
    @property
    def n_leaves(self) -> int: ...
    @property
    def q(self) -> int: ...
    @property
    def seed(self) -> int: ...
    @property
    def level_inertia(self) -> list[float]: ...
    def leaf_of(self, points_P3: npt.ArrayLike, exact: bool = False) -> npt.NDArray[np.int64]: ...
    def path_of(self, points_P3: npt.ArrayLike) -> npt.NDArray[np.int64]: ...
    @property
    def leaf_id_table(self) -> npt.NDArray[np.int64]: ...
    @property
    def leaf_candidates(self) -> npt.NDArray[np.float64]: ...
    @property
    def candidate_counts(self) -> npt.NDArray[np.int64]: ...
    @property
    def leaf_point_counts(self) -> npt.NDArray[np.int64]: ...
    @property
    def leaf_centers(self) -> npt.NDArray[np.float64]: ...
    def level_centers(self, level: int) -> npt.NDArray[np.float64]: ...

# --- pnp (crates/srcloc_py/src/pnp.rs); wrapped by srcloc.pnp ---

def ransac_defaults() -> dict[str, object]:
    """``ransac_core::RansacOptions::default()`` under srcloc.pnp.ransac's keyword names."""

def pnp_ransac(
    pixels_N2: npt.ArrayLike,
    candidates: npt.ArrayLike,
    K_33: npt.ArrayLike,
    hypotheses: int,
    threshold_px: float,
    refine_iters: int,
    seed: int,
    num_threads: int | None,
    soft_px: float,
    max_sample_tries: int,
    local_optimization: int,
    cauchy_px: float,
) -> dict[str, object]:
    """One-to-many PnP-RANSAC; see srcloc.pnp.ransac."""

def pnp_refine(
    pixels_N2: npt.ArrayLike,
    candidates: npt.ArrayLike,
    K_33: npt.ArrayLike,
    cam_from_world: npt.ArrayLike,
    threshold_px: float,
    refine_iters: int,
    soft_px: float,
    num_threads: int | None,
    cauchy_px: float,
) -> dict[str, object]:
    """Pose refinement; see srcloc.pnp.refine."""

def pnp_synthetic_problem(
    seed: int, inlier_ratio: float, q: int, scene_seed: int, noise_px: float
) -> dict[str, np.ndarray]:
    """Synthetic room problem; see srcloc.pnp.synthetic_problem."""

def match_in_leaves(
    query_NC: npt.ArrayLike,
    leaf_N: npt.ArrayLike,
    bank_MC: npt.ArrayLike,
    leaf_starts: npt.ArrayLike,
) -> npt.NDArray[np.int64]: ...
