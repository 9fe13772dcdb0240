"""Procedural surface textures for the synthetic room, one texel = ``TEXEL_M`` metres.

Seeded multi-octave value noise plus thousands of random shapes, lines and glyphs in
per-surface colours, so every 8x8 pixel cell of a render holds distinctive structure.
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
