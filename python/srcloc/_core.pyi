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

MAX_CANDIDATES: int  # candidates per pixel the RANSAC takes (ransac_core::MAX_CANDIDATES)

def ransac_defaults() -> dict[str, object]:
    """``ransac_core::RansacOptions::default()`` under srcloc.pnp.ransac's keyword names."""

def pnp_estimate(
    pixels_N2: npt.ArrayLike,
    candidates: npt.ArrayLike,
    K_33: npt.ArrayLike,
    options: dict[str, object],
    cam_from_world: npt.ArrayLike | None = None,
) -> dict[str, object]:
    """srcloc.pnp.ransac, or with cam_from_world srcloc.pnp.refine; options: its keywords."""

def pnp_synthetic_problem(options: dict[str, object]) -> dict[str, np.ndarray]:
    """Synthetic room problem; ``options``: every keyword of srcloc.pnp.synthetic_problem."""

# --- matching (crates/srcloc_py/src/matching.rs over crates/descriptor_bank) ---

def match_in_leaves(
    query_NC: npt.ArrayLike,
    leaf_N: npt.ArrayLike,
    bank_MC: npt.ArrayLike,
    leaf_starts: npt.ArrayLike,
) -> npt.NDArray[np.int64]:
    """(N,) bank row of the largest dot product in each pixel's leaf, -1 for none."""

def match_projected(
    query_HWC: npt.ArrayLike,
    bank_MC: npt.ArrayLike,
    points_M3: npt.ArrayLike,
    K_33: npt.ArrayLike,
    cam_from_world: npt.ArrayLike,
    stride_px: float,
    radius_cells: int,
) -> npt.NDArray[np.int64]:
    """(H * W,) bank row matched to each query cell among those the pose projects near it."""

# --- the query after the networks (crates/srcloc_py/src/{options,query}.rs over
# crates/query_core); wrapped by srcloc.localize and srcloc.confidence ---

GRID_STRIDE: int
MIN_QUERY_SIDE_PX: int

def localize_defaults() -> dict[str, object]:
    """``query_core::LocalizeOptions::default()`` under LocalizeConfig's field names."""

def check_localize_config(config: object) -> None:
    """Raise the InputError of a LocalizeConfig's first bad field (bf16 aside)."""

class QueryScene:
    """The arrays a model's queries are localized against, converted once."""

    def __init__(
        self,
        leaf_candidates_LQ3: npt.ArrayLike,
        bank_codes_MK: npt.ArrayLike | None = None,
        bank_basis_CK: npt.ArrayLike | None = None,
        bank_points_M3: npt.ArrayLike | None = None,
        bank_leaf_starts: npt.ArrayLike | None = None,
        bank_fine_MC: npt.ArrayLike | None = None,
        fine_stride_px: int = 0,
    ) -> None: ...
    @property
    def n_leaves(self) -> int: ...

def localize_grid(
    scene: QueryScene,
    features_CHW: npt.ArrayLike,
    leaf_N: npt.ArrayLike,
    prob_N: npt.ArrayLike,
    K_33: npt.ArrayLike,
    config: object,
    fine_HWC: npt.ArrayLike | None = None,
    fine_stride_px: int = 0,
) -> dict[str, object]:
    """The pose of one query from its network outputs; keys as srcloc.localize.Localization."""

def track_fine(
    scene: QueryScene,
    fine_HWC: npt.ArrayLike,
    fine_stride_px: int,
    K_33: npt.ArrayLike,
    config: object,
    prior_cam_to_world: npt.ArrayLike,
) -> dict[str, object]:
    """One video frame's pose from a prior and its fine map alone (query_core::track); keys
    as srcloc.localize.Localization."""

def sample_fine_map(
    fine_HWC: npt.ArrayLike, stride_px: int, pixels_N2: npt.ArrayLike
) -> npt.NDArray[np.float32]:
    """(N, C) a fine map's unit vectors bilinearly sampled at image pixels (u, v)."""

def decode_bank_rows(codes_MK: npt.ArrayLike, basis_CK: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """(M, C) unit descriptors of a bank's int8 codes in its orthonormal basis."""

def confidence_calibration() -> dict[str, object]:
    """The fitted calibrations: features, coefficients, projected_*, track_*, spread_blocks."""

def confidence_features(
    evidence: dict[str, float],
) -> tuple[list[float], list[float], list[float]]:
    """FEATURES, PROJECTED_FEATURES and TRACK_FEATURES of an evidence dict, in order."""

def confidence_of(evidence: dict[str, float]) -> tuple[float, float, float]:
    """The match refinement's, the projected match's and the tracked step's probabilities of
    an evidence dict."""

# --- kernels (crates/srcloc_py/src/kernels.rs over crates/nn_kernels) --------------------------

def selu_(values: npt.NDArray[np.float32], num_threads: int) -> None:
    """SELU in place over a C-contiguous, writeable float32 array (the extractor's gate)."""
