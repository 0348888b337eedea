"""Image side of the real-image corpus: decoding with corruption checks, bounded resizing and
perceptual hashes for near-duplicate removal.

The perceptual hash is the DCT hash ("pHash"): the grey image is area-resized to 32 x 32, its
2-D DCT taken, and the 8 x 8 lowest frequencies compared with their median, giving 64 bits stored
as one ``uint64``. Two hashes are near-duplicates when their Hamming distance (number of
differing bits) is at most a threshold; the distances of one hash to many are computed at once
with ``np.bitwise_count`` on XORed ``uint64`` arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

IMAGE_EXTS = (".jpg", ".jpeg", ".png")


class UndecodableImage(ValueError):
    """An image file that is corrupt, truncated or not an image; the message is the reason."""


@dataclass
class Decoded:
    """A decoded image: ``bgr`` (H, W, 3) uint8, OpenCV channel order."""

    bgr: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.bgr.shape[1]), int(self.bgr.shape[0])


def _truncated(data: bytes) -> str | None:
    """Why the encoded bytes look cut short, or None (OpenCV decodes a truncated JPEG silently).
    The format is read from the bytes, not the file name (packages ship PNGs named ``.jpg``)."""
    tail = data.rstrip(b"\0")[-4096:]
    if data[:2] == b"\xff\xd8" and b"\xff\xd9" not in tail:
        return "truncated JPEG (no end-of-image marker)"
    if data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in tail:
        return "truncated PNG (no IEND chunk)"
    return None


def decode(data: bytes) -> Decoded:
    """Decode JPEG/PNG bytes to 8-bit BGR (grey expanded, 16 bit scaled down; of an image with
    alpha, only its opaque part, see :func:`opaque_part`).

    Raises :class:`UndecodableImage` with the reason for a corrupt, truncated or empty file."""
    if not data:
        raise UndecodableImage("empty file")
    why = _truncated(data)
    if why:
        raise UndecodableImage(why)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise UndecodableImage("not decodable by OpenCV")
    if img.dtype != np.uint8:
        img = (img.astype(np.float32) * (255.0 / np.iinfo(img.dtype).max)).round().astype(np.uint8) \
            if np.issubdtype(img.dtype, np.integer) else np.clip(img * 255.0, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = opaque_part(img)
    return Decoded(np.ascontiguousarray(img[..., :3]))


def opaque_part(bgra: np.ndarray, min_opaque: float = 0.98) -> np.ndarray:
    """The rows and columns of a (H, W, 4) image that are almost all opaque (alpha > 250), as
    (h, w, 3): a panorama strip's transparent sky or a cut-out's background is no texture.
    An image with no such row or column gives a (0, 0, 3) array (then dropped as small)."""
    opaque = bgra[..., 3] > 250
    rows = np.flatnonzero(opaque.mean(axis=1) >= min_opaque)
    if len(rows) == 0:
        return bgra[:0, :0, :3]
    cols = np.flatnonzero(opaque[rows[0]:rows[-1] + 1].mean(axis=0) >= min_opaque)
    if len(cols) == 0:
        return bgra[:0, :0, :3]
    return bgra[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1, :3]


def resize_bounded(bgr: np.ndarray, max_side: int) -> np.ndarray:
    """``bgr`` (H, W, 3) area-downscaled so that max(H, W) <= ``max_side`` (never upscaled)."""
    h, w = bgr.shape[:2]
    scale = max_side / max(h, w)
    if scale >= 1.0:
        return bgr
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)


def grey_std(bgr: np.ndarray) -> float:
    """Standard deviation of the grey levels (0-255) of a (H, W, 3) image: ~0 for flat images."""
    small = cv2.resize(bgr, (64, 64), interpolation=cv2.INTER_AREA)
    return float(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY).std())


def phash(bgr: np.ndarray) -> np.uint64:
    """64-bit DCT perceptual hash of a (H, W, 3) uint8 BGR image (see the module docstring)."""
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    small = cv2.resize(grey, (32, 32), interpolation=cv2.INTER_AREA)
    low = cv2.dct(small)[:8, :8].reshape(-1)
    bits = low > np.median(low[1:])  # the DC term (overall brightness) would skew the median
    return np.packbits(bits).view(">u8")[0].astype(np.uint64)


def hash_hex(h: np.uint64 | int) -> str:
    """A hash as 16 hex digits (the manifest's and the reserved list's form)."""
    return f"{int(h):016x}"


def parse_hash(text: str) -> np.uint64:
    """The inverse of :func:`hash_hex`."""
    return np.uint64(int(text, 16))


def hamming(h: np.uint64, others: np.ndarray) -> np.ndarray:
    """Hamming distances (N,) int between one hash and ``others`` (N,) uint64."""
    if len(others) == 0:
        return np.zeros(0, np.int64)
    return np.bitwise_count(np.asarray(others, np.uint64) ^ np.uint64(h)).astype(np.int64)


def first_of_near_duplicates(hashes: np.ndarray, threshold: int) -> np.ndarray:
    """Greedy near-duplicate removal in the given order.

    Args:
        hashes: (N,) uint64 perceptual hashes, in the order of preference.
        threshold: largest Hamming distance that counts as a near-duplicate.
    Returns:
        (N,) int: -1 for an image kept, else the index of the kept image it duplicates (the first
        kept one within ``threshold``).
    """
    hashes = np.asarray(hashes, np.uint64)
    owner = np.full(len(hashes), -1, np.int64)
    kept: list[int] = []
    kept_hashes = np.zeros(len(hashes), np.uint64)
    for i, h in enumerate(hashes):
        d = hamming(h, kept_hashes[: len(kept)])
        close = np.flatnonzero(d <= threshold)
        if len(close):
            owner[i] = kept[int(close[0])]
        else:
            kept_hashes[len(kept)] = h
            kept.append(i)
    return owner
