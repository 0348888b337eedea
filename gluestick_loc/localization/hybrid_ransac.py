"""Hybrid point+line RANSAC for absolute pose (Camposeco et al., as used by LIMAP).

Entry point: :func:`estimate_pose`.

Conventions
-----------
* 2D observations are pixels in the camera's COLMAP convention (pixel centres at +0.5; hloc
  keypoints need ``+ 0.5`` first). 3D structure is in world metres.
* The returned pose is world-to-camera: ``x_cam = R @ X_world + t``, ``q = [qw, qx, qy, qz]``.
* Distorted camera models are handled by undistorting the observations once; all thresholds then
  apply to pixels of the undistorted pinhole camera with the same ``fx, fy, cx, cy``.

Algorithm
---------
Each iteration picks one of the enabled minimal solvers (P3P, P2P1L, P1P2L, P3L) with
probability proportional to ``P_s (1 - P_s)^(k_s - 1) prior_s``, where ``P_s`` is the chance
of an all-inlier sample (product of the current point / line inlier ratios to the sample sizes),
``k_s`` the iterations solver ``s`` has run so far and ``prior_s = C(n_p, k_p) C(n_l, k_l)`` the
number of distinct samples it can draw. The hypotheses of a sample are scored together with
truncated MSAC (separate point / line thresholds and weights; a line's error is the sum of the
squared distances of its two observed endpoints to the projected infinite 3D line, compared with
``line_threshold**2``), skipping the second correspondence type for hypotheses whose first-type
cost already exceeds the best (an exact bound). Every new best model is locally optimised by a
non-linear refinement on its inliers. After ``min_iterations``, the loop stops (or at
``max_iterations``) by one of two rules:

* ``stopping: per_solver`` (default; RansacLib's rule, as in LIMAP): once one solver alone has run
  the ``log(1 - success_prob) / log(1 - P_s)`` iterations it needs. Solvers that share the
  iterations then run up to their number times longer than one solver would.
* ``stopping: joint``: once the chance that no sample so far was all-inlier, ``prod_s (1 -
  P_s)^k_s`` over every solver, falls to ``1 - success_prob``. 2-3x fewer iterations at low
  inlier ratios, but ``P_s`` comes from the best model so far, and on scenes of repeated
  structure (the synthetic stairs: 65 / 60 % against 75 / 65 % within 5 cm / 5 deg on two
  seeds) stopping that early keeps a wrong step's pose more often.

The winner gets a final joint point+line refinement on its inliers.

Loops (``backend``): the sampling loop runs in compiled code (:mod:`.compiled_loop`, PoseLib's
own solvers called from C++) and comes back to Python for each new best model only; the Python
loop (``backend: python``; ``batch_size`` samples per round, 1 = strictly sequential) is the
reference the tests compare it with. The two draw different random samples, so they agree on
the result, not on every bit.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..utils.geometry import Pose
from ..config import merge_options

from . import compiled_loop
from .refine import RefineParams, pinhole_camera_dict, refine_pose, num_constraints
from .scoring import MsacParams, ScoringData, best_hypothesis, inlier_masks, msac_costs, score_poses
from .solvers import (
    SOLVER_SPECS,
    SolverInputs,
    bearings_from_normalized,
    homogeneous_lines_from_normalized,
    point_direction_from_endpoints,
    sample_distinct,
    seed_c_rand,
    solve_minimal,
    solve_minimal_batch,
)

DEFAULT_CONF: dict = {
    "solvers": ["p3p", "p2p1l", "p1p2l", "p3l"],
    "point_threshold": 5.0,  # px
    "line_threshold": 5.0,  # px, on sqrt(d1^2 + d2^2) of the two endpoint distances
    "point_weight": 1.0,
    "line_weight": 1.0,
    "min_iterations": 100,
    "max_iterations": 10000,
    "success_prob": 0.9999,
    # "per_solver": stop when one solver alone reaches success_prob (RansacLib / LIMAP);
    # "joint": when P(no all-inlier sample among all solvers' samples) <= 1 - success_prob
    "stopping": "per_solver",
    "initial_inlier_ratio": 0.1,  # used for solver selection / stopping until a model exists
    "seed": 0,
    # "auto": the compiled loop (C++ extension around PoseLib's solvers) where it was built,
    # else the Python loop with one warning; "compiled": that loop or an error; "python": always
    # the Python loop (the reference the tests compare with)
    "backend": "auto",
    # Python loop only: hypotheses drawn, solved and scored together per round (solver choice
    # and stopping are updated between rounds); 1 = the sequential reference loop
    "batch_size": 64,
    "min_inliers": 10,  # points + lines supporting the final pose (pure outliers reach ~7)
    "local_optimization": True,
    "lo_max_iterations": 25,
    "final_refinement": True,
    "refine_max_iterations": 100,
    "refine_loss": "CAUCHY",
    "refine_loss_scale": 0.5,  # times the type's threshold, in pixels
}


STOPPING_RULES = ("joint", "per_solver")

# ----------------------------------------------------------------------------------------------
# Cameras: COLMAP parameter orders, undistortion of observations.

_CAMERA_MODELS = {
    # name: (number of params, function params -> (fx, fy, cx, cy, k1, k2, p1, p2))
    "SIMPLE_PINHOLE": (3, lambda p: (p[0], p[0], p[1], p[2], 0.0, 0.0, 0.0, 0.0)),
    "PINHOLE": (4, lambda p: (p[0], p[1], p[2], p[3], 0.0, 0.0, 0.0, 0.0)),
    "SIMPLE_RADIAL": (4, lambda p: (p[0], p[0], p[1], p[2], p[3], 0.0, 0.0, 0.0)),
    "RADIAL": (5, lambda p: (p[0], p[0], p[1], p[2], p[3], p[4], 0.0, 0.0)),
    "OPENCV": (8, lambda p: tuple(p[:8])),
}


def parse_camera(camera: dict) -> tuple[tuple[float, float, float, float], tuple[float, ...]]:
    """COLMAP-style camera dict -> ((fx, fy, cx, cy), (k1, k2, p1, p2)).

    Raises:
        ValueError: unsupported model, wrong number of parameters or non-positive focal length.
    """
    if not isinstance(camera, dict) or "model" not in camera or "params" not in camera:
        raise ValueError("camera must be a dict with 'model' and 'params' (COLMAP convention)")
    model = str(camera["model"]).upper()
    if model not in _CAMERA_MODELS:
        raise ValueError(
            f"unsupported camera model {camera['model']!r}; supported: {sorted(_CAMERA_MODELS)}"
        )
    n, unpack = _CAMERA_MODELS[model]
    params = [float(v) for v in np.asarray(camera["params"], dtype=np.float64).ravel()]
    if len(params) != n:
        raise ValueError(f"camera model {model} takes {n} params, got {len(params)}")
    fx, fy, cx, cy, *dist = unpack(params)
    if not (fx > 0 and fy > 0 and all(math.isfinite(v) for v in params)):
        raise ValueError(f"camera params must be finite with positive focal lengths: {params}")
    return (fx, fy, cx, cy), tuple(dist)


def _distort(u: np.ndarray, v: np.ndarray, dist: tuple[float, ...]):
    """OpenCV/COLMAP radial-tangential distortion of normalised coordinates and its Jacobian."""
    k1, k2, p1, p2 = dist
    r2 = u * u + v * v
    radial = k1 * r2 + k2 * r2 * r2
    g = k1 + 2.0 * k2 * r2  # d radial / d r2
    du = u * radial + 2.0 * p1 * u * v + p2 * (r2 + 2.0 * u * u)
    dv = v * radial + p1 * (r2 + 2.0 * v * v) + 2.0 * p2 * u * v
    j00 = 1.0 + radial + 2.0 * g * u * u + 2.0 * p1 * v + 6.0 * p2 * u
    j11 = 1.0 + radial + 2.0 * g * v * v + 6.0 * p1 * v + 2.0 * p2 * u
    j01 = 2.0 * g * u * v + 2.0 * p1 * u + 2.0 * p2 * v
    return u + du, v + dv, j00, j01, j11


def normalize_pixels(
    pixels: np.ndarray,
    intrinsics: tuple[float, float, float, float],
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0),
    num_iters: int = 20,
) -> np.ndarray:
    """Pixels (..., 2) (COLMAP convention) -> undistorted normalised coordinates (..., 2).

    Distortion is inverted by vectorised Newton steps; points where it does not converge
    (far outside the valid domain of the model) come back as NaN.
    """
    fx, fy, cx, cy = intrinsics
    pix = np.asarray(pixels, dtype=np.float64)
    ud = (pix[..., 0] - cx) / fx
    vd = (pix[..., 1] - cy) / fy
    if not any(dist):
        return np.stack([ud, vd], axis=-1)
    u, v = ud.copy(), vd.copy()
    with np.errstate(all="ignore"):
        for _ in range(num_iters):
            x, y, j00, j01, j11 = _distort(u, v, dist)
            ex, ey = x - ud, y - vd
            det = j00 * j11 - j01 * j01
            u = u - (j11 * ex - j01 * ey) / det
            v = v - (j00 * ey - j01 * ex) / det
        x, y, *_ = _distort(u, v, dist)
        bad = ~(np.hypot(x - ud, y - vd) < 1e-9)
    u[bad] = np.nan
    v[bad] = np.nan
    return np.stack([u, v], axis=-1)


# ----------------------------------------------------------------------------------------------
# Input checks.


def _as_array(a, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    if a is None:
        return np.zeros((0, *shape_tail))
    arr = np.asarray(a, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, *shape_tail))
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape (K, {', '.join(map(str, shape_tail))}), got {arr.shape}")
    return arr


def structure_rank(P: np.ndarray) -> int:
    """Affine rank (0: one point, 1: collinear, 2: planar, 3: general) of (K,3) points."""
    if len(P) < 2:
        return 0
    c = P - P.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    scale = max(float(np.abs(P).max()), 1.0)
    if s[0] <= 1e-9 * scale * math.sqrt(len(P)):
        return 0
    return int(np.sum(s > 1e-7 * s[0]))


def check_conf(conf: dict | None) -> dict:
    """:data:`DEFAULT_CONF` with ``conf`` (:func:`gluestick_loc.config.merge_options`), its values
    checked; ValueError naming an unknown key, solver or rule."""
    merged = merge_options(DEFAULT_CONF, conf, "hybrid RANSAC options")
    solvers = list(merged["solvers"])
    bad = [s for s in solvers if s not in SOLVER_SPECS]
    if bad:
        raise ValueError(f"unknown solvers {bad}; valid: {list(SOLVER_SPECS)}")
    merged["solvers"] = [s for s in SOLVER_SPECS if s in solvers]  # canonical order
    if not 0.0 < float(merged["success_prob"]) < 1.0:
        raise ValueError(f"success_prob must be in (0, 1), got {merged['success_prob']}")
    if merged["stopping"] not in STOPPING_RULES:
        raise ValueError(f"unknown stopping rule {merged['stopping']!r}; valid: {list(STOPPING_RULES)}")
    if merged["backend"] not in compiled_loop.BACKENDS:
        raise ValueError(f"unknown backend {merged['backend']!r}; valid: {list(compiled_loop.BACKENDS)}")
    if merged["backend"] == "compiled" and compiled_loop.load() is None:
        raise ValueError(f"backend 'compiled' asked, but the compiled RANSAC loop is unavailable: "
                         f"{compiled_loop.unavailable_reason()}; use backend 'auto' or 'python'")
    return merged


def _log_comb(n: int, k: int) -> float:
    if k > n:
        return -math.inf
    return math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)


def _required_iterations(p_good: float, log_fail: float) -> float:
    """Iterations for P(at least one all-inlier sample) >= success_prob."""
    if p_good <= 0.0:
        return math.inf
    if p_good >= 1.0:
        return 1.0
    return log_fail / math.log1p(-p_good)


def _sample(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """k distinct indices in [0, n) (rejection for large n, where it is cheaper)."""
    if k == 0:
        return np.zeros(0, dtype=np.int64)
    if n < 32:
        return rng.choice(n, size=k, replace=False)
    while True:
        idx = rng.integers(0, n, size=k)
        if len(set(idx.tolist())) == k:
            return idx


# ----------------------------------------------------------------------------------------------


def _failure(reason: str, n_p: int, n_l: int, t0: float, pose: Pose | None = None, **extra) -> tuple[Pose, dict]:
    info = {
        "success": False,
        "reason": reason,
        "inliers_points": np.zeros(n_p, dtype=bool),
        "inliers_lines": np.zeros(n_l, dtype=bool),
        "num_inliers_points": 0,
        "num_inliers_lines": 0,
        "iterations": 0,
        "solver_counts": {s: 0 for s in SOLVER_SPECS},
        "solver": "",
        "score": math.inf,
        "runtime_ms": (time.perf_counter() - t0) * 1e3,
    }
    info.update(extra)
    return pose if pose is not None else Pose(), info


def estimate_pose(
    points2D: np.ndarray,
    points3D: np.ndarray,
    lines2D: np.ndarray,
    lines3D: np.ndarray,
    camera: dict,
    conf: dict | None = None,
) -> tuple[Pose, dict]:
    """Absolute pose from 2D-3D point and line correspondences with hybrid RANSAC.

    Args:
        points2D: (N,2) pixels, COLMAP convention (pixel centres at +0.5).
        points3D: (N,3) world points, metres.
        lines2D: (M,2,2) pixel segment endpoints ((x1, y1), (x2, y2)), COLMAP convention.
        lines3D: (M,2,3) world segment endpoints, metres.
            Either type may be empty or None.
        camera: COLMAP-style dict ``{"model", "width", "height", "params"}``; models
            SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV.
        conf: overrides of :data:`DEFAULT_CONF`.
    Returns:
        pose: world-to-camera :class:`Pose` (identity when nothing was found; the best pose
            found when it lacks support).
        info: ``success``, ``reason`` (empty on success), ``inliers_points`` bool (N,),
            ``inliers_lines`` bool (M,), ``num_inliers_points``, ``num_inliers_lines``,
            ``iterations``, ``solver_counts`` {p3p, p2p1l, p1p2l, p3l}, ``solver`` (the minimal
            solver whose sample seeded the returned pose, before local optimisation and
            refinement; '' when no hypothesis was found), ``score`` (truncated
            MSAC cost of the returned pose, squared pixels, lower is better), ``runtime_ms``.
    Raises:
        ValueError: malformed shapes, options or camera (never for degenerate data, which gives
            ``success=False`` and a ``reason``).
    """
    t0 = time.perf_counter()
    cfg = check_conf(conf)
    # Loading the compiled loop runs its self-check, which draws from rand(): before the seeding.
    core = compiled_loop.load() if cfg["backend"] != "python" else None
    seed_c_rand(int(cfg["seed"]))  # PoseLib's line solvers draw from rand(): same seed, same bits
    x_pix = _as_array(points2D, (2,), "points2D")
    X = _as_array(points3D, (3,), "points3D")
    l_pix = _as_array(lines2D, (2, 2), "lines2D")
    L = _as_array(lines3D, (2, 3), "lines3D")
    if len(x_pix) != len(X):
        raise ValueError(f"points2D and points3D differ in length: {len(x_pix)} vs {len(X)}")
    if len(l_pix) != len(L):
        raise ValueError(f"lines2D and lines3D differ in length: {len(l_pix)} vs {len(L)}")
    intrinsics, dist = parse_camera(camera)
    N, M = len(X), len(L)

    # Usable correspondences: finite, undistortable, non-degenerate segments.
    xn = normalize_pixels(x_pix, intrinsics, dist)
    ln = normalize_pixels(l_pix, intrinsics, dist)
    ok_p = np.isfinite(xn).all(axis=1) & np.isfinite(X).all(axis=1)
    ok_l = np.isfinite(ln).all(axis=(1, 2)) & np.isfinite(L).all(axis=(1, 2))
    with np.errstate(invalid="ignore"):
        ok_l &= np.linalg.norm(l_pix[:, 1] - l_pix[:, 0], axis=1) > 1e-6
        ok_l &= np.linalg.norm(L[:, 1] - L[:, 0], axis=1) > 1e-9
    ip_valid, il_valid = np.flatnonzero(ok_p), np.flatnonzero(ok_l)
    n_p, n_l = len(ip_valid), len(il_valid)

    solvers = [s for s in cfg["solvers"] if SOLVER_SPECS[s].num_points <= n_p and SOLVER_SPECS[s].num_lines <= n_l]
    min_inliers = max(int(cfg["min_inliers"]), 4)
    if not cfg["solvers"]:
        return _failure("no solver enabled", N, M, t0)
    if not solvers or n_p + n_l < min_inliers:
        return _failure(
            f"too few correspondences: {n_p} usable points, {n_l} usable lines "
            f"(solvers {cfg['solvers']}, min_inliers {min_inliers})",
            N, M, t0,
        )

    xn, X = xn[ip_valid], X[ip_valid]
    ln, L = ln[il_valid], L[il_valid]
    structure = np.concatenate([X, L.reshape(-1, 3)], axis=0)
    if structure_rank(structure) < 2:
        return _failure("degenerate 3D structure: all points / line endpoints coincide or are collinear", N, M, t0)
    obs = np.concatenate([bearings_from_normalized(xn), homogeneous_lines_from_normalized(ln)], axis=0)
    if np.ptp(obs, axis=0).max() < 1e-12:
        return _failure("degenerate 2D observations: all identical", N, M, t0)

    lX, lV = point_direction_from_endpoints(L)
    inputs = SolverInputs(
        bearings=bearings_from_normalized(xn),
        points3d=X,
        lines2d_h=homogeneous_lines_from_normalized(ln),
        lines3d=L,
        line_X=lX,
        line_V=lV,
    )
    data = ScoringData(xn=xn, X=X, ln=ln, L=L, focal=(intrinsics[0], intrinsics[1]))
    msac = MsacParams(
        point_threshold=float(cfg["point_threshold"]),
        line_threshold=float(cfg["line_threshold"]),
        point_weight=float(cfg["point_weight"]),
        line_weight=float(cfg["line_weight"]),
    )
    # Undistorted pixels and pinhole camera for PoseLib's refinement.
    fx, fy, cx, cy = intrinsics
    x_und = np.stack([xn[:, 0] * fx + cx, xn[:, 1] * fy + cy], axis=-1)
    l_und = np.stack([ln[..., 0] * fx + cx, ln[..., 1] * fy + cy], axis=-1)
    cam_pinhole = pinhole_camera_dict(intrinsics)

    def refine(R, t, inl_p, inl_l, iters):
        if num_constraints(int(inl_p.sum()), int(inl_l.sum())) < 6:
            return R, t
        params = RefineParams(
            max_iterations=iters,
            loss_type=str(cfg["refine_loss"]),
            point_loss_scale=float(cfg["refine_loss_scale"]) * msac.point_threshold,
            line_loss_scale=float(cfg["refine_loss_scale"]) * msac.line_threshold,
        )
        return refine_pose(R, t, x_und[inl_p], X[inl_p], l_und[inl_l], L[inl_l], cam_pinhole, params)

    def evaluate(R, t):
        cost, pe, le = score_poses(R[None], t[None], data, msac)
        return float(cost[0]), pe[0], le[0]

    # --- RANSAC state.
    rng = np.random.default_rng(cfg["seed"])
    log_fail = math.log1p(-float(cfg["success_prob"]))
    log_priors = {s: _log_comb(n_p, SOLVER_SPECS[s].num_points) + _log_comb(n_l, SOLVER_SPECS[s].num_lines) for s in solvers}
    r0 = float(cfg["initial_inlier_ratio"])
    ratio_p, ratio_l = r0, r0
    counts = {s: 0 for s in SOLVER_SPECS}

    def p_good(s: str) -> float:
        spec = SOLVER_SPECS[s]
        return (ratio_p**spec.num_points) * (ratio_l**spec.num_lines)

    best_cost = msac_costs(np.full((1, n_p), np.inf), np.full((1, n_l), np.inf), msac)[0]
    best_R, best_t = None, None
    best_pe = best_le = None
    best_solver = ""  # the minimal solver whose sample gave the best model
    required = {s: _required_iterations(p_good(s), log_fail) for s in solvers}
    min_iters, max_iters = int(cfg["min_iterations"]), int(cfg["max_iterations"])
    joint_stop = cfg["stopping"] == "joint"
    iterations = 0

    def local_optimization(cost, R, t, pe, le):
        """Re-estimate on the grown inlier set while it lowers the cost."""
        if cfg["local_optimization"]:
            for _ in range(3):
                inl_p, inl_l = inlier_masks(pe, le, msac)
                R_lo, t_lo = refine(R, t, inl_p, inl_l, int(cfg["lo_max_iterations"]))
                c_lo, pe_lo, le_lo = evaluate(R_lo, t_lo)
                if not c_lo < cost:
                    break
                cost, R, t, pe, le = c_lo, R_lo, t_lo, pe_lo, le_lo
        return cost, R, t, pe, le

    def inlier_ratios(pe, le):
        inl_p, inl_l = inlier_masks(pe, le, msac)
        return (inl_p.sum() / n_p if n_p else 0.0), (inl_l.sum() / n_l if n_l else 0.0)

    def solver_log_weights():
        # Adaptive solver choice: P_s (1 - P_s)^(k_s - 1) prior_s, in log space:
        # (1 - P_s)^(k_s - 1) underflows within a few dozen iterations when P_s is close to 1.
        out = []
        for s in solvers:
            p = min(p_good(s), 1.0 - 1e-9)
            out.append(math.log(p) + (counts[s] - 1) * math.log1p(-p) + log_priors[s] if p > 0 else -math.inf)
        return out

    def log_miss_probability() -> float:
        """log P(every sample drawn so far, by any solver, held an outlier)."""
        total = 0.0
        for name in solvers:
            p = p_good(name)
            if counts[name] and p > 0.0:
                if p >= 1.0:
                    return -math.inf
                total += counts[name] * math.log1p(-p)
        return total

    def consider(R: np.ndarray, t: np.ndarray, solver_of: str | np.ndarray) -> bool:
        """Score hypotheses (H,3,3) (H,3) drawn by ``solver_of`` (a name, or (H,) names); keep
        and refine the best if it beats the current one, update the inlier ratios and the
        iterations each solver needs. True: stop sampling."""
        nonlocal best_cost, best_R, best_t, best_pe, best_le, best_solver, ratio_p, ratio_l, required
        hit = best_hypothesis(R, t, data, msac, best_cost) if len(R) else None
        if hit is not None:
            j, best_cost, best_pe, best_le = hit
            best_solver = solver_of if isinstance(solver_of, str) else str(solver_of[j])
            best_cost, best_R, best_t, best_pe, best_le = local_optimization(
                best_cost, R[j], t[j], best_pe, best_le)
            ratio_p, ratio_l = inlier_ratios(best_pe, best_le)
            required = {name: _required_iterations(p_good(name), log_fail) for name in solvers}
        if iterations < min_iters:
            return False
        if joint_stop:
            return log_miss_probability() <= log_fail
        return any(counts[name] >= required[name] for name in solvers)

    batch_size = int(cfg["batch_size"])
    if core is not None:  # the compiled loop; back here for each new best model only
        loop = compiled_loop.Loop(core, inputs, xn, ln, (intrinsics[0], intrinsics[1]), msac, solvers, log_priors,
                                  log_fail, min_iters, max_iters, joint_stop, int(cfg["seed"]))
        while iterations < max_iters:
            found, R, t, drawn_by = loop.run(ratio_p, ratio_l, best_cost)
            iterations = loop.iterations
            counts.update(loop.counts)
            if not found or consider(R, t, drawn_by):
                break
    elif batch_size <= 1:  # the sequential reference loop: one sample, then its score, at a time
        while iterations < max_iters:
            log_w = solver_log_weights()
            top = max(log_w)
            if top == -math.inf:
                break  # no solver can draw an all-inlier sample under the current ratios
            weights = [math.exp(v - top) for v in log_w]
            total = sum(weights)
            u = rng.random() * total
            s = solvers[-1]
            acc = 0.0
            for name, w in zip(solvers, weights):
                acc += w
                if u < acc:
                    s = name
                    break
            spec = SOLVER_SPECS[s]
            ip = _sample(rng, n_p, spec.num_points)
            il = _sample(rng, n_l, spec.num_lines)
            counts[s] += 1
            iterations += 1

            if consider(*solve_minimal(s, inputs, ip, il), s):
                break
    else:  # batched: draw, solve and score up to batch_size samples per round
        while iterations < max_iters:
            log_w = np.array(solver_log_weights())
            if log_w.max() == -math.inf:
                break
            k = min(batch_size, max_iters - iterations)
            if iterations < min_iters:  # don't overshoot the first stopping check by much
                k = min(k, min_iters - iterations)
            w = np.exp(log_w - log_w.max())
            chosen = rng.choice(len(solvers), size=k, p=w / w.sum())
            R, t, drawn_by = [], [], []
            for si in np.unique(chosen):
                s = solvers[si]
                m = int((chosen == si).sum())
                spec = SOLVER_SPECS[s]
                Rs, ts = solve_minimal_batch(s, inputs, sample_distinct(rng, n_p, spec.num_points, m),
                                             sample_distinct(rng, n_l, spec.num_lines, m))
                counts[s] += m
                R.append(Rs)
                t.append(ts)
                drawn_by.append(np.full(len(Rs), s))
            iterations += k
            if consider(np.concatenate(R), np.concatenate(t), np.concatenate(drawn_by)):
                break

    solver_counts = dict(counts)
    if best_R is None:
        return _failure("no valid hypothesis found", N, M, t0, iterations=iterations, solver_counts=solver_counts)

    if cfg["final_refinement"]:
        for _ in range(2):
            inl_p, inl_l = inlier_masks(best_pe, best_le, msac)
            R_f, t_f = refine(best_R, best_t, inl_p, inl_l, int(cfg["refine_max_iterations"]))
            c_f, pe_f, le_f = evaluate(R_f, t_f)
            # The least-squares pose may trade a hair of truncated cost for accuracy; refuse
            # only a clear degradation.
            if not c_f <= 1.05 * best_cost + 1e-9:
                break
            changed = (inlier_masks(pe_f, le_f, msac)[0] != inl_p).any() or (inlier_masks(pe_f, le_f, msac)[1] != inl_l).any()
            best_cost, best_R, best_t, best_pe, best_le = c_f, R_f, t_f, pe_f, le_f
            if not changed:
                break

    inl_p, inl_l = inlier_masks(best_pe, best_le, msac)
    full_p = np.zeros(N, dtype=bool)
    full_p[ip_valid[inl_p]] = True
    full_l = np.zeros(M, dtype=bool)
    full_l[il_valid[inl_l]] = True
    pose = Pose(R=np.asarray(best_R, dtype=np.float64).copy(), t=np.asarray(best_t, dtype=np.float64).copy())
    n_in_p, n_in_l = int(inl_p.sum()), int(inl_l.sum())
    info = {
        "success": True,
        "reason": "",
        "inliers_points": full_p,
        "inliers_lines": full_l,
        "num_inliers_points": n_in_p,
        "num_inliers_lines": n_in_l,
        "iterations": iterations,
        "solver_counts": solver_counts,
        "solver": best_solver,
        "score": float(best_cost),
        "runtime_ms": 0.0,
    }
    if n_in_p + n_in_l < min_inliers:
        info.update(success=False, reason=f"best pose has only {n_in_p} point and {n_in_l} line inliers (< {min_inliers})")
    elif structure_rank(np.concatenate([X[inl_p], L[inl_l].reshape(-1, 3)], axis=0)) < 2:
        info.update(success=False, reason="degenerate inlier set: inlier structure is collinear")
    info["runtime_ms"] = (time.perf_counter() - t0) * 1e3
    return pose, info
