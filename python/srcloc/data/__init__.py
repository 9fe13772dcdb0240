"""Everything between dataset files on disk and training tensors (docs/design.md §1, §3, §4).

Readers return lists of :class:`Frame` (pixels loaded lazily, the whole set validated up
front); :mod:`~srcloc.data.fusion` fuses depth into a world point cloud,
:mod:`~srcloc.data.labels` labels the 1/8 pixel grid with partition-tree paths,
:mod:`~srcloc.data.synthetic` renders a textured room for tests and demos and
:mod:`~srcloc.data.degrade` makes such renders look like a real RGB-D camera's frames.
"""

from srcloc.data.frame import Frame, FrameList, few_shot
from srcloc.data.readers import (
    AceLayout,
    Cambridge,
    DepthCamera,
    SevenScenes,
    TwelveScenes,
    read_colmap,
    read_frames,
    read_nerfstudio,
    read_scannet,
    read_tum,
)

__all__ = [
    "AceLayout",
    "Cambridge",
    "DepthCamera",
    "Frame",
    "FrameList",
    "SevenScenes",
    "TwelveScenes",
    "few_shot",
    "read_colmap",
    "read_frames",
    "read_nerfstudio",
    "read_scannet",
    "read_tum",
]
