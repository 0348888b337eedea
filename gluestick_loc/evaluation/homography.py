"""Evaluation 2: homography estimation on real photos warped by known homographies (HPatches protocol).

Data. Each landmark photo (``tests/data/sacre_coeur/*.jpg``, downscaled so its longer side is
``max_size`` px) is image 0; image 1 is a synthetic view of it: image 0 warped by a random
homography, then photometrically changed. The warps are a FIXED set: warp ``k`` of photo ``i``
(photos in sorted file-name order) is drawn from ``numpy.random.default_rng([seed, i, k])`` by
:func:`sample_homography`, so the pairs only change with ``seed``:

* image 1 has the size of image 0 and is fully covered by it (no black borders, as HPatches
  viewpoint sequences): its four corners map into image 0 onto a quadrilateral obtained from the
  image rectangle by a scale ``s ~ U(0.6, 0.95)``, a rotation ``U(-25, 25)`` deg about the centre,
  an independent shift of every corner by ``U(-0.08, 0.08)`` of the image size (perspective), and
  a translation that keeps the quadrilateral inside image 0 (drawn uniformly in the free range);
* photometric change (:func:`photometric_change`): contrast ``U(0.7, 1.3)``, brightness
  ``U(-30, 30)`` grey levels, gamma ``U(0.7, 1.4)``, Gaussian blur sigma ``U(0, 1.2)`` and
  Gaussian noise sigma ``U(0, 4)`` grey levels, from the same generator;
* rotated pairs additionally turn image 1 by ``k`` quarter turns (``np.rot90``; photo ``i`` gets
  ``k = 1 + i % 3``, i.e. 90, 180 or 270 deg), to measure the rotation-robust matching option.

Coordinates are hloc pixels (pixel centres at integers) in both images; ``H_1_from_0`` maps
image-0 pixels to image-1 pixels (``cv2.warpPerspective`` uses the same convention).

Estimation. Points only: OpenCV ``findHomography`` (RANSAC, 3 px) -- row ``points (OpenCV)`` --
and the point+line RANSAC below fed with points only (row ``points``); rows ``keypoints`` and
``keypoints+lines`` leave the junction nodes out of the points
(:attr:`~gluestick_loc.api.TwoViewMatches.keypoint_matches`; a junction still counts through its
lines). Lines, and points + lines: :func:`ransac_homography`, a LO-free MSAC over a normalised DLT in which a point correspondence
gives the two usual rows and a line correspondence gives two point-on-line rows (both endpoints
of the image-0 segment must map onto the infinite image-1 line, ``l1^T H x0 = 0``), so any 4
features (points or lines) form a minimal sample. Residuals: forward transfer distance (points)
and the larger distance of the two mapped endpoints to the image-1 line (lines); the final model
is the least-squares DLT over the inliers, re-estimated twice. Segments enter with their sub-pixel
LSD endpoints (``orig_lines``, :func:`~.matching.matched_segments`).

Metrics. Mean distance between the four image-0 corners mapped by the estimate and by the GT
(inf on failure), AUC of its cumulative curve at 3/5/10 px (:func:`~.matching.error_auc`);
point and line precision/recall against the exact GT (:mod:`gluestick_loc.gt`, point radius
3 px) averaged over pairs, and the pooled line AP.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from .. import gt as gtlib
from .matching import (MatchRecord, error_auc, line_lengths, matched_segments,
                       msac)

AUC_THRESHOLDS = (3.0, 5.0, 10.0)
VARIANTS = ("points", "lines", "points+lines", "points (OpenCV)", "keypoints", "keypoints+lines")


# ----------------------------------------------------------------------------------------------
# Data: fixed warps
# ----------------------------------------------------------------------------------------------


def image_corners(size_wh) -> np.ndarray:
    """(4, 2) corners of the pixel area of an image (W, H) in hloc coordinates."""
    w, h = float(size_wh[0]), float(size_wh[1])
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])


def sample_homography(rng: np.random.Generator, size_wh, scale=(0.6, 0.95), max_angle_deg: float = 25.0,
                      perspective: float = 0.08, max_tries: int = 50) -> np.ndarray:
    """H_1_from_0 (3, 3) of a view fully covered by image 0 (see the module docstring).

    Both images have size ``size_wh`` = (W, H). The quadrilateral is drawn again (same
    generator) when it does not fit inside image 0; after ``max_tries`` the scale is shrunk.
    """
    w, h = float(size_wh[0]), float(size_wh[1])
    corners = image_corners((w, h))
    centre = np.array([(w - 1) / 2, (h - 1) / 2])
    lo, hi = np.array([-0.5, -0.5]), np.array([w - 0.5, h - 0.5])
    for attempt in range(max_tries + 1):
        s = rng.uniform(*scale) * (0.97 ** max(0, attempt - max_tries + 10))
        a = np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg))
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        quad = centre + s * (corners - centre) @ R.T
        quad = quad + rng.uniform(-perspective, perspective, (4, 2)) * np.array([w, h])
        free_lo, free_hi = lo - quad.min(0), hi - quad.max(0)
        if np.all(free_lo <= free_hi):
            quad = quad + rng.uniform(free_lo, free_hi)
            H_0_from_1 = cv2.getPerspectiveTransform(corners.astype(np.float32), quad.astype(np.float32))
            return np.linalg.inv(H_0_from_1.astype(np.float64))
    # Unreachable for the default ranges: fall back to a central zoom by 1 / scale[0].
    z = 1.0 / scale[0]
    return np.array([[z, 0, (1 - z) * centre[0]], [0, z, (1 - z) * centre[1]], [0, 0, 1.0]])


def photometric_change(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Contrast, brightness, gamma, blur and noise (ranges in the module docstring); uint8 in and out."""
    img = image.astype(np.float32)
    img = (img - 127.5) * rng.uniform(0.7, 1.3) + 127.5 + rng.uniform(-30, 30)
    img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** rng.uniform(0.7, 1.4)
    sigma = rng.uniform(0.0, 1.2)
    if sigma > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img = img + rng.normal(0.0, rng.uniform(0.0, 4.0), img.shape).astype(np.float32)
    return (np.clip(img, 0, 255) + 0.5).astype(np.uint8)


def rot90_matrix(k: int, size_wh) -> tuple[np.ndarray, tuple[int, int]]:
    """3x3 map of hloc pixels of an image (W, H) to those of ``np.rot90(image, k)``, and the new size."""
    w, h = int(size_wh[0]), int(size_wh[1])
    M = np.eye(3)
    for _ in range(k % 4):
        # np.rot90 (counter-clockwise): (x, y) -> (y, W - 1 - x)
        M = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, w - 1.0], [0.0, 0.0, 1.0]]) @ M
        w, h = h, w
    return M, (w, h)


def load_gray(path: str | Path, max_size: int | None) -> np.ndarray:
    """Grayscale uint8 photo, downscaled (area) so that max(W, H) <= ``max_size``."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"Could not read image {path}")
    if max_size and max(img.shape) > max_size:
        s = max_size / max(img.shape)
        img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                         interpolation=cv2.INTER_AREA)
    return img


def make_pairs(image_paths: Sequence[str | Path], num_warps: int = 2, seed: int = 0, max_size: int | None = 640,
               rotated: bool = False) -> list[dict]:
    """The fixed pairs: per photo ``num_warps`` warps (``rotated``: one rotated warp per photo).

    Returns dicts with ``name``, ``image0``, ``image1`` (uint8 (H, W)), ``H`` (3, 3) H_1_from_0
    and ``rotation`` (quarter turns of image 1).
    """
    pairs = []
    for i, path in enumerate(sorted(str(p) for p in image_paths)):
        img0 = load_gray(path, max_size)
        size = (img0.shape[1], img0.shape[0])
        for k in range(1 if rotated else num_warps):
            rng = np.random.default_rng([seed, i, k + (1000 if rotated else 0)])
            H = sample_homography(rng, size)
            img1 = photometric_change(cv2.warpPerspective(img0, H, size, flags=cv2.INTER_LINEAR,
                                                          borderMode=cv2.BORDER_REPLICATE), rng)
            quarter = 1 + i % 3 if rotated else 0
            if quarter:
                M, _ = rot90_matrix(quarter, size)
                img1 = np.ascontiguousarray(np.rot90(img1, quarter))
                H = M @ H
            pairs.append({"name": f"{Path(path).stem}/{'rot' if rotated else 'warp'}{k}",
                          "image0": img0, "image1": img1, "H": H / H[2, 2], "rotation": quarter})
    return pairs


# ----------------------------------------------------------------------------------------------
# Estimation: point + line DLT and MSAC
# ----------------------------------------------------------------------------------------------


def _normaliser(pts: np.ndarray) -> np.ndarray:
    """Hartley similarity (3, 3): centroid to the origin, mean distance sqrt(2)."""
    if pts.shape[0] == 0:
        return np.eye(3)
    c = pts.mean(0)
    d = np.linalg.norm(pts - c, axis=1).mean()
    s = np.sqrt(2.0) / d if d > 1e-12 else 1.0
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def _homog(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], -1)


def _lines_from_segments(seg: np.ndarray) -> np.ndarray:
    """(L, 2, 2) segments -> (L, 3) infinite lines with a^2 + b^2 = 1 (signed pixel distance)."""
    line = np.cross(_homog(seg[:, 0]), _homog(seg[:, 1]))
    n = np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    return line / np.where(n > 1e-12, n, 1.0)


def dlt_rows(p0: np.ndarray, p1: np.ndarray, l0: np.ndarray, l1: np.ndarray) -> np.ndarray:
    """Linear constraints on h = H.ravel(): (2P + 2L, 9), in whatever frame the inputs are.

    Points p0 -> p1 (P, 2); segments l0 (L, 2, 2) whose endpoints must map onto the lines of
    segments l1 (L, 2, 2).
    """
    x, y = p0[:, 0], p0[:, 1]
    u, v = p1[:, 0], p1[:, 1]
    z, o = np.zeros_like(x), np.ones_like(x)
    rows_p = np.stack([
        np.stack([-x, -y, -o, z, z, z, u * x, u * y, u], -1),
        np.stack([z, z, z, -x, -y, -o, v * x, v * y, v], -1),
    ], 1).reshape(-1, 9)
    lines1 = _lines_from_segments(l1)  # (L, 3)
    ends = _homog(l0)  # (L, 2, 3)
    rows_l = (lines1[:, None, :, None] * ends[:, :, None, :]).reshape(-1, 9)
    return np.concatenate([rows_p, rows_l], 0)


def _solve_batched(A: np.ndarray) -> np.ndarray:
    """Null vectors of (B, M, 9) -> (B, 3, 3)."""
    # Thin SVD once there are >= 9 rows: the full U of a tall system is needlessly large.
    _, _, vt = np.linalg.svd(A, full_matrices=A.shape[-2] < 9)
    return vt[..., -1, :].reshape(-1, 3, 3)


def _residuals(H: np.ndarray, p0, p1, l0, l1) -> np.ndarray:
    """(B, P + L) pixel residuals of hypotheses H (B, 3, 3); inf where a point maps to infinity."""
    out = []
    if len(p0):
        q = np.einsum("bij,nj->bni", H, _homog(p0))
        with np.errstate(divide="ignore", invalid="ignore"):
            q = q[..., :2] / q[..., 2:]
        out.append(np.nan_to_num(np.linalg.norm(q - p1[None], axis=-1), nan=np.inf))
    if len(l0):
        q = np.einsum("bij,nkj->bnki", H, _homog(l0))
        lines1 = _lines_from_segments(l1)
        with np.errstate(divide="ignore", invalid="ignore"):  # endpoints mapped to infinity -> inf below
            q = q[..., :2] / q[..., 2:]
            d = np.abs((q * lines1[None, :, None, :2]).sum(-1) + lines1[None, :, None, 2])
        out.append(np.nan_to_num(d.max(-1), nan=np.inf))
    return np.concatenate(out, 1) if out else np.zeros((H.shape[0], 0))


def ransac_homography(p0: np.ndarray, p1: np.ndarray, l0: np.ndarray | None = None, l1: np.ndarray | None = None,
                      threshold: float = 3.0, max_iters: int = 2000, confidence: float = 0.999,
                      seed: int = 0, batch: int = 128) -> tuple[np.ndarray | None, np.ndarray]:
    """Homography from point and/or line correspondences by MSAC over the point+line DLT.

    Args:
        p0, p1: (P, 2) matched points (hloc pixels); l0, l1: (L, 2, 2) matched segments.
        threshold: inlier residual in pixels (see the module docstring).
    Returns:
        H_1_from_0 (3, 3) or None when fewer than 4 features or no finite model, and the
        inlier mask (P + L,) (points first).
    """
    p0 = np.asarray(p0, np.float64).reshape(-1, 2)
    p1 = np.asarray(p1, np.float64).reshape(-1, 2)
    l0 = np.zeros((0, 2, 2)) if l0 is None else np.asarray(l0, np.float64).reshape(-1, 2, 2)
    l1 = np.zeros((0, 2, 2)) if l1 is None else np.asarray(l1, np.float64).reshape(-1, 2, 2)
    P, L = len(p0), len(l0)
    n = P + L
    if n < 4:
        return None, np.zeros(n, bool)
    T0 = _normaliser(np.concatenate([p0, l0.reshape(-1, 2)]))
    T1 = _normaliser(np.concatenate([p1, l1.reshape(-1, 2)]))
    tf = lambda T, x: x @ T[:2, :2].T + T[:2, 2]  # noqa: E731
    n0, n1 = tf(T0, p0), tf(T1, p1)
    m0, m1 = tf(T0, l0.reshape(-1, 2)).reshape(-1, 2, 2), tf(T1, l1.reshape(-1, 2)).reshape(-1, 2, 2)
    rows = dlt_rows(n0, n1, m0, m1).reshape(n, 2, 9)  # feature f -> its two rows
    T1inv = np.linalg.inv(T1)
    denorm = lambda Hn: T1inv @ Hn @ T0  # noqa: E731

    def fit(idx: np.ndarray) -> np.ndarray:  # (B, 4) features -> (B, 3, 3), 8 DLT rows each
        return np.array([denorm(Hn) for Hn in _solve_batched(rows[idx].reshape(len(idx), 8, 9))])

    def refit(inl: np.ndarray) -> np.ndarray:  # least squares over the inliers
        return denorm(_solve_batched(rows[inl].reshape(1, -1, 9))[0])

    H, inl = msac(n, 4, fit, lambda Hs: _residuals(Hs, p0, p1, l0, l1), threshold, refit, max_iters, confidence,
                  seed, batch)
    if H is None:
        return None, inl
    if abs(H[2, 2]) > 1e-12:
        H = H / H[2, 2]
    return H, inl


def opencv_homography(p0: np.ndarray, p1: np.ndarray, threshold: float = 3.0) -> np.ndarray | None:
    """OpenCV RANSAC homography from points, or None (fewer than 4 matches or failure)."""
    if len(p0) < 4:
        return None
    H, _ = cv2.findHomography(np.asarray(p0, np.float64), np.asarray(p1, np.float64), cv2.RANSAC, threshold,
                              maxIters=2000, confidence=0.999)
    return None if H is None or not np.all(np.isfinite(H)) else H


def corner_error(H_est: np.ndarray | None, H_gt: np.ndarray, size0_wh) -> float:
    """Mean distance (px) of the 4 image-0 corners mapped by H_est and H_gt; inf on failure."""
    if H_est is None or not np.all(np.isfinite(H_est)):
        return float("inf")
    c = _homog(image_corners(size0_wh))
    q_est, q_gt = c @ np.asarray(H_est).T, c @ np.asarray(H_gt).T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(q_est[:, :2] / q_est[:, 2:] - q_gt[:, :2] / q_gt[:, 2:], axis=1).mean()
    return float(err) if np.isfinite(err) else float("inf")


def estimate_all_variants(res, threshold: float = 3.0, seed: int = 0) -> dict[str, np.ndarray | None]:
    """Homographies from a :class:`~gluestick_loc.api.TwoViewMatches` for every variant."""
    k0, k1 = res.matched_points
    q0, q1 = res.matched_keypoints
    s0, s1 = matched_segments(res)
    return {
        "points": ransac_homography(k0, k1, None, None, threshold, seed=seed)[0],
        "lines": ransac_homography(np.zeros((0, 2)), np.zeros((0, 2)), s0, s1, threshold, seed=seed)[0],
        "points+lines": ransac_homography(k0, k1, s0, s1, threshold, seed=seed)[0],
        "points (OpenCV)": opencv_homography(k0, k1, threshold),
        "keypoints": ransac_homography(q0, q1, None, None, threshold, seed=seed)[0],
        "keypoints+lines": ransac_homography(q0, q1, s0, s1, threshold, seed=seed)[0],
    }


# ----------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------


def evaluate_pairs(matcher: Callable, pairs: Sequence[dict], threshold: float = 3.0,
                   point_radius: float = 3.0, on_pair: Callable | None = None) -> dict:
    """Match every pair, estimate the homographies and score them.

    Args:
        matcher: callable (image0, image1) -> TwoViewMatches (e.g. :class:`gluestick_loc.api.Matcher`).
        pairs: from :func:`make_pairs`.
        on_pair: optional callback (pair, TwoViewMatches, per-pair metrics) for figures.
    Returns:
        ``{"variants": {name: {"auc@3", "auc@5", "auc@10", "median_error"}}, "points": {precision,
        recall, ...}, "lines": {precision, recall, ap, ...}, "num_pairs", "time_s", "per_pair": [...],
        "line_record": MatchRecord, "point_record": MatchRecord}`` (the records pool the scores and
        correctness of every non-ignored match, for PR curves and the precision-abstention view).
    """
    errors = {v: [] for v in VARIANTS}
    pt_stats, ln_stats, per_pair = [], [], []
    record, point_record = MatchRecord(), MatchRecord()
    t_start = time.time()
    for pair in pairs:
        img0, img1, H = pair["image0"], pair["image1"], pair["H"]
        size0, size1 = (img0.shape[1], img0.shape[0]), (img1.shape[1], img1.shape[0])
        res = matcher(img0, img1)
        f0, f1 = res.features0, res.features1
        g0, g1 = gtlib.point_gt_homography(f0["keypoints"], f1["keypoints"], H, size1, radius=point_radius,
                                           image_size0=size0)
        pr_p = point_record.add(res.matches["matches0"], res.matches["matching_scores0"], g0, g1)
        lg0, lg1 = gtlib.line_gt_homography(f0["lines"], f1["lines"], H, size0, size1)
        pr_l = record.add(res.matches["line_matches0"], res.matches["line_matching_scores0"], lg0, lg1,
                          overlap=np.nan, lengths0=line_lengths(f0["lines"]))
        Hs = estimate_all_variants(res, threshold)
        errs = {v: corner_error(Hs[v], H, size0) for v in VARIANTS}
        for v in VARIANTS:
            errors[v].append(errs[v])
        pt_stats.append(pr_p)
        ln_stats.append(pr_l)
        info = {"name": pair["name"], "rotation_gt": int(pair.get("rotation", 0)),
                "rotation_found": int(getattr(res, "rotation", 0)), "points": pr_p, "lines": pr_l,
                "corner_error": errs}
        per_pair.append(info)
        if on_pair is not None:
            on_pair(pair, res, info)
    out = {"variants": {}, "num_pairs": len(pairs), "time_s": time.time() - t_start, "per_pair": per_pair}
    for v in VARIANTS:
        auc = error_auc(errors[v], AUC_THRESHOLDS)
        e = np.asarray(errors[v], np.float64)
        out["variants"][v] = {**{f"auc@{t:g}": auc[t] for t in AUC_THRESHOLDS},
                              "median_error": float(np.median(e)) if e.size else float("inf")}
    for key, stats in (("points", pt_stats), ("lines", ln_stats)):
        out[key] = {m: float(np.mean([s[m] for s in stats])) if stats else 0.0
                    for m in ("precision", "recall", "num_correct", "num_pred", "num_gt")}
    line_summary = record.summary()
    out["lines"]["ap"] = line_summary["ap"]
    out["line_record"] = record
    out["point_record"] = point_record
    return out
