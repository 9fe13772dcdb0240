"""`augment_frame`: a randomly warped copy of a mapping frame that is still a valid camera."""

from __future__ import annotations

import math

import numpy as np

from srcloc.mapping.config import MapConfig


def augment_frame(frame, rng: np.random.Generator, cfg: MapConfig, name: str):
    """A random similarity-warped, brightness-shifted copy of ``frame`` as a valid camera.

    Scaling by ``s`` and rotating by ``θ`` about the principal point is the image of the same
    scene seen by a camera with focal ``s·f`` rotated by ``θ`` about its optical axis, so the
    warped depth (nearest neighbour: no mixed depths at edges) with that camera's ``K`` and
    pose labels the new view exactly. (Exact for ``fx == fy``; near-exact otherwise.) Draws
    ``s`` from ``cfg.scale_range``, ``θ`` within ±``cfg.rotation_deg`` degrees and a grey
    level shift within ±``cfg.brightness``, in that order, from ``rng``.
    """
    import cv2

    from srcloc.data import Frame

    s = float(rng.uniform(*cfg.scale_range))
    theta = math.radians(float(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg)))
    delta = float(rng.uniform(-cfg.brightness, cfg.brightness))
    K = frame.K
    c = np.array([K[0, 2], K[1, 2]])
    R2 = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    A = np.concatenate([s * R2, (c - s * R2 @ c)[:, None]], axis=1)
    h, w = frame.size
    image = cv2.warpAffine(frame.image, A, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
    image = np.clip(image.astype(np.float32) + delta, 0, 255).astype(np.uint8)
    depth = cv2.warpAffine(
        frame.depth,
        A,
        (w, h),
        flags=cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    K_new = K.copy()
    K_new[0, 0] *= s
    K_new[1, 1] *= s
    K_new[0, 1] *= s
    R3 = np.eye(4)
    R3[:2, :2] = R2
    # New camera coordinates X' = R3 X, so cam_to_world' = cam_to_world · R3ᵀ.
    return Frame(image, depth, K_new, frame.cam_to_world @ R3.T, name)


__all__ = ["augment_frame"]
