"""A homography from point *and* line matches, for pairs with too few points for a fundamental matrix.

A point match ``x0 -> x1`` gives two linear equations on H (``x1 x (H x0) = 0``); a line match
gives two as well: both endpoints of the image-0 segment, mapped by H, lie on the image-1
segment's infinite line (``l1^T H p = 0``). Four matches of either kind fix H, so a pair with six
point matches and forty line matches can still be verified: the line matches that agree with
the homography that most matches agree with are the consistent ones. A homography is the right
model for a planar scene or a camera that mostly rotates; for a 3D scene with few points it
keeps the matches of its dominant plane.

Coordinates: pixels of each image (any one convention for both). The RANSAC draws
``num_hypotheses`` minimal samples of 4 at once (seeded), solves them by a batched DLT in
Hartley-normalised coordinates, scores every hypothesis against every match in one broadcast
(point transfer error, line endpoint-to-line distances, both <= ``max_error`` px), and refits the
best on its inliers.
"""

from __future__ import annotations

import numpy as np


def _normaliser(pts: np.ndarray) -> np.ndarray:
    """(3, 3) similarity taking ``pts`` (K, 2) to zero mean and mean distance sqrt(2)."""
    c = pts.mean(0)
    d = np.sqrt(((pts - c) ** 2).sum(1)).mean()
    s = np.sqrt(2.0) / max(d, 1e-12)
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def _h(p: np.ndarray) -> np.ndarray:
    return np.concatenate([p, np.ones_like(p[..., :1])], axis=-1)


def _rows(x0: np.ndarray, x1: np.ndarray, s0: np.ndarray, l1: np.ndarray) -> np.ndarray:
    """DLT rows (2 per match) in normalised coordinates: points x0, x1 (P, 3); line matches as
    segment endpoints s0 (L, 2, 3) and the partner's line l1 (L, 3). Returns (2P + 2L, 9)."""
    z = np.zeros_like(x0)
    pts = np.stack([np.concatenate([z, -x0, x1[:, 1:2] * x0], 1),
                    np.concatenate([x0, z, -x1[:, 0:1] * x0], 1)], 1).reshape(-1, 9)
    lines = (l1[:, None, :, None] * s0[:, :, None, :]).reshape(-1, 9)  # kron(l1, p) per endpoint
    return np.concatenate([pts, lines], 0)


def _errors(H: np.ndarray, x0: np.ndarray, x1: np.ndarray, s0: np.ndarray, l1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point transfer errors (N, P) and the larger endpoint-to-line distance of each line match
    (N, L) for hypotheses H (N, 3, 3); pixel coordinates, l1 with unit normals."""
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.einsum("nij,pj->npi", H, x0)
        ep = np.linalg.norm(q[..., :2] / q[..., 2:3] - x1[None, :, :2], axis=-1)
        m = np.einsum("nij,lej->nlei", H, s0)  # (N, L, 2, 3) mapped endpoints
        d = np.abs(np.einsum("nlei,li->nle", m / m[..., 2:3], l1)).max(-1)
    return np.nan_to_num(ep, nan=np.inf), np.nan_to_num(d, nan=np.inf)


def _solve(rows: np.ndarray) -> np.ndarray:
    """Null vectors of stacked DLT systems (..., R, 9) -> (..., 3, 3)."""
    _, _, vt = np.linalg.svd(rows)
    return vt[..., -1, :].reshape(*rows.shape[:-2], 3, 3)


def joint_homography(kp0: np.ndarray, kp1: np.ndarray, seg0: np.ndarray, seg1: np.ndarray, max_error: float = 2.0,
                     num_hypotheses: int = 500, seed: int = 0) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """H (3, 3) with ``x1 ~ H x0`` from matched points kp0, kp1 (P, 2) and matched segments seg0,
    seg1 (L, 2, 2); returns (H, point inlier mask (P,), line inlier mask (L,)), or (None, all
    False, all False) with fewer than 4 matches or no non-degenerate hypothesis. A line inlier
    has both mapped endpoints within ``max_error`` px of the partner's line (the caller checks
    overlap, e.g. :func:`gluestick_loc.verification.homography_line_agreement`)."""
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    seg0 = np.asarray(seg0, np.float64).reshape(-1, 2, 2)
    seg1 = np.asarray(seg1, np.float64).reshape(-1, 2, 2)
    P, L = len(kp0), len(seg0)
    none = (None, np.zeros(P, bool), np.zeros(L, bool))
    if P + L < 4:
        return none
    T0 = _normaliser(np.concatenate([kp0, seg0.reshape(-1, 2)]))
    T1 = _normaliser(np.concatenate([kp1, seg1.reshape(-1, 2)]))
    x0, x1 = _h(kp0) @ T0.T, _h(kp1) @ T1.T
    s0n = _h(seg0) @ T0.T
    a1, b1 = _h(seg1[:, 0]) @ T1.T, _h(seg1[:, 1]) @ T1.T
    l1n = np.cross(a1, b1)
    l1n /= np.maximum(np.linalg.norm(l1n[:, :2], axis=1, keepdims=True), 1e-12)
    rows = _rows(x0, x1, s0n, l1n).reshape(P + L, 2, 9)  # match k -> rows[k]
    rng = np.random.default_rng(seed)
    samples = np.argsort(rng.random((num_hypotheses, P + L)), axis=1)[:, :4]  # 4 distinct matches
    Hn = _solve(rows[samples].reshape(num_hypotheses, 8, 9))
    H = np.linalg.inv(T1)[None] @ Hn @ T0[None]
    ok = np.abs(np.linalg.det(H)) > 1e-12 * np.abs(H).max(axis=(1, 2)) ** 3
    if not ok.any():
        return none
    H = H[ok]
    s0 = _h(seg0)
    l1 = np.cross(_h(seg1[:, 0]), _h(seg1[:, 1]))
    l1 /= np.maximum(np.linalg.norm(l1[:, :2], axis=1, keepdims=True), 1e-12)
    ep, el = _errors(H, _h(kp0), kp1, s0, l1)
    count = (ep <= max_error).sum(1) + (el <= max_error).sum(1)
    best = int(np.argmax(count))
    in_p, in_l = ep[best] <= max_error, el[best] <= max_error
    if in_p.sum() + in_l.sum() >= 4:  # refit on the inliers, kept if it does not lose any
        sel = np.concatenate([np.flatnonzero(in_p), P + np.flatnonzero(in_l)])
        Hr = np.linalg.inv(T1) @ _solve(rows[sel].reshape(-1, 9)) @ T0
        ep_r, el_r = _errors(Hr[None], _h(kp0), kp1, s0, l1)
        if (ep_r[0] <= max_error).sum() + (el_r[0] <= max_error).sum() >= in_p.sum() + in_l.sum():
            H, in_p, in_l = Hr[None], ep_r[0] <= max_error, el_r[0] <= max_error
            best = 0
    return H[best] / H[best][2, 2] if abs(H[best][2, 2]) > 1e-12 else H[best], in_p, in_l
