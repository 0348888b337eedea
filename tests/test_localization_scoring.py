"""Reprojection errors and truncated MSAC of the hybrid RANSAC, checked against hand geometry."""

import numpy as np

from gluestick_loc.datasets.synthetic_inputs import random_rotation
from gluestick_loc.localization.scoring import (
    best_hypothesis,
    MsacParams,
    ScoringData,
    inlier_masks,
    line_errors,
    msac_costs,
    point_errors,
    score_poses,
)

FX, FY, CX, CY = 500.0, 400.0, 320.5, 240.5


def _norm(pix):
    pix = np.asarray(pix, dtype=np.float64)
    return np.stack([(pix[..., 0] - CX) / FX, (pix[..., 1] - CY) / FY], axis=-1)


def _proj(Xc):
    return np.stack([FX * Xc[..., 0] / Xc[..., 2] + CX, FY * Xc[..., 1] / Xc[..., 2] + CY], axis=-1)


IDENTITY = (np.eye(3)[None], np.zeros((1, 3)))


def test_point_error_is_squared_pixel_offset_and_inf_behind():
    X = np.array([[0.2, -0.1, 5.0], [0.0, 0.0, -3.0]])
    obs = _proj(X) + np.array([[3.0, -4.0], [0.0, 0.0]])
    data = ScoringData(_norm(obs), X, np.zeros((0, 2, 2)), np.zeros((0, 2, 3)), (FX, FY))
    err = point_errors(*IDENTITY, data)
    np.testing.assert_allclose(err[0, 0], 25.0, rtol=1e-9)
    assert np.isinf(err[0, 1])


def test_line_error_is_perpendicular_distance_to_infinite_line():
    # A horizontal 3D segment at depth 5 projects to the image row v = CY + FY * 0.2 / 5.
    L = np.array([[[-0.5, 0.2, 5.0], [0.5, 0.2, 5.0]]])
    row = CY + FY * 0.2 / 5.0
    # Observed endpoints slid along the line (even beyond the projected segment): zero error.
    along = np.array([[[100.0, row], [900.0, row]]])
    # Shifted 2 px and 3 px perpendicular: 2^2 + 3^2.
    off = np.array([[[250.0, row + 2.0], [300.0, row - 3.0]]])
    for obs, expected in ((along, 0.0), (off, 13.0)):
        data = ScoringData(np.zeros((0, 2)), np.zeros((0, 3)), _norm(obs), L, (FX, FY))
        np.testing.assert_allclose(line_errors(*IDENTITY, data)[0, 0], expected, atol=1e-9)


def test_line_error_oblique_line_with_anisotropic_focal():
    L = np.array([[[-0.4, -0.3, 4.0], [0.6, 0.5, 6.0]]])
    p1, p2 = _proj(L[0])
    d = (p2 - p1) / np.linalg.norm(p2 - p1)
    nrm = np.array([-d[1], d[0]])
    obs = np.stack([p1 + 0.3 * (p2 - p1) + 1.5 * nrm, p1 + 0.8 * (p2 - p1) - 0.5 * nrm])[None]
    data = ScoringData(np.zeros((0, 2)), np.zeros((0, 3)), _norm(obs), L, (FX, FY))
    np.testing.assert_allclose(line_errors(*IDENTITY, data)[0, 0], 1.5**2 + 0.5**2, rtol=1e-9)


def test_line_behind_camera_or_through_centre_is_invalid():
    L = np.array([
        [[0.0, 0.1, 5.0], [0.3, 0.1, -1.0]],  # second endpoint behind the camera
        [[0.0, 0.0, 2.0], [0.0, 0.0, 7.0]],  # line through the camera centre
    ])
    obs = np.array([[[300.0, 250.0], [340.0, 250.0]], [[300.0, 240.0], [320.0, 260.0]]])
    data = ScoringData(np.zeros((0, 2)), np.zeros((0, 3)), _norm(obs), L, (FX, FY))
    assert np.isinf(line_errors(*IDENTITY, data)).all()


def test_msac_truncates_and_weights_types():
    pe = np.array([[1.0, 100.0, np.inf]])
    le = np.array([[4.0, np.inf]])
    params = MsacParams(point_threshold=5.0, line_threshold=3.0, point_weight=2.0, line_weight=0.5)
    np.testing.assert_allclose(msac_costs(pe, le, params), [2.0 * (1 + 25 + 25) + 0.5 * (4 + 9)])
    inl_p, inl_l = inlier_masks(pe[0], le[0], params)
    np.testing.assert_array_equal(inl_p, [True, False, False])
    np.testing.assert_array_equal(inl_l, [True, False])


def test_score_many_hypotheses_matches_one_by_one():
    rng = np.random.default_rng(1)
    X = np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(3, 6, 50)]
    L = np.stack([X[:20], X[20:40] + 0.3], axis=1)
    data = ScoringData(_norm(rng.uniform(0, 640, (50, 2))), X, _norm(rng.uniform(0, 640, (20, 2, 2))), L, (FX, FY))
    Rs = np.array([random_rotation(rng) for _ in range(4)])
    ts = rng.normal(scale=0.1, size=(4, 3))
    params = MsacParams()
    costs, pe, le = score_poses(Rs, ts, data, params)
    for h in range(4):
        c1, pe1, le1 = score_poses(Rs[h : h + 1], ts[h : h + 1], data, params)
        np.testing.assert_allclose(costs[h], c1[0])
        np.testing.assert_allclose(pe[h], pe1[0])
        np.testing.assert_allclose(le[h], le1[0])
        # Independent per-point computation of this hypothesis' point errors.
        Xc = X @ Rs[h].T + ts[h]
        ref = ((_proj(Xc) - (data.xn * [FX, FY] + [CX, CY])) ** 2).sum(axis=1)
        np.testing.assert_allclose(pe[h], np.where(Xc[:, 2] > 0, ref, np.inf), rtol=1e-9)


def test_best_hypothesis_early_exit_agrees_with_full_scoring():
    rng = np.random.default_rng(2)
    for num_points, num_lines in ((300, 20), (10, 200)):  # points first, then lines first
        X = np.c_[rng.uniform(-1, 1, (num_points, 2)), rng.uniform(3, 6, num_points)]
        A = np.c_[rng.uniform(-1, 1, (num_lines, 2)), rng.uniform(3, 6, num_lines)]
        L = np.stack([A, A + rng.normal(scale=0.5, size=A.shape)], axis=1)
        R_true = np.eye(3)
        obs_p = _proj(X) + rng.normal(size=(num_points, 2))
        obs_l = _proj(L) + rng.normal(size=(num_lines, 2, 2))
        data = ScoringData(_norm(obs_p), X, _norm(obs_l), L, (FX, FY))
        Rs = np.stack([R_true] + [random_rotation(rng) for _ in range(5)])
        ts = np.r_[np.zeros((1, 3)), rng.normal(scale=0.1, size=(5, 3))]
        params = MsacParams(point_weight=1.0, line_weight=2.0)
        costs, pe, le = score_poses(Rs, ts, data, params)
        j, cost, pe_j, le_j = best_hypothesis(Rs, ts, data, params)
        assert j == int(np.argmin(costs)) == 0
        np.testing.assert_allclose(cost, costs.min())
        np.testing.assert_array_equal(pe_j, pe[j])
        np.testing.assert_array_equal(le_j, le[j])
        assert best_hypothesis(Rs, ts, data, params, bound=costs.min()) is None
        assert best_hypothesis(Rs[1:], ts[1:], data, params, bound=costs.min()) is None
