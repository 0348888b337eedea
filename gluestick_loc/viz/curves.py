"""Training curves: the loss and, per validation pool, line AP and point precision / recall.

Input: records of :func:`gluestick_loc.training.report.join_runs` (``type`` train / val /
baseline, a global step ``gstep``). The heuristic matcher's values (``type: baseline``) are grey
dashed lines; the ends of consecutive runs are orange vertical lines.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .canvas import put_text, write_png
from .plot import SERIES_COLORS, Axes, blank


def val_table(records: list[dict]) -> list[dict]:
    """One row per validation record (``type: val``): gstep, run, time_s and ``<pool>/<metric>`` values."""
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


def _panel(canvas, box, title, series, baselines, x_max, y_range=None) -> Axes:
    """Series [(label, xs, ys, colour)] and horizontal baselines [y] in one box."""
    ys_all = [y for _, _, ys, _ in series for y in ys if y is not None and np.isfinite(y)] + list(baselines)
    if y_range is None:
        lo, hi = (min(ys_all), max(ys_all)) if ys_all else (0.0, 1.0)
        pad = 0.05 * (hi - lo + 1e-9)
        y_range = (lo - pad, hi + pad)
    ax = Axes(canvas, box, (0.0, float(max(1, x_max))), y_range)
    lo, hi = y_range
    ax.frame(title, y_ticks=[lo, (lo + hi) / 2, hi], fmt="{:.2f}")
    x0, y0, w, h = box
    put_text(canvas, "step 0", (x0, y0 + h + 14), 0.35, (60, 60, 60))
    put_text(canvas, f"step {x_max}", (x0 + w - 70, y0 + h + 14), 0.35, (60, 60, 60))
    for y in baselines:
        ax.hline(y)
    for label, xs, ys, colour in series:
        ys = np.array([np.nan if y is None else y for y in ys], np.float64)
        ax.series(np.asarray(xs, np.float64), ys, colour)
        if 1 < len(xs) < 40:  # few points: mark them
            for p in ax.px(xs, ys)[np.isfinite(ys)]:
                cv2.circle(canvas, tuple(int(v) for v in np.round(p)), 2, colour, -1, cv2.LINE_AA)
    ax.legend([s[0] for s in series], [s[3] for s in series])
    if baselines:
        put_text(canvas, "grey dashed: nn_endpoints heuristic", (x0 + 6, y0 + h - 6), 0.35, (120, 120, 120))
    return ax


def draw_curves(records: list[dict], path: str | Path | None = None, run_ends: Sequence[int] = ()) -> np.ndarray:
    """A BGR uint8 figure of the curves of ``join_runs`` records; written to ``path`` if given."""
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
    canvas = blank(mx + cols * (pw + mx), my + rows * (ph + my))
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
        series.append((f"train {key} NLL", xs, list(ys), SERIES_COLORS[k]))
    _panel(canvas, boxes[0], "training loss (Eq. 8) vs step", series, [], x_max)
    for i, pool in enumerate(pools):
        vx = [row["gstep"] for row in vals]
        ap = [(f"{pool} line AP", vx, [row.get(f"{pool}/line_ap") for row in vals], SERIES_COLORS[0])]
        _panel(canvas, boxes[1 + 2 * i], f"{pool}: line AP", ap,
               [base[pool]["line_ap"]] if pool in base else [], x_max, (0.0, 1.0))
        pr = [(f"{pool} point precision", vx, [row.get(f"{pool}/point_precision") for row in vals], SERIES_COLORS[2]),
              (f"{pool} point recall", vx, [row.get(f"{pool}/point_recall") for row in vals], SERIES_COLORS[3])]
        bl = [base[pool]["point_precision"], base[pool]["point_recall"]] if pool in base else []
        _panel(canvas, boxes[2 + 2 * i], f"{pool}: point precision / recall", pr, bl, x_max, (0.0, 1.0))
    for end in run_ends:
        for (x0, y0, w, h) in boxes:
            x = int(x0 + w * end / max(1, x_max))
            cv2.line(canvas, (x, y0), (x, y0 + h), (0, 140, 255), 1)
    if path is not None:
        write_png(path, canvas)
    return canvas


COMPARED = (("line_ap", "line AP"), ("point_precision", "point precision"), ("point_recall", "point recall"))


def draw_comparison(runs: dict[str, list[dict]], path: str | Path | None = None) -> np.ndarray:
    """Runs trained on different data side by side: for every validation pool, line AP and point
    precision / recall against the step, one colour per run (``{label: records of one run}``). A
    pool a run does not validate on has no curve of that run."""
    labels = list(runs)
    vals = {label: val_table([{**r, "gstep": r.get("step", 0), "run": 0} for r in recs]) for label, recs in runs.items()}
    pools = sorted({k.split("/")[0] for rows in vals.values() for row in rows for k in row if "/" in k})
    pools = [p for p in pools if p.startswith("depth")] + [p for p in pools if not p.startswith("depth")]
    x_max = max([row["gstep"] for rows in vals.values() for row in rows] + [1])
    panels = len(pools) * len(COMPARED)
    cols = len(COMPARED)
    rows_n = max(1, len(pools))
    pw, ph, mx, my = 360, 200, 60, 40
    canvas = blank(mx + cols * (pw + mx), my + rows_n * (ph + my))
    for i in range(panels):
        pool, (key, name) = pools[i // cols], COMPARED[i % cols]
        box = (mx + (i % cols) * (pw + mx), my + (i // cols) * (ph + my), pw, ph)
        series = [(label, [row["gstep"] for row in vals[label]], [row.get(f"{pool}/{key}") for row in vals[label]],
                   SERIES_COLORS[k % len(SERIES_COLORS)])
                  for k, label in enumerate(labels) if any(f"{pool}/{key}" in row for row in vals[label])]
        _panel(canvas, box, f"{pool}: {name}", series, [], x_max, (0.0, 1.0))
    if path is not None:
        write_png(path, canvas)
    return canvas
