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


class ResultsFormatError(ValueError):
    """A results file line that is not ``name qw qx qy qz tx ty tz``."""


@dataclass(frozen=True)
class CamPose:
    """World-to-camera pose: ``x_cam = R @ X_world + t``. R (3, 3), t (3,), float64."""

    R: np.ndarray
    t: np.ndarray

    @property
    def q(self) -> np.ndarray:
        """[qw, qx, qy, qz], qw >= 0."""
        return rotmat_to_qvec(self.R)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates (3,)."""
        return -self.R.T @ self.t

    def matrix(self) -> np.ndarray:
        """(4, 4) cam_from_world."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    @classmethod
    def from_matrix(cls, cam_from_world: np.ndarray) -> "CamPose":
        T = np.asarray(cam_from_world, dtype=np.float64)
        return cls(T[:3, :3].copy(), T[:3, 3].copy())

    @classmethod
    def from_world_from_cam(cls, world_from_cam: np.ndarray) -> "CamPose":
        """From a (4, 4) camera-to-world matrix (e.g. a 7-Scenes ``pose.txt``)."""
        T = np.asarray(world_from_cam, dtype=np.float64)
        R = T[:3, :3].T
        return cls(R, -R @ T[:3, 3])

    @classmethod
    def from_qt(cls, q: Iterable[float], t: Iterable[float]) -> "CamPose":
        return cls(qvec_to_rotmat(q), np.asarray(list(t), dtype=np.float64).reshape(3))

    @classmethod
    def from_any(cls, pose) -> "CamPose":
        """From anything with world-to-camera ``R`` and ``t`` attributes (e.g. the hybrid RANSAC's
        ``Pose``, ``poselib.CameraPose``), a ``(R, t)`` tuple or a (4, 4) / (3, 4) cam_from_world."""
        if isinstance(pose, CamPose):
            return pose
        if hasattr(pose, "R") and hasattr(pose, "t"):
            return cls(np.asarray(pose.R, dtype=np.float64).reshape(3, 3), np.asarray(pose.t, dtype=np.float64).reshape(3))
        if isinstance(pose, tuple) and len(pose) == 2:
            return cls(np.asarray(pose[0], dtype=np.float64).reshape(3, 3), np.asarray(pose[1], dtype=np.float64).reshape(3))
        T = np.asarray(pose, dtype=np.float64)
        if T.shape in ((4, 4), (3, 4)):
            return cls(T[:3, :3].copy(), T[:3, 3].copy())
        raise TypeError(f"Cannot read a pose from {type(pose).__name__} {getattr(T, 'shape', '')}")


def qvec_to_rotmat(q: Iterable[float]) -> np.ndarray:
    """[qw, qx, qy, qz] (normalised here) -> (3, 3) rotation."""
    w, x, y, z = np.asarray(list(q), dtype=np.float64) / np.linalg.norm(np.asarray(list(q), dtype=np.float64))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> [qw, qx, qy, qz] with qw >= 0.

    Via the eigenvector of the symmetric 4x4 matrix of Bar-Itzhack's method, which is
    stable for every rotation and tolerates a slightly non-orthogonal R.
    """
    R = np.asarray(R, dtype=np.float64)
    (xx, yx, zx), (xy, yy, zy), (xz, yz, zz) = R  # transposed names: element (row, col) -> col+row
    K = np.array([
        [xx - yy - zz, 0, 0, 0],
        [yx + xy, yy - xx - zz, 0, 0],
        [zx + xz, zy + yz, zz - xx - yy, 0],
        [yz - zy, zx - xz, xy - yx, xx + yy + zz],
    ]) / 3.0
    w, V = np.linalg.eigh(K)
    q = V[[3, 0, 1, 2], np.argmax(w)]
    return -q if q[0] < 0 else q


def _fmt(v: float) -> str:
    return repr(float(v))


def write_results(path: str | Path, poses: Mapping[str, object], order: Iterable[str] | None = None) -> Path:
    """Write ``name qw qx qy qz tx ty tz`` lines (world-to-camera), in ``order`` if given.

    ``poses`` values are anything :meth:`CamPose.from_any` accepts. A name of ``order`` without a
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
        p = CamPose.from_any(poses[name])
        lines.append(" ".join([name, *map(_fmt, p.q), *map(_fmt, p.t)]) + "\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(lines))
    tmp.replace(path)
    return path


def read_results(path: str | Path) -> dict[str, CamPose]:
    """Read an hloc results (or ground-truth) file into ``{name: CamPose}``, file order kept.

    Raises FileNotFoundError, or ResultsFormatError naming the file and line for a line that is
    not a name and seven finite numbers with a non-zero quaternion.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Results file not found: {path}")
    poses: dict[str, CamPose] = {}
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
        poses[fields[0]] = CamPose.from_qt(vals[:4], vals[4:])
    return poses


def fill_fallback(estimates: Mapping[str, object | None], queries: Iterable[str],
                  top1: Mapping[str, str], db_poses: Mapping[str, object]) -> tuple[dict[str, CamPose], list[str]]:
    """Complete the estimates of ``queries`` with fallback poses.

    A query whose estimate is missing or None gets the pose of its top-1 retrieved database
    image (``top1[query]``), or the identity when it has none. Returns (poses in query order,
    names of the queries that got a fallback).
    """
    out: dict[str, CamPose] = {}
    fallbacks: list[str] = []
    for q in queries:
        est = estimates.get(q)
        if est is not None:
            out[q] = CamPose.from_any(est)
            continue
        fallbacks.append(q)
        db = top1.get(q)
        out[q] = CamPose.from_any(db_poses[db]) if db is not None and db in db_poses else CamPose(np.eye(3), np.zeros(3))
    return out, fallbacks
