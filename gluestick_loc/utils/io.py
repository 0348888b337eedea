"""Image reading with clear errors for bad files."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np


class ImageReadError(ValueError):
    """An image file exists but cannot be used."""


def read_image(path: str | os.PathLike, grayscale: bool = True) -> np.ndarray:
    """Read an image as uint8, (H, W) grayscale or (H, W, 3) RGB.

    Grayscale goes through OpenCV's IMREAD_GRAYSCALE decode, which is what the
    GlueStick reference uses (decoding in colour and converting differs by up to two
    grey levels on JPEGs). EXIF orientation is applied, an alpha channel dropped, and
    16-bit images are reduced to 8 bits. Raises FileNotFoundError or ImageReadError
    naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Image not found: {path}")
    if path.stat().st_size == 0:
        raise ImageReadError(f"Empty image file (0 bytes): {path}")
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    if image is None:
        raise ImageReadError(f"Cannot decode image (corrupt or unsupported format): {path}")
    if image.size == 0 or min(image.shape[:2]) == 0:
        raise ImageReadError(f"Image has zero size {image.shape}: {path}")
    if image.dtype != np.uint8:  # IMREAD_GRAYSCALE/COLOR already give 8 bits; keep the guarantee
        image = (image.astype(np.float64) / np.iinfo(image.dtype).max * 255).round().astype(np.uint8)
    if not grayscale:
        image = np.ascontiguousarray(image[..., ::-1])
    return image


def resize_max(image: np.ndarray, max_size: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Downscale so that the longer side is at most ``max_size`` (never upscale).

    Returns the image and ``scale`` (2,) = (W_orig / W_new, H_orig / H_new). Coordinates
    found in the resized image map back with ``(p + 0.5) * scale - 0.5`` (pixel centres
    at integer coordinates, as hloc does).
    """
    h, w = image.shape[:2]
    if not max_size or max(h, w) <= max_size:
        return image, np.ones(2, dtype=np.float64)
    f = max_size / max(h, w)
    new = (max(1, int(round(w * f))), max(1, int(round(h * f))))
    resized = cv2.resize(image, new, interpolation=cv2.INTER_AREA)
    return resized, np.array([w / new[0], h / new[1]], dtype=np.float64)
