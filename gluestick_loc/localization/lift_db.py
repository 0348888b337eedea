"""Moved to :mod:`gluestick_loc.stages.lift`; this path forwards to it."""

from ..utils.moved import forward

__getattr__ = forward("gluestick_loc.localization.lift_db", "gluestick_loc.stages.lift")
