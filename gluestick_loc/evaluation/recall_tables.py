"""Localization recall tables for the docs, generated from the JSON the batch runs wrote.

    python -m gluestick_loc.evaluation.recall_tables --run shipped=outputs/batch --run shipped=outputs/batch_hard \
        [--run "two-view rules=outputs/batch_hard_twoview" ...] --json docs/data/localization_recall.json \
        --md docs/localization_results.md [--command "..."] [--groups inloc_stairs ...]
    python -m gluestick_loc.evaluation.recall_tables --from-json docs/data/localization_recall.json --md docs/localization_results.md

``--run LABEL=DIR`` takes a ``pipelines.run`` batch output (its ``summary.json``); batch entries
named ``<name>_s<seed>`` are grouped over seeds. The bundle JSON keeps every row with the machine,
the date and the command; the Markdown is made from that JSON alone, so a test can check that the
committed tables are what the committed JSON gives (:func:`markdown`).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..cli import cli_errors
from ..utils.fs import atomic_write_text
from ..utils.machine import cpu_model

VARIANT_ORDER = ("points_lines", "points", "lines", "points_colmap")
SEED = re.compile(r"^(?P<base>.+)_s(?P<seed>\d+)$")


def collect(runs: Sequence[tuple[str, Path]]) -> list[dict[str, Any]]:
    """Rows ``{setting, group, scene, seed, variant, label, recall, num_queries, num_failed}`` of every
    run's ``summary.json``; ``group`` is the batch entry name without its ``_s<seed>``, ``scene``
    the 7-Scenes scene ("-" for an InLoc entry, one scene)."""
    rows = []
    for setting, folder in runs:
        path = Path(folder) / "summary.json"
        if not path.is_file():
            raise FileNotFoundError(f"No batch summary {path} (run pipelines.run into {folder} first)")
        for r in json.loads(path.read_text()):
            entry, _, scene = r["task"].partition("/")
            m = SEED.match(entry)
            group, seed = (m["base"], int(m["seed"])) if m else (entry, None)
            rows.append({"setting": setting, "group": group, "scene": scene or "-", "seed": seed,
                         "variant": r["variant"], "label": r["label"],
                         "recall": r["recall"], "num_queries": r["num_queries"], "num_failed": r["num_failed"]})
    return rows


def _cell(rows: list[dict]) -> str:
    """'s0 / s1 / s2 (mean)' of the first recall threshold, in %."""
    if not rows:
        return "-"
    rows = sorted(rows, key=lambda r: (r["seed"] is None, r["seed"]))
    vals = [100 * next(iter(r["recall"].values())) for r in rows]
    text = " / ".join(f"{v:.0f}" for v in vals)
    return f"{text} ({sum(vals) / len(vals):.1f})" if len(vals) > 1 else text


def markdown(bundle: Mapping[str, Any]) -> str:
    """The tables of a bundle: one row per (group, scene, setting), one column per variant."""
    rows = bundle["rows"]
    variants = [v for v in VARIANT_ORDER if any(r["variant"] == v for r in rows)]
    variants += sorted({r["variant"] for r in rows} - set(variants))
    labels = {r["variant"]: r["label"] for r in rows}
    keys = list(dict.fromkeys((r["group"], r["scene"]) for r in rows))
    settings = list(dict.fromkeys(r["setting"] for r in rows))
    out = [f"Recall per seed and (mean), %, at each dataset's first threshold (7-Scenes 5 cm / 5°, InLoc "
           f"0.25 m / 10°). {bundle['machine']}, {bundle['date']}: `{bundle['command']}`.", "",
           "| dataset | scene | setting | " + " | ".join(labels[v] for v in variants) + " |",
           "|" + "---|" * (3 + len(variants))]
    for group, scene in keys:
        for s in settings:
            sel = [r for r in rows if r["group"] == group and r["scene"] == scene and r["setting"] == s]
            if not sel:
                continue
            cells = [_cell([r for r in sel if r["variant"] == v]) for v in variants]
            out.append(f"| {group} | {scene} | {s} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def machine() -> str:
    """The CPU model and core count, e.g. 'AMD EPYC 7B13, 2 cores'."""
    return f"{cpu_model()}, {os.cpu_count()} cores"


def bundle_of(rows: list[dict], command: str) -> dict[str, Any]:
    return {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "command": command, "rows": rows}


@cli_errors
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", default=[], metavar="LABEL=DIR", help="a batch output and its label")
    p.add_argument("--from-json", type=Path, help="regenerate the Markdown from a bundle written before")
    p.add_argument("--json", type=Path, help="write the bundle here")
    p.add_argument("--md", type=Path, help="write the tables here (else print)")
    p.add_argument("--command", default="", help="the command(s) that made the runs, for the caption")
    p.add_argument("--groups", nargs="+", default=None,
                   help="keep only these batch entries (names without _s<seed>, e.g. inloc_stairs)")
    a = p.parse_args(argv)
    if a.from_json:
        bundle = json.loads(a.from_json.read_text())
    else:
        runs = []
        for item in a.run:
            label, sep, folder = item.partition("=")
            if not sep or not label or not folder:
                raise ValueError(f"--run {item!r} must be LABEL=DIR")
            runs.append((label, Path(folder)))
        if not runs:
            raise ValueError("give --run LABEL=DIR at least once, or --from-json")
        rows = collect(runs)
        if a.groups is not None:
            unknown = sorted(set(a.groups) - {r["group"] for r in rows})
            if unknown:
                raise ValueError(f"--groups {unknown}: no such batch entry in the runs "
                                 f"(they have {sorted({r['group'] for r in rows})})")
            rows = [r for r in rows if r["group"] in a.groups]
        bundle = bundle_of(rows, a.command)
        if a.json:
            atomic_write_text(a.json, json.dumps(bundle, indent=1) + "\n")
    md = markdown(bundle)
    if a.md:
        atomic_write_text(a.md, md)
    else:
        print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
