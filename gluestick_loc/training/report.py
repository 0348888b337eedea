"""Training curves from ``metrics.jsonl``: tables of numbers and a PNG drawn with OpenCV.

    python -m gluestick_loc.training.report RUN_DIR [RUN_DIR ...] --out curves.png

Several run folders (pre-training, then fine-tuning) are drawn one after the other on a common
step axis (the second run's steps are offset by the first run's last step). Panels: training
loss (mean over ``log_every`` steps), then for every validation pool its line AP and point
precision / recall, with the heuristic matcher's value (``type: baseline``) as a grey line.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from ..cli import cli_errors

COLOURS = [(200, 80, 20), (30, 140, 30), (20, 20, 200), (160, 40, 160)]  # BGR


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


def val_table(records: list[dict]) -> list[dict]:
    """One row per validation: gstep, run and ``<pool>/<metric>`` values."""
    rows = []
    for r in records:
        if r.get("type") != "val":
            continue
        row = {"gstep": r["gstep"], "run": r["run"], "time_s": r.get("time_s")}
        for pool, m in r.items():
            if isinstance(m, dict):
                for k, v in m.items():
                    row[f"{pool}/{k}"] = v
        rows.append(row)
    return rows


def _panel(canvas, box, title, series, baselines, x_max, y_range=None):
    """Draw line series [(label, xs, ys, colour)] and horizontal baselines [(label, y)] in box."""
    x0, y0, w, h = box
    cv2.rectangle(canvas, (x0, y0), (x0 + w, y0 + h), (0, 0, 0), 1)
    cv2.putText(canvas, title, (x0 + 4, y0 - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    ys_all = [y for _, _, ys, _ in series for y in ys if y is not None and np.isfinite(y)]
    ys_all += [y for _, y in baselines]
    if y_range is None:
        lo, hi = (min(ys_all), max(ys_all)) if ys_all else (0.0, 1.0)
        pad = 0.05 * (hi - lo + 1e-9)
        lo, hi = lo - pad, hi + pad
    else:
        lo, hi = y_range

    def px(x, y):
        return (int(x0 + w * x / max(1, x_max)), int(y0 + h - h * (y - lo) / (hi - lo + 1e-12)))

    for frac in (0.0, 0.5, 1.0):
        v = lo + frac * (hi - lo)
        cv2.putText(canvas, f"{v:.2f}", (x0 - 40, px(0, v)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1,
                    cv2.LINE_AA)
    for label, y in baselines:
        a, b = px(0, y), px(x_max, y)
        for xa in range(a[0], b[0], 12):  # dashed
            cv2.line(canvas, (xa, a[1]), (min(xa + 6, b[0]), a[1]), (150, 150, 150), 1, cv2.LINE_AA)
    for k, (label, xs, ys, colour) in enumerate(series):
        pts = [px(x, y) for x, y in zip(xs, ys) if y is not None and np.isfinite(y)]
        if len(pts) > 1:
            cv2.polylines(canvas, [np.array(pts, np.int32)], False, colour, 2, cv2.LINE_AA)
        for p in pts if len(pts) < 40 else []:
            cv2.circle(canvas, p, 2, colour, -1, cv2.LINE_AA)
        cv2.putText(canvas, label, (x0 + 6, y0 + 14 + 14 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.38, colour, 1, cv2.LINE_AA)
    cv2.putText(canvas, "step 0", (x0, y0 + h + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(canvas, f"step {x_max}", (x0 + w - 70, y0 + h + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (60, 60, 60), 1,
                cv2.LINE_AA)
    if baselines:
        cv2.putText(canvas, "grey dashed: nn_endpoints heuristic", (x0 + 6, y0 + h - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.35, (120, 120, 120), 1, cv2.LINE_AA)


def draw_curves(records: list[dict], path: str | Path | None = None, run_ends: Sequence[int] = ()) -> np.ndarray:
    """A BGR uint8 figure of the curves of :func:`join_runs` records; written to ``path`` if given."""
    train = [r for r in records if r.get("type") == "train" and r.get("loss") is not None]
    vals = val_table(records)
    base = next((r for r in records if r.get("type") == "baseline"), {})
    pools = sorted({k.split("/")[0] for row in vals for k in row if "/" in k})
    pools = [p for p in pools if p.startswith("depth")] + [p for p in pools if not p.startswith("depth")]
    x_max = max([r["gstep"] for r in records] + [1])
    panels = 1 + 2 * len(pools)
    cols = 2 if panels > 1 else 1
    rows = (panels + cols - 1) // cols
    pw, ph, mx, my = 460, 230, 60, 40
    canvas = np.full((my + rows * (ph + my), mx + cols * (pw + mx)), 255, np.uint8)
    canvas = cv2.cvtColor(canvas, cv2.COLOR_GRAY2BGR)
    boxes = [(mx + (i % cols) * (pw + mx), my + (i // cols) * (ph + my), pw, ph) for i in range(panels)]
    # Smooth the noisy per-25-step losses with a running mean over 8 records.
    xs = [r["gstep"] for r in train]
    series = []
    for k, key in enumerate(("loss", "points", "lines")):
        ys = np.array([np.nan if r.get(key) is None else r[key] for r in train], np.float64)
        if ys.size:
            kernel = np.ones(min(8, ys.size)) / min(8, ys.size)
            ok = np.isfinite(ys)
            ys = np.where(ok, ys, 0.0)
            ys = np.convolve(ys, kernel, "same") / np.maximum(np.convolve(ok.astype(float), kernel, "same"), 1e-9)
        series.append((f"train {key} NLL", xs, list(ys), COLOURS[k]))
    _panel(canvas, boxes[0], "training loss (Eq. 8) vs step", series, [], x_max)
    for i, pool in enumerate(pools):
        vx = [row["gstep"] for row in vals]
        ap = [(f"{pool} line AP", vx, [row.get(f"{pool}/line_ap") for row in vals], COLOURS[0])]
        _panel(canvas, boxes[1 + 2 * i], f"{pool}: line AP", ap,
               [("nn", base[pool]["line_ap"])] if pool in base else [], x_max, (0.0, 1.0))
        pr = [(f"{pool} point precision", vx, [row.get(f"{pool}/point_precision") for row in vals], COLOURS[1]),
              (f"{pool} point recall", vx, [row.get(f"{pool}/point_recall") for row in vals], COLOURS[2])]
        bl = [("p", base[pool]["point_precision"]), ("r", base[pool]["point_recall"])] if pool in base else []
        _panel(canvas, boxes[2 + 2 * i], f"{pool}: point precision / recall", pr, bl, x_max, (0.0, 1.0))
    for end in run_ends:
        for (x0, y0, w, h) in boxes:
            x = int(x0 + w * end / max(1, x_max))
            cv2.line(canvas, (x, y0), (x, y0 + h), (0, 140, 255), 1)
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), canvas):
            raise OSError(f"Could not write the curves figure {path}")
    return canvas


@cli_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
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
