"""The tables of ``docs/*.md``, generated from committed JSON, never typed.

A generated table sits between two markers naming its generator and its JSON::

    <!-- table: recall_tables docs/data/localization_recall.json -->
    | ... |
    <!-- /table -->

    python -m gluestick_loc.evaluation.docs_tables docs/*.md            # rewrite the tables
    python -m gluestick_loc.evaluation.docs_tables --check docs/*.md    # exit 1 where one differs

The speed table compares with the authors' code in one run of ``ab_reference.py`` (the A/B script
kept beside the project, which prints its rows); its printout becomes the table's JSON with::

    python -m gluestick_loc.evaluation.docs_tables --record-ab docs/data/ab_reference.json \
        --command "ab_reference.py --rounds 5" < ab_output.txt

Paths are relative to the working directory (the repository root). The generators are the
``markdown`` functions of the modules that wrote the JSON (:data:`GENERATORS`).
"""

from __future__ import annotations

import argparse
import datetime
import json
import re
import sys
from pathlib import Path
from typing import Callable

from ..cli import cli_errors
from ..utils.fs import atomic_write_text
from ..utils.machine import cpu_model


def _generators() -> dict[str, Callable[[dict], str]]:
    from ..benchmarks import ransac, speed
    from ..report import benchmark as report_benchmark
    from . import adaptive, correspondences, localization_settings, recall_tables, support_sweep, tables

    return {"adaptive": adaptive.markdown, "correspondences": correspondences.markdown,
            "recall_tables": recall_tables.markdown, "localization_settings": localization_settings.markdown_from_json,
            "support_sweep": support_sweep.markdown_from_json, "two_view": tables.two_view_markdown,
            "ab_reference": ab_reference_markdown, "report_benchmark": report_benchmark.markdown,
            "ransac": ransac.markdown, "speed_localization": speed.localization_markdown,
            "batched_pairs": speed.batched_markdown}


_AB_MATCHER = re.compile(r"^\| (\d+)/(\d+) \| ([\d.]+) \| ([\d.]+) \| [^|]+ \| ([\d.]+|nan) \| [^|]+ \| ([\d.e+-]+) \| "
                         r"(True|False) / (True|False) \|$")
_AB_FRONTEND = re.compile(r"^\| front-end \| reference ([\d.]+) ms \| ours ([\d.]+) ms \|")
_AB_NODES = re.compile(r"reference (\d+) nodes / (\d+) lines; ours (\d+) nodes / (\d+) lines")


def record_ab(text: str, command: str, load: str = "", machine: str | None = None,
              date: str | None = None) -> dict:
    """The JSON of one ``ab_reference.py`` run from its printout ``text``.

    Keeps the numbers of its matcher rows (nodes/lines, median ms of the reference and of ours,
    bf16 ms or None, max |delta log-assignment|, whether the matches are equal) and of its
    front-end row, with the machine, date, load and command the caption names. Raises
    ``ValueError`` when the printout holds no row.
    """
    threads = re.search(r", (\d+) threads", text)
    rows, frontend = [], None
    for line in text.splitlines():
        m = _AB_MATCHER.match(line.strip())
        if m:
            bf = None if m[5] == "nan" else float(m[5])
            rows.append({"nodes": int(m[1]), "lines": int(m[2]), "reference_ms": float(m[3]),
                         "ours_ms": float(m[4]), "ours_bf16_ms": bf, "max_dlog": float(m[6]),
                         "equal": m[7] == "True", "equal_bf16": m[8] == "True" if bf is not None else None})
        f = _AB_FRONTEND.match(line.strip())
        if f:
            frontend = {"reference_ms": float(f[1]), "ours_ms": float(f[2])}
    nodes = _AB_NODES.search(text)
    if frontend is not None and nodes:
        frontend.update(reference_nodes=int(nodes[1]), reference_lines=int(nodes[2]),
                        ours_nodes=int(nodes[3]), ours_lines=int(nodes[4]))
    if not rows and frontend is None:
        raise ValueError("No row of ab_reference.py found in its printout (expected '| N/L | ... |' lines)")
    return {"machine": machine or cpu_model(), "date": date or datetime.date.today().isoformat(),
            "command": command, "load": load, "threads": int(threads[1]) if threads else None,
            "matcher": rows, "frontend": frontend,
            "bf16_left_out": "bf16 left out" in text,
            # the script's own lines (its rows and notes), without the warnings of the libraries it ran
            "printout": "\n".join(ln for ln in text.splitlines()
                                   if ln.startswith(("torch ", "bf16 left out", "|", "front-end")))}


def ab_reference_markdown(bundle: dict) -> str:
    """Ratios of the authors' time to ours (>1: ours is faster) of one ``ab_reference.py`` run."""
    threads = f"{bundle['threads']} threads, " if bundle.get("threads") else ""
    load = f", load {bundle['load']}" if bundle.get("load") else ""
    out = [f"Authors' code (cvg/GlueStick) time / ours, same weights and inputs, timed alternately in one run "
           f"({threads}medians). {bundle['machine']}{load}, {bundle['date']}: `{bundle['command']}`.", "",
           "| what | size | authors' / ours, fp32 | authors' / ours, bf16 | same outputs |", "|---|---|---|---|---|"]
    for r in bundle["matcher"]:
        bf = (f"{r['reference_ms'] / r['ours_bf16_ms']:.2f}x" if r.get("ours_bf16_ms") else
              "- (no native bf16)" if bundle.get("bf16_left_out") else "-")
        same = "matches equal" if r["equal"] else "matches differ"
        out.append(f"| matcher (256-d, 9 blocks) | {r['nodes']} nodes / {r['lines']} lines per image "
                   f"| {r['reference_ms'] / r['ours_ms']:.2f}x | {bf} | {same}, max log-assignment diff {r['max_dlog']:.1e} |")
    f = bundle.get("frontend")
    if f:
        size = (f"640x480, {f['ours_nodes']} nodes / {f['ours_lines']} lines" if "ours_nodes" in f else "640x480")
        same = ("same counts" if (f.get("ours_nodes"), f.get("ours_lines")) == (f.get("reference_nodes"), f.get("reference_lines"))
                else "counts differ")
        out.append(f"| front-end: SuperPoint + LSD + wireframe | {size} | {f['reference_ms'] / f['ours_ms']:.2f}x | - | {same} |")
    return "\n".join(out) + "\n"


def caption(bundle: dict, body: str) -> str:
    """``body`` with a first line giving the machine, date and command of ``bundle`` that it lacks.

    A generator that writes them itself (e.g. ``recall_tables``) gets nothing added; a JSON without
    a ``machine`` says so instead of leaving it out.
    """
    machine = bundle.get("machine") or "machine not recorded"
    if isinstance(machine, dict):  # a record of its own machine fields (e.g. the report benchmark's)
        machine = machine.get("cpu") or "machine not recorded"
    parts = [machine if machine not in body else None,
             bundle.get("date") if bundle.get("date") and bundle["date"] not in body else None,
             f"`{bundle['command']}`" if bundle.get("command") and bundle["command"] not in body else None]
    parts = [x for x in parts if x]
    return (f"Run: {', '.join(parts)}.\n\n" if parts else "") + body


BLOCK = re.compile(r"(<!-- table: (?P<gen>\w+) (?P<json>\S+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)


def render(text: str, root: Path = Path(".")) -> str:
    """``text`` with every generated table made again from its JSON (``root``: where paths start)."""
    gens = _generators()

    def one(m: re.Match) -> str:
        gen, path = m["gen"], root / m["json"]
        if gen not in gens:
            raise ValueError(f"Unknown table generator {gen!r} in a docs marker; one of {sorted(gens)}")
        if not path.is_file():
            raise FileNotFoundError(f"Table data {path} (named in a docs marker) not found")
        bundle = json.loads(path.read_text())
        return m.group(1) + caption(bundle, gens[gen](bundle)) + m.group(5)

    return BLOCK.sub(one, text)


@cli_errors
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="*", type=Path)
    p.add_argument("--check", action="store_true", help="only compare; exit 1 where a table differs")
    p.add_argument("--record-ab", type=Path, metavar="JSON",
                   help="write the JSON of one ab_reference.py run, its printout read from stdin")
    p.add_argument("--command", default="ab_reference.py", help="with --record-ab: the command that ran")
    p.add_argument("--load", default="", help="with --record-ab: the load average around the run")
    a = p.parse_args(argv)
    if a.record_ab:
        bundle = record_ab(sys.stdin.read(), a.command, a.load)
        atomic_write_text(a.record_ab, json.dumps(bundle, indent=1) + "\n")
        print(ab_reference_markdown(bundle))
        return 0
    if not a.files:
        p.error("name the Markdown files whose tables to make (or --record-ab)")
    stale = []
    for f in a.files:
        text = f.read_text()
        new = render(text)
        if new != text:
            stale.append(f)
            if not a.check:
                atomic_write_text(f, new)
    if a.check and stale:
        print("Tables out of date (run python -m gluestick_loc.evaluation.docs_tables on them): "
              + ", ".join(map(str, stale)), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
