"""Lift database keypoints and line segments to 3D with depth or XYZ maps.

Conventions (shared with :mod:`gluestick_loc.gt`):

* 2D coordinates (keypoints, line endpoints) follow hloc: pixel centres at integer coordinates,
  so pixel ``(u, v)`` of a map ``M`` is ``M[v, u]`` and the image covers ``[-0.5, W - 0.5]``.
* ``K`` (3, 3) follows COLMAP by default (``k_convention="colmap"``): its principal point refers to
  pixel centres at +0.5, so a keypoint ``x`` is back-projected as ``K^-1 [x + 0.5, y + 0.5, 1]``.
  Pass ``k_convention="hloc"`` when ``K`` was already written for integer pixel centres.
* Depth maps are z-depth (distance along the optical axis) in metres, same resolution as the
  image the coordinates refer to; NaN, inf and values <= 0 are invalid.
* Poses are 4x4 matrices named for what they map: ``world_from_cam`` maps camera coordinates to
  world coordinates, ``X_world = R @ X_cam + t``.

Line lifting follows LIMAP's depth-based fitting: sample pixels along the segment, back-project
those with valid depth, 2-point RANSAC + PCA refit with an inlier threshold of ``px * depth / f``
metres, keep lines with enough valid samples and a high inlier share, endpoints = extreme
projections of the inliers. RANSAC runs batched over all lines with a fixed hypothesis count.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping

import numpy as np

from .config import merge_options

K_CONVENTIONS = ("colmap", "hloc")


# ----------------------------------------------------------------------------------------------
# Small shared helpers
# ----------------------------------------------------------------------------------------------


def hloc_intrinsics(K: np.ndarray, k_convention: str = "colmap") -> np.ndarray:
    """Return K (3, 3) written for hloc pixel coordinates (pixel centres at integers).

    A COLMAP-convention K has its principal point shifted by +0.5 px relative to hloc
    coordinates (x_colmap = x_hloc + 0.5), so we subtract 0.5 from (cx, cy); skew is unaffected.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    if k_convention not in K_CONVENTIONS:
        raise ValueError(f"k_convention must be one of {K_CONVENTIONS}, got {k_convention!r}")
    if abs(np.linalg.det(K)) < 1e-12:
        raise ValueError("K is singular")
    if k_convention == "colmap":
        K = K.copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
    return K


def as_pose(T: np.ndarray, name: str = "pose") -> np.ndarray:
    """Validate a rigid 4x4 transform and return it as float64."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite (4, 4) matrix, got shape {T.shape}")
    return T


def as_points2d(x: Any, name: str = "keypoints") -> np.ndarray:
    """Return (N, 2) float64 coordinates; an empty input becomes shape (0, 2)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return x.reshape(0, 2)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {x.shape}")
    return x


def as_lines2d(x: Any, name: str = "lines") -> np.ndarray:
    """Return (L, 2, 2) float64 segments ((x1, y1), (x2, y2)); (L, 4) is accepted too."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return x.reshape(0, 2, 2)
    if x.ndim == 2 and x.shape[1] == 4:
        x = x.reshape(-1, 2, 2)
    if x.ndim != 3 or x.shape[1:] != (2, 2):
        raise ValueError(f"{name} must have shape (L, 2, 2), got {x.shape}")
    return x


def depth_valid_mask(depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: finite and strictly positive depth."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > 0)


def _as_depth(depth: Any, name: str = "depth") -> np.ndarray:
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) map, got shape {depth.shape}")
    return depth


def _as_xyz(xyz: Any, name: str = "xyz") -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise ValueError(f"{name} must be an (H, W, 3) map, got shape {xyz.shape}")
    return xyz


def interpolate_bilinear(
    grid: np.ndarray, xy: np.ndarray, valid_mask: np.ndarray | None = None,
    edge_step: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinearly sample a map at sub-pixel hloc coordinates.

    Args:
        grid: (H, W) or (H, W, C) map; ``grid[v, u]`` is the value at pixel centre (u, v).
        xy: (N, 2) sample coordinates (x, y), hloc convention.
        valid_mask: (H, W) bool of usable pixels; default: all channels finite.
        edge_step: (H, W) depth maps only: where the four neighbours differ by more than this
            fraction of the nearest, the sample lies on a depth edge between two surfaces and
            the bilinear mean is a point on neither; it takes the nearest (foreground) depth
            instead, the surface whose boundary the edge is. None: plain bilinear everywhere.
    Returns:
        values: (N,) or (N, C) float64, NaN where invalid.
        valid: (N,) bool, True where the point lies inside the image ([-0.5, W - 0.5] per axis)
        and all four neighbours are valid. Points in the outer half-pixel border are clamped to
        the outermost pixel centres (the map is extended as a constant there).
    """
    grid = np.asarray(grid)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    H, W = grid.shape[:2]
    extra = grid.shape[2:]
    n = xy.shape[0]
    if valid_mask is None:
        finite = np.isfinite(grid)
        valid_mask = finite if grid.ndim == 2 else finite.all(axis=-1)
    if n == 0 or H == 0 or W == 0:
        return np.full((n, *extra), np.nan), np.zeros(n, dtype=bool)

    x, y = xy[:, 0], xy[:, 1]
    with np.errstate(invalid="ignore"):
        inside = (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5)
    xc = np.clip(np.where(inside, x, 0.0), 0.0, W - 1)
    yc = np.clip(np.where(inside, y, 0.0), 0.0, H - 1)
    # Lower neighbour clipped so that the upper one stays inside; at the last pixel centre the
    # weight simply moves entirely to the upper neighbour.
    x0 = np.clip(np.floor(xc).astype(np.int64), 0, max(W - 2, 0))
    y0 = np.clip(np.floor(yc).astype(np.int64), 0, max(H - 2, 0))
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    wx = xc - x0
    wy = yc - y0

    valid = inside.copy()
    acc = np.zeros((n, *extra), dtype=np.float64)
    lo, hi = np.full(n, np.inf), np.full(n, -np.inf)  # of the four neighbours (2-D maps)
    for yi, xi, w in (
        (y0, x0, (1 - wx) * (1 - wy)),
        (y0, x1, wx * (1 - wy)),
        (y1, x0, (1 - wx) * wy),
        (y1, x1, wx * wy),
    ):
        ok = valid_mask[yi, xi]
        valid &= ok
        v = grid[yi, xi].astype(np.float64)
        # Zero out invalid neighbours before the weighted sum so no NaN arithmetic happens.
        v = np.where(ok.reshape(-1, *([1] * len(extra))), v, 0.0)
        acc += w.reshape(-1, *([1] * len(extra))) * v
        if edge_step is not None and not extra:
            lo, hi = np.minimum(lo, v), np.maximum(hi, v)
    if edge_step is not None and not extra:
        with np.errstate(invalid="ignore"):
            acc = np.where(valid & (hi - lo > float(edge_step) * lo), lo, acc)
    acc[~valid] = np.nan
    return acc, valid


def backproject(xy: np.ndarray, z: np.ndarray, K_hloc: np.ndarray) -> np.ndarray:
    """(N, 2) hloc pixels with z-depth (N,) -> (N, 3) camera-frame points, K in hloc convention."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    homog = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    rays = homog @ np.linalg.inv(K_hloc).T
    rays = rays / rays[:, 2:3]  # unit z so that z-depth scales the ray directly
    return rays * np.asarray(z, dtype=np.float64).reshape(-1, 1)


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (..., 3) points."""
    return X @ T[:3, :3].T + T[:3, 3]


# ----------------------------------------------------------------------------------------------
# Points
# ----------------------------------------------------------------------------------------------


def lift_points(
    keypoints: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    world_from_cam: np.ndarray,
    k_convention: str = "colmap",
    depth_edge_step: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project keypoints to world points with a depth map.

    Args:
        keypoints: (N, 2) hloc pixel coordinates.
        depth: (H, W) z-depth in metres; NaN / inf / <= 0 invalid.
        K: (3, 3) intrinsics, COLMAP convention unless ``k_convention="hloc"``.
        world_from_cam: (4, 4) camera-to-world transform.
        depth_edge_step: on a depth edge (four neighbours differing by more than this
            fraction) take the foreground depth, not the bilinear mean (:func:`interpolate_bilinear`).
    Returns:
        points3D: (N, 3) float64 world points, NaN where invalid.
        valid: (N,) bool; bilinear depth needs all four neighbours valid.
    """
    kp = as_points2d(keypoints)
    depth = _as_depth(depth)
    Kh = hloc_intrinsics(K, k_convention)
    T = as_pose(world_from_cam, "world_from_cam")
    z, valid = interpolate_bilinear(depth, kp, depth_valid_mask(depth), depth_edge_step)
    points = np.full((kp.shape[0], 3), np.nan)
    if valid.any():
        points[valid] = transform_points(T, backproject(kp[valid], z[valid], Kh))
    return points, valid


def lift_points_xyz(
    keypoints: np.ndarray, xyz: np.ndarray, T: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Sample an XYZ map (e.g. InLoc ``XYZcut``) at keypoints and map the points with ``T``.

    Args:
        keypoints: (N, 2) hloc pixel coordinates.
        xyz: (H, W, 3) points per pixel (scan frame), NaN = missing.
        T: (4, 4) transform applied to the sampled points (e.g. world_from_scan, InLoc's
           ``P_after_GICP``); identity if None.
    Returns:
        points3D (N, 3) float64 (NaN where invalid), valid (N,) bool (four finite neighbours).
    """
    kp = as_points2d(keypoints)
    xyz = _as_xyz(xyz)
    T = np.eye(4) if T is None else as_pose(T, "T")
    points, valid = interpolate_bilinear(xyz, kp)
    if valid.any():
        points[valid] = transform_points(T, points[valid])
    return points, valid


# ----------------------------------------------------------------------------------------------
# Lines
# ----------------------------------------------------------------------------------------------


@dataclass
class LineLiftConfig:
    """Parameters of depth-based line lifting (defaults follow LIMAP where it has one)."""

    sample_spacing: float = 1.0  # px between samples along the 2D segment (LIMAP: every pixel)
    max_samples: int = 256  # cap per segment, bounds memory for very long segments
    min_valid_samples: int = 6  # a line needs strictly more valid samples than this
    inlier_threshold_px: float = 3.75  # LIMAP: 0.75 * var2d (5 px); metres = px * depth / f
    min_inlier_ratio: float = 0.6  # inliers / valid samples (LIMAP's min_percentage_inliers)
    num_hypotheses: int = 64  # fixed 2-point RANSAC hypotheses, shared by all lines
    refine_iterations: int = 2  # PCA refit -> re-score rounds
    seed: int = 0
    k_convention: str = "colmap"
    # Rendered depth maps (lift_db: geometry "rendered"), for line samples and keypoints: where
    # the four depth neighbours differ by more than this fraction, take the foreground depth
    # (None: plain bilinear). A depth camera leaves holes at those edges, which already
    # invalidate the samples there; a rendered map has none.
    depth_edge_step: float | None = 0.05

    @classmethod
    def make(cls, conf: "LineLiftConfig | Mapping[str, Any] | None") -> "LineLiftConfig":
        return merge_options(cls, conf, "line lifting options")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _empty_stats(num_lines: int) -> dict[str, int]:
    return {
        "num_lines": int(num_lines),
        "num_lifted": 0,
        "dropped_degenerate_2d": 0,
        "dropped_few_valid_samples": 0,
        "dropped_low_inlier_ratio": 0,
        "dropped_degenerate_3d": 0,
    }


def sample_segments(
    lines: np.ndarray, spacing: float, max_samples: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Evenly sample every segment, endpoints included, padded to a common count.

    Returns:
        xy: (L, S, 2) sample coordinates, s: (L, S) position in [0, 1] from endpoint 0 to 1,
        mask: (L, S) bool, False for padding.
    """
    L = lines.shape[0]
    length = np.linalg.norm(lines[:, 1] - lines[:, 0], axis=-1)
    with np.errstate(invalid="ignore"):
        n = np.ceil(np.nan_to_num(length) / max(spacing, 1e-6)).astype(np.int64) + 1
    n = np.clip(n, 2, max(int(max_samples), 2))
    S = int(n.max()) if L else 2
    idx = np.arange(S)[None, :]
    mask = idx < n[:, None]
    s = np.where(mask, idx / np.maximum(n[:, None] - 1, 1), 0.0)
    xy = lines[:, None, 0] + s[..., None] * (lines[:, None, 1] - lines[:, None, 0])
    return xy, s, mask


def _point_line_distance(P: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distances of (L, S, 3) points to lines through c (L, 3) with unit direction d (L, 3)."""
    v = P - c[:, None]
    along = np.einsum("lsk,lk->ls", v, d)
    perp = v - along[..., None] * d[:, None]
    return np.linalg.norm(perp, axis=-1)


def _pca_fit(P: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched PCA line fit of (L, S, 3) points with 0/1 weights (L, S).

    Returns centroid (L, 3), unit direction (L, 3), ok (L,) (>= 2 points and a non-zero spread).
    """
    cnt = w.sum(axis=1)
    safe = np.maximum(cnt, 1)[:, None]
    Pz = np.where(w[..., None], P, 0.0)
    c = Pz.sum(axis=1) / safe
    v = np.where(w[..., None], P - c[:, None], 0.0)
    cov = np.einsum("lsi,lsj->lij", v, v)
    evals, evecs = np.linalg.eigh(cov)
    d = evecs[:, :, -1]
    ok = (cnt >= 2) & (evals[:, -1] > 1e-18)
    return c, d, ok


def fit_lines_3d(
    P: np.ndarray,
    valid: np.ndarray,
    s: np.ndarray,
    threshold: np.ndarray,
    conf: LineLiftConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Robust 3D line fit for a batch of sample sets.

    Args:
        P: (L, S, 3) 3D samples (any frame); valid: (L, S) bool; s: (L, S) position of each
           sample along its 2D segment (orders the output endpoints);
           threshold: (L, S) inlier distance per sample, same unit as P.
    Returns:
        endpoints (L, 2, 3) (endpoint 0 on the side of s = 0), inlier ratio (L,) in [0, 1],
        n_valid (L,) int, fit_ok (L,) bool (a non-degenerate line was found).
    """
    L, S = valid.shape
    n_valid = valid.sum(axis=1)
    rng = np.random.default_rng(conf.seed)
    P = np.where(valid[..., None], P, 0.0)
    thr = np.where(valid, threshold, 0.0)
    # Valid samples first (stable), so a random index below n_valid picks a valid sample.
    order = np.argsort(~valid, axis=1, kind="stable")
    nv = np.maximum(n_valid, 2)
    rows = np.arange(L)

    best_score = np.full(L, -np.inf)
    best_c = np.zeros((L, 3))
    best_d = np.zeros((L, 3))
    for _ in range(max(int(conf.num_hypotheses), 1)):
        u = rng.random((L, 2))
        ia = np.minimum((u[:, 0] * nv).astype(np.int64), nv - 1)
        ib = (ia + 1 + np.minimum((u[:, 1] * (nv - 1)).astype(np.int64), nv - 2)) % nv
        A = P[rows, order[rows, ia]]
        B = P[rows, order[rows, ib]]
        d = B - A
        norm = np.linalg.norm(d, axis=1)
        good = norm > 1e-12
        d = d / np.where(good, norm, 1.0)[:, None]
        dist = _point_line_distance(P, A, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            r2 = np.where(valid, (dist / np.where(thr > 0, thr, 1.0)) ** 2, np.inf)
        # MSAC score: inliers contribute 1 - r^2, so tighter fits win among equal counts.
        score = np.where(r2 < 1.0, 1.0 - r2, 0.0).sum(axis=1)
        score = np.where(good & (n_valid >= 2), score, -np.inf)
        better = score > best_score
        best_score = np.where(better, score, best_score)
        best_c = np.where(better[:, None], A, best_c)
        best_d = np.where(better[:, None], d, best_d)

    c, d = best_c, best_d
    fit_ok = np.isfinite(best_score)
    inl = valid & (_point_line_distance(P, c, d) < thr) & fit_ok[:, None]
    for _ in range(max(int(conf.refine_iterations), 1)):
        c_new, d_new, ok = _pca_fit(P, inl)
        c = np.where(ok[:, None], c_new, c)
        d = np.where(ok[:, None], d_new, d)
        fit_ok &= ok
        inl = valid & (_point_line_distance(P, c, d) < thr) & fit_ok[:, None]

    n_inl = inl.sum(axis=1)
    t = np.einsum("lsk,lk->ls", P - c[:, None], d)
    # Orient the direction so that t grows with the 2D position s (covariance sign over inliers).
    cnt = np.maximum(n_inl, 1)
    s_mean = np.where(inl, s, 0).sum(1) / cnt
    t_mean = np.where(inl, t, 0).sum(1) / cnt
    cov_st = np.where(inl, (s - s_mean[:, None]) * (t - t_mean[:, None]), 0).sum(1)
    sign = np.where(cov_st < 0, -1.0, 1.0)
    t = t * sign[:, None]
    d = d * sign[:, None]
    t_min = np.where(inl, t, np.inf).min(axis=1, initial=np.inf)
    t_max = np.where(inl, t, -np.inf).max(axis=1, initial=-np.inf)
    fit_ok &= (n_inl >= 2) & (t_max > t_min)
    t_min = np.where(fit_ok, t_min, 0.0)
    t_max = np.where(fit_ok, t_max, 0.0)
    endpoints = np.stack([c + t_min[:, None] * d, c + t_max[:, None] * d], axis=1)
    ratio = n_inl / np.maximum(n_valid, 1)
    return endpoints, ratio, n_valid, fit_ok


def _finalize_lines(
    endpoints: np.ndarray,
    ratio: np.ndarray,
    n_valid: np.ndarray,
    fit_ok: np.ndarray,
    degenerate_2d: np.ndarray,
    conf: LineLiftConfig,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    L = endpoints.shape[0]
    stats = _empty_stats(L)
    few = ~degenerate_2d & (n_valid <= conf.min_valid_samples)
    low = ~degenerate_2d & ~few & fit_ok & (ratio < conf.min_inlier_ratio)
    bad3d = ~degenerate_2d & ~few & ~fit_ok
    valid = ~(degenerate_2d | few | low | bad3d)
    stats["dropped_degenerate_2d"] = int(degenerate_2d.sum())
    stats["dropped_few_valid_samples"] = int(few.sum())
    stats["dropped_low_inlier_ratio"] = int(low.sum())
    stats["dropped_degenerate_3d"] = int(bad3d.sum())
    stats["num_lifted"] = int(valid.sum())
    lines3d = np.where(valid[:, None, None], endpoints, np.nan)
    return lines3d, valid, stats


def lift_lines(
    lines: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    world_from_cam: np.ndarray,
    conf: LineLiftConfig | Mapping[str, Any] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Lift 2D segments to 3D world segments with a depth map (LIMAP style).

    Args:
        lines: (L, 2, 2) endpoints ((x1, y1), (x2, y2)), hloc pixel coordinates (sub-pixel).
        depth: (H, W) z-depth in metres; NaN / inf / <= 0 invalid.
        K: (3, 3) intrinsics, convention given by ``conf.k_convention`` (COLMAP by default).
        world_from_cam: (4, 4) camera-to-world transform.
        conf: :class:`LineLiftConfig` or a mapping of its fields.
    Returns:
        lines3D: (L, 2, 3) float64 world endpoints, endpoint k lifted from the side of 2D
                 endpoint k; NaN where invalid.
        valid: (L,) bool.
        stats: counts ``num_lines``, ``num_lifted`` and ``dropped_<reason>`` for each reason
               (degenerate_2d, few_valid_samples, low_inlier_ratio, degenerate_3d).
    """
    conf = LineLiftConfig.make(conf)
    lines = as_lines2d(lines)
    depth = _as_depth(depth)
    Kh = hloc_intrinsics(K, conf.k_convention)
    T = as_pose(world_from_cam, "world_from_cam")
    L = lines.shape[0]
    if L == 0:
        return np.zeros((0, 2, 3)), np.zeros(0, dtype=bool), _empty_stats(0)

    degenerate_2d = ~np.isfinite(lines).all(axis=(1, 2)) | (
        np.linalg.norm(np.nan_to_num(lines[:, 1] - lines[:, 0]), axis=-1) < 1e-6
    )
    safe_lines = np.where(degenerate_2d[:, None, None], 0.0, lines)
    xy, s, mask = sample_segments(safe_lines, conf.sample_spacing, conf.max_samples)
    S = xy.shape[1]
    z, ok = interpolate_bilinear(depth, xy.reshape(-1, 2), depth_valid_mask(depth), conf.depth_edge_step)
    ok = ok.reshape(L, S) & mask & ~degenerate_2d[:, None]
    z = np.where(ok, z.reshape(L, S), 1.0)
    Pc = backproject(xy.reshape(-1, 2), z.reshape(-1), Kh).reshape(L, S, 3)
    P = transform_points(T, Pc)
    focal = 0.5 * (Kh[0, 0] + Kh[1, 1])
    thr = conf.inlier_threshold_px * z / focal
    endpoints, ratio, n_valid, fit_ok = fit_lines_3d(P, ok, s, thr, conf)
    return _finalize_lines(endpoints, ratio, n_valid, fit_ok, degenerate_2d, conf)


def xyz_footprint(xyz: np.ndarray) -> np.ndarray:
    """(H, W) metres per pixel of an XYZ map: the smaller of the horizontal and vertical
    distances to the next pixel (the less slanted direction approximates depth / focal)."""
    H, W = xyz.shape[:2]
    dx = np.full((H, W), np.inf)
    dy = np.full((H, W), np.inf)
    with np.errstate(invalid="ignore"):
        if W > 1:
            gx = np.linalg.norm(xyz[:, 1:] - xyz[:, :-1], axis=-1)
            dx[:, :-1] = np.where(np.isfinite(gx), gx, np.inf)
        if H > 1:
            gy = np.linalg.norm(xyz[1:] - xyz[:-1], axis=-1)
            dy[:-1] = np.where(np.isfinite(gy), gy, np.inf)
    return np.minimum(dx, dy)


def lift_lines_xyz(
    lines: np.ndarray,
    xyz: np.ndarray,
    T: np.ndarray | None = None,
    conf: LineLiftConfig | Mapping[str, Any] | None = None,
    camera_center: np.ndarray | None = None,
    focal: float | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Lift 2D segments with an XYZ map (InLoc ``XYZcut``), then map them with ``T``.

    The pixel inlier threshold needs metres per pixel at each sample. With ``camera_center``
    (3,) in the XYZ frame and ``focal`` (px) it is ``range / focal``; otherwise it is the
    per-line median, over valid samples, of the map's pixel footprint (:func:`xyz_footprint`),
    which is robust to the jump at a depth discontinuity.

    Args:
        lines: (L, 2, 2) hloc pixel endpoints.
        xyz: (H, W, 3) points per pixel, NaN = missing.
        T: (4, 4) transform applied to the fitted endpoints (e.g. world_from_scan);
           identity if None.
    Returns:
        lines3D (L, 2, 3), valid (L,), stats — as :func:`lift_lines`.
    """
    conf = LineLiftConfig.make(conf)
    lines = as_lines2d(lines)
    xyz = _as_xyz(xyz)
    T = np.eye(4) if T is None else as_pose(T, "T")
    L = lines.shape[0]
    if L == 0:
        return np.zeros((0, 2, 3)), np.zeros(0, dtype=bool), _empty_stats(0)
    if (camera_center is None) != (focal is None):
        raise ValueError("camera_center and focal must be given together")

    degenerate_2d = ~np.isfinite(lines).all(axis=(1, 2)) | (
        np.linalg.norm(np.nan_to_num(lines[:, 1] - lines[:, 0]), axis=-1) < 1e-6
    )
    safe_lines = np.where(degenerate_2d[:, None, None], 0.0, lines)
    xy, s, mask = sample_segments(safe_lines, conf.sample_spacing, conf.max_samples)
    S = xy.shape[1]
    P, ok = interpolate_bilinear(xyz, xy.reshape(-1, 2))
    ok = ok.reshape(L, S) & mask & ~degenerate_2d[:, None]
    P = np.where(ok[..., None], P.reshape(L, S, 3), 0.0)

    if camera_center is not None:
        C = np.asarray(camera_center, dtype=np.float64).reshape(3)
        if not float(focal) > 0:
            raise ValueError(f"focal must be positive, got {focal}")
        scale = np.linalg.norm(P - C, axis=-1) / float(focal)
    else:
        fp = xyz_footprint(xyz)
        H, W = fp.shape
        ui = np.clip(np.rint(xy[..., 0]), 0, W - 1).astype(np.int64)
        vi = np.clip(np.rint(xy[..., 1]), 0, H - 1).astype(np.int64)
        f_s = np.where(ok, fp[vi, ui], np.nan)
        f_s = np.where(np.isfinite(f_s), f_s, np.nan)
        has = np.isfinite(f_s).any(axis=1)
        med = np.zeros(L)
        if has.any():
            med[has] = np.nanmedian(f_s[has], axis=1)
        scale = np.broadcast_to(med[:, None], (L, S))
    thr = conf.inlier_threshold_px * scale
    endpoints, ratio, n_valid, fit_ok = fit_lines_3d(P, ok, s, thr, conf)
    lines3d, valid, stats = _finalize_lines(endpoints, ratio, n_valid, fit_ok, degenerate_2d, conf)
    if valid.any():
        lines3d[valid] = transform_points(T, lines3d[valid])
    return lines3d, valid, stats
