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


def test_two_view_bundle_keeps_the_keypoint_fits_and_its_machine(tmp_path):
    from gluestick_loc.evaluation.tables import two_view_bundle, two_view_markdown

    def homography(variants):
        aucs = {v: {f"auc@{t}": a for t, a in zip((3, 5, 10), vals)} for v, vals in variants.items()}
        prf = {"precision": 0.9, "recall": 0.5}
        return {"upright": {"variants": aucs, "points": prf, "lines": prf}}

    new = homography({"points": (0.8, 0.9, 0.95), "keypoints": (0.86, 0.92, 0.96), "keypoints+lines": (0.81, 0.89, 0.94)})
    old = homography({"points": (0.7, 0.8, 0.9)})  # a results.json written before the keypoint fits
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"results": {"a": {"homography": new}, "b": {"homography": old}}}))
    bundle = two_view_bundle([("new", "a", path), ("old", "b", path)], "cmd")
    assert bundle["machine"] and bundle["rows"][0]["homography"]["auc_keypoints"] == [0.86, 0.92, 0.96]
    assert "auc_keypoints" not in bundle["rows"][1]["homography"]
    rows = two_view_markdown(bundle).splitlines()[-2:]
    assert "| new | - | 0.800 / 0.900 / 0.950 | 0.860 / 0.920 / 0.960 | 0.810 / 0.890 / 0.940 |" in rows[0]
    assert "| old | - | 0.700 / 0.800 / 0.900 | - | - |" in rows[1]
