"""Timing of the GlueStick matcher network on synthetic but realistic inputs.

``time_matcher(num_nodes, num_lines)`` builds the full default model (256-d, 9 self + 9 cross
layers) with random weights and times one image pair of ``num_nodes`` nodes and ``num_lines``
lines per image, nodes inside a 640x480 image, junction nodes first (every junction index < 2L).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import torch

from gluestick_loc.models.gluestick import GlueStick

IMAGE_WH = (640, 480)


def random_pair(num_nodes: int, num_lines: int, dim: int = 256, seed: int = 0) -> dict[str, torch.Tensor]:
    """Inputs of ``GlueStick.forward`` for one synthetic pair (B = 1), see module doc."""
    if num_lines and 2 * num_lines > num_nodes:
        raise ValueError(f"{num_lines} lines need 2 * {num_lines} junction nodes, got {num_nodes} nodes")
    g = torch.Generator().manual_seed(seed)
    w, h = IMAGE_WH
    data: dict[str, torch.Tensor] = {}
    for i in range(2):
        kpts = torch.rand(1, num_nodes, 2, generator=g) * torch.tensor([w - 1.0, h - 1.0])
        desc = torch.nn.functional.normalize(torch.randn(1, dim, num_nodes, generator=g), dim=1)
        # each line joins two distinct junction nodes among the first 2L
        a = torch.randint(0, max(2 * num_lines, 1), (1, num_lines), generator=g)
        off = torch.randint(1, max(2 * num_lines, 2), (1, num_lines), generator=g)
        junc = torch.stack([a, (a + off) % max(2 * num_lines, 1)], -1)  # [1, L, 2]
        data.update({
            f"keypoints{i}": kpts,
            f"keypoint_scores{i}": torch.rand(1, num_nodes, generator=g),
            f"descriptors{i}": desc,
            f"lines{i}": kpts[0][junc],  # [1, L, 2, 2], endpoints on their junction nodes
            f"lines_junc_idx{i}": junc,
            f"line_scores{i}": torch.rand(1, num_lines, generator=g),
            f"image_size{i}": torch.tensor([[float(w), float(h)]]),
        })
    return data


def _rss_mb(field: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    try:  # Linux: writing 5 resets the peak resident set size (VmHWM) of this process
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def time_matcher(num_nodes: int, num_lines: int, repeats: int = 5, conf: dict | None = None) -> dict:
    """Median wall time of one forward pass (inference mode) of the default GlueStick model.

    Returns ``median_ms``, ``times_ms`` (every repeat, after one warm-up run), ``peak_mem_mb``
    (peak resident memory of the process during the timed runs; None where /proc is missing),
    ``base_mem_mb`` (resident memory before them) and ``threads`` (torch intra-op threads).
    """
    torch.manual_seed(0)
    model = GlueStick(conf).eval()
    data = random_pair(num_nodes, num_lines, model.conf["input_dim"])
    with torch.inference_mode():
        model(data)  # warm-up: allocator, fused-weight cache, kernel selection
        base = _rss_mb("VmRSS")
        peak_ok = _reset_peak_rss()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(data)
            times.append((time.perf_counter() - t0) * 1e3)
    peak = _rss_mb("VmHWM") if peak_ok else None
    return {
        "median_ms": statistics.median(times),
        "times_ms": times,
        "peak_mem_mb": peak,
        "base_mem_mb": base,
        "threads": torch.get_num_threads(),
    }


if __name__ == "__main__":
    torch.set_num_threads(2)
    for n, l in ((1000, 250), (2000, 500)):
        r = time_matcher(n, l)
        print(f"{n} nodes / {l} lines per image: median {r['median_ms']:.0f} ms, "
              f"peak RSS {r['peak_mem_mb']:.0f} MB")
