"""hloc localization results files: ``name qw qx qy qz tx ty tz`` per line.

Poses in these files are world-to-camera (``x_cam = R @ X_world + t``), the quaternion is
Hamilton ``[qw, qx, qy, qz]``. Every query gets a line: one whose localization failed gets the
pose of its top-1 retrieved database image (hloc's convention, so that the file stays complete);
the failure itself is recorded in the per-query logs and counted by the evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from ..utils.fs import atomic_write, atomic_write_text
from ..utils.geometry import Pose, qvec_to_rotmat, rotmat_to_qvec  # noqa: F401  (re-exported)


class ResultsFormatError(ValueError):
    """A results file line that is not ``name qw qx qy qz tx ty tz``."""


def _fmt(v: float) -> str:
    return repr(float(v))


def write_results(path: str | Path, poses: Mapping[str, object], order: Iterable[str] | None = None) -> Path:
    """Write ``name qw qx qy qz tx ty tz`` lines (world-to-camera), in ``order`` if given.

    ``poses`` values are anything :meth:`Pose.from_any` accepts. A name of ``order`` without a
    pose is an error (callers fill failed queries with a fallback pose first).
    """
    path = Path(path)
    names = list(order) if order is not None else list(poses)
    missing = [n for n in names if n not in poses]
    if missing:
        raise KeyError(f"No pose for {len(missing)} queries of {path}, e.g. {missing[:3]}")
    lines = []
    for name in names:
        if any(c.isspace() for c in name):
            raise ValueError(f"Query name {name!r} contains whitespace; {path} could not be read back")
        p = Pose.from_any(poses[name])
        lines.append(" ".join([name, *map(_fmt, p.q), *map(_fmt, p.t)]) + "\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, "".join(lines))


def read_results(path: str | Path) -> dict[str, Pose]:
    """Read an hloc results (or ground-truth) file into ``{name: Pose}``, file order kept.

    Raises FileNotFoundError, or ResultsFormatError naming the file and line for a line that is
    not a name and seven finite numbers with a non-zero quaternion.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Results file not found: {path}")
    poses: dict[str, Pose] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        fields = s.split()
        if len(fields) != 8:
            raise ResultsFormatError(f"{path}:{lineno}: expected 'name qw qx qy qz tx ty tz', got {len(fields)} fields")
        try:
            vals = [float(v) for v in fields[1:]]
        except ValueError as err:
            raise ResultsFormatError(f"{path}:{lineno}: {err}") from None
        if not all(math.isfinite(v) for v in vals) or np.linalg.norm(vals[:4]) < 1e-12:
            raise ResultsFormatError(f"{path}:{lineno}: non-finite values or zero quaternion: {s!r}")
        poses[fields[0]] = Pose.from_qt(vals[:4], vals[4:])
    return poses


def fill_fallback(estimates: Mapping[str, object | None], queries: Iterable[str],
                  top1: Mapping[str, str], db_poses: Mapping[str, object]) -> tuple[dict[str, Pose], list[str]]:
    """Complete the estimates of ``queries`` with fallback poses.

    A query whose estimate is missing or None gets the pose of its top-1 retrieved database
    image (``top1[query]``), or the identity when it has none. Returns (poses in query order,
    names of the queries that got a fallback).
    """
    out: dict[str, Pose] = {}
    fallbacks: list[str] = []
    for q in queries:
        est = estimates.get(q)
        if est is not None:
            out[q] = Pose.from_any(est)
            continue
        fallbacks.append(q)
        db = top1.get(q)
        out[q] = Pose.from_any(db_poses[db]) if db is not None and db in db_poses else Pose(np.eye(3), np.zeros(3))
    return out, fallbacks


# ------------------------------------------------------------------------------ hloc's logs

LOGS_SUFFIX = "_logs.pkl"  # hloc: f"{results}_logs.pkl"


def hloc_logs_path(results: str | Path) -> Path:
    """Where hloc (and its ``visualize_loc``) looks for the logs of a results file."""
    return Path(f"{results}{LOGS_SUFFIX}")


def hloc_loc_entry(corr, info: Mapping, pose, matches: Mapping[str, Mapping[str, np.ndarray]],
                   db_keypoints: Mapping[str, np.ndarray]) -> dict:
    """One query's entry of ``logs["loc"]`` in the layout of hloc's ``localize_inloc`` (which
    ``hloc.visualization.visualize_loc`` draws without a COLMAP reconstruction), plus the lines.

    ``corr``: the query's :class:`~gluestick_loc.localization.localize.Correspondences`;
    ``info``: the estimator's info (``inliers_points`` / ``inliers_lines`` boolean masks over
    ``corr``; missing or mis-sized masks count as no inliers); ``pose``: world-to-camera or None;
    ``matches[db]``: what :func:`gluestick_loc.stages.match.read_matches` gave for (query, db);
    ``db_keypoints[db]``: (N_db, 2) keypoints of the db image in the features file (a
    rotation-searched pair's own ``keypoints1`` take precedence).

    Keys (N point correspondences, M line correspondences):

    * ``db`` list of database names; ``indices_db`` (N,) index into it per correspondence;
    * ``keypoints_query`` (N, 2), ``keypoints_db`` (N, 2): COLMAP pixel coordinates (+0.5, as
      hloc logs them); ``3d_points`` (N, 3) world; ``num_matches`` N;
    * ``PnP_ret``: ``success``, ``cam_from_world`` (pycolmap.Rigid3d, None on failure),
      ``num_inliers``, ``inlier_mask`` (N,) bool (points), ``line_inlier_mask`` (M,) bool;
    * ``lines_query`` (M, 2, 2) (+0.5), ``lines3D`` (M, 2, 3), ``line_indices_db`` (M,).
    """
    import pycolmap

    n, m = corr.num_points, corr.num_lines
    inl_p = np.asarray(info.get("inliers_points", np.zeros(0, bool)), bool)
    inl_l = np.asarray(info.get("inliers_lines", np.zeros(0, bool)), bool)
    inl_p = inl_p if inl_p.shape == (n,) else np.zeros(n, bool)
    inl_l = inl_l if inl_l.shape == (m,) else np.zeros(m, bool)
    kp_db = np.zeros((n, 2))
    for k, db in enumerate(corr.db_names):
        sel = np.flatnonzero(np.asarray(corr.point_db) == k)
        if not len(sel):
            continue
        mt = matches[db]
        nodes = np.asarray(mt["keypoints1"] if "keypoints1" in mt else db_keypoints[db], np.float64)
        kp_db[sel] = nodes[np.asarray(mt["matches0"])[np.asarray(corr.point_query_idx)[sel]]]
    cam_from_world = None
    if pose is not None:
        p = Pose.from_any(pose)
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(p.R), p.t)
    return {
        "db": list(corr.db_names),
        "PnP_ret": {"success": pose is not None, "cam_from_world": cam_from_world,
                    "num_inliers": int(inl_p.sum() + inl_l.sum()), "inlier_mask": inl_p, "line_inlier_mask": inl_l},
        "keypoints_query": np.asarray(corr.points2D, np.float64).reshape(n, 2) + 0.5,
        "keypoints_db": kp_db + 0.5,
        "3d_points": np.asarray(corr.points3D, np.float64).reshape(n, 3),
        "indices_db": np.asarray(corr.point_db, np.int64).reshape(n),
        "num_matches": n,
        "lines_query": np.asarray(corr.lines2D, np.float64).reshape(m, 2, 2) + 0.5,
        "lines3D": np.asarray(corr.lines3D, np.float64).reshape(m, 2, 3),
        "line_indices_db": np.asarray(corr.line_db, np.int64).reshape(m),
    }


def write_hloc_logs(results: str | Path, loc: Mapping[str, dict], features: str | Path, matches: str | Path,
                    retrieval: str | Path) -> Path:
    """Write ``{results}_logs.pkl`` as hloc's localizers do: ``{"features", "matches", "retrieval":
    paths, "loc": {query image name: entry}}`` (entries from :func:`hloc_loc_entry`, keyed by the
    query's name in the features file, i.e. its path below the image root). Atomic."""
    import pickle

    logs = {"features": Path(features), "matches": Path(matches), "retrieval": Path(retrieval), "loc": dict(loc)}
    path = hloc_logs_path(results)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda f: pickle.dump(logs, f))


def read_hloc_logs(results: str | Path) -> dict:
    """The logs written by :func:`write_hloc_logs` (or by hloc) next to a results file."""
    import pickle

    path = hloc_logs_path(results)
    if not path.is_file():
        raise FileNotFoundError(f"hloc logs not found: {path}")
    with open(path, "rb") as f:
        return pickle.load(f)


def hloc_loc_entry_from_files(query: str, corr, info: Mapping, pose, features_h5, matches_h5) -> dict:
    """:func:`hloc_loc_entry` of a query, reading its matches with the databases it used and
    their keypoints from the open features / matches files."""
    from ..stages.match import read_matches

    names = list(corr.db_names)
    matches = {db: read_matches(matches_h5, query, db) for db in names}
    keypoints = {db: features_h5[db]["keypoints"][()] for db in names if "keypoints1" not in matches[db]}
    return hloc_loc_entry(corr, info, pose, matches, keypoints)


def save_loc_entry(folder: str | Path, query: str, entry: Mapping) -> Path:
    """Keep one query's hloc log entry as ``{folder}/{query}.pkl`` (atomic), so that a resumed
    run can still write complete logs. Save it before the query is journaled: a journaled query
    then always has its entry."""
    import pickle

    path = Path(folder) / f"{query}.pkl"
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda f: pickle.dump(dict(entry), f))


def collect_hloc_logs(results: str | Path, folder: str | Path, queries: Iterable[str], features: str | Path,
                      matches: str | Path, retrieval: str | Path) -> Path:
    """Write ``{results}_logs.pkl`` from the entries :func:`save_loc_entry` kept for ``queries``
    (in that order; a query without an entry, e.g. one that could not be read, is left out)."""
    import pickle

    loc = {}
    for q in queries:
        path = Path(folder) / f"{q}.pkl"
        if path.is_file():
            with open(path, "rb") as f:
                loc[q] = pickle.load(f)
    return write_hloc_logs(results, loc, features, matches, retrieval)
