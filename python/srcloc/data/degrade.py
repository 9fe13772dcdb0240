"""What a real RGB-D camera does to a clean render (issue #32's realistic judge).

:func:`degrade_frames` turns exact synthetic frames into frames like a Kinect-class sensor's:

- depth noise that grows with distance: axial σ(z) = 1.2 mm + 1.9 mm · (z − 0.4 m)² (Nguyen,
  Izadi & Lovell 2012, Kinect v1), then rounded to the sensor's disparity steps
  (2.85 mm · z² per step);
- depth holes: at depth discontinuities (the projector's shadow, a band of ``edge_band_px``),
  on dark surfaces (too little IR comes back), in blobs of lost returns (shiny or absorbing
  patches) and beyond ``max_range_m``;
- depth and colour taken at slightly different times: the depth is the view of the camera
  moved by ``depth_shift_m`` and turned by ``depth_turn_deg`` (a random direction per frame),
  while the frame's pose stays the colour camera's;
- motion blur (a line kernel up to ``blur_px`` long), an exposure change (gain and gamma),
  sensor noise and JPEG compression of the colour image.

The pose and K stay exact: the judge asks how well a method copes with real frames, measured
against the truth. Every frame's degradation is drawn from ``(seed, index)``, so a list is
degraded the same way every time.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from srcloc.data.frame import Frame
from srcloc.data.registration import register_depth
from srcloc.errors import InputError


@dataclass(frozen=True)
class Degradation:
    """How far from a clean render; each effect is off at 0 (``NONE``: all of them)."""

    # Depth: axial noise scale (1 = the Kinect v1 model above) and disparity rounding.
    depth_noise: float = 1.0
    depth_quantise: bool = True
    # Holes: a band this wide beside every jump of more than edge_jump (relative depth).
    edge_band_px: int = 2
    edge_jump: float = 0.04
    # Holes: pixels darker than dark_level (0-255 luminance) lose depth with this probability.
    dark_level: float = 25.0
    dark_loss: float = 0.6
    # Holes: blobs of lost returns covering about this fraction of the image.
    blob_fraction: float = 0.02
    max_range_m: float = 4.5
    # Depth taken from the camera moved this far / turned this much (RGB/depth time offset).
    depth_shift_m: float = 0.008
    depth_turn_deg: float = 0.5
    # Colour: motion blur up to this length, gain in [1/(1+e), 1+e] with a gamma in
    # [1/(1+e/2), 1+e/2], Gaussian sensor noise (grey levels), JPEG quality (0: none).
    blur_px: float = 6.0
    exposure: float = 0.4
    rgb_noise: float = 2.0
    jpeg_quality: int = 80

    def validate(self) -> Degradation:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not isinstance(value, bool) and not value >= 0:
                raise InputError(f"degradation {field.name}: must be >= 0, got {value}")
        if self.jpeg_quality > 100:
            raise InputError(f"degradation jpeg_quality: must be <= 100, got {self.jpeg_quality}")
        if self.depth_turn_deg > 10 or self.depth_shift_m > 0.2:
            raise InputError(
                "degradation depth_shift_m / depth_turn_deg: a time offset, at most 0.2 m / 10°"
            )
        return self


NONE = Degradation(
    depth_noise=0.0,
    depth_quantise=False,
    edge_band_px=0,
    dark_loss=0.0,
    blob_fraction=0.0,
    max_range_m=math.inf,
    depth_shift_m=0.0,
    depth_turn_deg=0.0,
    blur_px=0.0,
    exposure=0.0,
    rgb_noise=0.0,
    jpeg_quality=0,
)


def kinect_sigma_m(z_m: np.ndarray) -> np.ndarray:
    """Axial depth noise σ (m) of a Kinect v1 at depth ``z_m`` (m), Nguyen et al. 2012."""
    return 0.0012 + 0.0019 * (np.asarray(z_m) - 0.4) ** 2


def degrade_frames(
    frames: Sequence[Frame], degradation: Degradation = Degradation(), seed: int = 0
) -> list[Frame]:
    """The frames as a real RGB-D camera would give them (module docstring); frame ``i``'s
    draws come from ``(seed, i)``. Names get a ``+degraded`` suffix; poses and K are kept."""
    degradation.validate()
    return [
        degrade_frame(f, degradation, np.random.default_rng([int(seed), i, 0xD16]))
        for i, f in enumerate(frames)
    ]


def degrade_frame(frame: Frame, degradation: Degradation, rng: np.random.Generator) -> Frame:
    """One frame degraded with draws from ``rng`` (see :func:`degrade_frames`)."""
    d = degradation
    image = frame.image
    depth = frame.depth
    if depth is not None:
        depth = _degrade_depth(depth, image, frame.K, d, rng)
    image = _degrade_colour(image, d, rng)
    return Frame(image, depth, frame.K, frame.cam_to_world, f"{frame.name}+degraded")


def _degrade_depth(depth, image, K, d: Degradation, rng) -> np.ndarray:
    z = depth.astype(np.float64)
    if d.depth_shift_m > 0 or d.depth_turn_deg > 0:
        # The depth camera's map, as the colour camera's would be registered: the map that
        # the moved camera sees (a z-buffered warp; what no pixel reaches is a hole).
        moved_in_cam = _small_motion(d.depth_shift_m, d.depth_turn_deg, rng)
        z = register_depth(z, K, K, np.linalg.inv(moved_in_cam), z.shape).astype(np.float64)
    valid = z > 0
    lost = ~valid | (z > d.max_range_m)
    if d.edge_band_px > 0:
        lost |= _edge_band(z, valid, d.edge_jump, d.edge_band_px)
    if d.dark_loss > 0:
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float64)
        lost |= (grey < d.dark_level) & (rng.random(z.shape) < d.dark_loss)
    if d.blob_fraction > 0:
        lost |= _blobs(z.shape, d.blob_fraction, rng)
    if d.depth_noise > 0:
        z = z + d.depth_noise * kinect_sigma_m(z) * rng.standard_normal(z.shape)
    if d.depth_quantise:
        # Kinect v1 measures disparity: its depth steps grow as z².
        step = 0.00285 * np.maximum(z, 0.0) ** 2
        z = np.where(step > 0, np.round(z / np.maximum(step, 1e-12)) * step, z)
    z[lost | (z <= 0)] = 0.0
    return z.astype(np.float32)


def _small_motion(shift_m: float, turn_deg: float, rng) -> np.ndarray:
    """(4, 4) pose of the moved camera in the colour camera's frame: a shift of ``shift_m``
    along a random direction and a turn of ``turn_deg`` about a random axis."""
    direction = rng.standard_normal(3)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    R, _ = cv2.Rodrigues(axis * math.radians(turn_deg))
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = shift_m * direction / np.linalg.norm(direction)
    return M


def _edge_band(z: np.ndarray, valid: np.ndarray, jump: float, band_px: int) -> np.ndarray:
    """Pixels within ``band_px`` of a neighbour pair whose depths differ by more than
    ``jump`` of the nearer one, or of a valid pixel beside an invalid one."""
    zz = np.where(valid, z, 0.0)
    edge = np.zeros(z.shape, dtype=bool)
    for axis in (0, 1):
        a = np.take(zz, range(zz.shape[axis] - 1), axis=axis)
        b = np.take(zz, range(1, zz.shape[axis]), axis=axis)
        near = np.minimum(a, b)
        step = (np.abs(a - b) > jump * np.maximum(near, 1e-6)) | ((a > 0) != (b > 0))
        pad = [(0, 0), (0, 0)]
        pad[axis] = (0, 1)
        edge |= np.pad(step, pad)
    kernel = np.ones((2 * band_px + 1, 2 * band_px + 1), np.uint8)
    return cv2.dilate(edge.astype(np.uint8), kernel).astype(bool)


def _blobs(shape: tuple[int, int], fraction: float, rng) -> np.ndarray:
    """A mask of smooth random blobs covering about ``fraction`` of the image."""
    h, w = shape
    coarse = rng.standard_normal((max(2, h // 24), max(2, w // 24)))
    field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    return field > np.quantile(field, 1.0 - fraction)


def _degrade_colour(image: np.ndarray, d: Degradation, rng) -> np.ndarray:
    x = image.astype(np.float32)
    if d.blur_px > 0:
        length = rng.uniform(0.0, d.blur_px)
        if length >= 1.0:
            x = cv2.filter2D(x, -1, _line_kernel(length, rng.uniform(0.0, math.pi)))
    if d.exposure > 0:
        gain = math.exp(rng.uniform(-1.0, 1.0) * math.log1p(d.exposure))
        gamma = math.exp(rng.uniform(-1.0, 1.0) * math.log1p(d.exposure / 2))
        x = 255.0 * np.clip(gain * x / 255.0, 0.0, 1.0) ** gamma
    if d.rgb_noise > 0:
        x = x + d.rgb_noise * rng.standard_normal(x.shape).astype(np.float32)
    out = np.clip(np.rint(x), 0, 255).astype(np.uint8)
    if d.jpeg_quality > 0:
        bgr = cv2.cvtColor(out, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(d.jpeg_quality)])
        if not ok:
            raise InputError("degradation: JPEG encoding failed")
        out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(out)


def _line_kernel(length: float, angle: float) -> np.ndarray:
    """A normalised line of ``length`` px at ``angle`` (rad): linear motion blur."""
    size = int(math.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    dx, dy = 0.5 * (length - 1) * math.cos(angle), 0.5 * (length - 1) * math.sin(angle)
    p0 = (int(round(c - dx)), int(round(c - dy)))
    p1 = (int(round(c + dx)), int(round(c + dy)))
    cv2.line(kernel, p0, p1, 1.0, 1)
    return kernel / kernel.sum()


__all__ = ["NONE", "Degradation", "degrade_frame", "degrade_frames", "kinect_sigma_m"]
