"""LSD line segments as the GlueStick reference front-end detects them.

pytlsd (Grompone von Gioi's LSD) runs on the uint8 image at increasing scales until one
scale yields enough raw segments; short segments are dropped and the longest kept.
Coordinates are full-resolution pixels with pixel centres at integers (pytlsd divides
by the scale and adds no offset), endpoints ordered as LSD returns them.
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import os
from typing import Sequence

import numpy as np
import pytlsd

DEFAULT_SCALES: tuple[float, ...] = (0.3, 0.4, 0.5, 0.7, 0.8, 1.0)

# pytlsd 0.0.2, the build on PyPI, leaks the gradient buffers of every call (about 50 MB per
# 640x480 image through all six scales; a known bug fixed upstream after that release). So LSD
# runs in a helper process that is replaced every few images, which hands the memory back.
# GLUESTICK_LOC_LSD_IN_PROCESS=1 runs it in this process instead.
TASKS_PER_WORKER = 8
_pool: tuple[int, object] | None = None  # (pid that created it, multiprocessing pool)


def _close_pool() -> None:
    global _pool
    if _pool is not None and _pool[0] == os.getpid():
        _pool[1].terminate()
    _pool = None


def _worker_pool():
    """The LSD helper pool of this process, or None where one cannot be used."""
    global _pool
    if os.environ.get("GLUESTICK_LOC_LSD_IN_PROCESS") == "1" or mp.current_process().daemon:
        return None  # daemonic processes (e.g. pool workers) may not start children
    if _pool is None or _pool[0] != os.getpid():  # none yet, or inherited through a fork
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        _pool = (os.getpid(), mp.get_context(method).Pool(1, maxtasksperchild=TASKS_PER_WORKER))
        atexit.register(_close_pool)
    return _pool[1]


def run_lsd_multiscale(image_u8: np.ndarray, min_count: int,
                       scales: Sequence[float] = DEFAULT_SCALES) -> tuple[np.ndarray, float]:
    """Run pytlsd at each scale in order and stop at the first with >= min_count segments.

    Returns the raw pytlsd output [n, 5] float32 (x1, y1, x2, y2, angle precision) of that
    scale, or of the last scale when none reaches min_count, and the scale used.
    """
    if len(scales) == 0:
        raise ValueError("scales must not be empty")
    segs = np.zeros((0, 5), np.float32)
    scale = float(scales[-1])
    for scale in scales:
        segs = pytlsd.lsd(image_u8, scale=float(scale))
        if len(segs) >= min_count:
            break
    return np.asarray(segs, dtype=np.float32).reshape(-1, 5), float(scale)


def detect_lsd_lines(image_u8: np.ndarray, max_n_lines: int = 250, min_length: float = 15,
                     scales: Sequence[float] = DEFAULT_SCALES) -> tuple[np.ndarray, np.ndarray]:
    """Detect at most ``max_n_lines`` LSD segments on a grayscale uint8 image (H, W).

    Returns lines (L, 2, 2) float32 ((x1, y1), (x2, y2)) and raw scores (L,) float32 =
    angle precision * sqrt(length), sorted by descending score (numpy's default argsort
    of -score, as the reference). Segments shorter than ``min_length`` px are dropped. An
    image without segments gives arrays of shape (0, 2, 2) and (0,).
    """
    image_u8 = np.asarray(image_u8)
    if image_u8.ndim != 2 or image_u8.dtype != np.uint8:
        raise ValueError(f"detect_lsd_lines expects a (H, W) uint8 image, got {image_u8.shape} {image_u8.dtype}")
    if image_u8.size == 0:
        raise ValueError(f"detect_lsd_lines got an empty image of shape {image_u8.shape}")
    if max_n_lines <= 0:
        return np.zeros((0, 2, 2), np.float32), np.zeros((0,), np.float32)
    image_u8 = np.ascontiguousarray(image_u8)
    pool = _worker_pool()
    if pool is None:
        segs, _ = run_lsd_multiscale(image_u8, max_n_lines, tuple(scales))
    else:
        segs, _ = pool.apply(run_lsd_multiscale, (image_u8, max_n_lines, tuple(scales)))
    lines = segs[:, :4].reshape(-1, 2, 2)
    lengths = np.linalg.norm(lines[:, 1] - lines[:, 0], axis=1)  # float32, as the reference
    keep = lengths >= min_length
    lines, lengths = lines[keep], lengths[keep]
    scores = segs[keep, 4] * np.sqrt(lengths)
    order = np.argsort(-scores)[:max_n_lines]
    return (np.ascontiguousarray(lines[order], dtype=np.float32),
            np.ascontiguousarray(scores[order], dtype=np.float32))
