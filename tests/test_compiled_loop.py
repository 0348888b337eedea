"""The compiled RANSAC loop against PoseLib's Python binding and the Python reference loop."""

import logging
import sys

import numpy as np
import pytest

from gluestick_loc.localization import compiled_loop
from gluestick_loc.datasets.synthetic_inputs import make_synthetic_query
from gluestick_loc.utils.geometry import rotation_error_deg, translation_error
from gluestick_loc.localization.hybrid_ransac import estimate_pose, normalize_pixels
from gluestick_loc.localization.solvers import (
    SOLVER_SPECS,
    SolverInputs,
    bearings_from_normalized,
    homogeneous_lines_from_normalized,
    point_direction_from_endpoints,
    sample_distinct,
    seed_c_rand,
    solve_minimal,
)

core = compiled_loop.load()
needs_core = pytest.mark.skipif(core is None, reason=f"compiled loop unavailable: {compiled_loop.unavailable_reason()}")
INTRINSICS = (500.0, 500.0, 320.5, 240.5)


def _args(q):
    return q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera


def _inputs(q):
    xn, ln = normalize_pixels(q.points2D, INTRINSICS), normalize_pixels(q.lines2D, INTRINSICS)
    lX, lV = point_direction_from_endpoints(q.lines3D)
    inputs = SolverInputs(bearings_from_normalized(xn), q.points3D, homogeneous_lines_from_normalized(ln),
                          q.lines3D, lX, lV)
    return inputs, xn, ln


def test_the_extension_is_built_where_a_compiler_is():
    # `pip install` builds it on every machine this project supports; a silent fallback would
    # make every query 4-10x slower.
    assert core is not None, compiled_loop.unavailable_reason()


@needs_core
@pytest.mark.parametrize("solver", list(SOLVER_SPECS))
def test_solvers_through_the_extension_are_poselibs_bit_for_bit(solver):
    q = make_synthetic_query(np.random.default_rng(5), num_points=60, num_lines=40, outlier_ratio=0.3)
    inputs, xn, ln = _inputs(q)
    P, L = compiled_loop.pack(inputs, xn, ln)
    spec, rng = SOLVER_SPECS[solver], np.random.default_rng(1)
    ip, il = sample_distinct(rng, 60, spec.num_points, 30), sample_distinct(rng, 40, spec.num_lines, 30)
    s = list(SOLVER_SPECS).index(solver)
    total = 0
    for i in range(30):
        seed_c_rand(i)  # the line solvers draw from rand()
        R_ref, t_ref = solve_minimal(solver, inputs, ip[i], il[i])
        seed_c_rand(i)
        R, t = compiled_loop.solve(core, s, P, L, ip[i], il[i])
        np.testing.assert_array_equal(R, R_ref)
        np.testing.assert_array_equal(t, t_ref)
        total += len(R)
    assert total >= 30  # the samples gave solutions to compare


@needs_core
@pytest.mark.parametrize("num_points,num_lines,outlier_ratio,seed", [(400, 100, 0.5, 21), (300, 60, 0.85, 22),
                                                                     (300, 60, 0.85, 23)])
def test_compiled_loop_agrees_with_the_sequential_reference(num_points, num_lines, outlier_ratio, seed):
    q = make_synthetic_query(np.random.default_rng(seed), num_points, num_lines, outlier_ratio)
    ref_pose, ref = estimate_pose(*_args(q), {"backend": "python", "batch_size": 1})
    pose, info = estimate_pose(*_args(q), {"backend": "compiled"})
    assert ref["success"] and info["success"]
    for key in ("inliers_points", "inliers_lines"):
        assert np.mean(info[key] != ref[key]) <= 0.01, key
    rot, trans = rotation_error_deg(pose.R, q.R_gt), translation_error(pose.R, pose.t, q.R_gt, q.t_gt)
    ref_rot = rotation_error_deg(ref_pose.R, q.R_gt)
    ref_trans = translation_error(ref_pose.R, ref_pose.t, q.R_gt, q.t_gt)
    assert rot < 0.5 and trans < 0.05
    assert abs(rot - ref_rot) < 0.05 and abs(trans - ref_trans) < 0.005
    assert info["score"] <= 1.01 * ref["score"]
    # same stopping rule on other random draws: the iteration counts differ only by chance
    assert 0.7 * ref["iterations"] - 100 <= info["iterations"] <= 1.3 * ref["iterations"] + 100
    assert sum(info["solver_counts"].values()) == info["iterations"]
    assert all(info["solver_counts"][s] > 0 for s in SOLVER_SPECS)


BACKENDS = [{"backend": "compiled"}, {"backend": "python"}, {"backend": "python", "batch_size": 1}]


@needs_core
@pytest.mark.parametrize("broken,winner", [("points", "p3l"), ("lines", "p3p")])
def test_every_loop_names_the_same_solver_that_won(broken, winner):
    # Only one solver can draw an all-inlier sample when one type is pure noise: the compiled,
    # batched and sequential loops must all name it, though they visit different samples.
    rng = np.random.default_rng(40)
    q = make_synthetic_query(rng, 150, 60, 0.0)
    W, H = q.camera["width"], q.camera["height"]
    if broken == "points":
        q.points2D = rng.uniform([0, 0], [W, H], q.points2D.shape)
    else:
        q.lines2D = rng.uniform([0, 0], [W, H], q.lines2D.shape)
    named = []
    for conf in BACKENDS:
        _, info = estimate_pose(*_args(q), conf)
        assert info["success"], (conf, info["reason"])
        named.append(info["solver"])
    assert named == [winner] * len(BACKENDS)


@needs_core
@pytest.mark.parametrize("solver", list(SOLVER_SPECS))
def test_a_lone_solver_is_the_one_named_by_both_loops(solver):
    q = make_synthetic_query(np.random.default_rng(41), 200, 60, 0.4)
    for conf in BACKENDS:
        _, info = estimate_pose(*_args(q), {**conf, "solvers": [solver]})
        assert info["success"] and info["solver"] == solver, conf


def test_no_hypothesis_names_no_solver():
    q = make_synthetic_query(np.random.default_rng(42), 5, 2, 0.0)
    _, info = estimate_pose(*_args(q))
    assert not info["success"] and info["solver"] == ""


@needs_core
def test_compiled_loop_same_seed_same_bits():
    q = make_synthetic_query(np.random.default_rng(30), 300, 60, 0.7)
    a = estimate_pose(*_args(q), {"backend": "compiled", "seed": 4})
    estimate_pose(*_args(q), {"backend": "compiled", "seed": 5})  # touches rand() and the caches
    b = estimate_pose(*_args(q), {"backend": "compiled", "seed": 4})
    np.testing.assert_array_equal(a[0].R, b[0].R)
    np.testing.assert_array_equal(a[0].t, b[0].t)
    assert a[1]["iterations"] == b[1]["iterations"] and a[1]["solver_counts"] == b[1]["solver_counts"]


@needs_core
def test_compiled_loop_honours_solver_flags_stopping_and_budget():
    q = make_synthetic_query(np.random.default_rng(31), 300, 60, 0.85)
    _, points_only = estimate_pose(*_args(q), {"backend": "compiled", "solvers": ["p3p"]})
    assert points_only["solver_counts"]["p3p"] == points_only["iterations"] > 0
    _, joint = estimate_pose(*_args(q), {"backend": "compiled", "stopping": "joint"})
    _, per_solver = estimate_pose(*_args(q), {"backend": "compiled"})
    assert joint["success"] and joint["iterations"] < per_solver["iterations"]
    _, capped = estimate_pose(*_args(q), {"backend": "compiled", "max_iterations": 150, "min_iterations": 50})
    assert capped["iterations"] <= 150


@needs_core
def test_compiled_loop_on_pure_outliers_fails_with_a_reason():
    rng = np.random.default_rng(32)
    q = make_synthetic_query(rng, 200, 40, 1.0)
    _, info = estimate_pose(*_args(q), {"backend": "compiled", "max_iterations": 2000})
    assert not info["success"] and "inliers" in info["reason"]


def test_unknown_backend_is_refused():
    q = make_synthetic_query(np.random.default_rng(33), 50, 10, 0.0)
    with pytest.raises(ValueError, match="unknown backend 'fast'.*auto"):
        estimate_pose(*_args(q), {"backend": "fast"})


def test_without_the_extension_auto_warns_once_and_compiled_is_refused(monkeypatch, caplog):
    # What a machine without a C++ compiler sees: the module cannot be imported.
    monkeypatch.setitem(sys.modules, "gluestick_loc.localization._ransac_core", None)
    compiled_loop._load.cache_clear()
    try:
        q = make_synthetic_query(np.random.default_rng(34), 200, 40, 0.3)
        with caplog.at_level(logging.WARNING, logger=compiled_loop.__name__):
            _, a = estimate_pose(*_args(q))
            _, b = estimate_pose(*_args(q))
        assert a["success"] and b["success"]
        warnings = [r for r in caplog.records if "compiled loop unavailable" in r.getMessage()]
        assert len(warnings) == 1 and "not built" in warnings[0].getMessage()
        with pytest.raises(ValueError, match="backend 'compiled' asked.*not built"):
            estimate_pose(*_args(q), {"backend": "compiled"})
    finally:
        monkeypatch.undo()
        compiled_loop._load.cache_clear()


@needs_core
def test_an_extension_of_an_older_layout_is_not_used(monkeypatch, caplog):
    # A checkout updated without rebuilding keeps the previous .so: its run() writes a shorter
    # out buffer (no winning solver), so the Python loop runs instead, saying why.
    monkeypatch.delattr(core, "OUT_SIZE")
    compiled_loop._load.cache_clear()
    try:
        with caplog.at_level(logging.WARNING, logger=compiled_loop.__name__):
            assert compiled_loop.load() is None
        assert "older source; rebuild" in compiled_loop.unavailable_reason()
        q = make_synthetic_query(np.random.default_rng(43), 100, 30, 0.2)
        _, info = estimate_pose(*_args(q))
        assert info["success"] and info["solver"] in SOLVER_SPECS
    finally:
        monkeypatch.undo()
        compiled_loop._load.cache_clear()


@needs_core
def test_run_checks_its_buffers():
    q = make_synthetic_query(np.random.default_rng(35), 20, 5, 0.0)
    inputs, xn, ln = _inputs(q)
    P, L = compiled_loop.pack(inputs, xn, ln)
    state, out = np.zeros(9, np.int64), np.empty(compiled_loop.OUT_SIZE)
    fparams, iparams = np.zeros(14), np.array([1, 10, 10, 0, 1], np.int64)
    with pytest.raises(ValueError, match="points"):
        core.run(P[:5], 20, L, 5, fparams, iparams, state, out)
    with pytest.raises(ValueError, match="solver 3 needs more"):
        core.run(P, 20, L, 2, fparams, np.array([8, 10, 10, 0, 1], np.int64), state, out)
    with pytest.raises(IndexError):
        compiled_loop.solve(core, 0, P, L, np.array([0, 1, 99]), np.zeros(0, np.int64))


@needs_core
def test_the_first_query_of_a_fresh_process_equals_a_later_one(tmp_path):
    # Loading the extension checks its solvers, which draw from rand(); that must happen before
    # the query seeds rand(), or a resumed run (new process) differs from an uninterrupted one.
    import subprocess

    code = (
        "import numpy as np, sys\n"
        "from gluestick_loc.datasets.synthetic_inputs import make_synthetic_query\n"
        "from gluestick_loc.localization.hybrid_ransac import estimate_pose\n"
        "q = make_synthetic_query(np.random.default_rng(36), 60, 120, 0.6)\n"
        "pose, _ = estimate_pose(q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera,"
        " {'seed': 3, 'solvers': ['p1p2l', 'p3l']})\n"
        "sys.stdout.write(pose.R.tobytes().hex() + pose.t.tobytes().hex())\n"
    )
    fresh = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    q = make_synthetic_query(np.random.default_rng(36), 60, 120, 0.6)
    pose, _ = estimate_pose(*_args(q), {"seed": 3, "solvers": ["p1p2l", "p3l"]})
    assert fresh == pose.R.tobytes().hex() + pose.t.tobytes().hex()
