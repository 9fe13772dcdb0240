"""Dataset readers: folders on disk to lists of `Frame`s, validated up front, loaded lazily.

Every reader checks the whole set before returning (files present, image/depth headers
readable and of the right size, poses rigid, sets consistent), so a broken file fails in
milliseconds with a DataError naming it, not an hour into mapping. With ``skip_bad=True`` bad
frames are left out instead and listed in the returned list's ``.skipped``.

One layout a module: :mod:`~.frames_folder` (:func:`read_frames`), :mod:`~.seven_scenes`,
:mod:`~.twelve_scenes`, :mod:`~.cambridge`, :mod:`~.ace`, and the formats users capture in:
:mod:`~.colmap` (:func:`read_colmap`), :mod:`~.nerfstudio` (:func:`read_nerfstudio`),
:mod:`~.scannet` (:func:`read_scannet`), :mod:`~.tum` (:func:`read_tum`); :mod:`~.build`
holds what they share.
"""

from srcloc.data.readers.ace import AceLayout
from srcloc.data.readers.build import (
    DepthCamera,
    load_intrinsics_file,
    pose_from_centre_quaternion,
)
from srcloc.data.readers.cambridge import CAMBRIDGE_FOCAL, CAMBRIDGE_SIZE, Cambridge
from srcloc.data.readers.colmap import read_colmap
from srcloc.data.readers.frames_folder import read_frames
from srcloc.data.readers.nerfstudio import NERFSTUDIO_DEPTH_UNIT_M, read_nerfstudio
from srcloc.data.readers.scannet import read_scannet
from srcloc.data.readers.seven_scenes import (
    SEVEN_SCENES_DEPTH_TO_RGB,
    SEVEN_SCENES_FEW_SHOT,
    SEVEN_SCENES_K_DEPTH,
    SEVEN_SCENES_K_RGB,
    SevenScenes,
)
from srcloc.data.readers.tum import TUM_DEFAULT_K, TUM_DEPTH_SCALE, read_tum
from srcloc.data.readers.twelve_scenes import TWELVE_SCENES_FOCAL, TwelveScenes
from srcloc.geometry import scale_intrinsics

__all__ = [
    "CAMBRIDGE_FOCAL",
    "CAMBRIDGE_SIZE",
    "NERFSTUDIO_DEPTH_UNIT_M",
    "SEVEN_SCENES_DEPTH_TO_RGB",
    "SEVEN_SCENES_FEW_SHOT",
    "SEVEN_SCENES_K_DEPTH",
    "SEVEN_SCENES_K_RGB",
    "TUM_DEFAULT_K",
    "TUM_DEPTH_SCALE",
    "TWELVE_SCENES_FOCAL",
    "AceLayout",
    "Cambridge",
    "DepthCamera",
    "SevenScenes",
    "TwelveScenes",
    "load_intrinsics_file",
    "pose_from_centre_quaternion",
    "read_colmap",
    "read_frames",
    "read_nerfstudio",
    "read_scannet",
    "read_tum",
    "scale_intrinsics",
]
