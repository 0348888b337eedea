"""Evaluation 3: pure camera rotation from point and/or line matches (Sec. 4.3.2 and supplementary).

Data. The paper crops pairs of 640x480 perspective views with an 80 deg field of view from
SUN360 panoramas. Here the crops are ray-cast from the synthetic ``room`` scene
(:mod:`gluestick_loc.datasets.synthetic`, :func:`~gluestick_loc.datasets.render.render_view`)
from one common centre (the room centre at camera height), which is exactly a panorama crop.
Pair ``i`` is drawn from ``numpy.random.default_rng([seed, i])``: a heading ``U(0, 360)`` deg, a
relative yaw ``+-U(50, 70)`` deg and a relative pitch ``+-U(0, 30)`` deg (random signs); the two
views pitch by ``-+pitch/2`` about the horizon so neither stares at the ceiling or floor; the
synthetic sensor effects (gain, white balance, gamma, noise) are applied to both.

Estimation (supplementary, "Pure Rotation Estimation"). With K known, x1 ~ K R K^-1 x0 where
R = R_cam1_from_cam0, so only the 3-DoF rotation is sought:

* points give bearing vectors f = K^-1 (x, y, 1) / |.| with f1 = R f0;
* a segment with endpoint bearings f_s, f_e gives its plane normal n = f_s x f_e / |.| with
  n1 = +-R n0; the sign is fixed by the paper's heuristic (n1 flipped to have n0 . n1 > 0, valid
  for rotations below 90 deg between the two normals, true for this protocol);
* any 2 correspondences (point-point, point-line, line-line) give R by the Kabsch algorithm; a
  2-sample MSAC (:func:`ransac_rotation`) scores hypotheses by the angular residual of points
  (angle between R f0 and f1) and lines (largest angle of the two image-1 endpoint bearings to
  the plane R n0), threshold ``threshold_px / f``, and refits a weighted Kabsch on the inliers.
* segments enter with their sub-pixel LSD endpoints (``orig_lines``,
  :func:`~.matching.matched_segments`).

Metrics: rotation error angle(R_est R_gt^T) in degrees (180 for a failure), average and median,
and the AUC of its cumulative curve at 0.25/0.5/1/2/5/10 deg; point and line precision/recall
against the exact GT (a pure rotation is the homography K R K^-1, :mod:`gluestick_loc.gt`).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from .. import gt as gtlib
from ..utils import geometry
from ..lifting import hloc_intrinsics
from .matching import (MatchRecord, error_auc, line_lengths, matched_segments, precision_recall,
                       msac)

AUC_THRESHOLDS = (0.25, 0.5, 1.0, 2.0, 5.0, 10.0)
VARIANTS = ("points", "lines", "points+lines")
FAILURE_DEG = 180.0


# ----------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------


def crop_camera(width: int = 640, height: int = 480, fov_deg: float = 80.0) -> dict:
    """PINHOLE camera (COLMAP convention) with the given horizontal field of view."""
    f = (width / 2) / np.tan(np.deg2rad(fov_deg) / 2)
    return {"model": "PINHOLE", "width": width, "height": height, "params": [f, f, width / 2, height / 2]}


def _look(center: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    from ..datasets.render import look_at

    d = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    return look_at(center, center + d)


def sample_rotation_pair(rng: np.random.Generator, yaw_range=(50.0, 70.0), pitch_range=(0.0, 30.0)
                         ) -> tuple[float, float, float]:
    """(heading, relative yaw, relative pitch) in degrees (module docstring)."""
    heading = rng.uniform(0.0, 360.0)
    yaw = rng.uniform(*yaw_range) * rng.choice([-1.0, 1.0])
    pitch = rng.uniform(*pitch_range) * rng.choice([-1.0, 1.0])
    return heading, yaw, pitch


def make_pairs(num_pairs: int = 12, seed: int = 0, scene: str = "room", width: int = 640, height: int = 480,
               fov_deg: float = 80.0, center=(3.0, 2.5, 1.5)) -> tuple[list[dict], dict]:
    """Rendered pairs: dicts with ``name``, ``image0``, ``image1`` (uint8 RGB), ``R`` (3, 3)
    R_cam1_from_cam0 and the angles; plus the camera."""
    from ..datasets import render, synthetic

    spec = synthetic.build_scene(scene, seed)
    camera = crop_camera(width, height, fov_deg)
    fx, fy, cx, cy = camera["params"]
    c = np.asarray(center, np.float64)
    pairs = []
    for i in range(num_pairs):
        rng = np.random.default_rng([seed, i])
        heading, yaw, pitch = sample_rotation_pair(rng)
        T0 = _look(c, np.deg2rad(heading), np.deg2rad(-pitch / 2))
        T1 = _look(c, np.deg2rad(heading + yaw), np.deg2rad(pitch / 2))
        imgs = [synthetic.photometric(render.render_view(spec.scene, T, width, height, fx, fy, cx, cy).rgb, rng)
                for T in (T0, T1)]
        R = T1[:3, :3].T @ T0[:3, :3]  # cam1_from_world @ world_from_cam0
        pairs.append({"name": f"{scene}/pair{i:02d}", "image0": imgs[0], "image1": imgs[1], "R": R,
                      "heading": heading, "yaw": yaw, "pitch": pitch})
    return pairs, camera


# ----------------------------------------------------------------------------------------------
# Estimation
# ----------------------------------------------------------------------------------------------


def bearings(xy: np.ndarray, K_hloc: np.ndarray) -> np.ndarray:
    """(..., 2) hloc pixels -> (..., 3) unit bearing vectors in the camera frame."""
    xy = np.asarray(xy, np.float64)
    h = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1) @ np.linalg.inv(K_hloc).T
    return h / np.linalg.norm(h, axis=-1, keepdims=True)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 1e-12, n, 1.0)


def kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Rotations R (B, 3, 3) minimising sum_i w_i |b_i - R a_i|^2 for vectors a, b (B, N, 3)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if w is not None:
        b = b * np.asarray(w, np.float64)[..., None]
    M = np.einsum("bni,bnj->bij", b, a)  # sum b a^T
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros_like(M)
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    return U @ D @ Vt


def rotation_residuals(R: np.ndarray, f0: np.ndarray, f1: np.ndarray, n0: np.ndarray, e1: np.ndarray) -> np.ndarray:
    """(B, P + L) angular residuals (rad) of rotations R (B, 3, 3).

    f0, f1 (P, 3): point bearings; n0 (L, 3): image-0 plane normals; e1 (L, 2, 3): image-1
    endpoint bearings. Lines: the larger angle of the two endpoints to the plane R n0.
    """
    out = []
    if len(f0):
        cos = np.einsum("bij,nj,ni->bn", R, f0, f1)
        out.append(np.arccos(np.clip(cos, -1.0, 1.0)))
    if len(n0):
        rn = np.einsum("bij,nj->bni", R, n0)
        s = np.abs(np.einsum("bni,nki->bnk", rn, e1)).max(-1)
        out.append(np.arcsin(np.clip(s, 0.0, 1.0)))
    return np.concatenate(out, 1) if out else np.zeros((R.shape[0], 0))


def ransac_rotation(f0: np.ndarray, f1: np.ndarray, e0: np.ndarray, e1: np.ndarray, threshold: float,
                    max_iters: int = 1000, confidence: float = 0.9999, seed: int = 0, batch: int = 256
                    ) -> tuple[np.ndarray | None, np.ndarray]:
    """R_cam1_from_cam0 from bearings f0 -> f1 (P, 3) and segments with endpoint bearings
    e0 -> e1 (L, 2, 3) by a 2-sample Kabsch MSAC (module docstring).

    Returns the rotation (None with fewer than 2 correspondences) and the inlier mask (P + L,).
    """
    f0 = np.asarray(f0, np.float64).reshape(-1, 3)
    f1 = np.asarray(f1, np.float64).reshape(-1, 3)
    e0 = np.asarray(e0, np.float64).reshape(-1, 2, 3)
    e1 = np.asarray(e1, np.float64).reshape(-1, 2, 3)
    c0, c1 = np.cross(e0[:, 0], e0[:, 1]), np.cross(e1[:, 0], e1[:, 1])
    n0, n1 = _unit(c0), _unit(c1)
    # Inverse-variance weights of the refit: an endpoint error of sigma rad tilts the normal of a
    # segment subtending angle theta by about sigma / sin(theta); a point bearing moves by sigma.
    sin2 = np.minimum((c0**2).sum(-1), (c1**2).sum(-1))
    weights = np.concatenate([np.ones(len(f0)), sin2])
    n1 = n1 * np.where((n0 * n1).sum(-1) < 0, -1.0, 1.0)[:, None]  # endpoint-order invariance
    a, b = np.concatenate([f0, n0]), np.concatenate([f1, n1])
    n = len(a)
    if n < 2:
        return None, np.zeros(n, bool)
    return msac(n, 2, lambda idx: kabsch(a[idx], b[idx]), lambda Rs: rotation_residuals(Rs, f0, f1, n0, e1),
                threshold, lambda inl: kabsch(a[inl][None], b[inl][None], weights[inl][None])[0], max_iters,
                confidence, seed, batch)


def rotation_error_deg(R_est: np.ndarray | None, R_gt: np.ndarray) -> float:
    """Angle of R_est R_gt^T in degrees; :data:`FAILURE_DEG` for a missing estimate."""
    if R_est is None or not np.all(np.isfinite(R_est)):
        return FAILURE_DEG
    return geometry.rotation_error_deg(R_est, R_gt)


def estimate_all_variants(res, K_hloc: np.ndarray, threshold_px: float = 2.0, seed: int = 0) -> dict:
    """Rotations from a TwoViewMatches for every variant."""
    k0, k1 = res.matched_points
    s0, s1 = matched_segments(res)
    f0, f1 = bearings(k0, K_hloc), bearings(k1, K_hloc)
    e0, e1 = bearings(s0, K_hloc), bearings(s1, K_hloc)
    thr = threshold_px / K_hloc[0, 0]
    none_p, none_l = np.zeros((0, 3)), np.zeros((0, 2, 3))
    return {
        "points": ransac_rotation(f0, f1, none_l, none_l, thr, seed=seed)[0],
        "lines": ransac_rotation(none_p, none_p, e0, e1, thr, seed=seed)[0],
        "points+lines": ransac_rotation(f0, f1, e0, e1, thr, seed=seed)[0],
    }


def evaluate(matcher: Callable, pairs: list[dict], camera: dict, threshold_px: float = 2.0,
             on_pair: Callable | None = None) -> dict:
    """Match the pairs, estimate rotations and score them.

    Returns ``{"variants": {name: {"mean_error", "median_error", "auc@0.25", ...}}, "points",
    "lines" (precision/recall, line AP), "per_pair", "num_pairs", "time_s", "line_record"}``.
    """
    from .depth_pairs import camera_matrix

    K = hloc_intrinsics(camera_matrix(camera))
    size = (camera["width"], camera["height"])
    errors = {v: [] for v in VARIANTS}
    pt_stats, ln_stats, per_pair = [], [], []
    record = MatchRecord()
    t0 = time.time()
    for pair in pairs:
        res = matcher(pair["image0"], pair["image1"])
        H = K @ pair["R"] @ np.linalg.inv(K)
        f0, f1 = res.features0, res.features1
        g0, g1 = gtlib.point_gt_homography(f0["keypoints"], f1["keypoints"], H, size, radius=3.0, image_size0=size)
        lg0, lg1 = gtlib.line_gt_homography(f0["lines"], f1["lines"], H, size, size)
        pr_p = precision_recall(res.matches["matches0"], g0, g1)
        pr_l = record.add(res.matches["line_matches0"], res.matches["line_matching_scores0"], lg0, lg1,
                          lengths0=line_lengths(f0["lines"]))
        Rs = estimate_all_variants(res, K, threshold_px)
        errs = {v: rotation_error_deg(Rs[v], pair["R"]) for v in VARIANTS}
        for v in VARIANTS:
            errors[v].append(errs[v])
        pt_stats.append(pr_p)
        ln_stats.append(pr_l)
        info = {"name": pair["name"], "yaw": pair["yaw"], "pitch": pair["pitch"], "points": pr_p, "lines": pr_l,
                "rotation_error": errs}
        per_pair.append(info)
        if on_pair is not None:
            on_pair(pair, res, info)
    out = {"variants": {}, "num_pairs": len(pairs), "time_s": time.time() - t0, "per_pair": per_pair}
    for v in VARIANTS:
        e = np.asarray(errors[v], np.float64)
        auc = error_auc(np.where(e >= FAILURE_DEG, np.inf, e), AUC_THRESHOLDS)
        out["variants"][v] = {"mean_error": float(e.mean()) if e.size else FAILURE_DEG,
                              "median_error": float(np.median(e)) if e.size else FAILURE_DEG,
                              **{f"auc@{t:g}": auc[t] for t in AUC_THRESHOLDS}}
    for key, stats in (("points", pt_stats), ("lines", ln_stats)):
        out[key] = {m: float(np.mean([s[m] for s in stats])) if stats else 0.0
                    for m in ("precision", "recall", "num_correct", "num_pred", "num_gt")}
    out["lines"]["ap"] = record.summary()["ap"]
    out["line_record"] = record
    return out
