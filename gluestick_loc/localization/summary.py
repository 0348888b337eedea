"""The summary table of a batch of localizations: one row per scene and method variant.

``summary.md`` (markdown) and ``summary.json`` from ``{task: {variant: metrics}}``, written
atomically.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping, Sequence

from ..utils.fs import atomic_write_text


def summary_rows(all_results: Mapping[str, Mapping[str, dict]], variants_conf: Mapping | None = None) -> list[dict]:
    rows = []
    for task_name, per_variant in all_results.items():
        for v, m in per_variant.items():
            label = (variants_conf or {}).get(v, {}).get("label", v) if variants_conf else v
            rows.append({"task": task_name, "variant": v, "label": label,
                         "num_queries": m.get("num_queries"), "num_failed": m.get("num_failed"),
                         "median_t_cm": m.get("median_t_cm"), "median_r_deg": m.get("median_r_deg"),
                         "recall": m.get("recall", {}), "mean_ransac_ms": m.get("mean_ransac_ms")})
    return rows


def _num(x, fmt: str) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "inf"
    return format(x, fmt)


def summary_markdown(rows: Sequence[Mapping]) -> str:
    keys = list(dict.fromkeys(k for r in rows for k in r["recall"]))
    head = ["task", "method", "queries", "failed", "median t (cm)", "median R (deg)", *[f"recall {k}" for k in keys],
            "RANSAC ms"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        rec = [(_num(100 * r["recall"][k], ".1f") + " %") if k in r["recall"] else "-" for k in keys]
        out.append("| " + " | ".join([r["task"], r["label"], str(r["num_queries"]), str(r["num_failed"]),
                                      _num(r["median_t_cm"], ".1f"), _num(r["median_r_deg"], ".2f"), *rec,
                                      _num(r["mean_ransac_ms"], ".1f")]) + " |")
    return "\n".join(out) + "\n"


def write_summary(out: Path, all_results: Mapping[str, Mapping[str, dict]], variants_conf: Mapping | None = None) -> str:
    """Print and write ``summary.md`` + ``summary.json`` of ``{task: {variant: metrics}}``."""
    from ..evaluation.localization import _jsonable

    rows = summary_rows(all_results, variants_conf)
    md = summary_markdown(rows)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "summary.md", md)
    atomic_write_text(out / "summary.json", json.dumps(_jsonable(rows), indent=2) + "\n")
    print(md)
    return md
