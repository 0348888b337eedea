"""Moved to :mod:`gluestick_loc.benchmarks.speed` (``python -m gluestick_loc.benchmarks.speed``); this path forwards to it."""

from .utils.moved import forward

__getattr__ = forward("gluestick_loc.benchmark", "gluestick_loc.benchmarks.speed")

if __name__ == "__main__":
    __getattr__("main")()
