"""Axes for the line plots (PR curves, training curves): a box with ranges, ticks and series."""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from .canvas import SHIFT, put_text

# BGR, one per series in order
SERIES_COLORS = [(200, 80, 0), (0, 140, 255), (40, 160, 40), (40, 40, 220), (180, 60, 180),
                 (0, 0, 0), (150, 150, 0), (90, 90, 90)]
GREY = (150, 150, 150)


class Axes:
    """Data coordinates ``x_range`` x ``y_range`` mapped to the canvas box ``(x0, y0, w, h)``."""

    def __init__(self, canvas: np.ndarray, box: tuple[int, int, int, int],
                 x_range: tuple[float, float], y_range: tuple[float, float]):
        self.canvas, self.box = canvas, box
        self.x_range, self.y_range = x_range, y_range

    def px(self, x, y) -> np.ndarray:
        """(..., 2) float canvas pixels of data points."""
        x0, y0, w, h = self.box
        (xa, xb), (ya, yb) = self.x_range, self.y_range
        u = x0 + w * (np.asarray(x, np.float64) - xa) / (xb - xa or 1.0)
        v = y0 + h - h * (np.asarray(y, np.float64) - ya) / (yb - ya or 1.0)
        return np.stack(np.broadcast_arrays(u, v), -1)

    def frame(self, title: str | None = None, x_label: str | None = None, y_label: str | None = None,
              grid: int = 0, x_ticks: Sequence[float] = (), y_ticks: Sequence[float] = (), fmt: str = "{:.1f}"):
        """Box, optional grid of ``grid`` cells, tick labels and axis labels."""
        x0, y0, w, h = self.box
        for k in range(1, grid):
            gx, gy = self.px(self.x_range[0] + k * (self.x_range[1] - self.x_range[0]) / grid,
                             self.y_range[0] + k * (self.y_range[1] - self.y_range[0]) / grid).round().astype(int)
            cv2.line(self.canvas, (gx, y0), (gx, y0 + h), (225, 225, 225), 1)
            cv2.line(self.canvas, (x0, gy), (x0 + w, gy), (225, 225, 225), 1)
        cv2.rectangle(self.canvas, (x0, y0), (x0 + w, y0 + h), (0, 0, 0), 1)
        for v in x_ticks:
            gx = int(round(self.px(v, self.y_range[0])[0]))
            put_text(self.canvas, fmt.format(v), (gx - 12, y0 + h + 16), 0.38, (60, 60, 60))
        for v in y_ticks:
            gy = int(round(self.px(self.x_range[0], v)[1]))
            put_text(self.canvas, fmt.format(v), (x0 - 40, gy + 4), 0.38, (60, 60, 60))
        if title:
            put_text(self.canvas, title, (x0 + 4, y0 - 8), 0.5)
        if x_label:
            put_text(self.canvas, x_label, (x0 + w // 2 - 20, y0 + h + 34), 0.45)
        if y_label:
            put_text(self.canvas, y_label, (max(2, x0 - 56), y0 - 8 if not title else y0 - 24), 0.45)

    def series(self, xs, ys, color, thickness: int = 2) -> None:
        """A polyline through the finite points (a dot when there is one)."""
        pts = self.px(xs, ys).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) == 0:
            return
        fp = np.round(pts * (1 << SHIFT)).astype(np.int32)
        if len(fp) == 1:
            cv2.circle(self.canvas, tuple(int(v) for v in fp[0]), 3 << SHIFT, color, -1, cv2.LINE_AA, SHIFT)
        else:
            cv2.polylines(self.canvas, [fp.reshape(-1, 1, 2)], False, color, thickness, cv2.LINE_AA, SHIFT)

    def hline(self, y: float, color=GREY, dashed: bool = True) -> None:
        """A horizontal reference line across the box."""
        (a, b) = self.px(np.array(self.x_range), np.array([y, y])).round().astype(int)
        step = 12 if dashed else b[0] - a[0]
        for xa in range(a[0], b[0], max(1, step)):
            cv2.line(self.canvas, (xa, a[1]), (min(xa + (6 if dashed else step), b[0]), a[1]), color, 1, cv2.LINE_AA)

    def legend(self, labels: Sequence[str], colors: Sequence, right: bool = False, max_chars: int = 34) -> None:
        """One row per label, with a colour swatch, in the box's top-left (or top-right) corner."""
        x0, y0, w, _ = self.box
        lx = x0 + w - 230 if right else x0 + 8
        for i, (label, color) in enumerate(zip(labels, colors)):
            y = y0 + 18 + 16 * i
            cv2.line(self.canvas, (lx, y - 4), (lx + 22, y - 4), color, 2, cv2.LINE_AA)
            put_text(self.canvas, label[:max_chars], (lx + 28, y), 0.4)


def blank(width: int, height: int) -> np.ndarray:
    """A white (height, width, 3) BGR canvas."""
    return np.full((height, width, 3), 255, np.uint8)
