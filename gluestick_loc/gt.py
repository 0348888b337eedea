"""Ground-truth point and line matches from depth + pose or from a homography (GlueStick Sec. 3.4).

Labels per feature: an index ``>= 0`` into the other image (``MATCHED``), ``UNMATCHED`` (-1) or
``IGNORE`` (-2, excluded from the loss).

Conventions (shared with :mod:`gluestick_loc.lifting`):

* Keypoints and line endpoints follow hloc: pixel centres at integer coordinates; image ``i``
  covers ``[-0.5, W_i - 0.5] x [-0.5, H_i - 0.5]``. Depth maps have the resolution of their image,
  ``depth[v, u]`` is the z-depth in metres at pixel centre (u, v); NaN, inf and <= 0 are invalid.
  Depth is sampled bilinearly and only where all four neighbours are valid.
* ``K0``, ``K1`` follow COLMAP by default (``k_convention="colmap"``, principal point for pixel
  centres at +0.5); they are converted to hloc coordinates by subtracting 0.5 from (cx, cy).
* ``T_1_from_0`` (4, 4) maps camera-0 coordinates to camera-1 coordinates: X1 = R X0 + t.
* Homographies act on hloc pixel coordinates: x1 ~ H_1_from_0 @ (x0, y0, 1).

Line GT, exactly as in the paper: K samples along each segment (endpoints included) are lifted
with depth and reprojected; a sample is invalid without depth, when its reprojection falls
outside the other image or has no depth there, or when occluded
(|d(X) - d_B| / d_B > t_occlusion). Segments with more than 50 % invalid samples are IGNORE.
C^B[i, j] counts valid samples of segment i of A whose reprojection lies closer than ``t_dist``
to segment j of B (distance to the *segment*, not the infinite line, so collinear but
disjoint segments do not count), C^A symmetrically; pairs with both counts >= t_overlap * K
get cost -C^B[i, j] C^A[j, i], others are forbidden; the Hungarian assignment gives MATCHED,
valid segments left unassigned are UNMATCHED.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from .lifting import (
    as_lines2d,
    as_points2d,
    as_pose,
    backproject,
    depth_valid_mask,
    hloc_intrinsics,
    interpolate_bilinear,
    transform_points,
)

MATCHED = 0  # labels >= MATCHED are matches; the label is the index in the other image
UNMATCHED = -1
IGNORE = -2

__all__ = [
    "MATCHED",
    "UNMATCHED",
    "IGNORE",
    "point_gt_depth",
    "point_gt_homography",
    "line_gt_depth",
    "line_gt_homography",
    "reproject_depth",
    "warp_homography",
    "segment_distances",
    "segment_sq_distances",
    "label_masks",
    "pair_gt_depth",
]


def label_masks(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(matched, unmatched, ignored) boolean masks of a label array."""
    labels = np.asarray(labels)
    return labels >= MATCHED, labels == UNMATCHED, labels == IGNORE


# Bound on the number of float64 entries of one (samples x segments) distance block.
_BLOCK = 1 << 22


# ----------------------------------------------------------------------------------------------
# Reprojection
# ----------------------------------------------------------------------------------------------


def _as_depth(depth, name: str) -> np.ndarray:
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) map, got shape {depth.shape}")
    return depth


def _inside(xy: np.ndarray, size_wh) -> np.ndarray:
    W, H = float(size_wh[0]), float(size_wh[1])
    with np.errstate(invalid="ignore"):
        return (
            np.isfinite(xy).all(axis=-1)
            & (xy[..., 0] >= -0.5)
            & (xy[..., 0] <= W - 0.5)
            & (xy[..., 1] >= -0.5)
            & (xy[..., 1] <= H - 0.5)
        )


def reproject_depth(
    xy0: np.ndarray,
    depth0: np.ndarray,
    depth1: np.ndarray,
    K0h: np.ndarray,
    K1h: np.ndarray,
    T_1_from_0: np.ndarray,
    t_occlusion: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Reproject (N, 2) hloc pixels of image 0 into image 1 (K in hloc convention).

    Returns xy1 (N, 2) (NaN where undefined) and valid (N,): depth0 valid at xy0, the point in
    front of camera 1, inside image 1, and — if ``t_occlusion`` is not None — depth1 valid at
    the reprojection with |z1 - d1| / d1 <= t_occlusion.
    """
    n = xy0.shape[0]
    xy1 = np.full((n, 2), np.nan)
    z0, valid = interpolate_bilinear(depth0, xy0, depth_valid_mask(depth0))
    if not valid.any():
        return xy1, valid
    X1 = transform_points(T_1_from_0, backproject(xy0[valid], z0[valid], K0h))
    z1 = X1[:, 2]
    front = z1 > 1e-9
    p = X1 @ K1h.T
    with np.errstate(divide="ignore", invalid="ignore"):
        p = p[:, :2] / np.where(front, p[:, 2], np.nan)[:, None]
    ok = front & _inside(p, (depth1.shape[1], depth1.shape[0]))
    if t_occlusion is not None:
        d1, has_d1 = interpolate_bilinear(depth1, p, depth_valid_mask(depth1))
        with np.errstate(invalid="ignore", divide="ignore"):
            consistent = np.abs(z1 - d1) / d1 <= t_occlusion
        ok &= has_d1 & consistent
    idx = np.flatnonzero(valid)
    xy1[idx] = p
    valid[idx] = ok
    xy1[~valid] = np.nan
    return xy1, valid


def _homography_ok(H: np.ndarray) -> bool:
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        return False
    with np.errstate(all="ignore"):
        c = np.linalg.cond(H)
    return bool(np.isfinite(c) and c < 1e12)


def warp_homography(xy: np.ndarray, H: np.ndarray, size_wh) -> tuple[np.ndarray, np.ndarray]:
    """Map (N, 2) points with H (3, 3); valid where the homogeneous scale is positive (the point
    is not mapped across the line at infinity) and the result lies inside ``size_wh`` = (W, H)."""
    n = xy.shape[0]
    homog = np.concatenate([xy, np.ones((n, 1))], axis=1) @ H.T
    w = homog[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.abs(H).max()
        front = w > 1e-12 * scale
        p = homog[:, :2] / np.where(front, w, np.nan)[:, None]
    valid = front & _inside(p, size_wh)
    p[~valid] = np.nan
    return p, valid


def _as_size(size, name: str) -> tuple[float, float]:
    size = np.asarray(size, dtype=np.float64).reshape(-1)
    if size.shape != (2,) or not np.all(size > 0):
        raise ValueError(f"{name} must be (W, H) with positive entries, got {size}")
    return float(size[0]), float(size[1])


# ----------------------------------------------------------------------------------------------
# Points
# ----------------------------------------------------------------------------------------------


def _mutual_point_labels(
    kp0: np.ndarray,
    kp1: np.ndarray,
    p01: np.ndarray,
    ok0: np.ndarray,
    p10: np.ndarray,
    ok1: np.ndarray,
    radius: float,
    ignore_radius: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    n0, n1 = kp0.shape[0], kp1.shape[0]
    m0 = np.where(ok0, UNMATCHED, IGNORE).astype(np.int64)
    m1 = np.where(ok1, UNMATCHED, IGNORE).astype(np.int64)
    if n0 == 0 or n1 == 0:
        return m0, m1
    # Symmetric reprojection error: the worse of the two directions, inf without a reprojection.
    # float32 keeps the (N0, N1) matrices small for a few thousand keypoints.
    d01 = np.linalg.norm((p01[:, None] - kp1[None]).astype(np.float32), axis=-1)
    d10 = np.linalg.norm((kp0[:, None] - p10[None]).astype(np.float32), axis=-1)
    d01 = np.where(ok0[:, None], d01, np.inf)
    d10 = np.where(ok1[None, :], d10, np.inf)
    dist = np.maximum(d01, d10)
    nn0 = dist.argmin(axis=1)
    nn1 = dist.argmin(axis=0)
    i = np.arange(n0)
    mutual = (nn1[nn0] == i) & (dist[i, nn0] < radius)
    if ignore_radius is not None:
        # Close to a keypoint but not a clean mutual match: ambiguous, keep out of the loss.
        near0 = d01.min(axis=1) < ignore_radius
        near1 = d10.min(axis=0) < ignore_radius
        m0[ok0 & near0] = IGNORE
        m1[ok1 & near1] = IGNORE
    m0[i[mutual]] = nn0[mutual]
    m1[nn0[mutual]] = i[mutual]
    return m0, m1


def point_gt_depth(
    kp0: np.ndarray,
    kp1: np.ndarray,
    depth0: np.ndarray,
    depth1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    T_1_from_0: np.ndarray,
    radius: float = 3.0,
    t_occlusion: float | None = None,
    ignore_radius: float | None = None,
    k_convention: str = "colmap",
) -> tuple[np.ndarray, np.ndarray]:
    """Point GT by reprojection with depth and relative pose (SuperGlue's recipe).

    Args:
        kp0, kp1: (N0, 2), (N1, 2) hloc pixel coordinates.
        depth0, depth1: (H0, W0), (H1, W1) z-depth in metres.
        K0, K1: (3, 3) intrinsics (COLMAP convention unless ``k_convention="hloc"``).
        T_1_from_0: (4, 4) camera-0 to camera-1 transform.
        radius: a match needs mutual nearest neighbours with symmetric reprojection error
            (max of both directions) below ``radius`` px.
        t_occlusion: if set, a reprojection whose depth disagrees with the other depth map by
            more than this relative amount (or lands on missing depth) is IGNORE.
        ignore_radius: if set, unmatched keypoints whose reprojection is closer than this to
            some keypoint are IGNORE instead of UNMATCHED (SuperGlue's negative threshold).
    Returns:
        gt_matches0 (N0,), gt_matches1 (N1,) int64: index, UNMATCHED or IGNORE. IGNORE where
        depth is invalid or the reprojection leaves the other image (or falls behind it).
    """
    kp0 = as_points2d(kp0, "kp0")
    kp1 = as_points2d(kp1, "kp1")
    depth0 = _as_depth(depth0, "depth0")
    depth1 = _as_depth(depth1, "depth1")
    K0h = hloc_intrinsics(K0, k_convention)
    K1h = hloc_intrinsics(K1, k_convention)
    T = as_pose(T_1_from_0, "T_1_from_0")
    p01, ok0 = reproject_depth(kp0, depth0, depth1, K0h, K1h, T, t_occlusion)
    p10, ok1 = reproject_depth(kp1, depth1, depth0, K1h, K0h, np.linalg.inv(T), t_occlusion)
    return _mutual_point_labels(kp0, kp1, p01, ok0, p10, ok1, radius, ignore_radius)


def point_gt_homography(
    kp0: np.ndarray,
    kp1: np.ndarray,
    H_1_from_0: np.ndarray,
    image_size1,
    radius: float = 3.0,
    image_size0=None,
    ignore_radius: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Point GT for a pair related by a homography.

    Args:
        kp0, kp1: (N0, 2), (N1, 2) hloc pixel coordinates.
        H_1_from_0: (3, 3) homography on hloc pixel coordinates.
        image_size1: (W1, H1); kp0 mapped outside image 1 are IGNORE.
        image_size0: optional (W0, H0); if given, kp1 mapped outside image 0 are IGNORE
            (without it only negative coordinates or a flip through infinity are caught).
    Returns:
        gt_matches0 (N0,), gt_matches1 (N1,) int64. A singular or non-finite homography gives
        all IGNORE.
    """
    kp0 = as_points2d(kp0, "kp0")
    kp1 = as_points2d(kp1, "kp1")
    H = np.asarray(H_1_from_0, dtype=np.float64)
    size1 = _as_size(image_size1, "image_size1")
    size0 = (np.inf, np.inf) if image_size0 is None else _as_size(image_size0, "image_size0")
    if not _homography_ok(H):
        return (np.full(kp0.shape[0], IGNORE, np.int64), np.full(kp1.shape[0], IGNORE, np.int64))
    p01, ok0 = warp_homography(kp0, H, size1)
    p10, ok1 = warp_homography(kp1, np.linalg.inv(H), size0)
    return _mutual_point_labels(kp0, kp1, p01, ok0, p10, ok1, radius, ignore_radius)


# ----------------------------------------------------------------------------------------------
# Lines
# ----------------------------------------------------------------------------------------------


def segment_sq_distances(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Squared Euclidean distance of (M, 2) points to (L, 2, 2) segments -> (M, L).

    Distance to the closest point of the segment (degenerate segments act as points).
    Works on x / y planes separately: no (M, L, 2) temporaries.
    """
    ax, ay = segments[:, 0, 0], segments[:, 0, 1]
    abx = segments[:, 1, 0] - ax
    aby = segments[:, 1, 1] - ay
    ab2 = abx * abx + aby * aby
    inv = np.where(ab2 > 0, 1.0 / np.where(ab2 > 0, ab2, 1.0), 0.0)
    dx = points[:, 0, None] - ax[None]
    dy = points[:, 1, None] - ay[None]
    t = np.clip((dx * abx + dy * aby) * inv, 0.0, 1.0)
    dx -= t * abx
    dy -= t * aby
    return dx * dx + dy * dy


def segment_distances(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Euclidean distance of (M, 2) points to (L, 2, 2) segments -> (M, L)."""
    return np.sqrt(segment_sq_distances(points, segments))


def _closeness(
    samples: np.ndarray, ok: np.ndarray, segments: np.ndarray, t_dist: float
) -> np.ndarray:
    """C (La, Lb): per segment of A, the number of valid reprojected samples (La, K, 2)
    closer than ``t_dist`` to each segment of B. Computed in blocks of segments of A."""
    La, K = ok.shape
    Lb = segments.shape[0]
    C = np.zeros((La, Lb), dtype=np.int64)
    if La == 0 or Lb == 0:
        return C
    rows = np.flatnonzero(ok.any(axis=1))
    step = max(1, _BLOCK // max(K * Lb, 1))
    pts = np.nan_to_num(samples)
    for start in range(0, rows.size, step):
        r = rows[start : start + step]
        d2 = segment_sq_distances(pts[r].reshape(-1, 2), segments).reshape(r.size, K, Lb)
        C[r] = ((d2 < t_dist * t_dist) & ok[r][..., None]).sum(axis=1)
    return C


def _sample_lines(lines: np.ndarray, num_samples: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, num_samples)
    return lines[:, None, 0] + s[None, :, None] * (lines[:, None, 1] - lines[:, None, 0])


def _assign_lines(
    ok0: np.ndarray,
    ok1: np.ndarray,
    C_B: np.ndarray,
    C_A: np.ndarray,
    num_samples: int,
    t_overlap: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Labels from per-sample validity (L0, K), (L1, K) and closeness C^B (L0, L1), C^A (L1, L0)."""
    # More than 50 % invalid samples -> IGNORE.
    valid0 = ok0.sum(axis=1) * 2 >= num_samples
    valid1 = ok1.sum(axis=1) * 2 >= num_samples
    m0 = np.where(valid0, UNMATCHED, IGNORE).astype(np.int64)
    m1 = np.where(valid1, UNMATCHED, IGNORE).astype(np.int64)
    if m0.size == 0 or m1.size == 0:
        return m0, m1
    min_count = max(1.0, t_overlap * num_samples)
    allowed = (C_B >= min_count) & (C_A.T >= min_count) & valid0[:, None] & valid1[None, :]
    rows = np.flatnonzero(allowed.any(axis=1))
    cols = np.flatnonzero(allowed.any(axis=0))
    if rows.size == 0:
        return m0, m1
    sub = allowed[np.ix_(rows, cols)]
    # Forbidden pairs cost 0 instead of inf: every partial assignment over allowed pairs extends
    # to a full one at no cost, so the optimum is the same and scipy never sees an infeasible
    # matrix; zero-cost assignments are dropped below.
    product = (C_B[np.ix_(rows, cols)] * C_A.T[np.ix_(rows, cols)]).astype(np.float64)
    cost = np.where(sub, -product, 0.0)
    r, c = linear_sum_assignment(cost)
    keep = sub[r, c]
    i, j = rows[r[keep]], cols[c[keep]]
    m0[i] = j
    m1[j] = i
    return m0, m1


def line_gt_depth(
    lines0: np.ndarray,
    lines1: np.ndarray,
    depth0: np.ndarray,
    depth1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    T_1_from_0: np.ndarray,
    num_samples: int = 10,
    t_occlusion: float = 0.1,
    t_dist: float = 5.0,
    t_overlap: float = 0.2,
    k_convention: str = "colmap",
) -> tuple[np.ndarray, np.ndarray]:
    """Line GT with depth and relative pose (paper Sec. 3.4, defaults from Sec. 4).

    Args:
        lines0, lines1: (L0, 2, 2), (L1, 2, 2) endpoints, hloc pixel coordinates.
        depth0, depth1: z-depth maps (metres) of the two images.
        K0, K1: (3, 3) intrinsics (COLMAP convention unless ``k_convention="hloc"``).
        T_1_from_0: (4, 4) camera-0 to camera-1 transform.
        num_samples: K samples per segment, endpoints included.
        t_occlusion: relative depth tolerance of the occlusion test; None skips the test and
            the requirement of depth at the reprojection.
        t_dist: pixel distance of a reprojected sample to a segment of the other image.
        t_overlap: minimum closeness count as a fraction of K (both directions).
    Returns:
        gt_line_matches0 (L0,), gt_line_matches1 (L1,) int64: index, UNMATCHED or IGNORE.
    """
    lines0 = as_lines2d(lines0, "lines0")
    lines1 = as_lines2d(lines1, "lines1")
    depth0 = _as_depth(depth0, "depth0")
    depth1 = _as_depth(depth1, "depth1")
    K0h = hloc_intrinsics(K0, k_convention)
    K1h = hloc_intrinsics(K1, k_convention)
    T = as_pose(T_1_from_0, "T_1_from_0")
    K = int(num_samples)
    if K < 2:
        raise ValueError(f"num_samples must be >= 2, got {num_samples}")
    L0, L1 = lines0.shape[0], lines1.shape[0]

    s0 = _sample_lines(lines0, K)
    s1 = _sample_lines(lines1, K)
    p01, ok0 = reproject_depth(s0.reshape(-1, 2), depth0, depth1, K0h, K1h, T, t_occlusion)
    p10, ok1 = reproject_depth(
        s1.reshape(-1, 2), depth1, depth0, K1h, K0h, np.linalg.inv(T), t_occlusion
    )
    p01, ok0 = p01.reshape(L0, K, 2), ok0.reshape(L0, K)
    p10, ok1 = p10.reshape(L1, K, 2), ok1.reshape(L1, K)
    C_B = _closeness(p01, ok0, lines1, t_dist)
    C_A = _closeness(p10, ok1, lines0, t_dist)
    return _assign_lines(ok0, ok1, C_B, C_A, K, t_overlap)


def line_gt_homography(
    lines0: np.ndarray,
    lines1: np.ndarray,
    H_1_from_0: np.ndarray,
    image_size0,
    image_size1,
    num_samples: int = 10,
    t_dist: float = 5.0,
    t_overlap: float = 0.2,
) -> tuple[np.ndarray, np.ndarray]:
    """Line GT for a pair related by a homography (no occlusion term).

    Samples mapped outside the other image (``image_size`` = (W, H)) or across the line at
    infinity are invalid. A singular or non-finite homography gives all IGNORE.
    Returns gt_line_matches0 (L0,), gt_line_matches1 (L1,) int64.
    """
    lines0 = as_lines2d(lines0, "lines0")
    lines1 = as_lines2d(lines1, "lines1")
    H = np.asarray(H_1_from_0, dtype=np.float64)
    size0 = _as_size(image_size0, "image_size0")
    size1 = _as_size(image_size1, "image_size1")
    K = int(num_samples)
    if K < 2:
        raise ValueError(f"num_samples must be >= 2, got {num_samples}")
    L0, L1 = lines0.shape[0], lines1.shape[0]
    if not _homography_ok(H):
        return np.full(L0, IGNORE, np.int64), np.full(L1, IGNORE, np.int64)
    s0 = _sample_lines(lines0, K).reshape(-1, 2)
    s1 = _sample_lines(lines1, K).reshape(-1, 2)
    # Samples must also lie in their own image to count.
    p01, ok0 = warp_homography(s0, H, size1)
    p10, ok1 = warp_homography(s1, np.linalg.inv(H), size0)
    ok0 &= _inside(s0, size0)
    ok1 &= _inside(s1, size1)
    p01, ok0 = p01.reshape(L0, K, 2), ok0.reshape(L0, K)
    p10, ok1 = p10.reshape(L1, K, 2), ok1.reshape(L1, K)
    C_B = _closeness(p01, ok0, lines1, t_dist)
    C_A = _closeness(p10, ok1, lines0, t_dist)
    return _assign_lines(ok0, ok1, C_B, C_A, K, t_overlap)


# ----------------------------------------------------------------------------------------------
# FeatureDict pairs
# ----------------------------------------------------------------------------------------------


def pair_gt_depth(
    features0: dict,
    features1: dict,
    depth0: np.ndarray,
    depth1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    T_1_from_0: np.ndarray,
    radius: float = 3.0,
    num_samples: int = 10,
    t_occlusion: float = 0.1,
    t_dist: float = 5.0,
    t_overlap: float = 0.2,
    k_convention: str = "colmap",
) -> dict[str, np.ndarray]:
    """Point and line GT for two FeatureDicts (``keypoints`` (N, 2), ``lines`` (L, 2, 2)).

    Returns ``gt_matches0`` (N0,), ``gt_matches1`` (N1,), ``gt_line_matches0`` (L0,),
    ``gt_line_matches1`` (L1,), all int64 labels. Missing ``lines`` count as no lines.
    """
    gt0, gt1 = point_gt_depth(
        features0["keypoints"], features1["keypoints"], depth0, depth1, K0, K1, T_1_from_0,
        radius=radius, k_convention=k_convention,
    )
    lgt0, lgt1 = line_gt_depth(
        features0.get("lines", np.zeros((0, 2, 2))), features1.get("lines", np.zeros((0, 2, 2))),
        depth0, depth1, K0, K1, T_1_from_0, num_samples=num_samples, t_occlusion=t_occlusion,
        t_dist=t_dist, t_overlap=t_overlap, k_convention=k_convention,
    )
    return {
        "gt_matches0": gt0,
        "gt_matches1": gt1,
        "gt_line_matches0": lgt0,
        "gt_line_matches1": lgt1,
    }
