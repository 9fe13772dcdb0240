"""Procedural textures of the synthetic scenes' faces.

:func:`surface_texture`: seeded multi-octave value noise plus thousands of random shapes,
lines and glyphs in per-surface colours, drawn for texels of ``TEXEL_M`` metres, so every
8x8 pixel cell of a room render holds distinctive structure. Outdoor faces
(:func:`face_texture`'s ``"facade"`` and ``"paving"``) lay the same texture at their coarser
texels, which scales its structure with them, and add what a street shows at metre scale:
blocks or bricks, windows, paving slabs.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

TEXEL_M = 0.005


_GLYPHS = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#%&@?"


def surface_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 RGB: coloured multi-octave value noise + random shapes, lines, glyphs."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(60, 200), rng.uniform(110, 200)]]])
    base = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)
    palette = np.clip(base + rng.normal(0, 55, size=(6, 3)), 10, 245).astype(np.float32)
    img = np.empty((h, w, 3), dtype=np.float32)
    img[:] = base
    # Value noise from 1 m blobs down to 1.5 cm grain; each of three fields mixes in one
    # palette colour.
    octaves = ((1.0, 0.8), (0.35, 0.7), (0.12, 0.6), (0.04, 0.5), (0.015, 0.35), (0.5, 0.6))
    for f in range(3):
        field = np.zeros((h, w), dtype=np.float32)
        for cell_m, amp in octaves[f::3]:
            gh = max(2, int(h * TEXEL_M / cell_m) + 2)
            gw = max(2, int(w * TEXEL_M / cell_m) + 2)
            g = rng.random((gh, gw), dtype=np.float32) - 0.5
            field += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        img += field[..., None] * (palette[f] - base)
    img = np.clip(img, 0, 255).astype(np.uint8)
    area_m2 = h * w * TEXEL_M**2
    n = int(area_m2 * 260) + 5
    # Draw every random number up front: per-shape generator calls would dominate the time.
    kinds = rng.integers(0, 6, size=n).tolist()
    sizes = np.exp(rng.uniform(np.log(0.012), np.log(0.16), size=n)) / TEXEL_M
    radii = np.maximum(2, (sizes / 2).astype(np.int64)).tolist()
    xs = rng.uniform(0, w, size=n)
    ys = rng.uniform(0, h, size=n)
    cols = palette[rng.integers(len(palette), size=n)] * rng.uniform(0.3, 1.4, size=(n, 1))
    mono = rng.random(n) < 0.25
    cols[mono] = np.where(rng.random((int(mono.sum()), 1)) < 0.5, 20.0, 235.0)
    cols = np.clip(cols, 0, 255).tolist()
    thick = rng.choice([-1, -1, 1, 2, 3], size=n).tolist()
    u1 = rng.random(n).tolist()
    u2 = rng.random(n).tolist()
    polys = rng.random((n, 2, 6))
    texts = rng.integers(0, len(_GLYPHS), size=(n, 3))
    fonts = rng.integers(0, 8, size=n).tolist()
    for i in range(n):
        k, r, col, th = kinds[i], radii[i], tuple(cols[i]), thick[i]
        x0, y0 = float(xs[i]), float(ys[i])
        centre = (int(x0), int(y0))
        if k == 0:
            cv2.circle(img, centre, r, col, th, cv2.LINE_AA)
        elif k == 1:
            axes = (r, max(1, int(r * (0.2 + 0.8 * u1[i]))))
            cv2.ellipse(img, centre, axes, 180 * u2[i], 0, 360, col, th, cv2.LINE_AA)
        elif k == 2:
            m = 3 + int(u1[i] * 4)
            ang = np.sort(polys[i, 0, :m]) * (2 * np.pi)
            rad = r * (0.4 + 0.6 * polys[i, 1, :m])
            pts = np.stack([x0 + rad * np.cos(ang), y0 + rad * np.sin(ang)], 1).astype(np.int32)
            if th < 0:
                cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
            else:
                cv2.polylines(img, [pts], True, col, th, cv2.LINE_AA)
        elif k == 3:
            ang = np.pi * u1[i]
            dx, dy = 2 * r * math.cos(ang), 2 * r * math.sin(ang)
            cv2.line(
                img,
                (int(x0 - dx), int(y0 - dy)),
                (int(x0 + dx), int(y0 + dy)),
                col,
                1 + int(3 * u2[i]),
                cv2.LINE_AA,
            )
        elif k == 4:
            text = "".join(_GLYPHS[g] for g in texts[i, : 1 + int(3 * u1[i])])
            scale = max(0.3, float(sizes[i]) / 30.0)
            cv2.putText(
                img, text, centre, fonts[i], scale, col, max(1, int(scale * 1.5)), cv2.LINE_AA
            )
        else:
            cv2.rectangle(
                img,
                (int(x0 - r), int(y0 - r * (0.3 + 0.7 * u1[i]))),
                (int(x0 + r), int(y0 + r)),
                col,
                th,
            )
    # Modulate everything (the insides of filled shapes too) with 1-3 cm noise, so no 8x8
    # pixel cell of a render at room scale is flat.
    mod = np.zeros((h, w), dtype=np.float32)
    for cell_m, amp in ((0.03, 0.45), (0.012, 0.35)):
        g = rng.random((int(h * TEXEL_M / cell_m) + 2, int(w * TEXEL_M / cell_m) + 2),
                       dtype=np.float32)  # fmt: skip
        mod += amp * (cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC) - 0.5)
    out = img.astype(np.float32) * (1.0 + mod[..., None])
    out += rng.integers(-8, 9, size=(h, w, 1), dtype=np.int16)
    return np.clip(out, 0, 255).astype(np.uint8)


def face_texture(
    rng: np.random.Generator, h: int, w: int, style: str, texel_m: float
) -> np.ndarray:
    """(h, w, 3) uint8 RGB texture of a face of texels ``texel_m`` metres, row 0 at the face's
    t = 0 edge (a wall's bottom): ``"surface"`` (:func:`surface_texture`), ``"facade"``
    (:func:`facade_texture`) or ``"paving"`` (:func:`paving_texture`)."""
    if style == "surface":
        return surface_texture(rng, h, w)
    if style == "facade":
        return facade_texture(rng, h, w, texel_m)
    if style == "paving":
        return paving_texture(rng, h, w, texel_m)
    raise ValueError(f"face_texture: unknown style {style!r}")


def _blocks(
    rng: np.random.Generator, h: int, w: int, texel_m: float, block_m: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """A running-bond grid of ``block_m`` (width, height) metre blocks: ((h, w) float32 tint
    around 1 per block, (h, w) bool mortar joints)."""
    bw, bh = max(2.0, block_m[0] / texel_m), max(2.0, block_m[1] / texel_m)
    rows = np.arange(h)[:, None] / bh
    course = np.floor(rows).astype(np.int64)
    cols = np.arange(w)[None, :] / bw + 0.5 * (course % 2)
    col = np.floor(cols).astype(np.int64)
    tint = rng.uniform(0.8, 1.2, size=(int(course.max()) + 1, int(col.max()) + 1))
    joint = ((rows - course) * bh < 1.0) | ((cols - col) * bw < 1.0)
    return tint[course, col].astype(np.float32), joint


def facade_texture(rng: np.random.Generator, h: int, w: int, texel_m: float) -> np.ndarray:
    """A building's wall: :func:`surface_texture` at these texels, tinted towards a wall
    colour, laid in blocks or bricks, with floors of windows (dark glass reflecting some of
    the wall's texture, light frames, some shutters), the lowest sills 1.8-2.2 m up."""
    img = surface_texture(rng, h, w).astype(np.float32)
    hsv = np.array([[[rng.uniform(0, 40), rng.uniform(20, 120), rng.uniform(120, 220)]]])
    wall = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)
    img = 0.45 * img + 0.55 * wall
    block_m = (rng.uniform(0.4, 1.2), rng.uniform(0.2, 0.5))
    tint, joint = _blocks(rng, h, w, texel_m, block_m)
    img *= tint[..., None]
    img[joint] *= 0.7
    floor_m, sill_m = rng.uniform(3.0, 3.6), rng.uniform(0.8, 1.2)
    win_w, win_h = rng.uniform(0.9, 1.6), rng.uniform(1.2, 1.9)
    pitch_m = win_w + rng.uniform(1.0, 2.5)
    frame_texels = max(1, int(round(0.08 / texel_m)))
    glass = np.array([rng.uniform(40, 90), rng.uniform(50, 100), rng.uniform(60, 120)])
    frame = np.clip(wall * 1.3 + 40, 0, 255)
    start_m = rng.uniform(0.3, 1.0) * pitch_m
    n_floors = int((h * texel_m - sill_m - win_h) // floor_m) + 1
    n_cols = int((w * texel_m - start_m - win_w) // pitch_m) + 1
    shutters = rng.random((max(n_floors, 0), max(n_cols, 0))) < 0.2
    for f in range(n_floors):
        y0 = int((1.0 + sill_m + f * floor_m) / texel_m)
        y1 = y0 + int(win_h / texel_m)
        for c in range(n_cols):
            x0 = int((start_m + c * pitch_m) / texel_m)
            x1 = x0 + int(win_w / texel_m)
            if y1 >= h or x1 >= w:
                continue
            pane = img[y0:y1, x0:x1]
            detail = 0.35 * (pane - pane.mean((0, 1)))
            if shutters[f, c]:  # a closed shutter: lighter, more of the wall's texture
                img[y0:y1, x0:x1] = (glass * 0.6 + detail) * 1.8
            else:  # dark glass reflecting a little of the wall's texture
                img[y0:y1, x0:x1] = glass + detail
            cv2.rectangle(img, (x0, y0), (x1, y1), tuple(float(v) for v in frame), frame_texels)
    return np.clip(img, 0, 255).astype(np.uint8)


def paving_texture(rng: np.random.Generator, h: int, w: int, texel_m: float) -> np.ndarray:
    """Ground: :func:`surface_texture` at these texels, greyed, in square slabs of 0.4-1 m."""
    img = surface_texture(rng, h, w).astype(np.float32)
    grey = img.mean(axis=2, keepdims=True)
    img = 0.5 * img + 0.5 * grey
    side_m = rng.uniform(0.4, 1.0)
    tint, joint = _blocks(rng, h, w, texel_m, (side_m, side_m))
    img *= tint[..., None]
    img[joint] *= 0.6
    return np.clip(img, 0, 255).astype(np.uint8)
