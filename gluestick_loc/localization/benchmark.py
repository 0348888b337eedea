"""Moved to :mod:`gluestick_loc.benchmarks.ransac` (``python -m gluestick_loc.benchmarks.ransac``); this path forwards to it."""

from ..utils.moved import forward

__getattr__ = forward("gluestick_loc.localization.benchmark", "gluestick_loc.benchmarks.ransac")

if __name__ == "__main__":
    __getattr__("main")()
