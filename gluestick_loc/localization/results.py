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

from ..utils.fs import atomic_write_text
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
