"""The two baselines srcloc's accuracy is reported beside, both on the same few mapping frames.

- :func:`nearest_frame_baseline` (:mod:`~srcloc.baselines.nearest_frame`): the pose of the
  mapping frame whose global image descriptor is the most similar to the query's;
- :func:`hloc_baseline` (:mod:`~srcloc.baselines.hloc`): the HLoc-style pipeline (ALIKED,
  retrieval, LightGlue, depth-lifted matches, PoseLib's LO-RANSAC PnP).

:mod:`~srcloc.baselines.features` holds the ALIKED / LightGlue / retrieval parts they share
and :mod:`~srcloc.baselines.pnp_peers` the PoseLib calls (PoseLib is optional). Results are
:class:`BaselineResult` objects carrying ``cam_to_world`` (None when no pose was found), the
inlier count and per-stage times in ms.
"""

from srcloc.baselines.features import (
    GLOBAL_POOLINGS,
    ImageFeatures,
    extract_features,
    lightglue_weights_path,
    load_aliked,
    load_lightglue,
    match_features,
    pool_global,
    retrieve,
)
from srcloc.baselines.hloc import HlocBaseline, HlocConfig, hloc_baseline
from srcloc.baselines.nearest_frame import nearest_frame_baseline
from srcloc.baselines.pnp_peers import import_poselib, opencv_pnp, poselib_camera, poselib_pnp
from srcloc.baselines.result import BaselineResult

__all__ = [
    "GLOBAL_POOLINGS",
    "BaselineResult",
    "HlocBaseline",
    "HlocConfig",
    "ImageFeatures",
    "extract_features",
    "hloc_baseline",
    "import_poselib",
    "lightglue_weights_path",
    "load_aliked",
    "load_lightglue",
    "match_features",
    "nearest_frame_baseline",
    "opencv_pnp",
    "pool_global",
    "poselib_camera",
    "poselib_pnp",
    "retrieve",
]
