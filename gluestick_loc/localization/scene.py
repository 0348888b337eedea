"""Moved to :mod:`gluestick_loc.datasets.scene` and :mod:`gluestick_loc.stages.pairs`; this path forwards to it."""

from ..utils.moved import forward

__getattr__ = forward("gluestick_loc.localization.scene", "gluestick_loc.datasets.scene", "gluestick_loc.stages.pairs")
