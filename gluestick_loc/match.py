"""Moved to :mod:`gluestick_loc.stages.match`; this path forwards to it."""

from .utils.moved import forward

__getattr__ = forward("gluestick_loc.match", "gluestick_loc.stages.match")

if __name__ == "__main__":
    __getattr__("cli")()
