"""Figures drawn with OpenCV: matches side by side, written as PNG."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def _to_bgr(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(image[..., ::-1])


def side_by_side(image0: np.ndarray, image1: np.ndarray, max_height: int = 800, gap: int = 10):
    """Both images scaled to one height and placed left/right.

    Returns the canvas (BGR) and, per image, (scale, x-offset) to map pixel coordinates.
    """
    h = min(max_height, max(image0.shape[0], image1.shape[0]))
    tiles, transforms, x = [], [], 0
    for im in (image0, image1):
        s = h / im.shape[0]
        tile = cv2.resize(_to_bgr(im), (max(1, round(im.shape[1] * s)), h), interpolation=cv2.INTER_AREA)
        tiles.append(tile)
        transforms.append((s, x))
        x += tile.shape[1] + gap
    canvas = np.full((h, x - gap, 3), 255, np.uint8)
    for tile, (_, off) in zip(tiles, transforms):
        canvas[:, off:off + tile.shape[1]] = tile
    return canvas, transforms


def _place(pts: np.ndarray, transform) -> np.ndarray:
    s, off = transform
    # pixel centres at integers: scale about the pixel-area origin
    return (np.asarray(pts, np.float64) + 0.5) * s - 0.5 + np.array([off, 0.0])


def match_colors(n: int, seed: int = 0) -> np.ndarray:
    """n distinct, saturated BGR colours."""
    hues = (np.arange(n) * 0.618034 + np.random.default_rng(seed).random()) % 1.0
    hsv = np.stack([hues * 179, np.full(n, 220), np.full(n, 255)], -1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0].astype(int) if n else np.zeros((0, 3), int)


def draw_matches(image0: np.ndarray, image1: np.ndarray, points0: np.ndarray, points1: np.ndarray,
                 lines0: np.ndarray, lines1: np.ndarray, path: str | Path | None = None,
                 title: str | None = None) -> np.ndarray:
    """Matched points (K, 2)/(K, 2) and matched segments (M, 2, 2)/(M, 2, 2) side by side.

    Each line match has its own colour in both images; point matches are green dots joined
    by thin lines. Returns the BGR canvas and writes it to ``path`` when given.
    """
    canvas, (t0, t1) = side_by_side(image0, image1)
    thick = max(1, round(canvas.shape[0] / 400))
    p0, p1 = _place(points0.reshape(-1, 2), t0), _place(points1.reshape(-1, 2), t1)
    overlay = canvas.copy()
    for a, b in zip(p0, p1):
        cv2.line(overlay, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), (60, 200, 60), 1, cv2.LINE_AA)
    canvas = cv2.addWeighted(overlay, 0.35, canvas, 0.65, 0)
    for a, b in zip(p0, p1):
        for q in (a, b):
            cv2.circle(canvas, tuple(np.round(q).astype(int)), thick + 1, (0, 200, 0), -1, cv2.LINE_AA)
    colors = match_colors(len(lines0))
    for seg0, seg1, c in zip(lines0, lines1, colors):
        for seg, t in ((seg0, t0), (seg1, t1)):
            e = np.round(_place(seg, t)).astype(int)
            cv2.line(canvas, tuple(e[0]), tuple(e[1]), tuple(int(v) for v in c), thick + 1, cv2.LINE_AA)
    if title:
        cv2.putText(canvas, title, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(canvas, title, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 1, cv2.LINE_AA)
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), canvas):
            raise OSError(f"Could not write figure {path}")
    return canvas
