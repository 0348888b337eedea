"""A homography from point and line matches together, and verification's second chance for
pairs with few points."""

from __future__ import annotations

import numpy as np

from gluestick_loc.joint_homography import joint_homography
from gluestick_loc.verification import check_conf, verify_matches

H_TRUE = np.array([[1.08, 0.04, 25.0], [-0.03, 0.96, -12.0], [1.2e-4, -1.5e-4, 1.0]])


def _map(p: np.ndarray) -> np.ndarray:
    q = np.c_[p, np.ones(len(p))] @ H_TRUE.T
    return q[:, :2] / q[:, 2:]


def _segments(rng, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n segments of image 0 and their images under H_TRUE with other endpoints along the line
    (a line detector cuts the two views' segments differently)."""
    seg0 = rng.uniform(50, 550, (n, 2, 2))
    seg1 = _map(seg0.reshape(-1, 2)).reshape(n, 2, 2)
    t = rng.uniform(-0.15, 0.15, (n, 2, 1)) + np.array([[[0.0]], [[1.0]]]).reshape(1, 2, 1)
    return seg0, seg1[:, :1] + t * (seg1[:, 1:] - seg1[:, :1])


def test_six_points_and_forty_lines_fix_the_homography():
    rng = np.random.default_rng(0)
    kp0 = rng.uniform(50, 550, (6, 2))
    kp1 = _map(kp0) + rng.normal(0, 0.3, (6, 2))
    seg0, seg1 = _segments(rng, 48)
    seg1[40:] = rng.uniform(50, 550, (8, 2, 2))  # 8 wrong line matches
    H, in_p, in_l = joint_homography(kp0, kp1, seg0, seg1, max_error=2.0)
    assert in_p.all() and in_l[:40].all() and not in_l[40:].any()
    corners = np.array([[0, 0], [600, 0], [600, 600], [0, 600]], float)
    q = np.c_[corners, np.ones(4)] @ H.T
    np.testing.assert_allclose(q[:, :2] / q[:, 2:], _map(corners), atol=1.0)


def test_unrelated_matches_fit_only_by_chance():
    rng = np.random.default_rng(1)
    H, in_p, in_l = joint_homography(rng.uniform(0, 600, (6, 2)), rng.uniform(0, 600, (6, 2)),
                                     rng.uniform(0, 600, (40, 2, 2)), rng.uniform(0, 600, (40, 2, 2)))
    assert in_p.sum() + in_l.sum() <= 6  # a minimal sample and a few chance agreements


def test_too_few_matches_give_no_homography():
    H, in_p, in_l = joint_homography(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((2, 2, 2)), np.zeros((2, 2, 2)))
    assert H is None and in_p.shape == (1,) and in_l.shape == (2,) and not in_p.any()


def _pair(rng, n_points: int, n_lines: int):
    """Features and a MatchDict of a planar pair: n_points point matches, n_lines line matches."""
    kp0 = rng.uniform(50, 550, (n_points, 2))
    seg0, seg1 = _segments(rng, n_lines)
    f0 = {"keypoints": kp0, "lines": seg0}
    f1 = {"keypoints": _map(kp0) + rng.normal(0, 0.3, kp0.shape), "lines": seg1}
    idx = np.arange(n_points)
    lidx = np.arange(n_lines)
    m = {"matches0": idx.copy(), "matches1": idx.copy(), "matching_scores0": np.full(n_points, 0.9, np.float32),
         "matching_scores1": np.full(n_points, 0.9, np.float32), "line_matches0": lidx.copy(),
         "line_matches1": lidx.copy(), "line_matching_scores0": np.full(n_lines, 0.8, np.float32),
         "line_matching_scores1": np.full(n_lines, 0.8, np.float32)}
    return f0, f1, m


def test_verification_keeps_a_point_poor_pair_through_its_lines():
    f0, f1, m = _pair(np.random.default_rng(2), 6, 40)
    points_only = verify_matches(f0, f1, m, check_conf({"model": "fundamental"}))
    assert (points_only["matches0"] < 0).all() and (points_only["line_matches0"] < 0).all()
    joint = verify_matches(f0, f1, m, check_conf({"model": "fundamental", "joint_homography": True}))
    assert (joint["matches0"] >= 0).sum() == 6 and (joint["line_matches0"] >= 0).sum() == 40


def test_the_joint_fallback_still_abstains_on_unrelated_matches():
    rng = np.random.default_rng(3)
    f0, f1, m = _pair(rng, 6, 40)
    f1 = {"keypoints": rng.uniform(50, 550, (6, 2)), "lines": rng.uniform(50, 550, (40, 2, 2))}
    out = verify_matches(f0, f1, m, check_conf({"model": "fundamental", "joint_homography": True}))
    assert (out["matches0"] < 0).all() and (out["line_matches0"] < 0).all()
