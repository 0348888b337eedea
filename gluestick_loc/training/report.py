"""Training curves from ``metrics.jsonl``: tables of numbers and a PNG (:mod:`gluestick_loc.viz.curves`).

    python -m gluestick_loc.training.report RUN_DIR [RUN_DIR ...] --out curves.png
    python -m gluestick_loc.training.report --compare LABEL=RUN_DIR|METRICS_JSONL ... --out sources.png

Several run folders (pre-training, then fine-tuning) are drawn one after the other on a common
step axis (the second run's steps are offset by the first run's last step). Panels: training
loss (mean over ``log_every`` steps), then for every validation pool its line AP and point
precision / recall, with the heuristic matcher's value (``type: baseline``) as a grey line.

``--compare`` draws runs trained on different data on the same axes instead, one colour per run:
for every validation pool, line AP and point precision and recall against the step (which data
source helped which pool how much).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

from ..cli import cli_errors
from ..viz.curves import draw_comparison, draw_curves, val_table


def read_metrics(path: str | Path) -> list[dict]:
    """Records of a metrics.jsonl (a line cut by a kill is skipped)."""
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def join_runs(run_dirs: Sequence[str | Path]) -> list[dict]:
    """Records of consecutive runs with a global ``gstep`` and the run index ``run``."""
    out, offset = [], 0
    for k, d in enumerate(run_dirs):
        recs = read_metrics(Path(d) / "metrics.jsonl")
        for r in recs:
            out.append({**r, "gstep": r.get("step", 0) + offset, "run": k})
        offset += max((r.get("step", 0) for r in recs), default=0)
    return out


@cli_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="*", type=Path)
    parser.add_argument("--compare", nargs="+", metavar="LABEL=RUN_DIR", help="runs on different data, overlaid")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.compare:
        if args.runs:
            raise ValueError("give run folders either as consecutive runs or with --compare, not both")
        runs = {}
        for item in args.compare:
            label, sep, folder = item.partition("=")
            if not sep or not label or not folder:
                raise ValueError(f"--compare {item!r} must be LABEL=RUN_DIR")
            path = Path(folder)  # a run folder or its metrics.jsonl (e.g. one kept in docs/data)
            runs[label] = read_metrics(path if path.is_file() else path / "metrics.jsonl")
        draw_comparison(runs, args.out)
        return
    if not args.runs:
        raise ValueError("give the run folders (or --compare LABEL=RUN_DIR ...)")
    recs = join_runs(args.runs)
    ends, offset = [], 0
    for d in args.runs[:-1]:
        offset += max((r.get("step", 0) for r in read_metrics(d / "metrics.jsonl")), default=0)
        ends.append(offset)
    draw_curves(recs, args.out, ends)
    for row in val_table(recs):
        print(json.dumps(row))


if __name__ == "__main__":
    main()
