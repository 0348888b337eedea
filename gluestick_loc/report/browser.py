"""Opening a report in headless Chromium: what the browser test and the benchmark both do.

A page is opened from disk (``file://``) by a fresh Chromium process with a fresh profile and
software WebGL (SwiftShader), as on a machine without a GPU. ``--dump-dom`` returns the document
once its scripts have run; the report's own script records on ``<body>`` when it has drawn the
table, the curves and the 3D view (``data-ready-ms``, milliseconds since navigation started) and
how long each part took (``data-marks``).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

WINDOW = (1400, 1600)  # px, the screenshot's size
FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
         "--force-device-scale-factor=1", f"--window-size={WINDOW[0]},{WINDOW[1]}", "--no-first-run",
         "--disable-extensions")
# Virtual time: the dump waits for the page's timers (up to this many virtual ms) instead of
# returning at the load event.
VIRTUAL_TIME_MS = 15_000


def chromium_executable() -> str | None:
    """Chromium's (or Chrome's) executable on PATH, or None."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        exe = shutil.which(name)
        if exe:
            return exe
    return None


@dataclass
class Load:
    """One opening of a page: the DOM after its scripts, the process's wall time (launch to
    dump, seconds) and what the page recorded on ``<body>``."""

    dom: str
    seconds: float
    body: dict[str, str] = field(default_factory=dict)

    @property
    def ready_ms(self) -> float | None:
        """Milliseconds from navigation start to the page's script having drawn everything
        (None: the script did not run to its end)."""
        v = self.body.get("data-ready-ms")
        return float(v) if v is not None else None


def body_attributes(dom: str) -> dict[str, str]:
    """The ``data-*`` attributes of a dumped document's ``<body>``."""
    m = re.search(r"<body([^>]*)>", dom)
    return dict(re.findall(r'(data-[\w-]+)="([^"]*)"', m.group(1))) if m else {}


def open_page(html: str | Path, fragment: str = "", exe: str | None = None, virtual_time: bool = True,
              timeout: float = 120.0) -> Load:
    """Open ``html`` (a file) with ``fragment`` (e.g. ``#q=NAME``) and return its :class:`Load`.

    Raises:
        FileNotFoundError: no Chromium on PATH (and no ``exe``).
        subprocess.TimeoutExpired: the page did not finish within ``timeout`` seconds.
    """
    exe = exe or chromium_executable()
    if exe is None:
        raise FileNotFoundError("Chromium is not installed (Debian: apt-get install chromium)")
    url = Path(html).resolve().as_uri() + fragment
    flags = [*FLAGS, *([f"--virtual-time-budget={VIRTUAL_TIME_MS}"] if virtual_time else [])]
    with tempfile.TemporaryDirectory() as profile:
        t0 = time.perf_counter()
        dom = subprocess.run([exe, *flags, f"--user-data-dir={profile}", "--dump-dom", url], capture_output=True,
                             text=True, timeout=timeout).stdout
        seconds = time.perf_counter() - t0
    return Load(dom, seconds, body_attributes(dom))


def screenshot(html: str | Path, out_png: str | Path, fragment: str = "", exe: str | None = None,
               timeout: float = 120.0) -> Path:
    """A ``WINDOW``-sized PNG screenshot of the page (after its timers, in virtual time)."""
    exe = exe or chromium_executable()
    if exe is None:
        raise FileNotFoundError("Chromium is not installed (Debian: apt-get install chromium)")
    url = Path(html).resolve().as_uri() + fragment
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([exe, *FLAGS, f"--virtual-time-budget={VIRTUAL_TIME_MS}", f"--user-data-dir={profile}",
                        f"--screenshot={Path(out_png).resolve()}", url], capture_output=True, timeout=timeout)
    return Path(out_png)


def version(exe: str | None = None) -> str:
    """``chromium --version``'s first line ('' when it cannot be run)."""
    exe = exe or chromium_executable()
    try:
        out = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=30).stdout if exe else ""
    except (OSError, subprocess.TimeoutExpired):
        return ""
    return out.strip().splitlines()[0] if out.strip() else ""
