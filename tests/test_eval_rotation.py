"""Pure-rotation evaluation: Kabsch, the 2-sample point+line RANSAC, rendered pairs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gluestick_loc.evaluation import rotation as rot


def _rotation(axis, deg):
    axis = np.asarray(axis, np.float64)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * np.deg2rad(deg))[0]


R_GT = _rotation([0.2, 1.0, 0.1], 60.0)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_kabsch_two_vectors_and_reflection_guard():
    rng = np.random.default_rng(0)
    a = _unit(rng.normal(size=(2, 3)))
    R = rot.kabsch(a[None], (a @ R_GT.T)[None])[0]
    np.testing.assert_allclose(R, R_GT, atol=1e-9)
    assert np.linalg.det(rot.kabsch(a[None], -a[None])[0]) == pytest.approx(1.0)


def test_rotation_error_deg():
    assert rot.rotation_error_deg(R_GT, R_GT) == pytest.approx(0.0, abs=1e-9)
    assert rot.rotation_error_deg(_rotation([0, 0, 1], 3.0) @ R_GT, R_GT) == pytest.approx(3.0)
    assert rot.rotation_error_deg(None, R_GT) == rot.FAILURE_DEG


def _synthetic_matches(rng, n_pts=60, n_lines=30, outliers=0.3, noise=1e-3):
    f0 = _unit(rng.normal(size=(n_pts, 3)) * [1, 1, 0.3] + [0, 0, 1])
    f1 = _unit(f0 @ R_GT.T + rng.normal(0, noise, f0.shape))
    f1[: int(outliers * n_pts)] = _unit(rng.normal(size=(int(outliers * n_pts), 3)))
    e0 = _unit(rng.normal(size=(n_lines, 2, 3)) * [1, 1, 0.3] + [0, 0, 1])
    # image-1 endpoints: other points of the same 3D line (great circle), in random order
    t = rng.uniform(-0.3, 1.3, (n_lines, 2, 1))
    e1 = _unit((e0[:, :1] + t * (e0[:, 1:] - e0[:, :1])) @ R_GT.T + rng.normal(0, noise, (n_lines, 2, 3)))
    swap = rng.random(n_lines) < 0.5
    e1[swap] = e1[swap][:, ::-1]
    e1[: int(outliers * n_lines)] = _unit(rng.normal(size=(int(outliers * n_lines), 2, 3)))
    return f0, f1, e0, e1


@pytest.mark.parametrize("use", ["points", "lines", "points+lines"])
def test_ransac_rotation_recovers_r_with_outliers_and_swapped_endpoints(use):
    f0, f1, e0, e1 = _synthetic_matches(np.random.default_rng(1))
    if use == "points":
        e0, e1 = e0[:0], e1[:0]
    if use == "lines":
        f0, f1 = f0[:0], f1[:0]
    R, inl = rot.ransac_rotation(f0, f1, e0, e1, threshold=4e-3)
    assert rot.rotation_error_deg(R, R_GT) < 0.3
    n_out = int(0.3 * len(f0)) + int(0.3 * len(e0))
    assert abs(inl.sum() - (len(inl) - n_out)) <= 3


def test_ransac_rotation_too_few_matches():
    R, inl = rot.ransac_rotation(np.zeros((1, 3)) + [0, 0, 1], np.zeros((1, 3)) + [0, 0, 1],
                                 np.zeros((0, 2, 3)), np.zeros((0, 2, 3)), threshold=1e-2)
    assert R is None and inl.shape == (1,)


def test_rendered_pairs_follow_the_protocol_and_the_gt_rotation():
    pairs, camera = rot.make_pairs(2, seed=0, width=160, height=120)
    assert camera["params"][0] == pytest.approx(80 / np.tan(np.deg2rad(40)))
    for p in pairs:
        assert 50 <= abs(p["yaw"]) <= 70 and abs(p["pitch"]) <= 30
        # the relative rotation angle is at least the yaw
        assert rot.rotation_error_deg(p["R"], np.eye(3)) >= abs(p["yaw"]) - 1e-6
        assert p["image0"].shape == (120, 160, 3) and p["image0"].dtype == np.uint8
    again, _ = rot.make_pairs(1, seed=0, width=160, height=120)
    np.testing.assert_array_equal(again[0]["image1"], pairs[0]["image1"])


def test_evaluate_end_to_end_on_one_rendered_pair():
    from gluestick_loc.api import Matcher

    pairs, camera = rot.make_pairs(1, seed=0, width=320, height=240)
    r = rot.evaluate(Matcher("weightfree"), pairs, camera)
    assert r["variants"]["points"]["median_error"] < 1.0
    assert r["variants"]["points+lines"]["median_error"] < 1.0
    assert r["points"]["precision"] > 0.5 and r["lines"]["num_gt"] > 0


def test_ransac_rotation_on_pure_outliers_does_not_crash():
    rng = np.random.default_rng(5)
    f0, f1 = _unit(rng.normal(size=(20, 3))), _unit(rng.normal(size=(20, 3)))
    R, inl = rot.ransac_rotation(f0, f1, np.zeros((0, 2, 3)), np.zeros((0, 2, 3)), threshold=1e-6, max_iters=50)
    assert R is None and not inl.any()
