"""Inliers of a localized query reprojected with its pose, like the paper's Fig. 11.

Detected 2D points and line segments of the inlier correspondences are drawn in green, their 3D
points and lines projected with the estimated pose in red; a short header gives the inlier
counts. Coordinates: the figure draws hloc pixels (centres at integer coordinates); projections
use the COLMAP camera (centres at +0.5) and are shifted back by 0.5.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import cv2
import numpy as np

from ..utils.geometry import Pose
from .canvas import SHIFT, fixed, put_text, to_bgr, write_png

GREEN = (40, 200, 40)  # BGR
RED = (40, 40, 230)


def pinhole_K(camera: Mapping) -> np.ndarray:
    """(3, 3) K of a PINHOLE / SIMPLE_PINHOLE (or radial, distortion ignored) camera dict, COLMAP convention."""
    model, p = str(camera["model"]).upper(), [float(v) for v in camera["params"]]
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    else:
        fx, fy, cx, cy = p[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def project(X: np.ndarray, pose: Pose, camera: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) world points -> (..., 2) hloc pixels and (...,) bool in front of the camera."""
    Xc = np.asarray(X, np.float64) @ pose.R.T + pose.t
    z = Xc[..., 2]
    front = z > 1e-6
    K = pinhole_K(camera)
    zs = np.where(front, z, 1.0)[..., None]
    uv = (Xc[..., :2] / zs) * K[[0, 1], [0, 1]] + K[:2, 2] - 0.5
    return uv, front


def draw_reprojection(image: np.ndarray, pose: Pose, camera: Mapping,
                      points2D: np.ndarray, points3D: np.ndarray,
                      lines2D: np.ndarray, lines3D: np.ndarray, title: str = "") -> np.ndarray:
    """BGR uint8 figure of an RGB or grayscale ``image``. ``points2D`` (N, 2) / ``lines2D`` (M, 2, 2)
    hloc pixels of the detected query features, ``points3D`` (N, 3) / ``lines3D`` (M, 2, 3) their
    world structure."""
    # Dim the photo so that the overlay reads.
    canvas = (0.6 * to_bgr(image).astype(np.float32)).astype(np.uint8)
    h, w = canvas.shape[:2]
    s = max(1, int(round(max(h, w) / 640)))
    for seg in np.asarray(lines2D, np.float64).reshape(-1, 2, 2):
        cv2.line(canvas, fixed(seg[0]), fixed(seg[1]), GREEN, 2 * s, cv2.LINE_AA, SHIFT)
    if len(lines3D):
        uv, front = project(np.asarray(lines3D).reshape(-1, 2, 3), pose, camera)
        for seg, ok in zip(uv, front.all(axis=1)):
            if ok and np.abs(seg).max() < 10 * max(h, w):
                cv2.line(canvas, fixed(seg[0]), fixed(seg[1]), RED, s, cv2.LINE_AA, SHIFT)
    for p in np.asarray(points2D, np.float64).reshape(-1, 2):
        cv2.circle(canvas, fixed(p), (3 * s) << SHIFT, GREEN, s, cv2.LINE_AA, SHIFT)
    if len(points3D):
        uv, front = project(np.asarray(points3D).reshape(-1, 3), pose, camera)
        for p in uv[front]:
            if np.abs(p).max() < 10 * max(h, w):
                cv2.circle(canvas, fixed(p), (1 * s + 1) << SHIFT, RED, -1, cv2.LINE_AA, SHIFT)
    if title:
        cv2.rectangle(canvas, (0, 0), (w, 22 * s), (0, 0, 0), -1)
        put_text(canvas, title, (6 * s, 16 * s), 0.5 * s, (255, 255, 255), thickness=s)
    return canvas


def save_reprojection(path: str | Path, image: np.ndarray, pose: Pose, camera: Mapping,
                      corr, info: Mapping, title: str | None = None) -> Path:
    """Draw the inlier correspondences of a localized query (``corr`` from
    :func:`gluestick_loc.localization.localize.gather`, ``info`` with ``inliers_points`` /
    ``inliers_lines`` masks over it) and write a PNG."""
    ip = np.asarray(info.get("inliers_points", np.zeros(0, bool)), bool)
    il = np.asarray(info.get("inliers_lines", np.zeros(0, bool)), bool)
    ip = ip if len(ip) == corr.num_points else np.zeros(corr.num_points, bool)
    il = il if len(il) == corr.num_lines else np.zeros(corr.num_lines, bool)
    if title is None:
        title = f"{int(ip.sum())} point / {int(il.sum())} line inliers (green: detected, red: projected)"
    fig = draw_reprojection(image, pose, camera, corr.points2D[ip], corr.points3D[ip],
                            corr.lines2D[il], corr.lines3D[il], title)
    return write_png(path, fig)
