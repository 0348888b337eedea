"""Hybrid point+line RANSAC on synthetic queries with a known world-to-camera pose."""

import numpy as np
import poselib
import pytest

from gluestick_loc.datasets.synthetic_inputs import make_synthetic_query
from gluestick_loc.localization.hybrid_ransac import (
    Pose,
    estimate_pose,
    normalize_pixels,
    parse_camera,
)
from gluestick_loc.localization.solvers import (
    SolverInputs,
    bearings_from_normalized,
    cheirality_mask,
    homogeneous_lines_from_normalized,
    point_direction_from_endpoints,
    poses_to_arrays,
    solve_minimal,
)
from gluestick_loc.utils.geometry import rotation_error_deg, translation_error

EMPTY2, EMPTY3 = np.zeros((0, 2, 2)), np.zeros((0, 2, 3))


def _errors(pose, q):
    return rotation_error_deg(pose.R, q.R_gt), translation_error(pose.R, pose.t, q.R_gt, q.t_gt)


def _assert_masks_match(est: np.ndarray, gt: np.ndarray, tol: float = 0.02):
    assert est.shape == gt.shape and est.dtype == bool
    assert np.mean(est != gt) <= tol, f"{np.sum(est != gt)} of {len(gt)} inlier labels wrong"


def test_points_only_with_outliers():
    q = make_synthetic_query(np.random.default_rng(1), num_points=500, num_lines=0, outlier_ratio=0.5)
    pose, info = estimate_pose(q.points2D, q.points3D, None, None, q.camera)
    assert info["success"], info["reason"]
    rot, trans = _errors(pose, q)
    assert rot < 0.5 and trans < 0.03
    _assert_masks_match(info["inliers_points"], q.inlier_points)
    assert info["inliers_lines"].shape == (0,)
    assert info["solver_counts"]["p3p"] == info["iterations"] > 0
    assert info["solver_counts"]["p3l"] == info["solver_counts"]["p2p1l"] == 0


def test_lines_only_with_outliers():
    q = make_synthetic_query(np.random.default_rng(2), num_points=0, num_lines=150, outlier_ratio=0.3)
    pose, info = estimate_pose(None, None, q.lines2D, q.lines3D, q.camera)
    assert info["success"], info["reason"]
    rot, trans = _errors(pose, q)
    assert rot < 0.5 and trans < 0.05
    _assert_masks_match(info["inliers_lines"], q.inlier_lines)
    assert info["solver_counts"]["p3l"] == info["iterations"]


def test_mixed_half_outliers_uses_all_solvers():
    q = make_synthetic_query(np.random.default_rng(3), num_points=400, num_lines=100, outlier_ratio=0.5)
    pose, info = estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera)
    assert info["success"], info["reason"]
    rot, trans = _errors(pose, q)
    assert rot < 0.5 and trans < 0.03
    _assert_masks_match(info["inliers_points"], q.inlier_points)
    _assert_masks_match(info["inliers_lines"], q.inlier_lines)
    assert info["num_inliers_points"] == info["inliers_points"].sum()
    assert info["num_inliers_lines"] == info["inliers_lines"].sum()
    assert all(info["solver_counts"][s] > 0 for s in ("p3p", "p2p1l", "p1p2l", "p3l"))
    assert sum(info["solver_counts"].values()) == info["iterations"]
    assert np.isfinite(info["score"]) and info["runtime_ms"] > 0
    # The quaternion follows poselib's [qw, qx, qy, qz] convention.
    np.testing.assert_allclose(pose.q, pose.to_poselib().q * np.sign(pose.to_poselib().q[0]), atol=1e-9)


def test_solver_flags_restrict_sampling():
    q = make_synthetic_query(np.random.default_rng(4), num_points=300, num_lines=100, outlier_ratio=0.3)
    pose, info = estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera, {"solvers": ["p3l"]})
    assert info["success"]
    assert info["solver_counts"]["p3l"] == info["iterations"]
    # Points still count as support although no point solver is sampled.
    _assert_masks_match(info["inliers_points"], q.inlier_points)
    assert _errors(pose, q)[0] < 0.5


def test_seed_reproducibility():
    q = make_synthetic_query(np.random.default_rng(5), num_points=300, num_lines=60, outlier_ratio=0.5)
    args = (q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera)
    p1, i1 = estimate_pose(*args, {"seed": 7})
    p2, i2 = estimate_pose(*args, {"seed": 7})
    np.testing.assert_array_equal(p1.R, p2.R)
    np.testing.assert_array_equal(p1.t, p2.t)
    assert i1["solver_counts"] == i2["solver_counts"]
    p3, i3 = estimate_pose(*args, {"seed": 8})
    assert i3["success"] and _errors(p3, q)[0] < 0.5


@pytest.mark.parametrize("kind", ["identical", "collinear"])
def test_degenerate_points(kind):
    rng = np.random.default_rng(6)
    x = rng.uniform(0, 640, (50, 2))
    if kind == "identical":
        X = np.tile([0.3, -0.2, 5.0], (50, 1))
    else:
        X = np.array([0.0, 0.0, 5.0]) + np.linspace(-1, 1, 50)[:, None] * np.array([1.0, 0.5, 0.2])
    pose, info = estimate_pose(x, X, None, None, {"model": "PINHOLE", "width": 640, "height": 480,
                                                  "params": [500, 500, 320, 240]})
    assert not info["success"]
    assert "degenerate" in info["reason"]
    assert info["inliers_points"].shape == (50,) and not info["inliers_points"].any()
    assert isinstance(pose, Pose)


def test_too_few_correspondences():
    q = make_synthetic_query(np.random.default_rng(7), num_points=3, num_lines=2, outlier_ratio=0.0)
    _, info = estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera)
    assert not info["success"] and "too few" in info["reason"]
    # Points only, but only line solvers enabled.
    q = make_synthetic_query(np.random.default_rng(7), num_points=50, num_lines=0, outlier_ratio=0.0)
    _, info = estimate_pose(q.points2D, q.points3D, EMPTY2, EMPTY3, q.camera, {"solvers": ["p3l"]})
    assert not info["success"] and "too few" in info["reason"]


def test_invalid_inputs_raise_clear_errors():
    q = make_synthetic_query(np.random.default_rng(8), num_points=20, num_lines=5)
    with pytest.raises(ValueError, match="unsupported camera model"):
        estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, {"model": "FOV", "params": [1, 2, 3, 4, 5]})
    with pytest.raises(ValueError, match="differ in length"):
        estimate_pose(q.points2D[:-1], q.points3D, q.lines2D, q.lines3D, q.camera)
    with pytest.raises(ValueError, match="unknown solvers"):
        estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera, {"solvers": ["p4p"]})
    with pytest.raises(ValueError, match="Unknown hybrid RANSAC options"):
        estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera, {"treshold": 3})


def test_non_finite_correspondences_are_ignored():
    q = make_synthetic_query(np.random.default_rng(9), num_points=200, num_lines=40, outlier_ratio=0.2)
    q.points3D[:5] = np.nan
    q.lines2D[:3, 1] = q.lines2D[:3, 0]  # zero-length segments
    pose, info = estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera)
    assert info["success"]
    assert not info["inliers_points"][:5].any() and not info["inliers_lines"][:3].any()
    assert _errors(pose, q)[0] < 0.5


def test_distorted_camera_via_undistortion():
    cam = {"model": "OPENCV", "width": 640, "height": 480,
           "params": [500.0, 510.0, 320.5, 240.5, -0.2, 0.05, 1e-3, -5e-4]}
    intr, dist = parse_camera(cam)
    rng = np.random.default_rng(10)
    xn = rng.uniform(-0.6, 0.6, (100, 2))
    # Forward distortion of the normalised points, then pixels; normalize_pixels must invert it.
    k1, k2, p1, p2 = dist
    u, v = xn.T
    r2 = u * u + v * v
    radial = 1 + k1 * r2 + k2 * r2 * r2
    ud = u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    vd = v * radial + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
    pix = np.stack([ud * intr[0] + intr[2], vd * intr[1] + intr[3]], axis=1)
    np.testing.assert_allclose(normalize_pixels(pix, intr, dist), xn, atol=1e-9)

    # A pose from distorted observations of a synthetic pinhole scene.
    q = make_synthetic_query(np.random.default_rng(11), num_points=300, num_lines=0, outlier_ratio=0.3,
                             camera={"model": "PINHOLE", "width": 640, "height": 480,
                                     "params": [500.0, 510.0, 320.5, 240.5]})
    xq = normalize_pixels(q.points2D, (500.0, 510.0, 320.5, 240.5))
    u, v = xq.T
    r2 = u * u + v * v
    radial = 1 + k1 * r2 + k2 * r2 * r2
    ud = u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    vd = v * radial + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
    pix = np.stack([ud * 500.0 + 320.5, vd * 510.0 + 240.5], axis=1)
    pose, info = estimate_pose(pix, q.points3D, None, None, cam)
    assert info["success"] and _errors(pose, q)[0] < 0.5
    _assert_masks_match(info["inliers_points"], q.inlier_points)


def _line_inputs(rng, R, t, num):
    """Noise-free calibrated line observations of random 3D segments in front of (R, t)."""
    A = np.c_[rng.uniform(-1.5, 1.5, (num, 2)), rng.uniform(4, 6, num)]
    B = A + rng.normal(size=(num, 3))
    seg2d = np.stack([A[:, :2] / A[:, 2:], B[:, :2] / B[:, 2:]], axis=1)
    Lw = (np.stack([A, B], axis=1) - t) @ R  # camera -> world
    X, V = point_direction_from_endpoints(Lw)
    return SolverInputs(np.zeros((0, 3)), np.zeros((0, 3)), homogeneous_lines_from_normalized(seg2d), Lw, X, V)


def test_line_solver_cheirality_rejects_solutions_behind_camera():
    """poselib.p3ll returns poses that put a sampled line behind the camera; ours drops them."""
    R, t = np.eye(3), np.zeros(3)
    rng = np.random.default_rng(12)
    found_behind = 0
    for _ in range(50):
        inputs = _line_inputs(rng, R, t, 3)
        idx = np.arange(3)
        raw_R, raw_t = poses_to_arrays(poselib.p3ll(inputs.lines2d_h, inputs.line_X, inputs.line_V))
        raw_ok = cheirality_mask(raw_R, raw_t, None, inputs.lines3d)
        found_behind += int((~raw_ok).sum())
        Rs, ts = solve_minimal("p3l", inputs, np.zeros(0, dtype=int), idx)
        assert len(Rs) == raw_ok.sum()
        for Ri, ti in zip(Rs, ts):
            depths = (inputs.lines3d @ Ri.T + ti)[..., 2]
            assert (depths > 0).all()
        # The true pose survives the filter.
        assert any(np.abs(Ri - R).max() < 1e-6 and np.abs(ti - t).max() < 1e-6 for Ri, ti in zip(Rs, ts))
    assert found_behind > 0, "test needs at least one raw solution behind the camera"


def test_cheirality_mask_points_and_degenerate_viewing_plane():
    R = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0])])  # the second looks backwards
    t = np.zeros((2, 3))
    X = np.array([[0.1, 0.2, 5.0], [-0.3, 0.1, 4.0]])
    np.testing.assert_array_equal(cheirality_mask(R, t, X, None), [True, False])
    # A 3D line through the camera centre has no viewing plane.
    through_centre = np.array([[[0.0, 0.0, 2.0], [0.0, 0.0, 6.0]]])
    np.testing.assert_array_equal(cheirality_mask(R[:1], t[:1], None, through_centre), [False])
    ordinary = np.array([[[0.0, 0.0, 2.0], [1.0, 0.0, 6.0]]])
    np.testing.assert_array_equal(cheirality_mask(R[:1], t[:1], None, ordinary), [True])


def test_point_solver_bearings_round_trip():
    rng = np.random.default_rng(13)
    Xc = np.c_[rng.uniform(-1, 1, (3, 2)), rng.uniform(4, 6, 3)]
    b = bearings_from_normalized(Xc[:, :2] / Xc[:, 2:])
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0)
    inputs = SolverInputs(b, Xc, np.zeros((0, 3)), np.zeros((0, 2, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    Rs, ts = solve_minimal("p3p", inputs, np.arange(3), np.zeros(0, dtype=int))
    assert any(np.abs(Ri - np.eye(3)).max() < 1e-8 and np.abs(ti).max() < 1e-8 for Ri, ti in zip(Rs, ts))


@pytest.mark.parametrize(
    "model,params,expected",
    [
        ("SIMPLE_PINHOLE", [500, 320, 240], ((500, 500, 320, 240), (0, 0, 0, 0))),
        ("PINHOLE", [500, 510, 320, 240], ((500, 510, 320, 240), (0, 0, 0, 0))),
        ("SIMPLE_RADIAL", [500, 320, 240, 0.1], ((500, 500, 320, 240), (0.1, 0, 0, 0))),
        ("RADIAL", [500, 320, 240, 0.1, -0.01], ((500, 500, 320, 240), (0.1, -0.01, 0, 0))),
        ("OPENCV", [500, 510, 320, 240, 0.1, -0.01, 1e-3, 2e-3], ((500, 510, 320, 240), (0.1, -0.01, 1e-3, 2e-3))),
    ],
)
def test_parse_camera_colmap_parameter_orders(model, params, expected):
    intr, dist = parse_camera({"model": model, "width": 640, "height": 480, "params": params})
    np.testing.assert_allclose(intr, expected[0])
    np.testing.assert_allclose(dist, expected[1])


def test_parse_camera_rejects_wrong_parameter_count():
    with pytest.raises(ValueError, match="takes 4 params"):
        parse_camera({"model": "PINHOLE", "width": 640, "height": 480, "params": [500, 320, 240]})


def test_inloc_style_thresholds_and_weights():
    q = make_synthetic_query(np.random.default_rng(14), num_points=300, num_lines=80, outlier_ratio=0.5,
                             noise_px=3.0)
    pose, info = estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera,
                               {"point_threshold": 12.0, "line_threshold": 12.0, "line_weight": 0.5})
    assert info["success"]
    rot, trans = _errors(pose, q)
    assert rot < 1.0 and trans < 0.1
    _assert_masks_match(info["inliers_points"], q.inlier_points, tol=0.05)


def test_pure_outliers_fail_with_reason():
    q = make_synthetic_query(np.random.default_rng(15), num_points=200, num_lines=40, outlier_ratio=1.0)
    _, info = estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera, {"max_iterations": 2000})
    assert not info["success"]
    assert "inliers" in info["reason"]
    assert info["iterations"] <= 2000


def test_outlier_free_input_keeps_sampling_until_min_iterations():
    # With P_s close to 1 the selection weights P (1 - P)^(k - 1) vanish after a few dozen
    # iterations per solver; the loop must still run min_iterations.
    q = make_synthetic_query(np.random.default_rng(16), num_points=100, num_lines=30, outlier_ratio=0.0,
                             noise_px=0.1)
    pose, info = estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera, {"min_iterations": 300})
    assert info["success"] and info["iterations"] == 300
    assert info["num_inliers_points"] == 100 and info["num_inliers_lines"] == 30


# ------------------------------------------------------------------------------------------
# Batched Python loop against the sequential reference loop (batch_size: 1)
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("num_points,num_lines,outlier_ratio,seed", [(400, 100, 0.5, 21), (300, 60, 0.85, 22)])
def test_batched_loop_agrees_with_the_sequential_reference(num_points, num_lines, outlier_ratio, seed):
    q = make_synthetic_query(np.random.default_rng(seed), num_points, num_lines, outlier_ratio)
    args = (q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera)
    ref_pose, ref = estimate_pose(*args, {"backend": "python", "batch_size": 1})
    pose, info = estimate_pose(*args, {"backend": "python"})
    assert ref["success"] and info["success"]
    for key in ("inliers_points", "inliers_lines"):
        assert np.mean(info[key] != ref[key]) <= 0.01, key
    (rot, trans), (ref_rot, ref_trans) = _errors(pose, q), _errors(ref_pose, q)
    assert rot < 0.5 and trans < 0.05
    assert abs(rot - ref_rot) < 0.05 and abs(trans - ref_trans) < 0.005
    assert info["score"] <= 1.01 * ref["score"]
    # the batched loop stops at the same rule, at most one round later
    assert info["iterations"] <= max(ref["iterations"], 100) + 64
    assert sum(info["solver_counts"].values()) == info["iterations"]


def test_sample_distinct_rows():
    from gluestick_loc.localization.solvers import sample_distinct

    rng = np.random.default_rng(0)
    idx = sample_distinct(rng, 4, 3, 500)  # small n: many rows need a redraw
    assert idx.shape == (500, 3) and idx.min() >= 0 and idx.max() < 4
    assert all(len(set(r)) == 3 for r in idx.tolist())
    assert sample_distinct(rng, 10, 0, 7).shape == (7, 0)
    with pytest.raises(ValueError, match="3 distinct"):
        sample_distinct(rng, 2, 3, 1)


@pytest.mark.parametrize("solver", ["p3p", "p2p1l", "p1p2l", "p3l"])
def test_solve_minimal_batch_equals_one_sample_at_a_time(solver):
    from gluestick_loc.localization.solvers import SOLVER_SPECS, sample_distinct, solve_minimal_batch

    q = make_synthetic_query(np.random.default_rng(23), num_points=50, num_lines=30, outlier_ratio=0.3)
    xn = normalize_pixels(q.points2D, (500.0, 500.0, 320.5, 240.5))
    ln = normalize_pixels(q.lines2D, (500.0, 500.0, 320.5, 240.5))
    lX, lV = point_direction_from_endpoints(q.lines3D)
    inputs = SolverInputs(bearings_from_normalized(xn), q.points3D, homogeneous_lines_from_normalized(ln),
                          q.lines3D, lX, lV)
    spec, rng = SOLVER_SPECS[solver], np.random.default_rng(0)
    ip, il = sample_distinct(rng, 50, spec.num_points, 40), sample_distinct(rng, 30, spec.num_lines, 40)
    R, t = solve_minimal_batch(solver, inputs, ip, il)
    one = [solve_minimal(solver, inputs, ip[i], il[i]) for i in range(40)]
    Rt = np.concatenate([R.reshape(-1, 9), t], 1)
    ref = np.concatenate([np.concatenate([r.reshape(-1, 9), t_], 1) for r, t_ in one])
    # PoseLib's line solvers may order (and round) their solutions differently from call to call
    assert len(Rt) == len(ref) > 0
    assert np.abs(Rt[:, None] - ref[None]).max(-1).min(1).max() < 1e-6


def test_same_seed_same_bits_whatever_ran_before():
    """PoseLib's line solvers draw from the C library's rand(): estimate_pose reseeds it, so a call
    gives the same bits after any number of earlier calls (a resumed run equals an uninterrupted one)."""
    from gluestick_loc.localization.solvers import _libc

    q = make_synthetic_query(np.random.default_rng(12), num_points=60, num_lines=120, outlier_ratio=0.6)
    args = (q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera, {"seed": 3, "solvers": ["p1p2l", "p3l"]})
    first, _ = estimate_pose(*args)
    libc = _libc()
    if libc is None:
        pytest.skip("no C library reachable")
    for _ in range(12345):  # what other queries' solver calls would have drawn
        libc.rand()
    again, _ = estimate_pose(*args)
    assert first.R.tobytes() == again.R.tobytes() and first.t.tobytes() == again.t.tobytes()


# ------------------------------------------------------------------------------------------
# Stopping rules
# ------------------------------------------------------------------------------------------
def _log_miss(info: dict, inlier_ratio_p: float, inlier_ratio_l: float) -> float:
    """log P(no all-inlier sample) of the samples info says each solver drew."""
    from gluestick_loc.localization.solvers import SOLVER_SPECS

    total = 0.0
    for name, k in info["solver_counts"].items():
        spec = SOLVER_SPECS[name]
        total += k * np.log1p(-(inlier_ratio_p**spec.num_points) * inlier_ratio_l**spec.num_lines)
    return total


def test_joint_stopping_reaches_the_confidence_over_all_solvers_and_no_more():
    # 15 % inliers, all four solvers alike: the joint rule stops once the samples of all solvers
    # together make a miss less likely than 1 - success_prob; the per-solver rule (RansacLib's)
    # waits until one solver alone does, up to four times as long.
    q = make_synthetic_query(np.random.default_rng(5), 300, 60, 0.85)
    args = (q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera)
    pose_j, joint = estimate_pose(*args, {"stopping": "joint"})
    pose_s, per_solver = estimate_pose(*args, {"stopping": "per_solver"})
    assert joint["success"] and per_solver["success"]
    ratio_p = joint["num_inliers_points"] / 300
    ratio_l = joint["num_inliers_lines"] / 60
    log_fail = np.log1p(-0.9999)
    assert _log_miss(joint, ratio_p, ratio_l) <= log_fail * 0.98  # confident enough ...
    last_round = {s: max(0, k - 64) for s, k in joint["solver_counts"].items()}
    assert _log_miss({"solver_counts": last_round}, ratio_p, ratio_l) > log_fail * 1.02  # ... not long before
    assert per_solver["iterations"] > 1.5 * joint["iterations"]
    for pose in (pose_j, pose_s):
        rot, trans = _errors(pose, q)
        assert rot < 0.5 and trans < 0.05
    assert np.mean(joint["inliers_points"] != per_solver["inliers_points"]) <= 0.01


def test_unknown_stopping_rule_is_refused():
    q = make_synthetic_query(np.random.default_rng(6), 50, 10, 0.2)
    with pytest.raises(ValueError, match="unknown stopping rule 'sometimes'.*joint.*per_solver"):
        estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera, {"stopping": "sometimes"})
