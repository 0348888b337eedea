"""Size and opening time of a run's report (a benchmark, not a test).

    python -m gluestick_loc.report.benchmark RUN [--repeats 3] [--max-mb 20] [--keep] [--out FILE]

``RUN`` is a scene's output folder. Its ``report.html`` is written again (timed; ``--keep``
measures the one already there), then opened ``--repeats`` times from disk in headless Chromium
exactly as the browser test opens it (:mod:`.browser`), after as many openings of an empty page
(Chromium's own start). "Opens" means: from launching Chromium until the page's own script has
drawn the recall table, the error curves, the 3D view and the per-query table (the DOM is dumped
after it; ``ready_ms`` is the page's clock for the same, from navigation start). The JSON
(``{RUN}/report_benchmark.json`` unless ``--out``) holds the size against the limit, every
opening's wall and CPU seconds (all Chromium processes), the page's own marks, what the page holds
(rows, figures, map points) and the machine (CPU, cores, load average, date).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import re
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

from ..cli import BadInput, cli_errors
from ..utils.fs import atomic_write_text
from . import MAX_MB, REPORT, write_report
from .data import SCENE_INFO, is_scene_dir
from . import browser
from ..utils.machine import cpu_model

OPEN_LIMIT_S = 5.0  # the target: a 1 000-query report opens in under 5 s


def embedded(html_path: str | Path) -> dict:
    """The data a report page draws (its ``<script id="data">`` JSON)."""
    text = Path(html_path).read_text()
    m = re.search(r'<script id="data" type="application/json">(.*?)</script>', text, re.S)
    if m is None:
        raise BadInput(f"{html_path} is not a localization report (no embedded data)")
    return json.loads(m.group(1).replace("<\\/", "</"))


def contents(d: dict) -> dict:
    """What a page holds: rows per variant, figures, map points and segments shown / lifted."""
    figs = [f for v in (d.get("figures") or {}).values() for f in v.values()]
    m = d.get("map") or {}
    return {"queries": len(d.get("queries", [])), "rows": {v: len(x["rows"]) for v, x in d["variants"].items()},
            "rows_with_figures": sum(f.get("reproj") is not None or f.get("match") is not None for f in figs),
            "images": len(d.get("images", [])), "image_bytes": sum(map(len, d.get("images", []))),
            "map_points": [m.get("shown_points"), m.get("num_points")],
            "map_segments": [m.get("shown_lines"), m.get("num_lines")], "notes": d.get("notes", [])}


def machine() -> dict:
    """Where the figures come from."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "load_average": [round(x, 2) for x in load] if load else None,
            "date_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M"), "python": sys.version.split()[0],
            "chromium": browser.version()}


def _timed_open(path: Path, exe: str) -> dict:
    """One opening: wall seconds, CPU seconds of Chromium's processes, the page's own record."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = browser.open_page(path, exe=exe)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    err = re.search(r'id="js-errors"[^>]*>(.*?)</div>', load.dom, re.S)
    return {"wall_s": round(load.seconds, 3), "cpu_s": round(cpu, 3), "ready_ms": load.ready_ms,
            "marks": load.body.get("data-marks", ""), "webgl": load.body.get("data-webgl") == "1",
            "js_errors": err.group(1) if err else "", "ran_to_end": load.ready_ms is not None}


def measure(scene_dir: str | Path, repeats: int = 3, max_mb: float = MAX_MB, keep: bool = False) -> dict:
    """The benchmark's record of one scene folder (see the module doc)."""
    scene_dir = Path(scene_dir)
    exe = browser.chromium_executable()
    if exe is None:
        raise BadInput("Chromium is not installed (Debian: apt-get install chromium): nothing to measure")
    path = scene_dir / REPORT
    build_s = None
    if keep:
        if not path.is_file():
            raise BadInput(f"--keep: {path} does not exist")
    else:
        t0 = time.perf_counter()
        path = write_report(scene_dir, max_mb)
        build_s = round(time.perf_counter() - t0, 2)
    size = path.stat().st_size
    with tempfile.TemporaryDirectory() as tmp:
        empty = Path(tmp) / "empty.html"
        empty.write_text("<!DOCTYPE html><html><body><script>document.body.dataset.readyMs = "
                         "performance.now().toFixed(0);</script></body></html>\n")
        start = [_timed_open(empty, exe) for _ in range(repeats)]
    opens = [_timed_open(path, exe) for _ in range(repeats)]
    wall = statistics.median(o["wall_s"] for o in opens)
    ready = [o["ready_ms"] for o in opens if o["ready_ms"] is not None]
    return {
        "report": str(path), "command": "python -m gluestick_loc.report.benchmark " + " ".join(sys.argv[1:]),
        "size_mb": round(size / 1e6, 2), "limit_mb": max_mb, "within_limit": size <= max_mb * 1e6,
        "build_s": build_s, "contents": contents(embedded(path)),
        "open_s_median": wall, "open_limit_s": OPEN_LIMIT_S,
        "opens_in_time": wall < OPEN_LIMIT_S and all(o["ran_to_end"] and not o["js_errors"] for o in opens),
        "ready_ms_median": statistics.median(ready) if ready else None,
        "cpu_s_median": statistics.median(o["cpu_s"] for o in opens),
        "chromium_start_s_median": statistics.median(o["wall_s"] for o in start),
        "chromium_start_cpu_s_median": statistics.median(o["cpu_s"] for o in start),
        "opens": opens, "machine": machine(),
    }


def markdown(rec: dict) -> str:
    """The table of one record, with its caption (``docs_tables`` generator "report_benchmark")."""
    c, m = rec["contents"], rec["machine"]
    load = ", ".join(f"{x:g}" for x in m["load_average"] or [])
    rows = [f"Run: {m['cpu']}, {m['cores']} cores, load average {load}, {m['chromium']}, {m['date_utc']} UTC, "
            f"`{rec['command']}`.", "",
            "| opening | launch to dumped page, s | navigation to drawn (`ready_ms`), s | Chromium CPU, s | "
            "JavaScript errors |", "|---|---|---|---|---|"]
    for i, o in enumerate(rec["opens"], 1):
        ready = "did not finish" if o["ready_ms"] is None else f"{o['ready_ms'] / 1e3:.2f}"
        rows.append(f"| {i} | {o['wall_s']:.2f} | {ready} | {o['cpu_s']:.2f} | {o['js_errors'] or 'none'} |")
    return ("\n".join(rows) + f"\n\n{rec['size_mb']:.1f} MB (limit {rec['limit_mb']:g}), "
            f"{sum(c['rows'].values())} rows ({', '.join(f'{v} {k}' for k, v in c['rows'].items())}), "
            f"{c['rows_with_figures']} with figures, {c['map_points'][0]} of {c['map_points'][1]} map points and "
            f"{c['map_segments'][0]} of {c['map_segments'][1]} segments shown; an empty page takes "
            f"{rec['chromium_start_s_median']:.2f} s (Chromium's start). Opens within {rec['open_limit_s']:g} s "
            f"(median over the openings, launch to dumped page): {'yes' if rec['opens_in_time'] else 'no'}.\n")


@cli_errors
def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m gluestick_loc.report.benchmark", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="a scene's output folder (holding scene.json or a variant's logs)")
    p.add_argument("--repeats", type=int, default=3, help="openings of the report (and of an empty page)")
    p.add_argument("--max-mb", type=float, default=MAX_MB, help=f"the report's size limit (default {MAX_MB:g})")
    p.add_argument("--keep", action="store_true", help="measure the report.html already there")
    p.add_argument("--out", type=Path, help="JSON file (default RUN/report_benchmark.json)")
    a = p.parse_args(argv)
    if not is_scene_dir(a.run):
        raise BadInput(f"{a.run} is not a scene's output folder (no {SCENE_INFO} and no variant folder with "
                       f"logs.jsonl, results.txt or metrics.json)")
    if a.repeats < 1:
        raise BadInput(f"--repeats must be at least 1, got {a.repeats}")
    rec = measure(a.run, a.repeats, a.max_mb, a.keep)
    text = json.dumps(rec, indent=1) + "\n"
    atomic_write_text(a.out or a.run / "report_benchmark.json", text)
    sys.stdout.write(text)


if __name__ == "__main__":
    main()
