"""Points-only baseline: COLMAP's LO-RANSAC P3P + refinement (``pycolmap``), as hloc localizes.

It runs on exactly the point correspondences the hybrid RANSAC gets (same gathering and
deduplication, :func:`gluestick_loc.localization.localize.gather`), so a comparison isolates
the estimator and the use of lines. 2D points go to pycolmap in its pixel convention (hloc
keypoints + 0.5). pycolmap 4.x: ``estimate_and_refine_absolute_pose(points2D, points3D, camera,
estimation_options, refinement_options)`` returns None or a dict with ``cam_from_world``
(``Rigid3d``, world-to-camera), ``num_inliers`` and ``inlier_mask``.
"""

from __future__ import annotations

import time
from typing import Any, Mapping

import numpy as np
import pycolmap

from ..utils.geometry import Pose


def pycolmap_camera(camera: Mapping) -> pycolmap.Camera:
    """A ``pycolmap.Camera`` of a COLMAP-style camera dict."""
    return pycolmap.Camera(model=str(camera["model"]), width=int(camera["width"]), height=int(camera["height"]),
                           params=[float(p) for p in camera["params"]])


def estimate_points_only(points2D: np.ndarray, points3D: np.ndarray, camera: Mapping,
                         max_error: float = 5.0, min_inliers: int = 6, seed: int = 0
                         ) -> tuple[Pose | None, dict]:
    """Absolute pose from 2D-3D points with pycolmap.

    Args:
        points2D: (N, 2) pixels, COLMAP convention (centres at +0.5).
        points3D: (N, 3) world points.
        max_error: RANSAC threshold in pixels.
    Returns:
        (world-to-camera pose or None, info with ``success``, ``num_inliers_points``,
        ``inliers_points`` (N,) bool, ``runtime_ms``, ``reason``).
    """
    t0 = time.perf_counter()
    x = np.asarray(points2D, np.float64).reshape(-1, 2)
    X = np.asarray(points3D, np.float64).reshape(-1, 3)
    n = len(X)
    info = {"success": False, "reason": "", "num_inliers_points": 0, "num_inliers_lines": 0,
            "inliers_points": np.zeros(n, bool), "inliers_lines": np.zeros(0, bool)}
    if n < max(4, min_inliers):
        info["reason"] = f"too few point correspondences ({n})"
        info["runtime_ms"] = 1e3 * (time.perf_counter() - t0)
        return None, info
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = float(max_error)
    opts.ransac.random_seed = int(seed)
    ret = pycolmap.estimate_and_refine_absolute_pose(x, X, pycolmap_camera(camera), opts)
    info["runtime_ms"] = 1e3 * (time.perf_counter() - t0)
    if ret is None:
        info["reason"] = "pycolmap found no pose"
        return None, info
    T = np.asarray(ret["cam_from_world"].matrix())
    mask = np.asarray(ret["inlier_mask"], bool).reshape(-1)
    info.update(num_inliers_points=int(ret["num_inliers"]), inliers_points=mask)
    if info["num_inliers_points"] < min_inliers:
        info["reason"] = f"only {info['num_inliers_points']} inliers (< {min_inliers})"
        return None, info
    info["success"] = True
    return Pose(T[:3, :3].copy(), T[:3, 3].copy()), info


def estimate(corr: Any, camera: Mapping, max_error: float = 5.0, min_inliers: int = 6,
             seed: int = 0) -> tuple[Pose | None, dict]:
    """:func:`estimate_points_only` on the point part of gathered correspondences (``corr``: a
    :class:`~gluestick_loc.localization.localize.Correspondences`; read: ``points2D`` (N, 2) in
    hloc pixels, ``points3D`` (N, 3) world). Not imported: localize calls this module."""
    return estimate_points_only(corr.points2D + 0.5, corr.points3D, camera, max_error, min_inliers, seed)
