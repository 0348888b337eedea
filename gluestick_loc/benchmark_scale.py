"""Moved to :mod:`gluestick_loc.benchmarks.scale` (``python -m gluestick_loc.benchmarks.scale``); this path forwards to it."""

from .utils.moved import forward

__getattr__ = forward("gluestick_loc.benchmark_scale", "gluestick_loc.benchmarks.scale")

if __name__ == "__main__":
    __getattr__("main")()
