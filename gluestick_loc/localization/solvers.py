"""Minimal absolute-pose solvers from points and lines (PoseLib) with cheirality filtering.

Conventions
-----------
* Poses map world to camera: ``x_cam = R @ X_world + t``.
* 2D points enter the solvers as unit bearing vectors in the camera frame (from normalised,
  undistorted image coordinates).
* 2D lines enter as normalised homogeneous lines in calibrated coordinates: the cross product of
  the two homogeneous endpoints, scaled to unit norm.
* 3D lines enter as a point ``X`` (the first endpoint) plus a unit direction ``V``; the second
  endpoint is kept for the cheirality test.

PoseLib's ``p3p`` already drops solutions behind the camera, its line solvers do not, so every
solver here returns only the hypotheses that see all sampled structure in front of the camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np
import poselib

# Below this sine of the angle between the rays to the two endpoints of a 3D line, the camera
# centre lies (numerically) on the line: the viewing plane is undefined.
MIN_VIEWING_PLANE_SINE = 1e-6


@dataclass(frozen=True)
class SolverSpec:
    """A minimal solver: how many points and lines one sample needs."""

    name: str
    num_points: int
    num_lines: int


SOLVER_SPECS: dict[str, SolverSpec] = {
    "p3p": SolverSpec("p3p", 3, 0),
    "p2p1l": SolverSpec("p2p1l", 2, 1),
    "p1p2l": SolverSpec("p1p2l", 1, 2),
    "p3l": SolverSpec("p3l", 0, 3),
}


def bearings_from_normalized(xn: np.ndarray) -> np.ndarray:
    """(N,2) normalised image coordinates -> (N,3) unit bearing vectors."""
    xh = np.concatenate([xn, np.ones_like(xn[:, :1])], axis=1)
    return xh / np.linalg.norm(xh, axis=1, keepdims=True)


def homogeneous_lines_from_normalized(segments: np.ndarray) -> np.ndarray:
    """(M,2,2) normalised segment endpoints -> (M,3) unit homogeneous lines l (l . [x, y, 1] = 0).

    Degenerate segments (coincident endpoints) give a zero vector; callers drop those first.
    """
    p1 = np.concatenate([segments[:, 0], np.ones_like(segments[:, 0, :1])], axis=1)
    p2 = np.concatenate([segments[:, 1], np.ones_like(segments[:, 1, :1])], axis=1)
    lines = np.cross(p1, p2)
    norm = np.linalg.norm(lines, axis=1, keepdims=True)
    return lines / np.maximum(norm, 1e-300)


def point_direction_from_endpoints(lines3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M,2,3) 3D endpoints -> point X (M,3) = first endpoint, unit direction V (M,3)."""
    d = lines3d[:, 1] - lines3d[:, 0]
    return lines3d[:, 0].copy(), d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)


def poses_to_arrays(poses: list) -> tuple[np.ndarray, np.ndarray]:
    """List of ``poselib.CameraPose`` -> R (H,3,3), t (H,3), dropping non-finite solutions."""
    if not poses:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    Rt = np.array([p.Rt for p in poses], dtype=np.float64)  # (H,3,4): one binding call per pose
    Rt = Rt[np.isfinite(Rt).all(axis=(1, 2))]
    return Rt[:, :, :3], Rt[:, :, 3]


def _in_front(Y: np.ndarray, P: int, L: int) -> np.ndarray:
    """(H,) bool of camera-frame structure Y (H,3,P+2L) = P points, then the L lines' first and
    L second endpoints: every depth positive and every line's viewing plane well defined."""
    ok = (Y[:, 2] > 0).all(axis=1)
    if L:
        a, b = Y[:, :, P : P + L], Y[:, :, P + L :]
        n2 = (
            (a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]) ** 2
            + (a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]) ** 2
            + (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) ** 2
        )  # |a x b|^2 without np.cross's axis juggling (hot path)
        ab2 = (a * a).sum(axis=1) * (b * b).sum(axis=1)
        ok &= (n2 > MIN_VIEWING_PLANE_SINE**2 * ab2).all(axis=1)
    return ok


def cheirality_mask(
    R: np.ndarray,
    t: np.ndarray,
    points3d: np.ndarray | None = None,
    lines3d: np.ndarray | None = None,
) -> np.ndarray:
    """Which hypotheses see the given structure in front of the camera.

    Args:
        R: (H,3,3), t: (H,3) world-to-camera hypotheses.
        points3d: (P,3) world points that must have positive depth.
        lines3d: (L,2,3) world segments whose two endpoints must have positive depth and whose
            viewing plane (camera centre + line) must be well defined.
    Returns:
        (H,) bool.
    """
    P = 0 if points3d is None else len(points3d)
    L = 0 if lines3d is None else len(lines3d)
    if P + L == 0:
        return np.ones(len(R), dtype=bool)
    parts = ([points3d] if P else []) + ([lines3d[:, 0], lines3d[:, 1]] if L else [])
    Y = R @ np.concatenate(parts).T + t[:, :, None]  # (H,3,P+2L), one product for all
    return _in_front(Y, P, L)


@dataclass
class SolverInputs:
    """Per-correspondence solver inputs, precomputed once per query.

    bearings (N,3), points3d (N,3), lines2d_h (M,3) unit homogeneous lines in calibrated
    coordinates, lines3d (M,2,3) endpoints, line_X (M,3), line_V (M,3).
    """

    bearings: np.ndarray
    points3d: np.ndarray
    lines2d_h: np.ndarray
    lines3d: np.ndarray
    line_X: np.ndarray
    line_V: np.ndarray


def _p3p(s: SolverInputs, ip: np.ndarray, il: np.ndarray) -> list:
    return poselib.p3p(s.bearings[ip], s.points3d[ip])


def _p2p1l(s: SolverInputs, ip: np.ndarray, il: np.ndarray) -> list:
    return poselib.p2p1ll(s.bearings[ip], s.points3d[ip], s.lines2d_h[il], s.line_X[il], s.line_V[il])


def _p1p2l(s: SolverInputs, ip: np.ndarray, il: np.ndarray) -> list:
    return poselib.p1p2ll(s.bearings[ip], s.points3d[ip], s.lines2d_h[il], s.line_X[il], s.line_V[il])


def _p3l(s: SolverInputs, ip: np.ndarray, il: np.ndarray) -> list:
    return poselib.p3ll(s.lines2d_h[il], s.line_X[il], s.line_V[il])


_SOLVER_FNS: dict[str, Callable[[SolverInputs, np.ndarray, np.ndarray], list]] = {
    "p3p": _p3p,
    "p2p1l": _p2p1l,
    "p1p2l": _p1p2l,
    "p3l": _p3l,
}


def solve_minimal(
    name: str, inputs: SolverInputs, point_idx: np.ndarray, line_idx: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Run one minimal solver on a sample and keep the physically valid hypotheses.

    Args:
        name: one of ``SOLVER_SPECS``.
        inputs: precomputed per-correspondence inputs.
        point_idx: (k_p,) indices into the points; line_idx: (k_l,) indices into the lines.
    Returns:
        R (H,3,3), t (H,3) world-to-camera hypotheses, H <= 8, all passing the cheirality test
        on the sampled points and lines.
    """
    R, t = poses_to_arrays(_SOLVER_FNS[name](inputs, point_idx, line_idx))
    if len(R) == 0 or name == "p3p":
        return R, t  # PoseLib's P3P only returns solutions with positive depths already
    ok = cheirality_mask(
        R,
        t,
        inputs.points3d[point_idx] if len(point_idx) else None,
        inputs.lines3d[line_idx] if len(line_idx) else None,
    )
    return R[ok], t[ok]


def sample_distinct(rng: np.random.Generator, n: int, k: int, m: int) -> np.ndarray:
    """(m, k) indices in [0, n), distinct within each row: m minimal samples at once.

    Rows with a repeated index are redrawn (rejection, as for one sample); for k <= 3 and
    n >> k few rows need it. k > n is a caller error.
    """
    if k > n:
        raise ValueError(f"cannot draw {k} distinct indices from {n}")
    out = rng.integers(0, n, size=(m, k))
    if k < 2:
        return out
    while True:
        s = np.sort(out, axis=1)
        bad = np.flatnonzero((s[:, 1:] == s[:, :-1]).any(axis=1))
        if not len(bad):
            return out
        out[bad] = rng.integers(0, n, size=(len(bad), k))


def solve_minimal_batch(
    name: str, inputs: SolverInputs, point_idx: np.ndarray, line_idx: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``solve_minimal`` for m samples at once: point_idx (m, k_p), line_idx (m, k_l).

    One PoseLib call per sample (the solvers themselves), then one array conversion and one
    vectorised cheirality test for all hypotheses. Returns R (H,3,3), t (H,3), H <= 8 m.
    """
    m = max(len(point_idx), len(line_idx))
    # gather every sample's inputs once; the loop hands PoseLib views
    x, X = inputs.bearings[point_idx], inputs.points3d[point_idx]  # (m, k_p, 3)
    l, lX, lV = inputs.lines2d_h[line_idx], inputs.line_X[line_idx], inputs.line_V[line_idx]  # (m, k_l, 3)
    if name == "p3p":
        sols = [poselib.p3p(x[i], X[i]) for i in range(m)]
    elif name == "p2p1l":
        sols = [poselib.p2p1ll(x[i], X[i], l[i], lX[i], lV[i]) for i in range(m)]
    elif name == "p1p2l":
        sols = [poselib.p1p2ll(x[i], X[i], l[i], lX[i], lV[i]) for i in range(m)]
    elif name == "p3l":
        sols = [poselib.p3ll(l[i], lX[i], lV[i]) for i in range(m)]
    else:
        raise ValueError(f"unknown solver {name!r}; valid: {list(SOLVER_SPECS)}")
    owner = [i for i, ps in enumerate(sols) for _ in ps]
    poses = [p for ps in sols for p in ps]
    if not poses:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    Rt = np.array([p.Rt for p in poses], dtype=np.float64)  # (H,3,4)
    owner = np.asarray(owner)
    ok = np.isfinite(Rt).all(axis=(1, 2))
    R, t = Rt[:, :, :3], Rt[:, :, 3]
    if name != "p3p":  # PoseLib's P3P only returns solutions with positive depths already
        ok &= cheirality_mask_per_hypothesis(
            R, t,
            inputs.points3d[point_idx[owner]] if point_idx.shape[1] else None,
            inputs.lines3d[line_idx[owner]] if line_idx.shape[1] else None,
        )
    return R[ok], t[ok]


def cheirality_mask_per_hypothesis(
    R: np.ndarray, t: np.ndarray, points3d: np.ndarray | None = None, lines3d: np.ndarray | None = None
) -> np.ndarray:
    """``cheirality_mask`` where every hypothesis has its own structure.

    points3d (H,P,3), lines3d (H,L,2,3) -> (H,) bool.
    """
    P = 0 if points3d is None else points3d.shape[1]
    L = 0 if lines3d is None else lines3d.shape[1]
    if P + L == 0:
        return np.ones(len(R), dtype=bool)
    parts = ([points3d] if P else []) + ([lines3d[:, :, 0], lines3d[:, :, 1]] if L else [])
    # A degenerate minimal sample can yield a non-finite pose; every comparison with NaN is
    # False, so such a hypothesis is rejected here, and numpy's warning about it is noise.
    with np.errstate(invalid="ignore", over="ignore"):
        Y = np.einsum("hij,hkj->hik", R, np.concatenate(parts, axis=1)) + t[:, :, None]  # (H,3,P+2L)
        return _in_front(Y, P, L)


@lru_cache(maxsize=1)
def _libc():
    import ctypes
    import ctypes.util

    for name in (None, ctypes.util.find_library("c"), "ucrtbase", "msvcrt"):
        try:
            lib = ctypes.CDLL(name)
            lib.srand  # noqa: B018  (raises when the symbol is missing)
            return lib
        except (OSError, AttributeError, TypeError):
            continue
    return None


def seed_c_rand(seed: int) -> bool:
    """Seed the C library's ``rand()`` (process-wide), which PoseLib's re3q3-based line solvers
    draw from. False where no C library could be reached (results then stay correct but may
    differ by a few ulp between a resumed and an uninterrupted run)."""
    lib = _libc()
    if lib is None:
        return False
    lib.srand(int(seed) & 0xFFFFFFFF)
    return True
