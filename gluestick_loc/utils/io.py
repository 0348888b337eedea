"""Image reading, checked at the door: strict decoding, a size limit, EXIF orientation.

Every image the project reads goes through :func:`read_image` (pixels) or :func:`image_size`
(the size a camera is derived from), so that both agree:

* EXIF orientation is applied (a phone photo stored sideways is returned upright, and its size
  is the upright size);
* a file that is empty, not an image, or cut short (a JPEG without its end-of-image marker, a PNG
  without its IEND chunk) raises :class:`ImageReadError` naming the file: OpenCV would silently
  return a partly grey image;
* an image larger than ``max_pixels`` (width x height; default :data:`MAX_IMAGE_PIXELS` = 250
  million, changed with the environment variable ``GLUESTICK_LOC_MAX_IMAGE_PIXELS``) raises
  :class:`ImageTooLargeError` from its header, before any pixel is decoded.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import cv2
import numpy as np

MAX_IMAGE_PIXELS = 250_000_000
MAX_PIXELS_ENV = "GLUESTICK_LOC_MAX_IMAGE_PIXELS"


class ImageReadError(ValueError):
    """An image file exists but cannot be used."""


class ImageTooLargeError(ImageReadError):
    """An image has more pixels than the configured maximum."""


def max_image_pixels() -> int:
    value = os.environ.get(MAX_PIXELS_ENV)
    if not value:
        return MAX_IMAGE_PIXELS
    try:
        return int(float(value))
    except ValueError:
        raise ImageReadError(f"{MAX_PIXELS_ENV}={value!r} is not a number of pixels") from None


# ---------------------------------------------------------------------------------- headers


def _jpeg_info(data: bytes) -> tuple[int, int, int, bool] | None:
    """(width, height, EXIF orientation, complete) from the markers of a JPEG, or None.

    Complete: an end-of-image marker after the last start-of-scan (entropy-coded data never
    holds 0xFFDA or 0xFFD9: a 0xFF byte there is stuffed or a restart marker).
    """
    if not data.startswith(b"\xff\xd8"):
        return None
    i, size, orientation = 2, None, 1
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker in (0xFF, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2 if marker != 0xFF else 1
            continue
        if marker == 0xDA:  # start of scan: the rest is image data
            break
        length = struct.unpack(">H", data[i + 2:i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF) \
                and i + 9 <= len(data):
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            size = (w, h)
        elif marker == 0xE1 and data[i + 4:i + 10] == b"Exif\0\0":
            orientation = _exif_orientation(data[i + 10:i + 2 + length]) or 1
        i += 2 + length
    if size is None:
        return None
    sos, eoi = data.rfind(b"\xff\xda"), data.rfind(b"\xff\xd9")
    return size[0], size[1], orientation, eoi > sos >= 0


def _exif_orientation(tiff: bytes) -> int | None:
    """The Orientation tag (0x0112) of IFD0 of an EXIF TIFF block."""
    if len(tiff) < 8 or tiff[:2] not in (b"II", b"MM"):
        return None
    e = "<" if tiff[:2] == b"II" else ">"
    ifd = struct.unpack(e + "I", tiff[4:8])[0]
    if ifd + 2 > len(tiff):
        return None
    count = struct.unpack(e + "H", tiff[ifd:ifd + 2])[0]
    for k in range(count):
        entry = tiff[ifd + 2 + 12 * k: ifd + 14 + 12 * k]
        if len(entry) < 12:
            return None
        tag, _type, _n = struct.unpack(e + "HHI", entry[:8])
        if tag == 0x0112:
            return struct.unpack(e + "H", entry[8:10])[0]
    return None


def header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) as stored in the header of a JPEG, PNG, BMP, PNM or WebP, or None.

    The stored size: before EXIF orientation.
    """
    if data.startswith(b"\x89PNG\r\n\x1a\n") and data[12:16] == b"IHDR":
        return struct.unpack(">II", data[16:24])
    if data.startswith(b"\xff\xd8"):
        info = _jpeg_info(data)
        return None if info is None else info[:2]
    if data.startswith(b"BM") and len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return abs(w), abs(h)
    if data[:1] == b"P" and data[1:2] in b"123456" and len(data) > 3:
        fields = data[2:256].split(b"#")[0].split()
        if len(fields) >= 2 and fields[0].isdigit() and fields[1].isdigit():
            return int(fields[0]), int(fields[1])
    if data.startswith(b"RIFF") and data[8:12] == b"WEBP":
        chunk = data[12:16]
        if chunk == b"VP8X" and len(data) >= 30:
            return 1 + int.from_bytes(data[24:27], "little"), 1 + int.from_bytes(data[27:30], "little")
        if chunk == b"VP8 " and len(data) >= 30:
            w, h = struct.unpack("<HH", data[26:30])
            return w & 0x3FFF, h & 0x3FFF
        if chunk == b"VP8L" and len(data) >= 25:
            b = int.from_bytes(data[21:25], "little")
            return 1 + (b & 0x3FFF), 1 + ((b >> 14) & 0x3FFF)
    return None


def _check(path: Path, data: bytes, max_pixels: int | None) -> None:
    """Size limit and completeness from the header, before decoding."""
    size = header_size(data)
    limit = max_image_pixels() if max_pixels is None else max_pixels
    if size is not None and size[0] * size[1] > limit:
        raise ImageTooLargeError(
            f"Image too large: {path} is {size[0]}x{size[1]} = {size[0] * size[1] / 1e6:.0f} megapixels, "
            f"more than the limit of {limit / 1e6:.0f} (set {MAX_PIXELS_ENV} to raise it)")
    if data.startswith(b"\xff\xd8"):
        info = _jpeg_info(data)
        if info is not None and not info[3]:
            raise ImageReadError(f"Truncated JPEG (no end-of-image marker after the image data): {path}")
    elif data.startswith(b"\x89PNG\r\n\x1a\n") and b"IEND" not in data[-16:]:
        raise ImageReadError(f"Truncated PNG (no IEND chunk at the end): {path}")


def _load(path: str | os.PathLike) -> tuple[Path, bytes]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Image not found: {path}")
    data = path.read_bytes()
    if not data:
        raise ImageReadError(f"Empty image file (0 bytes): {path}")
    return path, data


# ---------------------------------------------------------------------------------- reading


def read_image(path: str | os.PathLike, grayscale: bool = True, max_pixels: int | None = None) -> np.ndarray:
    """Read an image as uint8, (H, W) grayscale or (H, W, 3) RGB.

    Grayscale goes through OpenCV's IMREAD_GRAYSCALE decode, which is what the
    GlueStick reference uses (decoding in colour and converting differs by up to two
    grey levels on JPEGs). EXIF orientation is applied, an alpha channel dropped, and
    16-bit images are reduced to 8 bits. Raises FileNotFoundError, ImageReadError or
    ImageTooLargeError naming the file (see the module docstring).
    """
    path, data = _load(path)
    _check(path, data, max_pixels)
    buf = np.frombuffer(data, np.uint8)
    image = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    if image is None:
        raise ImageReadError(f"Cannot decode image (corrupt or not an image file): {path}")
    if image.size == 0 or min(image.shape[:2]) == 0:
        raise ImageReadError(f"Image has zero size {image.shape}: {path}")
    limit = max_image_pixels() if max_pixels is None else max_pixels
    if image.shape[0] * image.shape[1] > limit:  # a format whose header was not read
        raise ImageTooLargeError(f"Image too large: {path} is {image.shape[1]}x{image.shape[0]} pixels, "
                                 f"more than the limit of {limit} (set {MAX_PIXELS_ENV} to raise it)")
    if image.dtype != np.uint8:  # IMREAD_GRAYSCALE/COLOR already give 8 bits; keep the guarantee
        image = (image.astype(np.float64) / np.iinfo(image.dtype).max * 255).round().astype(np.uint8)
    if not grayscale:
        image = np.ascontiguousarray(image[..., ::-1])
    return image


def image_size(path: str | os.PathLike, max_pixels: int | None = None) -> tuple[int, int]:
    """(width, height) of the image :func:`read_image` returns for ``path``: after EXIF orientation.

    From the header for JPEG (with its EXIF orientation) and PNG; by decoding otherwise.
    """
    path, data = _load(path)
    _check(path, data, max_pixels)
    if data.startswith(b"\xff\xd8"):
        info = _jpeg_info(data)
        if info is not None:
            w, h, orientation, _ = info
            return (h, w) if orientation in (5, 6, 7, 8) else (w, h)
    elif data.startswith(b"\x89PNG\r\n\x1a\n") and b"eXIf" not in data:  # no orientation to apply
        w, h = header_size(data)
        return int(w), int(h)
    image = read_image(path, grayscale=True, max_pixels=max_pixels)
    return image.shape[1], image.shape[0]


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
