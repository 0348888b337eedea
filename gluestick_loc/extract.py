"""Moved to :mod:`gluestick_loc.stages.extract`; this path forwards to it."""

from .utils.moved import forward

__getattr__ = forward("gluestick_loc.extract", "gluestick_loc.stages.extract")

if __name__ == "__main__":
    __getattr__("cli")()
