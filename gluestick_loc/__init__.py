"""gluestick_loc: visual localization with points and lines."""

__version__ = "0.1.0"
