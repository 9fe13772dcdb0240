"""Depth geometry: lifting depth maps to 3D and registering a depth camera into a colour camera."""

from __future__ import annotations

import numpy as np

from srcloc.errors import InputError


def pixel_rays(K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) camera-frame rays K^-1 [u, v, 1] (z = 1), pixel centres at integer (u, v)."""
    H, W = size
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    u = np.arange(W, dtype=np.float64)
    v = np.arange(H, dtype=np.float64)
    rays = np.empty((H, W, 3))
    rays[..., 0] = Kinv[0, 0] * u[None, :] + Kinv[0, 1] * v[:, None] + Kinv[0, 2]
    rays[..., 1] = Kinv[1, 1] * v[:, None] + Kinv[1, 2]
    rays[..., 2] = 1.0
    return rays


def lift(depth_HW: np.ndarray, K: np.ndarray, pixels_N2: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame 3D points of pixels with depth z: z K^-1 [u, v, 1].

    Without `pixels_N2`, every pixel: returns (H, W, 3). With integer `pixels_N2` (u, v):
    returns (N, 3) of those pixels. Invalid depth (0) gives points at the camera centre; mask
    them with `depth > 0`.
    """
    depth_HW = np.asarray(depth_HW)
    if pixels_N2 is None:
        return pixel_rays(K, depth_HW.shape) * depth_HW[..., None]
    uv = np.asarray(pixels_N2)
    z = depth_HW[uv[:, 1], uv[:, 0]].astype(np.float64)
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    rays = np.column_stack([uv.astype(np.float64), np.ones(len(uv))]) @ Kinv.T
    return rays * z[:, None]


def transform(T_44: np.ndarray, points_N3: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (..., 3) points."""
    return points_N3 @ T_44[:3, :3].T + T_44[:3, 3]


def splat_depth(
    points_N3: np.ndarray, K: np.ndarray, size: tuple[int, int], *, min_depth_m: float = 1e-6
) -> np.ndarray:
    """Z-buffer camera-frame points into a (H, W) float32 depth map (nearest pixel, 0 = empty).

    Each point lands on the pixel nearest to its projection; where several land on one pixel
    the nearest to the camera wins (occlusion).
    """
    H, W = size
    pts = np.asarray(points_N3, dtype=np.float64)
    z = pts[:, 2]
    ok = z > min_depth_m
    pts, z = pts[ok], z[ok]
    u = np.rint(K[0, 0] * pts[:, 0] / z + K[0, 1] * pts[:, 1] / z + K[0, 2])
    v = np.rint(K[1, 1] * pts[:, 1] / z + K[1, 2])
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    idx = (v[inside] * W + u[inside]).astype(np.int64)
    z = z[inside]
    # Stable sort by depth, then the first occurrence of each pixel is its nearest point.
    order = np.argsort(z, kind="stable")
    idx, z = idx[order], z[order]
    first_idx, first = np.unique(idx, return_index=True)
    out = np.zeros(H * W, dtype=np.float32)
    out[first_idx] = z[first]
    return out.reshape(H, W)


def register_depth(
    depth_HW: np.ndarray,
    K_depth: np.ndarray,
    K_rgb: np.ndarray,
    depth_to_rgb: np.ndarray,
    rgb_size: tuple[int, int],
) -> np.ndarray:
    """Re-express a depth camera's map in the colour camera: (H_rgb, W_rgb) float32 metres.

    Lift every valid depth pixel with `K_depth`, move it by `depth_to_rgb` (4x4, maps
    depth-camera coordinates to colour-camera coordinates), project with `K_rgb`, z-buffer.
    Colour pixels that no depth pixel reaches stay 0 (invalid): holes are not invented.
    """
    depth_HW = np.asarray(depth_HW)
    if depth_HW.ndim != 2:
        raise InputError(f"register_depth: depth_HW must be 2-D, got shape {depth_HW.shape}")
    valid = depth_HW > 0
    pts = lift(depth_HW, K_depth)[valid]
    pts = transform(np.asarray(depth_to_rgb, dtype=np.float64), pts)
    return splat_depth(pts, np.asarray(K_rgb, dtype=np.float64), rgb_size)


def decode_depth_png(raw_HW: np.ndarray, depth_scale: float = 1000.0) -> np.ndarray:
    """uint16 depth-PNG units (mm by default) to float32 metres; 0 and 65535 become 0."""
    raw = np.asarray(raw_HW)
    out = raw.astype(np.float32) / np.float32(depth_scale)
    out[(raw == 0) | (raw == 65535)] = 0.0
    return out
