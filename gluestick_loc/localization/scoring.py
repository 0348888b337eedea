"""Vectorised reprojection errors and truncated MSAC scoring for point and line correspondences.

All errors are squared and in pixels of an undistorted pinhole camera with intrinsics
``(fx, fy, cx, cy)``; observations are passed as normalised image coordinates
``((u - cx) / fx, (v - cy) / fy)`` so the pixel convention (COLMAP, centres at +0.5) only matters
where those were computed. Hypotheses are world-to-camera: ``x_cam = R @ X + t``.

* Point error: squared distance between the observed and the projected point.
* Line error: sum over the two observed 2D endpoints of the squared perpendicular distance to the
  projection of the infinite 3D line through the two 3D endpoints.

A correspondence whose structure is behind the camera (a point with depth <= 0, a line with an
endpoint at depth <= 0, or a line whose viewing plane through the camera centre is undefined)
gets an infinite error, i.e. it is an outlier and costs the full truncation value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .solvers import MIN_VIEWING_PLANE_SINE


@dataclass
class ScoringData:
    """Observations and structure, precomputed once per query.

    xn: (N,2) normalised point observations; X: (N,3) world points.
    ln: (M,2,2) normalised 2D segment endpoints; L: (M,2,3) world 3D segment endpoints.
    focal: (fx, fy) in pixels.
    """

    xn: np.ndarray
    X: np.ndarray
    ln: np.ndarray
    L: np.ndarray
    focal: tuple[float, float]

    def __post_init__(self) -> None:
        # Transposed, contiguous copies: one (H,3,3) @ (3,K) product transforms all points
        # for all hypotheses, and per-coordinate rows are contiguous for the arithmetic.
        self._XT = np.ascontiguousarray(self.X.T)
        self._AT = np.ascontiguousarray(self.L[:, 0].T)
        self._BT = np.ascontiguousarray(self.L[:, 1].T)
        self._xu, self._xv = (np.ascontiguousarray(c) for c in self.xn.T)
        self._q1 = tuple(np.ascontiguousarray(c) for c in self.ln[:, 0].T)
        self._q2 = tuple(np.ascontiguousarray(c) for c in self.ln[:, 1].T)


def _transform(R: np.ndarray, t: np.ndarray, XT: np.ndarray) -> np.ndarray:
    """R (H,3,3), t (H,3), XT (3,N) -> R @ X + t (H,3,N) as one (3H,3) @ (3,N) product (numpy's
    stacked matmul runs H tiny products instead). t is added in place: a second (H,3,N)
    temporary of this size costs more than the product (page faults on every call)."""
    Y = (R.reshape(-1, 3) @ XT).reshape(len(R), 3, -1)
    Y += t[:, :, None]
    return Y


def point_errors(R: np.ndarray, t: np.ndarray, data: ScoringData) -> np.ndarray:
    """Squared point reprojection errors in pixels, (H,N) (a view into one work array); inf
    behind the camera.

    Every step works in place on the transformed coordinates: the hot loop otherwise allocates
    a dozen (H,N) temporaries per call, and where the allocator hands such blocks back to the
    system each one costs page faults again (seen as ~40 % of the low-inlier RANSAC time).
    The arithmetic and its order are those of ``fx * (x / z - u)``, so the bits are unchanged.
    """
    if len(data.X) == 0:
        return np.zeros((len(R), 0))
    Y = _transform(R, t, data._XT)  # (H,3,N) camera coordinates
    x, y, z = Y[:, 0], Y[:, 1], Y[:, 2]
    behind = ~(z > 0)  # NaN depths too
    fx, fy = data.focal
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(1.0, z, out=z)  # 1 / z
        x *= z
        x -= data._xu
        x *= fx  # du
        y *= z
        y -= data._xv
        y *= fy  # dv
        x *= x
        y *= y
        x += y  # du^2 + dv^2
    x[behind] = np.inf
    return x


def line_errors(R: np.ndarray, t: np.ndarray, data: ScoringData) -> np.ndarray:
    """Summed squared endpoint-to-projected-line distances in pixels, (H,M); inf if invalid.

    Computed in one preallocated work array, in the order of the formulas in the comments
    (same bits; see ``point_errors`` for why the temporaries matter).
    """
    if len(data.L) == 0:
        return np.zeros((len(R), 0))
    a = _transform(R, t, data._AT)  # (H,3,M)
    b = _transform(R, t, data._BT)
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    nx, ny, nz, n2, ab2, s2, w1, w2 = np.empty((8, *ax.shape))
    # Normal of the viewing plane in camera coordinates, n = a x b. It is the image line in
    # calibrated coordinates; K^-T maps it to pixels, whose first two entries are (n0 / fx, n1 / fy).
    np.multiply(ay, bz, out=nx)
    nx -= np.multiply(az, by, out=w1)
    np.multiply(az, bx, out=ny)
    ny -= np.multiply(ax, bz, out=w1)
    np.multiply(ax, by, out=nz)
    nz -= np.multiply(ay, bx, out=w1)
    # n2 = |n|^2, ab2 = |a|^2 |b|^2
    np.multiply(nx, nx, out=n2)
    n2 += np.multiply(ny, ny, out=w1)
    n2 += np.multiply(nz, nz, out=w1)
    np.multiply(ax, ax, out=ab2)
    ab2 += np.multiply(ay, ay, out=w1)
    ab2 += np.multiply(az, az, out=w1)
    np.multiply(bx, bx, out=w2)
    w2 += np.multiply(by, by, out=w1)
    w2 += np.multiply(bz, bz, out=w1)
    ab2 *= w2
    ab2 *= MIN_VIEWING_PLANE_SINE**2
    valid = (az > 0) & (bz > 0) & (n2 > ab2)
    fx, fy = data.focal
    # s2 = (nx / fx)^2 + (ny / fy)^2
    np.divide(nx, fx, out=s2)
    s2 *= s2
    np.divide(ny, fy, out=w1)
    w1 *= w1
    s2 += w1
    valid &= s2 > 0
    (q1u, q1v), (q2u, q2v) = data._q1, data._q2
    # e1 = n . (q1, 1), e2 = n . (q2, 1); err = (e1^2 + e2^2) / s2
    e1, e2 = w1, n2  # n2 and ab2 are no longer needed
    np.multiply(nx, q1u, out=e1)
    e1 += np.multiply(ny, q1v, out=w2)
    e1 += nz
    np.multiply(nx, q2u, out=e2)
    e2 += np.multiply(ny, q2v, out=ab2)
    e2 += nz
    e1 *= e1
    e2 *= e2
    e1 += e2
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 /= s2
    e1[~valid] = np.inf
    return e1


@dataclass(frozen=True)
class MsacParams:
    """Truncated MSAC settings: thresholds in pixels, per-type weights."""

    point_threshold: float = 5.0
    line_threshold: float = 5.0
    point_weight: float = 1.0
    line_weight: float = 1.0


def msac_costs(
    point_err: np.ndarray, line_err: np.ndarray, params: MsacParams
) -> np.ndarray:
    """Truncated MSAC cost per hypothesis (lower is better), (H,).

    cost = w_p * sum_i min(e_i, tau_p^2) + w_l * sum_j min(e_j, tau_l^2), errors squared pixels.
    """
    tp2 = params.point_threshold**2
    tl2 = params.line_threshold**2
    cost = params.point_weight * np.minimum(point_err, tp2).sum(axis=1)
    cost = cost + params.line_weight * np.minimum(line_err, tl2).sum(axis=1)
    return cost


def best_hypothesis(
    R: np.ndarray, t: np.ndarray, data: ScoringData, params: MsacParams, bound: float = np.inf
) -> tuple[int, float, np.ndarray, np.ndarray] | None:
    """The lowest-cost hypothesis if it beats ``bound``, else None.

    Exact early exit: both per-type MSAC terms are non-negative, so hypotheses whose first
    term alone reaches ``bound`` cannot win and skip the second. The type that can contribute
    more (weight * count * threshold^2) goes first since it prunes more.

    Returns:
        (index into R, cost, point errors (N,), line errors (M,)) or None.
    """
    tp2, tl2 = params.point_threshold**2, params.line_threshold**2
    points_first = params.point_weight * len(data.X) * tp2 >= params.line_weight * len(data.L) * tl2
    first, second = (point_errors, line_errors) if points_first else (line_errors, point_errors)
    (w1, th1), (w2, th2) = ((params.point_weight, tp2), (params.line_weight, tl2))[:: 1 if points_first else -1]
    e1 = first(R, t, data)
    c1 = w1 * np.minimum(e1, th1).sum(axis=1)
    keep = np.flatnonzero(c1 < bound)
    if len(keep) == 0:
        return None
    e2 = second(R[keep], t[keep], data)
    cost = c1[keep] + w2 * np.minimum(e2, th2).sum(axis=1)
    j = int(np.argmin(cost))
    if not cost[j] < bound:
        return None
    e1j, e2j = e1[keep[j]], e2[j]
    pe, le = (e1j, e2j) if points_first else (e2j, e1j)
    return int(keep[j]), float(cost[j]), pe, le


def inlier_masks(
    point_err: np.ndarray, line_err: np.ndarray, params: MsacParams
) -> tuple[np.ndarray, np.ndarray]:
    """Inliers of one hypothesis: errors (N,), (M,) -> bool masks (N,), (M,)."""
    return point_err <= params.point_threshold**2, line_err <= params.line_threshold**2


def score_poses(
    R: np.ndarray, t: np.ndarray, data: ScoringData, params: MsacParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Score H hypotheses at once.

    Returns:
        costs (H,), point errors (H,N), line errors (H,M) (squared pixels).
    """
    pe = point_errors(R, t, data)
    le = line_errors(R, t, data)
    return msac_costs(pe, le, params), pe, le
