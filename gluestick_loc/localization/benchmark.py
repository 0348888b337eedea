"""Synthetic benchmark: hybrid point+line RANSAC vs PoseLib's union-sampling PnPL RANSAC.

    python -m gluestick_loc.localization.benchmark [--trials 10] [--cases default,low_inlier]
        [--out results.json] [--backend auto|compiled|python] [--stopping per_solver|joint]

Each trial draws a random world-to-camera pose, point and line correspondences at ~5 m depth in
front of a 640x480 PINHOLE camera (f = 500 px), 1 px Gaussian noise on every 2D observation and
a share of outliers (observations replaced by uniform random pixels). Cases (``CASES``):
``default`` 1000 points + 200 lines, 50 % outliers; ``low_inlier`` 300 points + 60 lines, 85 %
outliers (15 % inliers). Both estimators get the same correspondences and the same pixel
thresholds, one after the other per trial; the table reports medians over trials and the
process's peak resident memory after each case.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import poselib

from ..utils.fs import atomic_write_text
from ..utils.geometry import rotation_error_deg

from .compiled_loop import BACKENDS, load
from .hybrid_ransac import STOPPING_RULES, estimate_pose
from ..cli import cli_errors

CAMERA = {"model": "PINHOLE", "width": 640, "height": 480, "params": [500.0, 500.0, 320.5, 240.5]}
CASES = {
    "default": {"num_points": 1000, "num_lines": 200, "outlier_ratio": 0.5},
    "low_inlier": {"num_points": 300, "num_lines": 60, "outlier_ratio": 0.85},
}


@dataclass
class SyntheticQuery:
    """One synthetic query with ground truth.

    points2D (N,2) / lines2D (M,2,2) in pixels (COLMAP convention), points3D (N,3) /
    lines3D (M,2,3) in world metres, R_gt (3,3), t_gt (3,) world-to-camera, inlier_points (N,)
    / inlier_lines (M,) bool ground-truth inlier masks.
    """

    points2D: np.ndarray
    points3D: np.ndarray
    lines2D: np.ndarray
    lines3D: np.ndarray
    R_gt: np.ndarray
    t_gt: np.ndarray
    inlier_points: np.ndarray
    inlier_lines: np.ndarray
    camera: dict


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random rotation matrix (3,3) via a random unit quaternion."""
    qw, qx, qy, qz = rng.normal(size=4) / 1.0
    n = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    return np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )


def _project(Xc: np.ndarray, camera: dict) -> np.ndarray:
    fx, fy, cx, cy = camera["params"]
    return np.stack([fx * Xc[..., 0] / Xc[..., 2] + cx, fy * Xc[..., 1] / Xc[..., 2] + cy], axis=-1)


def _sample_in_view(rng: np.random.Generator, n: int, camera: dict, depth: tuple[float, float]) -> np.ndarray:
    """(n,3) camera-frame points whose projections fall inside the image."""
    fx, fy, cx, cy = camera["params"]
    u = rng.uniform(0, camera["width"], n)
    v = rng.uniform(0, camera["height"], n)
    z = rng.uniform(*depth, n)
    return np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)


def make_synthetic_query(
    rng: np.random.Generator,
    num_points: int = 1000,
    num_lines: int = 200,
    outlier_ratio: float = 0.5,
    noise_px: float = 1.0,
    depth: tuple[float, float] = (4.0, 6.0),
    camera: dict = CAMERA,
) -> SyntheticQuery:
    """Random scene (points and 0.5-2 m segments at ``depth``) seen by a random pose."""
    R = random_rotation(rng)
    t = rng.uniform(-2.0, 2.0, 3)
    W, H = camera["width"], camera["height"]

    Pc = _sample_in_view(rng, num_points, camera, depth)
    x = _project(Pc, camera) + rng.normal(scale=noise_px, size=(num_points, 2))
    out_p = rng.random(num_points) < outlier_ratio
    x[out_p] = rng.uniform([0, 0], [W, H], (int(out_p.sum()), 2))

    A = _sample_in_view(rng, num_lines, camera, depth)
    # Second endpoint: 0.5-2 m away in a random direction, resampled until it is in view.
    B = np.empty_like(A)
    todo = np.arange(num_lines)
    while len(todo):
        d = rng.normal(size=(len(todo), 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cand = A[todo] + d * rng.uniform(0.5, 2.0, (len(todo), 1))
        uv = _project(cand, camera) if len(todo) else np.zeros((0, 2))
        good = (cand[:, 2] > 1.0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        good &= np.linalg.norm(uv - _project(A[todo], camera), axis=1) > 20.0
        B[todo[good]] = cand[good]
        todo = todo[~good]
    Lc = np.stack([A, B], axis=1)
    l2d = _project(Lc, camera) + rng.normal(scale=noise_px, size=(num_lines, 2, 2))
    out_l = rng.random(num_lines) < outlier_ratio
    l2d[out_l] = rng.uniform([0, 0], [W, H], (int(out_l.sum()), 2, 2))

    # Camera -> world: X_w = R^T (X_c - t).
    Pw = (Pc - t) @ R
    Lw = (Lc - t) @ R
    return SyntheticQuery(x, Pw, l2d, Lw, R, t, ~out_p, ~out_l, camera)


def translation_error(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> float:
    """Camera-centre distance in metres."""
    return float(np.linalg.norm(R_est.T @ t_est - R_gt.T @ t_gt))


def run_poselib(q: SyntheticQuery, threshold: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """PoseLib's PnPL RANSAC (uniform sampling over the union) with its default options.

    Returns R, t, wall-clock ms, process CPU ms.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    pose, _ = poselib.estimate_absolute_pose_pnpl(
        q.points2D, q.points3D,
        q.lines2D[:, 0], q.lines2D[:, 1], q.lines3D[:, 0], q.lines3D[:, 1],
        q.camera,
        {"max_reproj_error": threshold, "max_epipolar_error": threshold},
        {},
    )
    return np.asarray(pose.R), np.asarray(pose.t), (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


def run_ours(q: SyntheticQuery, threshold: float, seed: int, backend: str = "auto",
             stopping: str = "per_solver") -> tuple[np.ndarray, np.ndarray, float, float, dict]:
    """Our hybrid RANSAC; returns R, t, wall-clock ms, process CPU ms, info."""
    t0, c0 = time.perf_counter(), time.process_time()
    pose, info = estimate_pose(
        q.points2D, q.points3D, q.lines2D, q.lines3D, q.camera,
        {"point_threshold": threshold, "line_threshold": threshold, "seed": seed, "backend": backend,
         "stopping": stopping},
    )
    return pose.R, pose.t, (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3, info


def benchmark(trials: int = 10, seed: int = 0, threshold: float = 5.0, num_points: int = 1000,
              num_lines: int = 200, outlier_ratio: float = 0.5, noise_px: float = 1.0,
              backend: str = "auto", stopping: str = "per_solver") -> dict:
    """Run both estimators on the same synthetic queries; returns per-method medians.

    ``backend``: our RANSAC's loop (``auto``: the compiled one where it is built); ``stopping``:
    its stopping rule."""
    backend = resolve_backend(backend)
    rng = np.random.default_rng(seed)
    rows: dict[str, dict[str, list]] = {
        m: {"ms": [], "cpu_ms": [], "rot_deg": [], "trans_m": []} for m in ("hybrid", "poselib")
    }
    iters = []
    for i in range(trials):
        q = make_synthetic_query(rng, num_points, num_lines, outlier_ratio, noise_px)
        R, t, ms, cpu, info = run_ours(q, threshold, seed + i, backend, stopping)
        iters.append(info["iterations"])
        for name, (Re, te, mse, cpue) in (("hybrid", (R, t, ms, cpu)), ("poselib", run_poselib(q, threshold))):
            rows[name]["ms"].append(mse)
            rows[name]["cpu_ms"].append(cpue)
            rows[name]["rot_deg"].append(rotation_error_deg(Re, q.R_gt))
            rows[name]["trans_m"].append(translation_error(Re, te, q.R_gt, q.t_gt))
    summary = {
        name: {f"median_{k}": float(np.median(v)) for k, v in r.items()} for name, r in rows.items()
    }
    summary["hybrid"]["median_iterations"] = float(np.median(iters))
    summary["peak_mem_mb"] = _peak_rss_mb()
    return {
        "setup": {"trials": trials, "seed": seed, "threshold_px": threshold, "num_points": num_points,
                  "num_lines": num_lines, "outlier_ratio": outlier_ratio, "noise_px": noise_px,
                  "camera": CAMERA, "backend": backend, "stopping": stopping},
        "results": summary,
        "per_trial": rows,
    }


def resolve_backend(backend: str) -> str:
    """The loop ``backend`` names: ``auto`` becomes ``compiled`` or ``python``."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {list(BACKENDS)}")
    if backend == "auto":
        return "compiled" if load() is not None else "python"
    return backend


def _peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far (VmHWM), MB; None without /proc."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def to_markdown(result: dict) -> str:
    peak = result["results"].get("peak_mem_mb")
    lines = [
        "| method | median ms / query (wall) | median CPU ms / query | median rot. err. (deg) "
        "| median transl. err. (m) | peak MB (process) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, label in (("hybrid", "hybrid RANSAC (ours)"), ("poselib", "poselib.estimate_absolute_pose_pnpl")):
        r = result["results"][name]
        lines.append(
            f"| {label} | {r['median_ms']:.1f} | {r['median_cpu_ms']:.1f} | {r['median_rot_deg']:.4f} "
            f"| {r['median_trans_m']:.4f} | {peak if peak is None else round(peak)} |"
        )
    return "\n".join(lines)


@cli_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threshold", type=float, default=5.0, help="point and line threshold, px")
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, of {list(CASES)}")
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    parser.add_argument("--backend", default="auto", choices=BACKENDS,
                        help="our RANSAC's loop: auto = the compiled one where it is built")
    parser.add_argument("--stopping", default="per_solver", choices=STOPPING_RULES, help="our RANSAC's stopping rule")
    args = parser.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    unknown = [c for c in cases if c not in CASES]
    if unknown or not cases:
        raise ValueError(f"unknown --cases {unknown or args.cases!r}; valid: {list(CASES)}")
    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    results = {}
    for case in cases:
        result = results[case] = benchmark(trials=args.trials, seed=args.seed, threshold=args.threshold,
                                           backend=args.backend, stopping=args.stopping, **CASES[case])
        s = result["setup"]
        print(f"\n{case}: {s['num_points']} points + {s['num_lines']} lines, {s['outlier_ratio']:.0%} outliers, "
              f"{s['noise_px']} px noise, {s['trials']} trials, threshold {s['threshold_px']} px, "
              f"our loop: {s['backend']}, stopping: {s['stopping']}")
        print(to_markdown(result))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
