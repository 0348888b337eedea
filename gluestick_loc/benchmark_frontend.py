"""Timing of the SuperPoint + LSD wireframe front-end on a 640x480 image.

``python -m gluestick_loc.benchmark_frontend`` prints the median time per image. The
SuperPoint weights are a seeded random init (no download needed): the run time of the
network does not depend on the weight values, and with random weights SuperPoint finds
its full budget of keypoints, the slowest case of the post-processing.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import torch

from .models.wireframe import SuperPointWireframe


def synthetic_image(width: int = 640, height: int = 480, seed: int = 0) -> np.ndarray:
    """Deterministic grayscale uint8 (H, W) test scene: textured background, polygons, bars."""
    rng = np.random.default_rng(seed)
    # Smooth texture: low-resolution noise upsampled, plus fine noise.
    coarse = rng.uniform(60, 190, size=(height // 16 + 1, width // 16 + 1)).astype(np.float32)
    image = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    for _ in range(40):
        centre = rng.uniform([0, 0], [width, height])
        n = int(rng.integers(3, 7))
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        radii = rng.uniform(15, 70, n)
        poly = centre + np.stack([np.cos(angles), np.sin(angles)], 1) * radii[:, None]
        cv2.fillPoly(image, [np.round(poly * 16).astype(np.int32)], float(rng.uniform(0, 255)),
                     lineType=cv2.LINE_AA, shift=4)
    for _ in range(25):
        p, q = rng.uniform([0, 0], [width, height], size=(2, 2))
        cv2.line(image, tuple(np.round(p * 16).astype(int)), tuple(np.round(q * 16).astype(int)),
                 float(rng.uniform(0, 255)), int(rng.integers(2, 6)), lineType=cv2.LINE_AA, shift=4)
    image += rng.normal(0, 3, size=image.shape).astype(np.float32)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def _reset_peak_rss() -> bool:
    # Linux: writing 5 to clear_refs resets the VmHWM peak-RSS counter of this process.
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def time_frontend(repeats: int = 5, image: np.ndarray | None = None, num_threads: int | None = 2,
                  warmup: int = 1) -> dict[str, float]:
    """Time SuperPointWireframe (random SuperPoint weights) on ``image`` (default: the
    deterministic 640x480 synthetic_image()).

    Returns median_ms (median wall time of one call over ``repeats`` calls after
    ``warmup`` untimed calls), min_ms, and peak_mem_mb: the peak resident memory of the
    process during the timed calls (VmHWM after resetting it; the whole-process peak
    where the kernel does not allow the reset). ``num_threads`` sets torch's intra-op
    threads for the run (restored afterwards); None leaves it unchanged.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    image = synthetic_image() if image is None else image
    previous_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    try:
        extractor = SuperPointWireframe({"allow_random_weights": True})
        for _ in range(warmup):
            extractor(image)
        _reset_peak_rss()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            feats = extractor(image)
            times.append(time.perf_counter() - start)
        peak = _peak_rss_mb()
    finally:
        torch.set_num_threads(previous_threads)
    return {
        "median_ms": float(np.median(times) * 1e3),
        "min_ms": float(np.min(times) * 1e3),
        "peak_mem_mb": float(peak),
        "num_nodes": int(len(feats["keypoints"])),
        "num_lines": int(len(feats["lines"])),
    }


if __name__ == "__main__":
    result = time_frontend()
    print(", ".join(f"{k}: {v:.1f}" if isinstance(v, float) else f"{k}: {v}" for k, v in result.items()))
