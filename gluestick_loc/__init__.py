"""gluestick_loc: visual localization with points and lines."""

__version__ = "0.1.0"


def __getattr__(name):  # keep `import gluestick_loc` light: torch loads only when needed
    if name in ("Matcher", "TwoViewMatches"):
        from . import api

        return getattr(api, name)
    raise AttributeError(name)
