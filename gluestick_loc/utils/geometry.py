"""Rotations, quaternions and poses shared by every module.

Conventions: quaternions are [qw, qx, qy, qz] (COLMAP/hloc order) with qw >= 0; a ``Pose``
is world-to-camera, ``x_cam = R @ X_world + t``; 4x4 matrices are named by what they map
(``cam_from_world``, ``world_from_cam``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np


def qvec_to_rotmat(q: Iterable[float]) -> np.ndarray:
    """[qw, qx, qy, qz] (normalised here) -> (3, 3) rotation."""
    q = np.asarray(list(q), dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> [qw, qx, qy, qz] with qw >= 0.

    The eigenvector of Bar-Itzhack's symmetric 4x4 matrix: stable for every rotation
    (the trace formula is not near 180 degrees) and tolerant of a slightly non-orthogonal R.
    """
    R = np.asarray(R, dtype=np.float64)
    K = np.array([
        [R[0, 0] - R[1, 1] - R[2, 2], 0, 0, 0],
        [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], 0, 0],
        [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], 0],
        [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(K)
    x, y, z, w = vecs[:, np.argmax(vals)]
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of R_est R_gt^T in degrees."""
    E = np.asarray(R_est, np.float64) @ np.asarray(R_gt, np.float64).T
    # atan2 of (2 sin, 2 cos) stays accurate near 0 and 180 deg, unlike arccos of the trace.
    s = np.linalg.norm([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    return float(np.rad2deg(np.arctan2(s, np.trace(E) - 1)))


def translation_error(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> float:
    """Camera-centre distance in metres."""
    return float(np.linalg.norm(R_est.T @ t_est - R_gt.T @ t_gt))


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform, e.g. world_from_cam -> cam_from_world."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


@dataclass(frozen=True)
class Pose:
    """World-to-camera pose: ``x_cam = R @ X_world + t``. R (3, 3), t (3,), float64."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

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

    def to_poselib(self):
        """As ``poselib.CameraPose``."""
        import poselib

        p = poselib.CameraPose()
        p.R, p.t = np.asarray(self.R, np.float64), np.asarray(self.t, np.float64)
        return p

    @classmethod
    def from_matrix(cls, cam_from_world: np.ndarray) -> "Pose":
        T = np.asarray(cam_from_world, dtype=np.float64)
        return cls(T[:3, :3].copy(), T[:3, 3].copy())

    @classmethod
    def from_world_from_cam(cls, world_from_cam: np.ndarray) -> "Pose":
        """From a (4, 4) camera-to-world matrix (e.g. a 7-Scenes ``pose.txt``)."""
        return cls.from_matrix(invert_pose(world_from_cam))

    @classmethod
    def from_qt(cls, q: Iterable[float], t: Iterable[float]) -> "Pose":
        return cls(qvec_to_rotmat(q), np.asarray(list(t), dtype=np.float64).reshape(3))

    @classmethod
    def from_any(cls, pose) -> "Pose":
        """From anything with world-to-camera ``R`` and ``t`` attributes (``poselib.CameraPose``
        too), a ``(R, t)`` tuple or a (4, 4) / (3, 4) cam_from_world."""
        if isinstance(pose, cls):
            return pose
        if hasattr(pose, "R") and hasattr(pose, "t"):
            return cls(np.asarray(pose.R, np.float64).reshape(3, 3), np.asarray(pose.t, np.float64).reshape(3))
        if isinstance(pose, tuple) and len(pose) == 2:
            return cls(np.asarray(pose[0], np.float64).reshape(3, 3), np.asarray(pose[1], np.float64).reshape(3))
        T = np.asarray(pose, dtype=np.float64)
        if T.shape in ((4, 4), (3, 4)):
            return cls(T[:3, :3].copy(), T[:3, 3].copy())
        raise TypeError(f"Cannot read a pose from {type(pose).__name__} {getattr(T, 'shape', '')}")
