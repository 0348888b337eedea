"""Old import paths kept for a deprecation period: a module that moved leaves a two-line shim.

    # gluestick_loc/benchmark.py
    from .utils.moved import forward
    __getattr__ = forward("gluestick_loc.benchmark", "gluestick_loc.benchmarks.speed")

Importing the old path warns once (``DeprecationWarning`` naming the new one); every attribute
is then looked up in the new module, so ``from old import name`` and ``old.main()`` keep working.
A shim that was a ``python -m`` entry point adds ``if __name__ == "__main__": __getattr__("main")()``.
"""

from __future__ import annotations

import importlib
import warnings
from typing import Any, Callable


def forward(old: str, new: str) -> Callable[[str], Any]:
    """A module ``__getattr__`` for ``old`` that forwards to ``new`` (both dotted module names)."""
    warnings.warn(f"{old} moved to {new}; the old path forwards to it for now", DeprecationWarning,
                  stacklevel=2)

    def __getattr__(name: str) -> Any:
        if name.startswith("__") and name.endswith("__"):  # module protocol lookups (__path__, ...)
            raise AttributeError(name)
        return getattr(importlib.import_module(new), name)

    return __getattr__
