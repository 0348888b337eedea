"""Helpers every figure shares: image conversion, the match palette, layout, text, PNG output.

Images are (H, W) grayscale or (H, W, 3) arrays, uint8 or float in [0, 1]. Canvases are BGR
uint8 (OpenCV's order) unless a function says otherwise. Coordinates are hloc pixels (pixel
centres at integers).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

SHIFT = 4  # OpenCV fixed-point bits for sub-pixel drawing
FONT = cv2.FONT_HERSHEY_SIMPLEX


def to_uint8_rgb(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 from a (H, W) / (H, W, 3|4) image, uint8 or float in [0, 1] (or [0, 255])."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {image.shape}")
    image = image[..., :3]
    if image.dtype != np.uint8:
        scale = 255.0 if image.max(initial=0) <= 1.0 else 1.0
        image = np.clip(image.astype(np.float64) * scale, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image)


def to_bgr(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR from an RGB or grayscale image (see :func:`to_uint8_rgb`)."""
    return np.ascontiguousarray(to_uint8_rgb(image)[..., ::-1])


def match_colors(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) int BGR: n distinct, saturated colours (golden-ratio hues)."""
    if n == 0:
        return np.zeros((0, 3), int)
    hues = (np.arange(n) * 0.618034 + np.random.default_rng(seed).random()) % 1.0
    hsv = np.stack([hues * 179, np.full(n, 220), np.full(n, 255)], -1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0].astype(int)


def side_by_side(image0: np.ndarray, image1: np.ndarray, max_height: int | None = 800, gap: int = 10):
    """Both images left/right on a white BGR canvas.

    With ``max_height`` both are scaled to one height (at most ``max_height``); with ``None``
    they keep their size and are top-aligned. Returns the canvas and, per image,
    ``(scale, x_offset)`` for :func:`place`.
    """
    tiles = [to_bgr(im) for im in (image0, image1)]
    h = max(t.shape[0] for t in tiles)
    if max_height is not None:
        h = min(max_height, h)
        tiles = [t if t.shape[0] == h else
                 cv2.resize(t, (max(1, round(t.shape[1] * h / t.shape[0])), h), interpolation=cv2.INTER_AREA)
                 for t in tiles]
    transforms, x = [], 0
    for t, im in zip(tiles, (image0, image1)):
        transforms.append((t.shape[0] / np.asarray(im).shape[0], x))
        x += t.shape[1] + gap
    canvas = np.full((h, x - gap, 3), 255, np.uint8)
    for t, (_, off) in zip(tiles, transforms):
        canvas[: t.shape[0], off:off + t.shape[1]] = t
    return canvas, transforms


def place(points: np.ndarray, transform) -> np.ndarray:
    """(..., 2) hloc pixels of an image -> canvas pixels, for a ``(scale, x_offset)`` of :func:`side_by_side`."""
    s, off = transform
    # pixel centres at integers: scale about the pixel-area origin
    return (np.asarray(points, np.float64) + 0.5) * s - 0.5 + np.array([off, 0.0])


def fixed(p) -> tuple[int, int]:
    """A float pixel as OpenCV fixed-point coordinates (``shift=SHIFT``)."""
    return int(round(float(p[0]) * (1 << SHIFT))), int(round(float(p[1]) * (1 << SHIFT)))


def put_text(canvas: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.45,
             color=(0, 0, 0), outline: bool = False, thickness: int = 1) -> None:
    """Text at ``org`` (bottom-left); ``outline`` draws it white on a dark rim, readable on photos."""
    if outline:
        cv2.putText(canvas, text, org, FONT, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
        color = (255, 255, 255)
    cv2.putText(canvas, text, org, FONT, scale, color, thickness, cv2.LINE_AA)


def write_png(path: str | Path, canvas: np.ndarray) -> Path:
    """Write a BGR canvas as PNG (parent folders created); an OSError names the path on failure."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), canvas):
        raise OSError(f"Could not write figure {path}")
    return path
