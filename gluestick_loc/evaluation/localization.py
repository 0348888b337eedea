"""Localization metrics: pose errors, medians and recalls at (metres, degrees) thresholds.

Errors of a query are the distance between estimated and true camera centres (metres) and the
angle of the relative rotation R_est R_gt^T (degrees). Following hloc, a query without an
estimate is infinitely wrong, and so is a query whose localization failed (its results line holds
only a fallback pose): failures count as failures, whatever the fallback happens to be.

Standard thresholds: 7-Scenes recall at 5 cm / 5 deg, InLoc at (0.25 m, 10 deg), (0.5 m,
10 deg) and (1 m, 10 deg).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..utils.geometry import Pose

SEVENSCENES_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.05, 5.0),)
INLOC_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.25, 10.0), (0.5, 10.0), (1.0, 10.0))


def pose_error(est, gt) -> tuple[float, float]:
    """(translation error in metres, rotation error in degrees) of two world-to-camera poses."""
    e, g = Pose.from_any(est), Pose.from_any(gt)
    dt = float(np.linalg.norm(e.center - g.center))
    dR = e.R @ g.R.T
    # atan2 of sine and cosine: accurate for small angles too, unlike arccos of the trace.
    cos = (np.trace(dR) - 1.0) / 2.0
    sin = np.linalg.norm([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2.0
    dr = float(np.degrees(np.arctan2(sin, cos)))
    return dt, dr


def threshold_key(t_m: float, r_deg: float) -> str:
    """Name of a recall threshold, e.g. '5cm_5deg', '0.25m_10deg'."""
    dist = f"{t_m * 100:g}cm" if t_m < 0.1 else f"{t_m:g}m"
    return f"{dist}_{r_deg:g}deg"


def query_errors(results: Mapping[str, object], gt: Mapping[str, object],
                 failures: Iterable[str] = ()) -> dict[str, tuple[float, float]]:
    """Per ground-truth query (t_err m, r_err deg); inf for missing and failed queries."""
    failed = set(failures)
    errs: dict[str, tuple[float, float]] = {}
    for name, g in gt.items():
        if name in failed or name not in results or results[name] is None:
            errs[name] = (math.inf, math.inf)
        else:
            errs[name] = pose_error(results[name], g)
    return errs


def summarize(errors: Mapping[str, tuple[float, float]],
              thresholds: Sequence[Sequence[float]] = SEVENSCENES_THRESHOLDS,
              failures: Iterable[str] = (), missing: Iterable[str] = ()) -> dict:
    """Median errors (cm, deg) and recalls (fractions in [0, 1]) over all queries of ``errors``."""
    n = len(errors)
    dt = np.array([e[0] for e in errors.values()], dtype=np.float64)
    dr = np.array([e[1] for e in errors.values()], dtype=np.float64)
    recall = {}
    for t_m, r_deg in thresholds:
        ok = (dt < float(t_m)) & (dr < float(r_deg))
        recall[threshold_key(float(t_m), float(r_deg))] = float(ok.mean()) if n else 0.0
    failed = set(failures) & set(errors)
    return {
        "num_queries": n,
        "num_failed": len(failed),
        "num_missing": len(set(missing) & set(errors)),
        "median_t_cm": float(np.median(dt) * 100) if n else math.inf,
        "median_r_deg": float(np.median(dr)) if n else math.inf,
        "recall": recall,
    }


def evaluate(results: Mapping[str, object], gt: Mapping[str, object], failures: Iterable[str] = (),
             thresholds: Sequence[Sequence[float]] = SEVENSCENES_THRESHOLDS) -> dict:
    """Metrics of ``results`` (``{name: pose}``) against ``gt`` over the queries of ``gt``.

    Returns the :func:`summarize` dict plus ``per_query`` {name: [t_err_m, r_err_deg]}
    (inf as None in JSON, see :func:`write_metrics`).
    """
    failures = list(failures)
    errs = query_errors(results, gt, failures)
    missing = [n for n in gt if n not in results or results[n] is None]
    metrics = summarize(errs, thresholds, failures, missing)
    metrics["per_query"] = {n: [e[0], e[1]] for n, e in errs.items()}
    return metrics


def _jsonable(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None  # JSON has no inf; a null error means "infinitely wrong"
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    return x


def write_metrics(path: str | Path, metrics: Mapping) -> Path:
    """metrics.json; infinite errors are written as null."""
    from ..utils.fs import atomic_write_text

    return atomic_write_text(Path(path), json.dumps(_jsonable(dict(metrics)), indent=2) + "\n")


def format_metrics(metrics: Mapping) -> str:
    """One line: medians and recalls in percent."""
    rec = ", ".join(f"{k}: {100 * v:.1f}%" for k, v in metrics["recall"].items())
    return (f"{metrics['num_queries']} queries ({metrics['num_failed']} failed): median "
            f"{metrics['median_t_cm']:.1f} cm, {metrics['median_r_deg']:.2f} deg; {rec}")
