"""The matching evaluation's Markdown tables and JSON form."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from gluestick_loc.evaluation.rotation import AUC_THRESHOLDS
from gluestick_loc.evaluation.tables import format_markdown, jsonable


def _rotation_result(error: float) -> dict:
    metrics = {"mean_error": error, "median_error": error, **{f"auc@{t:g}": 0.5 for t in AUC_THRESHOLDS}}
    prf = {"precision": 0.9, "recall": 0.4, "ap": float("nan")}
    return {"num_pairs": 2, "variants": {"points": metrics}, "points": prf, "lines": prf, "time_s": 3.2}


def test_markdown_has_a_section_per_evaluation_and_notes_skipped_configs():
    results = {"weightfree": {"rotation": _rotation_result(1.25)}}
    md = format_markdown(results, {"gluestick": "skipped: weights missing"}, {"seed": 0, "time_s": 12.0, "quick": True})
    assert md.startswith("# Matching evaluation")
    assert "(--quick: smoke-test sizes)" in md and "* `gluestick`: skipped: weights missing" in md
    assert "## 3. Pure rotation estimation" in md and "## 1." not in md and "## 2." not in md
    row = next(ln for ln in md.splitlines() if ln.startswith("| weightfree | points |"))
    assert "| 1.25 | 1.25 |" in row
    assert "| weightfree | 0.900 | 0.400 | 0.900 | 0.400 | - | 3 |" in md  # NaN AP shown as '-'


def test_json_form_of_numpy_values_paths_and_non_finite_numbers():
    x = {1: np.arange(3), "p": Path("a/b"), "f": np.float32(0.5), "inf": math.inf, "b": np.bool_(True),
         "t": (np.int64(4), float("nan"))}
    out = jsonable(x)
    assert out == {"1": [0, 1, 2], "p": "a/b", "f": 0.5, "inf": "inf", "b": True, "t": [4, "nan"]}
    json.dumps(out, allow_nan=False)  # strict JSON
