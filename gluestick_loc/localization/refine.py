"""Non-linear joint point+line pose refinement (PoseLib's ``refine_absolute_pose_pnpl``).

Observations are pixels of the undistorted pinhole camera ``(fx, fy, cx, cy)`` in the COLMAP
convention (pixel centres at +0.5), the same convention PoseLib's camera uses. Poses are
world-to-camera (``x_cam = R @ X + t``). PoseLib minimises point reprojection errors and the
perpendicular distances of the 2D segment endpoints to the projected 3D lines; ``loss_scale``
is given in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import poselib


@dataclass(frozen=True)
class RefineParams:
    """Robust loss and iteration budget of one refinement."""

    max_iterations: int = 100
    loss_type: str = "CAUCHY"
    point_loss_scale: float = 1.0  # pixels
    line_loss_scale: float = 1.0  # pixels


def to_camera_pose(R: np.ndarray, t: np.ndarray) -> poselib.CameraPose:
    """(3,3), (3,) world-to-camera -> ``poselib.CameraPose``."""
    pose = poselib.CameraPose()
    pose.R = np.asarray(R, dtype=np.float64)
    pose.t = np.asarray(t, dtype=np.float64)
    return pose


def pinhole_camera_dict(intrinsics: tuple[float, float, float, float]) -> dict:
    """(fx, fy, cx, cy) -> COLMAP-style PINHOLE camera dict for PoseLib (size is unused)."""
    fx, fy, cx, cy = intrinsics
    return {
        "model": "PINHOLE",
        "width": int(max(1, round(2 * cx))),
        "height": int(max(1, round(2 * cy))),
        "params": [fx, fy, cx, cy],
    }


def num_constraints(num_points: int, num_lines: int) -> int:
    """Scalar residuals available to fix 6 pose DoF: two per point, two per line."""
    return 2 * num_points + 2 * num_lines


def refine_pose(
    R: np.ndarray,
    t: np.ndarray,
    points2d: np.ndarray,
    points3d: np.ndarray,
    lines2d: np.ndarray,
    lines3d: np.ndarray,
    camera: dict,
    params: RefineParams = RefineParams(),
) -> tuple[np.ndarray, np.ndarray]:
    """Refine a world-to-camera pose on (inlier) correspondences.

    Args:
        R: (3,3), t: (3,) initial pose.
        points2d: (N,2) pixels; points3d: (N,3) world metres.
        lines2d: (M,2,2) pixel segment endpoints; lines3d: (M,2,3) world segment endpoints.
        camera: PINHOLE camera dict of the undistorted observations.
        params: loss and iterations.
    Returns:
        Refined R (3,3), t (3,); the initial pose unchanged when there are fewer than 6
        constraints or PoseLib returns a non-finite result.
    """
    if num_constraints(len(points2d), len(lines2d)) < 6:
        return R, t
    bundle = {
        "max_iterations": int(params.max_iterations),
        "loss_type": params.loss_type,
        "loss_scale": float(params.point_loss_scale),
    }
    line_bundle = dict(bundle, loss_scale=float(params.line_loss_scale))
    pose, _ = poselib.refine_absolute_pose_pnpl(
        np.ascontiguousarray(points2d, dtype=np.float64).reshape(-1, 2),
        np.ascontiguousarray(points3d, dtype=np.float64).reshape(-1, 3),
        np.ascontiguousarray(lines2d[:, 0], dtype=np.float64).reshape(-1, 2),
        np.ascontiguousarray(lines2d[:, 1], dtype=np.float64).reshape(-1, 2),
        np.ascontiguousarray(lines3d[:, 0], dtype=np.float64).reshape(-1, 3),
        np.ascontiguousarray(lines3d[:, 1], dtype=np.float64).reshape(-1, 3),
        to_camera_pose(R, t),
        camera,
        bundle,
        line_bundle,
    )
    R_new, t_new = np.asarray(pose.R), np.asarray(pose.t)
    if not (np.isfinite(R_new).all() and np.isfinite(t_new).all()):
        return R, t
    return R_new, t_new
