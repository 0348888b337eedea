"""What machine a figure was measured on, for the captions and records of benchmarks and tables."""

from __future__ import annotations

import datetime
import os
import platform
import sys
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :mod:`platform` knows (e.g. 'x86_64')."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_record(module: str, argv: list[str] | None = None) -> dict:
    """Where and when a benchmark ran, for its JSON (the docs' table captions read these keys):
    ``machine`` (CPU model), ``cores``, ``load_average`` (1, 5, 15 min, at the end of the run),
    ``date`` (UTC) and ``command`` (``python -m module`` with ``argv``, default ``sys.argv[1:]``)."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    args = sys.argv[1:] if argv is None else list(argv)
    return {"machine": cpu_model(), "cores": os.cpu_count(),
            "load_average": [round(x, 2) for x in load] if load else None,
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "command": " ".join(["python -m", module, *args])}
