"""Two-view geometric verification of one pair's point and line matches.

A matcher's matches of two images of one static scene obey one epipolar geometry; matches of
two images of different places, or the chance matches of a real pair, do not. Verification
fits a fundamental matrix to the point matches with PoseLib's LO-RANSAC (Sampson error) and then

* drops the point matches that are not its inliers;
* drops a line match whose segments do not overlap along the epipolar lines: the epipolar
  lines of the two endpoints of one segment cut the other segment's infinite line in an
  interval that must meet that segment (up to ``max_error`` pixels), in both directions.
  A line nearly parallel to the epipolar lines cannot be checked this way and is kept;
* with ``planar_ratio`` set (0.8 in ``sift_gluestick``, as COLMAP; off by default), when a homography explains at least that share
  of the fundamental matrix's matches (a planar scene or a camera that only rotated: the
  fundamental matrix is then not determined, and a loose one lets wrong matches near its
  epipole through), verifies with the homography instead, as COLMAP's two-view geometry does
  with 0.8: a point match must map within ``max_error`` pixels, and each endpoint of a line
  within ``max_error`` pixels of the partner's infinite line, the mapped segment meeting the
  partner (both directions). On photos warped by homographies this lifts line precision from
  0.89 to 0.97, but 13 of the 24 RGB-D pairs of the 3D room pass for planar too (the
  homography fits at least 80 % of the fundamental matrix's inliers within 2 px), and there it
  drops true line matches with more parallax than that (line AP 0.685 -> 0.605); with
  ``guided_lines`` those lines are matched again among the pairs the homography accepts, and
  the RGB-D line AP stays near the fundamental matrix's (docs/model_card.md);
* with ``guided_lines`` (on in ``sift_gluestick``), matches the lines of a verified pair again
  instead of only dropping: every line pair that the epipolar test accepts (a pair it cannot
  test, lines along the epipolar lines, is not a candidate) and every kept match are the
  candidates, the others are removed before the matcher's line assignment is recomputed
  (GlueStick: its line dual-softmax with its dustbin, ``GlueStickMatcher.rescore_lines``), and a
  match needs ``guided_line_threshold`` (null: the matcher's line threshold). A line whose
  network partner failed the test can so find the partner the geometry allows; a kept match is
  its two lines' only candidate, so it stays (its score can only rise; it needs that threshold
  too); with ``guided_points`` the same for the point matches, whose candidates are the pairs
  within ``max_error`` of the verified F (Sampson) or H (transfer error);
* abstains on the whole pair (no point and no line match) when fewer than ``min_inliers``
  point matches, or fewer than ``min_inlier_ratio`` of them, agree (COLMAP's two-view geometry
  uses the same two rules, with 15 and 0.25);
* with ``joint_homography`` (on in ``sift_gluestick``), a pair that fails those point rules --
  blurred, dark or texture-poor images with few points and many lines -- gets a second chance:
  one homography fitted to its point and line matches together
  (:func:`gluestick_loc.joint_homography.joint_homography`); the points and lines consistent
  with it are kept when they are ``min_inliers`` or more together, and the pair-level support
  (``matcher.support``, :mod:`gluestick_loc.abstention`) decides on them.

Chance agreement grows with the number of matches: the best of RANSAC's fundamental matrices
fits 13 / 16 / 20 / 25 of 60 / 120 / 250 / 500 uniformly random matches within 2 px (18 / 28 / 39
of 120 / 250 / 500 within 4 px), because an epipole inside the image makes every match near it
agree. The count alone would let large random match sets through; with the ratio, none of these
passes, while a matcher's real pairs keep most of their matches.

Coordinates are the FeatureDict's pixels in one convention for both images (the fundamental
matrix does not depend on which). Works on any matcher's MatchDict; ``build_matcher`` applies it
when a matcher config has ``verification.model`` set (``configs/sift_gluestick.yaml``).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .config import merge_options

DEFAULT_CONF: dict[str, Any] = {
    "model": None,  # None: off | "fundamental"
    "max_error": 2.0,  # px: Sampson error of a point inlier; slack of the line overlap test
    "min_inliers": 15,  # fewer verified point matches: no match at all for the pair
    "min_inlier_ratio": 0.25,  # nor when fewer than this share of the point matches agree
    # a homography explaining this share of the fundamental matrix's inliers takes over
    # (planar scene or pure rotation; COLMAP uses 0.8); null: the fundamental matrix only
    "planar_ratio": None,
    "max_iterations": 10000,
    "seed": 0,
    "lines": True,  # also test line matches against the epipolar geometry
    # below this sine of the angle between a line and the epipolar lines, the cut points are
    # ill-conditioned and the line is kept unchecked
    "min_line_epipolar_sine": 0.05,
    # guided line matching: the matcher scores the lines again with every geometrically
    # inconsistent candidate removed (GlueStick: its line dual-softmax over the allowed pairs)
    "guided_lines": False,
    "guided_line_threshold": None,  # score a re-matched line needs; null: the matcher's own
    # guided point matching: the same for the points, over the pairs within max_error of the
    # verified geometry (Sampson error for F, transfer error for H)
    "guided_points": False,
    "guided_point_threshold": None,  # null: the matcher's point threshold
    # a pair whose points fail the rules above is verified again with one homography fitted to
    # its point and line matches together (gluestick_loc/joint_homography.py): its consistent
    # points and lines are kept when they are min_inliers or more, counted together
    "joint_homography": False,
}
MODELS = (None, "fundamental")


def check_conf(conf: Mapping[str, Any] | None) -> dict[str, Any]:
    """Defaults merged with ``conf``; unknown keys or models raise ValueError naming them."""
    merged = merge_options(DEFAULT_CONF, conf, "verification keys")
    if merged["model"] not in MODELS:
        raise ValueError(f"verification.model must be one of {list(MODELS)}, got {merged['model']!r}")
    if not float(merged["max_error"]) > 0:
        raise ValueError(f"verification.max_error must be > 0 px, got {merged['max_error']}")
    for key in ("guided_line_threshold", "guided_point_threshold"):
        thr = merged[key]
        if thr is not None and not 0.0 <= float(thr) < 1.0:
            raise ValueError(f"verification.{key} must be in [0, 1) (a match score) or null, got {thr}")
    return merged


def _fit(estimator: str, error_key: str, min_matches: int, kp0: np.ndarray, kp1: np.ndarray,
         conf: Mapping[str, Any]) -> tuple[np.ndarray | None, np.ndarray]:
    """PoseLib's ``estimator`` (LO-RANSAC) on matched keypoints (K,2), (K,2) -> (3,3) model and
    inlier mask (K,); (None, all False) below ``min_matches`` or without a usable model."""
    import poselib

    k = len(kp0)
    if k < min_matches:
        return None, np.zeros(k, dtype=bool)
    opt = {error_key: float(conf["max_error"]), "max_iterations": int(conf["max_iterations"]),
           "seed": int(conf["seed"])}
    M, info = getattr(poselib, estimator)(np.asarray(kp0, np.float64), np.asarray(kp1, np.float64), opt, {})
    M = np.asarray(M, dtype=np.float64)
    inliers = np.asarray(info.get("inliers", []), dtype=bool)
    if inliers.shape != (k,) or not np.isfinite(M).all() or not np.abs(M).max() > 0:
        return None, np.zeros(k, dtype=bool)
    return M, inliers


def fundamental_inliers(kp0: np.ndarray, kp1: np.ndarray, conf: Mapping[str, Any]) -> tuple[np.ndarray | None, np.ndarray]:
    """F (3,3) with ``x1^T F x0 = 0`` (Sampson error) and the inlier mask (K,); see :func:`_fit`."""
    return _fit("estimate_fundamental", "max_epipolar_error", 8, kp0, kp1, conf)


def homography_inliers(kp0: np.ndarray, kp1: np.ndarray, conf: Mapping[str, Any]) -> tuple[np.ndarray | None, np.ndarray]:
    """H (3,3) with ``x1 ~ H x0`` (transfer error in image 1) and the inlier mask (K,); a
    singular H counts as none."""
    H, inliers = _fit("estimate_homography", "max_reproj_error", 4, kp0, kp1, conf)
    if H is not None and abs(np.linalg.det(H)) < 1e-12:
        return None, np.zeros(len(kp0), dtype=bool)
    return H, inliers


def _homography_one_way(Hm: np.ndarray, src: np.ndarray, dst: np.ndarray, tol_px: float) -> np.ndarray:
    """Segments src (..., 2, 2) mapped by Hm against dst (..., 2, 2), broadcast -> (...) bool (see
    :func:`homography_line_agreement`); component-wise, like :func:`_overlap_one_way`."""
    ax, ay, bx, by = dst[..., 0, 0], dst[..., 0, 1], dst[..., 1, 0], dst[..., 1, 1]
    dx, dy = bx - ax, by - ay
    length = np.maximum(np.hypot(dx, dy), 1e-12)
    ok, ts, side = True, [], None
    with np.errstate(divide="ignore", invalid="ignore"):
        for end in (0, 1):
            px, py = src[..., end, 0], src[..., end, 1]
            u, v, w = (Hm[k, 0] * px + Hm[k, 1] * py + Hm[k, 2] for k in range(3))
            side = np.sign(w) if side is None else side
            ok = ok & (w * side > 1e-12)  # both endpoints on one side of the horizon
            mx, my = u / w - ax, v / w - ay
            ok = ok & (np.abs(mx * -dy + my * dx) / length <= tol_px)  # distance to dst's line
            ts.append((mx * dx + my * dy) / length**2)  # 0 at a, 1 at b
        slack = tol_px / length
        return ok & (np.maximum(*ts) >= -slack) & (np.minimum(*ts) <= 1.0 + slack)


def homography_line_agreement(H: np.ndarray, seg0: np.ndarray, seg1: np.ndarray, tol_px: float) -> np.ndarray:
    """(K,) bool: seg0 (K,2,2) mapped by H lies on seg1's (K,2,2) line and meets seg1, and back.

    Each mapped endpoint must be within ``tol_px`` of the partner's infinite line and the mapped
    segment must overlap the partner (extended by ``tol_px`` at both ends); an endpoint mapped
    through the horizon (behind the camera) fails.
    """
    seg0 = np.asarray(seg0, np.float64).reshape(-1, 2, 2)
    seg1 = np.asarray(seg1, np.float64).reshape(-1, 2, 2)
    if len(seg0) == 0:
        return np.zeros(0, dtype=bool)
    return _homography_one_way(H, seg0, seg1, tol_px) & _homography_one_way(np.linalg.inv(H), seg1, seg0, tol_px)


def _hom(p: np.ndarray) -> np.ndarray:
    return np.concatenate([p, np.ones_like(p[..., :1])], axis=-1)


def _overlap_one_way(Fm: np.ndarray, src: np.ndarray, dst: np.ndarray, slack_px: float, min_sine: float,
                     untestable: bool) -> np.ndarray:
    """Segments src (..., 2, 2) and dst (..., 2, 2), broadcast against each other -> (...) bool:
    the epipolar lines ``Fm x`` of src's endpoints cut dst's infinite line in an interval that
    meets dst (see :func:`epipolar_overlap`). Component-wise, so (K,) against (K,) tests K pairs
    and (L0, 1) against (1, L1) every pair without (L0 L1, 2, 2) copies."""
    ax, ay, bx, by = dst[..., 0, 0], dst[..., 0, 1], dst[..., 1, 0], dst[..., 1, 1]
    l0, l1, l2 = ay - by, bx - ax, ax * by - ay * bx  # dst's infinite line, (a, 1) x (b, 1)
    dx, dy = bx - ax, by - ay
    length2 = np.maximum(dx * dx + dy * dy, 1e-12)
    norm_l = np.hypot(l0, l1)
    testable, ts = True, []
    for end in (0, 1):
        px, py = src[..., end, 0], src[..., end, 1]
        e0, e1, e2 = (Fm[k, 0] * px + Fm[k, 1] * py + Fm[k, 2] for k in range(3))  # epipolar line
        cross = np.abs(l0 * e1 - l1 * e0)
        testable = testable & (cross > min_sine * np.maximum(np.hypot(e0, e1) * norm_l, 1e-300))
        x0, x1, x2 = l1 * e2 - l2 * e1, l2 * e0 - l0 * e2, l0 * e1 - l1 * e0  # cut point, homogeneous
        with np.errstate(divide="ignore", invalid="ignore"):
            ts.append(((x0 / x2 - ax) * dx + (x1 / x2 - ay) * dy) / length2)  # 0 at a, 1 at b
    lo, hi = np.minimum(*ts), np.maximum(*ts)
    slack = slack_px / np.sqrt(length2)
    with np.errstate(invalid="ignore"):
        meets = (hi >= -slack) & (lo <= 1.0 + slack)
    return (~testable & untestable) | (testable & meets)


def epipolar_overlap(F: np.ndarray, seg0: np.ndarray, seg1: np.ndarray, slack_px: float,
                     min_sine: float = 0.05, untestable: bool = True) -> np.ndarray:
    """(K,) bool: segments seg0 (K,2,2) in image 0 and seg1 (K,2,2) in image 1 overlap along F.

    The epipolar lines ``F x`` of seg0's endpoints cut seg1's infinite line at two points; the
    interval between them must meet seg1, extended by ``slack_px`` at both ends. The same test
    runs from image 1 to image 0 with ``F^T``. A direction whose epipolar lines are within
    ``asin(min_sine)`` of parallel to the target line cannot be tested: it passes, or with
    ``untestable=False`` fails.
    """
    seg0 = np.asarray(seg0, np.float64).reshape(-1, 2, 2)
    seg1 = np.asarray(seg1, np.float64).reshape(-1, 2, 2)
    if len(seg0) == 0:
        return np.zeros(0, dtype=bool)
    return (_overlap_one_way(F, seg0, seg1, slack_px, min_sine, untestable)
            & _overlap_one_way(F.T, seg1, seg0, slack_px, min_sine, untestable))


def epipolar_overlap_pairwise(F: np.ndarray, lines0: np.ndarray, lines1: np.ndarray, slack_px: float,
                              min_sine: float = 0.05, untestable: bool = True) -> np.ndarray:
    """:func:`epipolar_overlap` of every segment of image 0 (L0,2,2) with every segment of image
    1 (L1,2,2) -> (L0, L1) bool, by broadcasting."""
    lines0 = np.asarray(lines0, np.float64).reshape(-1, 1, 2, 2)
    lines1 = np.asarray(lines1, np.float64).reshape(1, -1, 2, 2)
    if lines0.shape[0] == 0 or lines1.shape[1] == 0:
        return np.zeros((lines0.shape[0], lines1.shape[1]), dtype=bool)
    return (_overlap_one_way(F, lines0, lines1, slack_px, min_sine, untestable)
            & _overlap_one_way(F.T, lines1, lines0, slack_px, min_sine, untestable))


def pairwise_line_consistency(F: np.ndarray | None, H: np.ndarray | None, lines0: np.ndarray,
                              lines1: np.ndarray, conf: Mapping[str, Any]) -> np.ndarray:
    """(L0, L1) bool: which line pairs pass the test of a verified match (H if given, else F),
    every pair at once by broadcasting; a pair that F cannot test (lines along the epipolar
    lines) does not pass."""
    if H is None:
        return epipolar_overlap_pairwise(F, lines0, lines1, float(conf["max_error"]),
                                         float(conf["min_line_epipolar_sine"]), untestable=False)
    l0 = np.asarray(lines0, np.float64).reshape(-1, 1, 2, 2)
    l1 = np.asarray(lines1, np.float64).reshape(1, -1, 2, 2)
    if l0.shape[0] == 0 or l1.shape[1] == 0:
        return np.zeros((l0.shape[0], l1.shape[1]), dtype=bool)
    tol = float(conf["max_error"])
    return _homography_one_way(H, l0, l1, tol) & _homography_one_way(np.linalg.inv(H), l1, l0, tol)


def pairwise_point_consistency(F: np.ndarray | None, H: np.ndarray | None, kp0: np.ndarray, kp1: np.ndarray,
                               max_error: float) -> np.ndarray:
    """(N0, N1) bool: which keypoint pairs lie within ``max_error`` px of the verified geometry:
    transfer error ``|H x0 - x1|`` if H is given, else the Sampson error of F (the error
    PoseLib's estimators threshold)."""
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    if H is not None:
        q = _hom(kp0) @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            p = q[:, :2] / q[:, 2:3]
        d2 = (p * p).sum(1)[:, None] + (kp1 * kp1).sum(1)[None] - 2.0 * p @ kp1.T
        return np.nan_to_num(d2, nan=np.inf) <= max_error**2
    x0, x1 = _hom(kp0), _hom(kp1)
    Fx0, Ftx1 = x0 @ F.T, x1 @ F  # (N0,3) epipolar lines in image 1, (N1,3) in image 0
    # Sampson: (x1^T F x0)^2 <= e^2 (|(F x0)_12|^2 + |(F^T x1)_12|^2), in two (N0, N1) arrays
    num = Fx0 @ x1.T
    np.square(num, out=num)
    e2 = max_error**2
    den = np.add((e2 * (Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2))[:, None], (e2 * (Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2))[None])
    return np.less_equal(num, den)


def _only_kept(allowed: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Candidates where the kept matches (rows[k], cols[k]) are their rows' and columns' only
    entry: a kept match stays matched, and guidance only adds matches between the others."""
    allowed[rows, :] = False
    allowed[:, cols] = False
    allowed[rows, cols] = True
    return allowed


def _drop(out: dict, side: str, keep0: np.ndarray) -> None:
    """Unmatch the matches ``i -> j`` of ``{side}matches0`` where ``keep0[i]`` is False."""
    m0, m1 = out[f"{side}matches0"], out[f"{side}matches1"]
    s0, s1 = out[f"{side}matching_scores0"], out[f"{side}matching_scores1"]
    gone = np.flatnonzero((m0 >= 0) & ~keep0)
    m1[m0[gone]] = -1
    s1[m0[gone]] = 0
    m0[gone] = -1
    s0[gone] = 0


def verify_matches(feats0: Mapping[str, Any], feats1: Mapping[str, Any], matches: Mapping[str, Any],
                   conf: Mapping[str, Any], rescore_lines=None, rescore_points=None) -> dict[str, Any]:
    """The MatchDict ``matches`` with what fails verification removed (a new dict; see module doc).

    Without ``guided_lines`` it adds nothing and changes no score of a kept match. With it,
    ``rescore_lines(raw_line_scores (L0, L1), allowed (L0, L1) bool, threshold) ->
    (line_matches0, line_matches1, line_matching_scores0, line_matching_scores1)`` re-matches
    the lines of a verified pair among the geometrically consistent candidates only
    (``threshold``: ``guided_line_threshold``); ``raw_line_scores`` stays as it is. With
    ``guided_points``, ``rescore_points`` does the same for the points, from the
    ``raw_point_scores`` (N0, N1) of the MatchDict (which the result never carries).
    """
    conf = check_conf(conf)
    raw_points = matches.get("raw_point_scores")
    out = {k: (np.array(v, copy=True) if isinstance(v, np.ndarray) else v) for k, v in matches.items()
           if k != "raw_point_scores"}
    if conf["model"] is None:
        return out
    m0 = out["matches0"]
    idx0 = np.flatnonzero(m0 >= 0)
    kp0 = np.asarray(feats0["keypoints"], np.float64).reshape(-1, 2)
    kp1 = np.asarray(feats1["keypoints"], np.float64).reshape(-1, 2)
    F, inl = fundamental_inliers(kp0[idx0], kp1[m0[idx0]], conf)
    H = None
    if F is not None and conf["planar_ratio"] is not None:
        H, inl_h = homography_inliers(kp0[idx0], kp1[m0[idx0]], conf)
        if H is not None and inl_h.sum() >= float(conf["planar_ratio"]) * inl.sum():
            inl = inl_h
        else:
            H = None
    keep = np.zeros(len(m0), dtype=bool)
    keep[idx0[inl]] = True
    n_in = int(keep.sum())
    keep_l = None  # line matches already decided by the joint homography
    if F is None or n_in < int(conf["min_inliers"]) or n_in < float(conf["min_inlier_ratio"]) * len(idx0):
        keep[:] = False
        if conf["joint_homography"] and "line_matches0" in out:
            F, H, keep, keep_l = _joint_fallback(feats0, feats1, out, kp0, kp1, idx0, conf)
    _drop(out, "", keep)
    if conf["guided_points"] and rescore_points is not None and raw_points is not None and keep.any():
        # candidates: the pairs within max_error of the verified geometry; kept matches stay
        allowed = _only_kept(pairwise_point_consistency(F, H, kp0, kp1, float(conf["max_error"])),
                             np.flatnonzero(keep), m0[keep])
        m0, m1, s0, s1 = rescore_points(np.asarray(raw_points), allowed, conf["guided_point_threshold"])
        out.update(matches0=m0, matches1=m1, matching_scores0=s0, matching_scores1=s1)
    if "line_matches0" in out and keep_l is not None:
        _drop(out, "line_", keep_l)
        if conf["guided_lines"] and rescore_lines is not None and "raw_line_scores" in out and keep_l.any():
            _guide_lines(feats0, feats1, out, None, H, keep_l, rescore_lines, conf)
        return out
    if "line_matches0" in out:
        lm0 = out["line_matches0"]
        keep_l = np.zeros(len(lm0), dtype=bool)
        if keep.any():
            li = np.flatnonzero(lm0 >= 0)
            if conf["lines"] and len(li):
                lines0 = np.asarray(feats0["lines"], np.float64).reshape(-1, 2, 2)
                lines1 = np.asarray(feats1["lines"], np.float64).reshape(-1, 2, 2)
                if H is not None:
                    keep_l[li] = homography_line_agreement(H, lines0[li], lines1[lm0[li]], float(conf["max_error"]))
                else:
                    keep_l[li] = epipolar_overlap(F, lines0[li], lines1[lm0[li]], float(conf["max_error"]),
                                                  float(conf["min_line_epipolar_sine"]))
                if conf["guided_lines"] and rescore_lines is not None and "raw_line_scores" in out:
                    # candidates: the pairs the geometry tests and accepts; kept matches stay
                    _guide_lines(feats0, feats1, out, F, H, keep_l, rescore_lines, conf)
                    return out
            else:
                keep_l[li] = True
        _drop(out, "line_", keep_l)
    return out


def _joint_fallback(feats0, feats1, out, kp0, kp1, idx0, conf):
    """The joint point-line homography of a pair whose points failed: (None, H or None, point keep
    (N0,), line keep (L0,)); nothing kept below ``min_inliers`` consistent matches in all."""
    from .joint_homography import joint_homography

    m0, lm0 = out["matches0"], out["line_matches0"]
    li = np.flatnonzero(lm0 >= 0)
    lines0 = np.asarray(feats0["lines"], np.float64).reshape(-1, 2, 2)
    lines1 = np.asarray(feats1["lines"], np.float64).reshape(-1, 2, 2)
    keep = np.zeros(len(m0), dtype=bool)
    keep_l = np.zeros(len(lm0), dtype=bool)
    H, in_p, in_l = joint_homography(kp0[idx0], kp1[m0[idx0]], lines0[li], lines1[lm0[li]],
                                     float(conf["max_error"]), seed=int(conf["seed"]))
    if H is None:
        return None, None, keep, keep_l
    in_l &= homography_line_agreement(H, lines0[li], lines1[lm0[li]], float(conf["max_error"]))
    if int(in_p.sum() + in_l.sum()) < int(conf["min_inliers"]):
        return None, None, keep, keep_l
    keep[idx0[in_p]] = True
    keep_l[li[in_l]] = True
    return None, H, keep, keep_l


def _guide_lines(feats0, feats1, out, F, H, keep_l, rescore_lines, conf) -> None:
    """Guided line matching (see the module doc) around the kept line matches ``keep_l`` (L0,),
    in place: the candidates are the line pairs the geometry (H if given, else F) accepts, a kept
    match its two lines' only candidate."""
    lm0 = out["line_matches0"]
    lines0 = np.asarray(feats0["lines"], np.float64).reshape(-1, 2, 2)
    lines1 = np.asarray(feats1["lines"], np.float64).reshape(-1, 2, 2)
    kept = np.flatnonzero(keep_l)
    allowed = _only_kept(pairwise_line_consistency(F, H, lines0, lines1, conf), kept, lm0[kept])
    lm0, lm1, ls0, ls1 = rescore_lines(np.asarray(out["raw_line_scores"]), allowed, conf["guided_line_threshold"])
    out.update(line_matches0=lm0, line_matches1=lm1, line_matching_scores0=ls0, line_matching_scores1=ls1)


class VerifiedMatcher:
    """A matcher whose MatchDicts pass through :func:`verify_matches` (attributes delegate)."""

    def __init__(self, matcher, conf: Mapping[str, Any]):
        self.matcher = matcher
        self.verification = check_conf(conf)
        self.rescore_lines = getattr(matcher, "rescore_lines", None)
        self.rescore_points = getattr(matcher, "rescore_points", None)
        for kind, fn in (("lines", self.rescore_lines), ("points", self.rescore_points)):
            if self.verification[f"guided_{kind}"] and fn is None:
                raise ValueError(f"verification.guided_{kind} needs a matcher that can score its {kind} again "
                                 f"(GlueStick); {type(matcher).__name__} cannot")

    def __call__(self, feats0, feats1):
        if self.verification["guided_points"]:
            matches = self.matcher(feats0, feats1, point_scores=True)
        else:
            matches = self.matcher(feats0, feats1)
        return verify_matches(feats0, feats1, matches, self.verification, self.rescore_lines, self.rescore_points)

    def __getattr__(self, name):  # only called for names this wrapper lacks
        if "matcher" not in self.__dict__:  # e.g. during unpickling
            raise AttributeError(name)
        return getattr(self.__dict__["matcher"], name)
