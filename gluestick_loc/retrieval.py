"""Moved to :mod:`gluestick_loc.stages.pairs`; this path forwards to it."""

from .utils.moved import forward

__getattr__ = forward("gluestick_loc.retrieval", "gluestick_loc.stages.pairs")

if __name__ == "__main__":
    __getattr__("cli")()
