"""Synthetic benchmark: hybrid point+line RANSAC vs PoseLib's union-sampling PnPL RANSAC.

    python -m gluestick_loc.benchmarks.ransac [--trials 10] [--cases default,low_inlier]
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
from pathlib import Path

import numpy as np
import poselib

from ..utils.fs import atomic_write_text
from ..utils.machine import run_record
from ..datasets.synthetic_inputs import CAMERA, SyntheticQuery, make_synthetic_query
from ..utils.geometry import rotation_error_deg, translation_error

from ..localization.compiled_loop import BACKENDS, load
from ..localization.hybrid_ransac import STOPPING_RULES, estimate_pose
from ..cli import cli_errors

CASES = {
    "default": {"num_points": 1000, "num_lines": 200, "outlier_ratio": 0.5},
    "low_inlier": {"num_points": 300, "num_lines": 60, "outlier_ratio": 0.85},
}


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
        record = {**results, **run_record("gluestick_loc.benchmarks.ransac", argv)}
        atomic_write_text(args.out, json.dumps(record, indent=2))


def markdown(record: dict) -> str:
    """One table of a ``--out`` record, a row per case and method (``docs_tables`` generator "ransac")."""
    rows = ["| case | method | median ms / query | median rot. err. (deg) | median transl. err. (m) |",
            "|---|---|---:|---:|---:|"]
    for case, result in record.items():
        if not isinstance(result, dict) or "setup" not in result:
            continue
        s = result["setup"]
        what = (f"{case}: {s['num_points']} points + {s['num_lines']} lines, {s['outlier_ratio']:.0%} outliers, "
                f"{s['trials']} trials")
        for name, label in (("hybrid", f"hybrid RANSAC ({s['backend']} loop)"),
                            ("poselib", "poselib.estimate_absolute_pose_pnpl")):
            r = result["results"][name]
            rows.append(f"| {what} | {label} | {r['median_ms']:.1f} | {r['median_rot_deg']:.4f} | "
                        f"{r['median_trans_m']:.4f} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    main()
