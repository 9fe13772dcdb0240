"""The one-to-one PnP-RANSAC peers of :func:`srcloc.pnp.ransac`: PoseLib and OpenCV.

Both return ``cam_from_world`` (4, 4, world → camera). PoseLib is an optional dependency
(``pip install poselib``, also in the ``test`` extra): it is imported inside the functions
that need it, so srcloc itself runs without it.
"""

from __future__ import annotations

import numpy as np

from srcloc.errors import SrclocError


def import_poselib():
    """The ``poselib`` module, or a one-line :class:`SrclocError` saying how to install it."""
    try:
        import poselib
    except ImportError as exc:
        raise SrclocError(
            "poselib: not installed; the PoseLib peers need it (pip install 'poselib>=2.0')"
        ) from exc
    return poselib


def poselib_camera(K_33: np.ndarray, size_wh: tuple[int, int]) -> dict:
    """PoseLib's camera dict of a pinhole ``K_33`` for images of ``size_wh`` (width, height) px."""
    return {
        "model": "PINHOLE",
        "width": int(size_wh[0]),
        "height": int(size_wh[1]),
        "params": [float(K_33[0, 0]), float(K_33[1, 1]), float(K_33[0, 2]), float(K_33[1, 2])],
    }


def poselib_pnp(
    pixels_N2: np.ndarray,
    points_N3: np.ndarray,
    K_33: np.ndarray,
    size_wh: tuple[int, int],
    ransac: dict,
) -> tuple[np.ndarray, int]:
    """PoseLib's LO-RANSAC absolute pose with PoseLib's ``ransac`` options (e.g.
    ``max_reproj_error`` in px, ``seed``, ``min_iterations``) and its default refinement.

    Returns (4, 4) ``cam_from_world`` (world → camera) and the inlier count.
    """
    poselib = import_poselib()
    pose, info = poselib.estimate_absolute_pose(
        pixels_N2, points_N3, poselib_camera(K_33, size_wh), ransac, {}
    )
    cam_from_world = np.eye(4)
    cam_from_world[:3, :4] = pose.Rt
    return cam_from_world, int(info.get("num_inliers", 0))


def opencv_pnp(
    pixels_N2: np.ndarray,
    points_N3: np.ndarray,
    K_33: np.ndarray,
    flags: int,
    *,
    iterations: int,
    threshold_px: float,
) -> np.ndarray | None:
    """OpenCV's ``solvePnPRansac`` with minimal solver / RANSAC variant ``flags`` (e.g.
    ``cv2.SOLVEPNP_AP3P``, ``cv2.USAC_DEFAULT``): ``cam_from_world`` or None (no pose)."""
    import cv2

    ok, rvec, tvec, _ = cv2.solvePnPRansac(
        points_N3,
        pixels_N2,
        K_33,
        None,
        iterationsCount=iterations,
        reprojectionError=threshold_px,
        confidence=0.999,
        flags=flags,
    )
    if not ok:
        return None
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = cv2.Rodrigues(rvec)[0]
    cam_from_world[:3, 3] = np.ravel(tvec)
    return cam_from_world


__all__ = ["import_poselib", "opencv_pnp", "poselib_camera", "poselib_pnp"]
