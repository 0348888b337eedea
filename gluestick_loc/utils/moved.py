"""Old import paths kept for a deprecation period: a module that moved leaves a two-line shim.

    # gluestick_loc/benchmark.py
    from .utils.moved import forward
    __getattr__ = forward("gluestick_loc.benchmark", "gluestick_loc.benchmarks.speed")

Importing the old path warns once (``DeprecationWarning`` naming the new one); every attribute
is then looked up in the new module (the first of several that has it, for a module split in
two), so ``from old import name`` and ``old.main()`` keep working. A shim that was a
``python -m`` entry point adds ``if __name__ == "__main__": __getattr__("cli")()`` (its entry).
"""

from __future__ import annotations

import importlib
import warnings
from typing import Any, Callable


def forward(old: str, *new: str) -> Callable[[str], Any]:
    """A module ``__getattr__`` for ``old`` that forwards to the modules ``new`` (dotted names),
    looked up in order."""
    warnings.warn(f"{old} moved to {' and '.join(new)}; the old path forwards to it for now",
                  DeprecationWarning, stacklevel=2)

    def __getattr__(name: str) -> Any:
        if not (name.startswith("__") and name.endswith("__")):  # not module protocol (__path__, ...)
            for target in new:
                module = importlib.import_module(target)
                if hasattr(module, name):
                    return getattr(module, name)
        raise AttributeError(f"module {old!r} has no attribute {name!r} (it moved to {', '.join(new)})")

    return __getattr__


def moved_name(old: str, new: str, name: str) -> Any:
    """``name`` of module ``new``, looked up through module ``old`` where it used to be (a module
    ``__getattr__`` of a module that kept the rest): warns (``DeprecationWarning``), then forwards."""
    warnings.warn(f"{old}.{name} moved to {new}.{name}; the old name forwards to it for now",
                  DeprecationWarning, stacklevel=3)
    return getattr(importlib.import_module(new), name)
