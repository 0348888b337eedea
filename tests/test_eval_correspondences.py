"""Why a query was not localized (gluestick_loc.evaluation.correspondences): the classes and errors."""

import pytest

from gluestick_loc.evaluation.correspondences import CLASSES, classify, markdown


@pytest.mark.parametrize("localized,right,inliers,expected", [
    (True, 3, 40, "localized"),                  # within the threshold, whatever the counts
    (False, 6, 30, "too few right"),             # the true pose could not pass min_inliers=10
    (False, 25, 37, "wrong pose preferred"),     # the matches favour another pose
    (False, 25, 12, "missed"),                   # the true pose explains more: RANSAC missed it
    (False, 25, None, "missed"),                 # ... or found nothing at all
])
def test_classes(localized, right, inliers, expected):
    assert classify(localized, right, inliers, min_inliers=10) == expected


def test_markdown_counts_each_class_per_run():
    rows = [{"class": "localized", "right_points": 30, "right_lines": 10},
            {"class": "too few right", "right_points": 2, "right_lines": 1},
            {"class": "missed", "right_points": 9, "right_lines": 6}]
    run = {"scene": "inloc", "label": "runs/inloc_stairs_s0", "queries": 3,
           "classes": {c: sum(r["class"] == c for r in rows) for c in CLASSES}, "rows": rows}
    text = markdown({"runs": [run]})
    assert "| runs/inloc_stairs_s0 | 3 | 1 | 1 | 0 | 1 | 9 |" in text
