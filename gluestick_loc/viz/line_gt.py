"""Ground-truth line labels of an image pair (as the paper's supplementary Fig. 12).

Colours: MATCHED green (or one colour per matched pair), UNMATCHED red, IGNORE blue.
Images are (H, W) grayscale or (H, W, 3) RGB arrays (uint8, or float in [0, 1]); coordinates
are hloc pixel coordinates (pixel centres at integers).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..gt import IGNORE, MATCHED, UNMATCHED
from ..lifting import as_lines2d
from .canvas import SHIFT, fixed, match_colors, side_by_side, write_png

# RGB
GREEN = (0, 200, 0)
RED = (230, 0, 0)
BLUE = (0, 90, 255)


def pair_colors(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) uint8 RGB colours: the palette of :func:`gluestick_loc.viz.canvas.match_colors`."""
    return np.ascontiguousarray(match_colors(n, seed)[:, ::-1]).astype(np.uint8).reshape(n, 3)


def _line_colors(gt: np.ndarray, pair_color: np.ndarray | None) -> list[tuple[int, int, int]]:
    colors = []
    for k, g in enumerate(gt):
        if g >= MATCHED:
            colors.append(tuple(int(c) for c in pair_color[k]) if pair_color is not None else GREEN)
        elif g == UNMATCHED:
            colors.append(RED)
        else:
            colors.append(BLUE)
    return colors


def render_line_gt(
    image0: np.ndarray,
    image1: np.ndarray,
    lines0: np.ndarray,
    lines1: np.ndarray,
    gt0: np.ndarray,
    gt1: np.ndarray,
    color_pairs: bool = False,
    thickness: int = 2,
    gap: int = 10,
) -> np.ndarray:
    """Side-by-side RGB canvas (max(H0, H1), W0 + gap + W1, 3) uint8 with the labelled lines.

    ``gt0`` (L0,) / ``gt1`` (L1,) are labels from :mod:`gluestick_loc.gt`. With
    ``color_pairs`` each matched pair (i, gt0[i]) gets its own colour in both images.
    """
    lines0, lines1 = as_lines2d(lines0, "lines0"), as_lines2d(lines1, "lines1")
    gt0, gt1 = np.asarray(gt0, np.int64).reshape(-1), np.asarray(gt1, np.int64).reshape(-1)
    if gt0.shape[0] != lines0.shape[0] or gt1.shape[0] != lines1.shape[0]:
        raise ValueError("gt0 / gt1 must have one label per line of lines0 / lines1")
    canvas, (_, (_, dx1)) = side_by_side(image0, image1, max_height=None, gap=gap)
    canvas = np.ascontiguousarray(canvas[..., ::-1])  # this figure is RGB

    c0 = c1 = None
    if color_pairs:
        palette = pair_colors(lines0.shape[0])
        c0 = palette
        c1 = np.zeros((lines1.shape[0], 3), np.uint8)
        matched = np.flatnonzero((gt0 >= MATCHED) & (gt0 < lines1.shape[0]))
        c1[gt0[matched]] = palette[matched]

    # Draw ignored first, so matched/unmatched lines stay visible where they overlap.
    for lines, gt, colors, dx in (
        (lines0, gt0, _line_colors(gt0, c0), 0),
        (lines1, gt1, _line_colors(gt1, c1), dx1),
    ):
        order = np.argsort(gt != IGNORE, kind="stable")
        for k in order:
            p, q = lines[k]
            if not (np.isfinite(p).all() and np.isfinite(q).all()):
                continue
            cv2.line(canvas, fixed((p[0] + dx, p[1])), fixed((q[0] + dx, q[1])), colors[k], thickness,
                     cv2.LINE_AA, shift=SHIFT)
    return canvas


def draw_line_gt(
    image0: np.ndarray,
    image1: np.ndarray,
    lines0: np.ndarray,
    lines1: np.ndarray,
    gt0: np.ndarray,
    gt1: np.ndarray,
    path: str | Path,
    color_pairs: bool = False,
    thickness: int = 2,
) -> np.ndarray:
    """Render :func:`render_line_gt` and write it to ``path`` (PNG). Returns the RGB canvas."""
    canvas = render_line_gt(image0, image1, lines0, lines1, gt0, gt1, color_pairs, thickness)
    write_png(path, cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
    return canvas
