"""Pose verification by view synthesis: choose among RANSAC hypotheses the one whose rendering of
the database looks like the query.

Repeated structure (identical steps, tiles, windows) lets a wrong pose explain almost as many
correspondences as the right one: one step up a flight of identical stairs, the matches to the
repeated texture still fit, and only the few matches to what is *not* repeated (a door, the end of
the flight) tell the poses apart. RANSAC counts inliers, and there the wrong pose can win. InLoc's
dense pose verification (Taira et al., CVPR 2018) instead renders the database into each candidate
pose and compares the rendering with the query image pixel by pixel, where everything in view
counts, repeated or not.

Here:

1. **Hypotheses** (:func:`hypotheses`): the hybrid RANSAC runs again on the correspondences the
   earlier hypotheses left unexplained, up to ``num_hypotheses`` poses; a hypothesis is kept when
   it explains at least ``min_inlier_ratio`` of the best one's inliers (points + lines, counted
   over all correspondences). With one hypothesis left, nothing is rendered.
2. **Rendering** (:func:`render`): the database images' dense geometry (7-Scenes depth with its
   pose, InLoc ``XYZcut`` with its alignment), sampled every ``step`` pixels, is splatted into
   the candidate camera at ``render_width`` pixels wide with a z-buffer (the nearest surface wins).
   Each sample carries the *locally normalised* intensity of its database image (mean and
   deviation over a ``window`` x ``window`` neighbourhood), so exposure, gain and gamma changes
   between database and query cancel.
3. **Score** (:func:`view_score`): the median absolute difference between the normalised query
   and the rendering over the rendered pixels (eroded by one pixel, so splat holes at occlusion
   edges do not count); lower is better. A rendering covering less than ``min_coverage`` of the
   query cannot be judged (score infinity). The lowest score wins; when no candidate can be
   judged, RANSAC's best stays.

Conventions: poses are world-to-camera (``x_cam = R @ X + t``); pixels follow COLMAP (centre of
the top-left pixel at (0.5, 0.5)); the query camera is a COLMAP camera dict.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import cv2
import numpy as np

from ..utils.io import read_image
from .hybrid_ransac import _distort, parse_camera

logger = logging.getLogger(__name__)


@dataclass
class PoseVerificationConfig:
    """``localization.pose_verification``: see the module doc."""

    enabled: bool = True
    num_hypotheses: int = 3  # RANSAC runs, each on what the earlier ones left unexplained
    min_inlier_ratio: float = 0.5  # of the best hypothesis' inliers, for a hypothesis to compete
    render_width: int = 160  # pixels; the query and the renderings are compared at this width
    window: int = 9  # pixels at render_width: the local intensity normalisation
    min_coverage: float = 0.1  # share of the query a rendering must cover to be judged
    num_db: int = 10  # retrieved database images rendered (best first)

    def check(self) -> "PoseVerificationConfig":
        key = "localization.pose_verification"
        if isinstance(self.num_hypotheses, bool) or int(self.num_hypotheses) != self.num_hypotheses \
                or self.num_hypotheses < 1:
            raise ValueError(f"{key}.num_hypotheses must be a whole number >= 1, got {self.num_hypotheses!r}")
        if not 0.0 < float(self.min_inlier_ratio) <= 1.0:
            raise ValueError(f"{key}.min_inlier_ratio must lie in (0, 1], got {self.min_inlier_ratio!r}")
        if not 0.0 <= float(self.min_coverage) < 1.0:
            raise ValueError(f"{key}.min_coverage must lie in [0, 1), got {self.min_coverage!r}")
        for name, low in (("render_width", 16), ("window", 3), ("num_db", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < low:
                raise ValueError(f"{key}.{name} must be a whole number >= {low}, got {v!r}")
        return self


def normalise(image: np.ndarray, window: int) -> np.ndarray:
    """(H, W) intensities -> (H, W) float32 ``(I - local mean) / local deviation`` over
    ``window`` x ``window`` pixels (deviation floored at 2 grey levels: flat walls stay ~0)."""
    img = np.asarray(image, np.float32)
    k = (int(window), int(window))
    mean = cv2.blur(img, k)
    var = cv2.blur(img * img, k) - mean * mean
    return (img - mean) / np.sqrt(np.maximum(var, 4.0))


@dataclass
class DenseView:
    """One database image as coloured 3D samples: ``points`` (N, 3) float32 world, ``values`` (N,)
    float32 locally normalised intensities (:func:`normalise`)."""

    points: np.ndarray
    values: np.ndarray


def dense_view(image: np.ndarray, geometry: Mapping[str, Any], step: int, window: int) -> DenseView:
    """Sample a database image every ``step`` pixels with its geometry (see
    :mod:`~gluestick_loc.stages.lift`): ``{"depth" (H, W) metres, "K" (3, 3) COLMAP
    convention, "world_from_cam" (4, 4)}`` or ``{"xyz" (H, W, 3), "T" (4, 4) world_from_xyz or
    None}``. ``image`` (H, W) grey. Samples without geometry (depth <= 0, NaN) are dropped."""
    H, W = image.shape[:2]
    step = max(1, int(step))
    h, w = H // step, W // step
    # the image averaged over each step x step cell, the geometry at the cell's centre pixel
    small = cv2.resize(np.asarray(image, np.float32)[: h * step, : w * step], (w, h), interpolation=cv2.INTER_AREA)
    vals = normalise(small, window)
    rows = np.arange(h) * step + step // 2
    cols = np.arange(w) * step + step // 2
    if "depth" in geometry:
        depth = np.asarray(geometry["depth"], np.float64)
        if depth.shape != (H, W):
            raise ValueError(f"depth map has shape {depth.shape}, the image is {H}x{W} (H x W)")
        z = depth[np.ix_(rows, cols)]
        ok = np.isfinite(z) & (z > 0)
        K = np.asarray(geometry["K"], np.float64)
        u, v = np.meshgrid(cols + 0.5, rows + 0.5)  # COLMAP pixel centres
        zc = z[ok]
        Xc = np.stack([(u[ok] - K[0, 2]) / K[0, 0] * zc, (v[ok] - K[1, 2]) / K[1, 1] * zc, zc], 1)
        T = np.asarray(geometry["world_from_cam"], np.float64)
    elif "xyz" in geometry:
        xyz = np.asarray(geometry["xyz"], np.float64)
        if xyz.shape[:2] != (H, W):
            raise ValueError(f"XYZ map has shape {xyz.shape}, the image is {H}x{W}")
        Xs = xyz[np.ix_(rows, cols)]
        ok = np.all(np.isfinite(Xs), axis=-1)
        Xc = Xs[ok]
        T = np.eye(4) if geometry.get("T") is None else np.asarray(geometry["T"], np.float64)
    else:
        raise ValueError("geometry has neither 'depth' nor 'xyz'")
    Xw = Xc @ T[:3, :3].T + T[:3, 3]
    return DenseView(Xw.astype(np.float32), vals[ok].astype(np.float32))


def render_size(camera: Mapping, render_width: int) -> tuple[int, int, float]:
    """(width, height, factor): the render grid of a query ``camera`` at ``render_width`` pixels
    wide, ``factor`` = render pixels per query pixel."""
    factor = float(render_width) / float(camera["width"])
    return int(render_width), max(1, int(round(float(camera["height"]) * factor))), factor


def render(views: Sequence[DenseView], R: np.ndarray, t: np.ndarray, camera: Mapping,
           render_width: int) -> tuple[np.ndarray, np.ndarray]:
    """Splat ``views`` into the camera ``(R, t)`` (world-to-camera) of COLMAP ``camera``, at
    ``render_width`` pixels wide. Returns (h, w) float32 values and (h, w) bool coverage;
    where samples collide the nearest one wins (z-buffer)."""
    (fx, fy, cx, cy), dist = parse_camera(dict(camera))
    w, h, f = render_size(camera, render_width)
    out = np.zeros(h * w, np.float32)
    zbuf = np.full(h * w, np.inf, np.float32)
    if not views:
        return out.reshape(h, w), np.zeros((h, w), bool)
    X = np.concatenate([v.points for v in views])
    val = np.concatenate([v.values for v in views])
    R = np.asarray(R, np.float32)
    t = np.asarray(t, np.float32)
    # x_cam = R @ X + t, one coordinate at a time in float32 (a BLAS call per (N, 3) product
    # costs more than the arithmetic)
    x, y, z = (X[:, 0] * R[i, 0] + X[:, 1] * R[i, 1] + X[:, 2] * R[i, 2] + t[i] for i in range(3))
    front = z > 1e-3
    z, val = z[front], val[front]
    xn, yn = x[front] / z, y[front] / z
    if any(dist):
        xn, yn = _distort(xn, yn, dist)[:2]
    u = (fx * xn + cx) * f  # COLMAP pixels: render pixel (i, j) spans [j, j+1) x [i, i+1) in u, v
    v = (fy * yn + cy) * f
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = v[inside].astype(np.int64) * w + u[inside].astype(np.int64)
    z, val = z[inside], val[inside]
    np.minimum.at(zbuf, idx, z)  # the nearest sample of each pixel wins
    near = z <= zbuf[idx]
    out[idx[near]] = val[near]
    return out.reshape(h, w), np.isfinite(zbuf).reshape(h, w)


def view_score(query_values: np.ndarray, rendered: np.ndarray, cover: np.ndarray, min_coverage: float) -> float:
    """Median |query - rendering| over the covered pixels eroded by one (lower is better);
    infinity when that covers less than ``min_coverage`` of the query."""
    inner = cv2.erode(cover.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    if inner.mean() < max(float(min_coverage), 1e-9) or not inner.any():
        return float("inf")
    return float(np.median(np.abs(query_values - rendered)[inner]))


def query_values(image: np.ndarray, camera: Mapping, conf: PoseVerificationConfig) -> np.ndarray:
    """The (h, w) normalised query at the render size (``image`` (H, W) grey, the camera's size)."""
    w, h, _ = render_size(camera, conf.render_width)
    small = cv2.resize(np.asarray(image, np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return normalise(small, conf.window)


@dataclass
class Hypothesis:
    """A world-to-camera ``pose`` (``.R`` (3, 3), ``.t`` (3,)) with its RANSAC ``info`` and inlier
    masks over *all* the query's correspondences (``inliers_points`` (N,), ``inliers_lines`` (M,))."""

    pose: Any
    info: dict
    inliers_points: np.ndarray
    inliers_lines: np.ndarray

    @property
    def num_inliers(self) -> int:
        return int(self.inliers_points.sum() + self.inliers_lines.sum())


def hypotheses(num_points: int, num_lines: int, estimate: Callable[[np.ndarray, np.ndarray], tuple[Any, dict]],
               inliers_of: Callable[[Any], tuple[np.ndarray, np.ndarray]], conf: PoseVerificationConfig
               ) -> list[Hypothesis]:
    """Up to ``num_hypotheses`` poses, each estimated on the correspondences left unexplained.

    ``estimate(point_mask (N,), line_mask (M,))`` -> (pose or None, info) runs RANSAC on a subset;
    ``inliers_of(pose)`` -> (N,), (M,) masks of its inliers over all correspondences. The first is
    RANSAC's answer on everything; later ones stop at the first failure. Those with fewer than
    ``min_inlier_ratio`` of the first's inliers are dropped."""
    left_p, left_l = np.ones(num_points, bool), np.ones(num_lines, bool)
    out: list[Hypothesis] = []
    for _ in range(int(conf.num_hypotheses)):
        pose, info = estimate(left_p, left_l)
        if pose is None:
            break
        if out:  # RANSAC's own masks cover the subset; count over everything
            ip, il = inliers_of(pose)
        else:
            ip, il = np.asarray(info["inliers_points"], bool), np.asarray(info["inliers_lines"], bool)
        out.append(Hypothesis(pose, info, ip, il))
        left_p &= ~ip
        left_l &= ~il
    if not out:
        return out
    need = conf.min_inlier_ratio * out[0].num_inliers
    return [out[0]] + [h for h in out[1:] if h.num_inliers >= need]


def choose(cands: Sequence[Hypothesis], views: Callable[[], Sequence[DenseView]], query: Callable[[], np.ndarray],
           camera: Mapping, conf: PoseVerificationConfig) -> tuple[int, list[float]]:
    """Index of the candidate whose rendering is closest to the query, and every score.

    ``views()`` and ``query()`` are called only when there is a choice to make (two candidates
    or more). Ties and unjudgeable candidates keep the earlier (RANSAC's best first)."""
    if len(cands) < 2:
        return 0, []
    dense, qv = views(), query()
    scores = [view_score(qv, *render(dense, c.pose.R, c.pose.t, camera, conf.render_width), conf.min_coverage)
              for c in cands]
    best = int(np.argmin(scores))
    return (best if np.isfinite(scores[best]) else 0), scores


def db_view_loader(image_root: str | Path, db_geometry: Callable[[str], Mapping], conf: PoseVerificationConfig
                   ) -> Callable[[str], DenseView]:
    """``name -> DenseView`` of a database image under ``image_root`` (its geometry from the
    scene's ``db_geometry``), sampled on a grid ``render_width`` cells wide: about one render
    pixel per sample for a query seen from where the database image was taken."""

    def load(name: str) -> DenseView:
        try:
            image = read_image(Path(image_root) / name, grayscale=True)
            step = max(1, int(round(image.shape[1] / float(conf.render_width))))
            return dense_view(image, db_geometry(name), step, conf.window)
        except (OSError, ValueError, KeyError) as err:  # lift_db reports the image; it renders nothing
            logger.warning("Pose verification leaves out database image %s: %s", name, err)
            return DenseView(np.zeros((0, 3), np.float32), np.zeros(0, np.float32))

    return load
