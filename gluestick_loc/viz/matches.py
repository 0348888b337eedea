"""Point and line matches of an image pair, side by side."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .canvas import match_colors, place, put_text, side_by_side, write_png


def draw_matches(image0: np.ndarray, image1: np.ndarray, points0: np.ndarray, points1: np.ndarray,
                 lines0: np.ndarray, lines1: np.ndarray, path: str | Path | None = None,
                 title: str | None = None) -> np.ndarray:
    """Matched points (K, 2)/(K, 2) and matched segments (M, 2, 2)/(M, 2, 2) side by side.

    Images are RGB or grayscale. Each line match has its own colour in both images; point
    matches are green dots joined by thin lines. Returns the BGR canvas and writes it to
    ``path`` when given.
    """
    canvas, (t0, t1) = side_by_side(image0, image1)
    thick = max(1, round(canvas.shape[0] / 400))
    p0, p1 = place(np.reshape(points0, (-1, 2)), t0), place(np.reshape(points1, (-1, 2)), t1)
    overlay = canvas.copy()
    for a, b in zip(p0, p1):
        cv2.line(overlay, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), (60, 200, 60), 1, cv2.LINE_AA)
    canvas = cv2.addWeighted(overlay, 0.35, canvas, 0.65, 0)
    for a, b in zip(p0, p1):
        for q in (a, b):
            cv2.circle(canvas, tuple(np.round(q).astype(int)), thick + 1, (0, 200, 0), -1, cv2.LINE_AA)
    for seg0, seg1, c in zip(lines0, lines1, match_colors(len(lines0))):
        for seg, t in ((seg0, t0), (seg1, t1)):
            e = np.round(place(seg, t)).astype(int)
            cv2.line(canvas, tuple(e[0]), tuple(e[1]), tuple(int(v) for v in c), thick + 1, cv2.LINE_AA)
    if title:
        put_text(canvas, title, (10, 30), 0.8, outline=True)
    if path is not None:
        write_png(path, canvas)
    return canvas
