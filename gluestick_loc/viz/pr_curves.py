"""Precision-recall curves of line matches (the paper's ETH3D-style figure)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .canvas import write_png
from .plot import SERIES_COLORS, Axes, blank


def draw_pr_curves(curves: Sequence[tuple[str, np.ndarray, np.ndarray]], path: str | Path | None = None,
                   title: str | None = None, size: tuple[int, int] = (640, 520), xlabel: str = "recall") -> np.ndarray:
    """Precision (y) against recall (x) in [0, 1]^2, one polyline per curve, legend with labels.

    ``xlabel`` names the x axis (any quantity in [0, 1], e.g. the share of matches abstained).

    ``curves``: (label, recall (K,), precision (K,)); empty curves are listed in the legend only.
    Returns the BGR canvas (H, W, 3) and writes it as PNG to ``path`` when given.
    """
    W, H = size
    left, right, top, bottom = 60, 20, 48 if title else 28, 50
    canvas = blank(W, H)
    ax = Axes(canvas, (left, top, W - left - right, H - top - bottom), (0.0, 1.0), (0.0, 1.0))
    ticks = [k / 5 for k in range(6)]
    ax.frame(title, xlabel, "precision", grid=10, x_ticks=ticks, y_ticks=ticks)
    colors = [SERIES_COLORS[i % len(SERIES_COLORS)] for i in range(len(curves))]
    for (label, recall, precision), color in zip(curves, colors):
        ax.series(recall, precision, color)
    ax.legend([c[0] for c in curves], colors, right=True)
    if path is not None:
        write_png(path, canvas)
    return canvas
