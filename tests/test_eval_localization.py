"""Localization metrics: pose errors, medians, recalls; failures and missing queries are wrong."""

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gluestick_loc.evaluation.localization import (
    INLOC_THRESHOLDS, evaluate, pose_error, threshold_key, write_metrics)
from gluestick_loc.utils.geometry import Pose


def perturbed(gt: Pose, dt_m: float, dr_deg: float, seed: int = 0) -> Pose:
    """A pose whose centre is dt_m away and whose rotation differs by dr_deg."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    dR = Rotation.from_rotvec(np.deg2rad(dr_deg) * axis / np.linalg.norm(axis)).as_matrix()
    d = rng.normal(size=3)
    c = gt.center + dt_m * d / np.linalg.norm(d)
    R = dR @ gt.R
    return Pose(R, -R @ c)


GT = Pose(Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), np.array([0.5, -1.0, 2.0]))


def test_pose_error_measures_centre_distance_and_rotation_angle():
    dt, dr = pose_error(perturbed(GT, 0.03, 2.0), GT)
    assert dt == pytest.approx(0.03, abs=1e-9)
    assert dr == pytest.approx(2.0, abs=1e-6)
    assert pose_error(GT, GT) == pytest.approx((0.0, 0.0), abs=1e-6)


def test_threshold_names():
    assert threshold_key(0.05, 5) == "5cm_5deg"
    assert [threshold_key(*t) for t in INLOC_THRESHOLDS] == ["0.25m_10deg", "0.5m_10deg", "1m_10deg"]


def test_recall_counts_failures_and_missing_queries_as_wrong(tmp_path):
    gt = {f"q{i}": GT for i in range(5)}
    results = {
        "q0": perturbed(GT, 0.01, 1.0),   # within 5 cm / 5 deg
        "q1": perturbed(GT, 0.04, 4.0),   # within
        "q2": perturbed(GT, 0.10, 1.0),   # too far
        "q3": perturbed(GT, 0.001, 0.1),  # accurate, but a failure (fallback pose)
        # q4 missing
    }
    m = evaluate(results, gt, failures=["q3"])
    assert m["recall"]["5cm_5deg"] == pytest.approx(2 / 5)
    assert m["num_failed"] == 1 and m["num_missing"] == 1
    assert m["per_query"]["q3"] == [math.inf, math.inf]
    assert m["median_t_cm"] == pytest.approx(10.0, abs=1e-6)  # sorted: 1, 4, 10, inf, inf
    path = write_metrics(tmp_path / "metrics.json", m)
    back = json.loads(path.read_text())
    assert back["per_query"]["q4"] == [None, None]  # inf -> null
    assert back["recall"]["5cm_5deg"] == pytest.approx(0.4)


def test_inloc_thresholds_are_cumulative():
    gt = {"a": GT, "b": GT, "c": GT}
    results = {"a": perturbed(GT, 0.2, 5), "b": perturbed(GT, 0.4, 5), "c": perturbed(GT, 0.4, 15)}
    rec = evaluate(results, gt, thresholds=INLOC_THRESHOLDS)["recall"]
    assert rec == pytest.approx({"0.25m_10deg": 1 / 3, "0.5m_10deg": 2 / 3, "1m_10deg": 2 / 3})
