"""Geometric verification: a fundamental matrix from the point matches removes what disagrees."""

from pathlib import Path

import numpy as np
import pytest

from gluestick_loc.abstention import SupportedMatcher
from gluestick_loc.config import ConfigError, load_config
from gluestick_loc.models import build_matcher
from gluestick_loc.verification import VerifiedMatcher, check_conf, epipolar_overlap, verify_matches

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
ASSETS = Path(__file__).resolve().parents[1] / "gluestick_loc" / "assets" / "train_images"


def _project(R, t, X):
    x = (X @ R.T + t) @ K.T
    return x[..., :2] / x[..., 2:]


def _two_views(seed: int):
    """World points / segment endpoints 4-8 m in front of camera 0; camera 1 moved 1 m sideways."""
    rng = np.random.default_rng(seed)
    R0, t0 = np.eye(3), np.zeros(3)
    R1 = _small_rotation(rng)
    t1 = np.array([-1.0, 0.1, 0.2])
    def points(n):
        uv = rng.uniform([40, 40], [600, 440], (n, 2))
        z = rng.uniform(4, 8, n)
        return np.concatenate([(uv - K[:2, 2]) / 500.0 * z[:, None], z[:, None]], axis=1)
    return rng, (R0, t0), (R1, t1), points


def _small_rotation(rng):
    w = rng.normal(size=3) * 0.05
    th = np.linalg.norm(w)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def _pair(seed: int, n_true: int, n_wrong: int, n_lines: int = 0, n_wrong_lines: int = 0):
    """FeatureDicts of two views and a MatchDict: n_true correct point matches, n_wrong random
    ones, n_lines correct and n_wrong_lines shuffled line matches."""
    rng, (R0, t0), (R1, t1), points = _two_views(seed)
    X = points(n_true + n_wrong)
    kp0, kp1 = _project(R0, t0, X), _project(R1, t1, X)
    kp1[n_true:] = rng.uniform([0, 0], [640, 480], (n_wrong, 2))  # wrong partners
    kp0 = kp0 + rng.normal(scale=0.5, size=kp0.shape)
    kp1 = kp1 + rng.normal(scale=0.5, size=kp1.shape)
    n = len(X)
    A = points(n_lines + n_wrong_lines)  # 3D segments of 0.3-1 m from A
    d = rng.normal(size=A.shape)
    B = A + d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.3, 1.0, (len(A), 1))
    L = np.stack([A, B], axis=1)  # (M,2,3)
    lines0, lines1 = _project(R0, t0, L), _project(R1, t1, L)
    m = len(L)
    line_m0 = np.arange(m)
    if n_wrong_lines:  # the last n_wrong_lines lines of image 0 point at unrelated 20-80 px segments
        centre = rng.uniform([0, 0], [640, 480], (n_wrong_lines, 1, 2))
        angle = rng.uniform(0, np.pi, n_wrong_lines)
        half = rng.uniform(10, 40, n_wrong_lines)[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
        lines1[n_lines:] = centre + np.stack([-half, half], axis=1)
    feats0 = {"keypoints": kp0, "lines": lines0}
    feats1 = {"keypoints": kp1, "lines": lines1}
    matches = {
        "matches0": np.arange(n), "matches1": np.arange(n),
        "matching_scores0": np.ones(n, np.float32), "matching_scores1": np.ones(n, np.float32),
        "line_matches0": line_m0.copy(), "line_matches1": line_m0.copy(),
        "line_matching_scores0": np.ones(m, np.float32), "line_matching_scores1": np.ones(m, np.float32),
        "raw_line_scores": np.zeros((m, m), np.float32),
    }
    return feats0, feats1, matches


ON = {"model": "fundamental"}
PLANAR = {**ON, "planar_ratio": 0.8}


def test_wrong_point_matches_are_removed_and_correct_ones_kept():
    feats0, feats1, matches = _pair(0, n_true=80, n_wrong=40)
    out = verify_matches(feats0, feats1, matches, ON)
    kept = out["matches0"] >= 0
    assert kept[:80].mean() >= 0.95
    assert kept[80:].mean() <= 0.1
    # both directions agree and removed matches score 0
    assert np.array_equal(out["matches1"][out["matches0"][kept]], np.flatnonzero(kept))
    assert (out["matching_scores0"][~kept] == 0).all() and (out["matching_scores1"][~kept] == 0).all()
    assert (matches["matches0"] >= 0).all()  # the input is left alone


def test_line_matches_must_overlap_along_the_epipolar_lines():
    feats0, feats1, matches = _pair(1, n_true=60, n_wrong=0, n_lines=40, n_wrong_lines=40)
    out = verify_matches(feats0, feats1, matches, ON)
    kept = out["line_matches0"] >= 0
    assert kept[:40].mean() >= 0.95
    assert kept[40:].mean() <= 0.4  # a random segment still meets the epipolar band now and then
    assert (out["line_matching_scores0"][~kept] == 0).all()
    off = verify_matches(feats0, feats1, matches, {**ON, "lines": False})
    assert (off["line_matches0"] >= 0).all()


def test_the_overlap_test_uses_F_in_the_right_direction():
    feats0, feats1, matches = _pair(2, n_true=60, n_wrong=0, n_lines=30)
    from gluestick_loc.verification import fundamental_inliers

    F, inl = fundamental_inliers(feats0["keypoints"], feats1["keypoints"], check_conf(ON))
    assert inl.mean() > 0.95
    assert epipolar_overlap(F, feats0["lines"], feats1["lines"], 4.0).mean() >= 0.95
    # a segment shifted far along its own line no longer overlaps its partner
    seg1 = feats1["lines"].copy()
    d = seg1[:, 1] - seg1[:, 0]
    shifted = seg1 + 3.0 * d[:, None, :]
    assert epipolar_overlap(F, feats0["lines"], shifted, 4.0).mean() <= 0.2


def test_matches_of_unrelated_images_are_all_refused():
    feats0, feats1, matches = _pair(3, n_true=0, n_wrong=60, n_lines=0, n_wrong_lines=30)
    out = verify_matches(feats0, feats1, matches, ON)
    assert (out["matches0"] == -1).all() and (out["matches1"] == -1).all()
    assert (out["line_matches0"] == -1).all() and (out["line_matches1"] == -1).all()


def test_too_few_matches_abstain_and_off_changes_nothing():
    feats0, feats1, matches = _pair(4, n_true=10, n_wrong=0, n_lines=5)
    assert (verify_matches(feats0, feats1, matches, ON)["matches0"] == -1).all()  # 10 < min_inliers 15
    assert (verify_matches(feats0, feats1, matches, {**ON, "min_inliers": 8})["matches0"] >= 0).sum() >= 9
    off = verify_matches(feats0, feats1, matches, {})
    assert all(np.array_equal(off[k], matches[k]) for k in matches)


def test_bad_settings_name_the_key():
    with pytest.raises(ValueError, match="Unknown verification keys \\['max_eror'\\]"):
        check_conf({"max_eror": 2})
    with pytest.raises(ValueError, match="verification.model must be one of"):
        check_conf({"model": "homografy"})
    with pytest.raises(ConfigError, match="max_eror"):
        load_config("sift_gluestick", ["matcher.verification.max_eror=2"])


def test_a_config_with_verification_builds_a_verified_matcher():
    conf = load_config("weightfree", ["matcher.verification.model=fundamental"])
    m = build_matcher(conf.matcher)
    # verification first, then the pair's joint support decides on the verified matches
    assert isinstance(m, SupportedMatcher) and isinstance(m.matcher, VerifiedMatcher)
    assert m.verification["min_inliers"] == 15 and m.support.min_support == 10
    assert m.conf["ratio_threshold"] == 0.8  # attributes of the wrapped matcher
    assert not isinstance(build_matcher(load_config("weightfree").matcher).matcher, VerifiedMatcher)


def test_default_matcher_keeps_the_facade_pair_and_refuses_another_place():
    from gluestick_loc import Matcher

    m = Matcher("sift_gluestick")
    pair = m(ASSETS / "gluestick_pair_img1.jpg", ASSETS / "gluestick_pair_img2.jpg")
    assert len(pair.point_matches) >= 25 and len(pair.line_matches) >= 40
    other = m(ASSETS / "gluestick_pair_img1.jpg", ASSETS / "sacre_coeur_32809961_8274055477.jpg")
    assert len(other.point_matches) == 0 and len(other.line_matches) == 0


def _planar_pair(seed: int, n_true: int, n_wrong: int, n_lines: int):
    """As _pair, but every point and segment lies on the plane z = 6 m: one homography."""
    rng, (R0, t0), (R1, t1), _ = _two_views(seed)
    def on_plane(n):
        uv = rng.uniform([40, 40], [600, 440], (n, 2))
        return np.concatenate([(uv - K[:2, 2]) / 500.0 * 6.0, np.full((n, 1), 6.0)], axis=1)
    X = on_plane(n_true + n_wrong)
    kp0 = _project(R0, t0, X) + rng.normal(scale=0.5, size=(len(X), 2))
    kp1 = _project(R1, t1, X) + rng.normal(scale=0.5, size=(len(X), 2))
    kp1[n_true:] = rng.uniform([0, 0], [640, 480], (n_wrong, 2))
    A = on_plane(n_lines)
    d = rng.normal(size=(n_lines, 2))
    B = A + np.concatenate([d / np.linalg.norm(d, axis=1, keepdims=True) * 0.6, np.zeros((n_lines, 1))], axis=1)
    L = np.stack([A, B], axis=1)
    feats0 = {"keypoints": kp0, "lines": _project(R0, t0, L)}
    feats1 = {"keypoints": kp1, "lines": _project(R1, t1, L)}
    n, m = len(X), n_lines
    matches = {
        "matches0": np.arange(n), "matches1": np.arange(n),
        "matching_scores0": np.ones(n, np.float32), "matching_scores1": np.ones(n, np.float32),
        "line_matches0": np.arange(m), "line_matches1": np.arange(m),
        "line_matching_scores0": np.ones(m, np.float32), "line_matching_scores1": np.ones(m, np.float32),
    }
    return feats0, feats1, matches


def test_a_planar_scene_is_verified_with_a_homography():
    feats0, feats1, matches = _planar_pair(7, n_true=100, n_wrong=60, n_lines=30)
    with_h = verify_matches(feats0, feats1, matches, PLANAR)
    f_only = verify_matches(feats0, feats1, matches, ON)
    kept_h, kept_f = with_h["matches0"] >= 0, f_only["matches0"] >= 0
    assert kept_h[:100].mean() >= 0.95
    assert kept_h[100:].sum() <= 1  # a wrong match must land within 2 px of its true partner
    assert kept_f[100:].sum() >= kept_h[100:].sum()  # the epipolar band is wider than a point
    assert (with_h["line_matches0"] >= 0).mean() >= 0.9
    # a segment moved 10 px off its partner's line fails the homography test
    moved = {**feats1, "lines": feats1["lines"] + np.array([0.0, 10.0])}
    assert (verify_matches(feats0, moved, matches, PLANAR)["line_matches0"] >= 0).mean() <= 0.2


def test_a_scene_with_depth_keeps_the_fundamental_matrix():
    feats0, feats1, matches = _pair(8, n_true=80, n_wrong=20, n_lines=20)
    with_h = verify_matches(feats0, feats1, matches, PLANAR)
    f_only = verify_matches(feats0, feats1, matches, ON)
    assert all(np.array_equal(with_h[k], f_only[k]) for k in matches)


GUIDED = {**ON, "guided_lines": True}


def _guided_case(seed: int = 9):
    """A verified pair of 40 true lines; image 1 also holds, for each of the first 20, a copy
    moved 250 px across the (near-horizontal) epipolar lines, which the network preferred: raw
    line scores 45 for the copy, 40 for the true partner (the shipped model's line dustbin
    scores 22.4), and those 20 lines matched to their copies."""
    feats0, feats1, matches = _pair(seed, n_true=60, n_wrong=0, n_lines=40)
    m = 40
    copies = feats1["lines"][:20] + np.array([0.0, 250.0])
    feats1["lines"] = np.concatenate([feats1["lines"], copies])
    raw = np.full((m, m + 20), -5.0, np.float32)
    raw[np.arange(m), np.arange(m)] = 40.0
    raw[np.arange(20), m + np.arange(20)] = 45.0
    lm0 = np.arange(m)
    lm0[:20] += m
    lm1 = np.full(m + 20, -1)
    lm1[lm0] = np.arange(m)
    matches.update(line_matches0=lm0, line_matches1=lm1, line_matching_scores1=np.ones(m + 20, np.float32),
                   raw_line_scores=raw)
    return feats0, feats1, matches


def test_guided_line_matching_finds_the_partner_the_geometry_allows():
    matcher = build_matcher(load_config("sift_gluestick").matcher)  # GlueStick: can score lines again
    feats0, feats1, matches = _guided_case()
    plain = verify_matches(feats0, feats1, matches, ON)
    guided = verify_matches(feats0, feats1, matches, GUIDED, matcher.rescore_lines)
    lm_plain, lm_guided = plain["line_matches0"], guided["line_matches0"]
    assert (lm_plain[:20] == np.arange(20)).sum() == 0  # verification alone can only drop them
    # the true partners, found again, except where a line runs along the epipolar lines (its
    # candidates cannot be tested, so guidance does not admit them)
    assert (lm_guided[:20] == np.arange(20)).sum() >= 14
    assert np.array_equal(lm_guided[20:], np.arange(20, 40))  # verified matches stay
    assert not ((lm_guided >= 0) & (lm_guided != np.arange(40))).any()
    ok = lm_guided >= 0
    assert np.array_equal(guided["line_matches1"][lm_guided[ok]], np.flatnonzero(ok))
    assert (guided["line_matching_scores0"][~ok] == 0).all() and (guided["line_matching_scores0"][ok] > 0).all()
    # a pair that abstains stays empty: guidance never adds matches to an unverified pair
    f0, f1, unrelated = _pair(3, n_true=0, n_wrong=60, n_lines=0, n_wrong_lines=30)
    unrelated["raw_line_scores"] = np.eye(30, dtype=np.float32) * 40
    out = verify_matches(f0, f1, unrelated, GUIDED, matcher.rescore_lines)
    assert (out["line_matches0"] == -1).all()


def test_guided_line_threshold_and_matchers_that_cannot_rescore():
    matcher = build_matcher(load_config("sift_gluestick").matcher)
    feats0, feats1, matches = _guided_case()
    # true partners 1.6 above the line dustbin (22.4): each scores about 0.83 once the copies are gone
    matches["raw_line_scores"][np.arange(40), np.arange(40)] = 24.0

    def num_lines(threshold):
        out = verify_matches(feats0, feats1, matches, {**GUIDED, "guided_line_threshold": threshold},
                             matcher.rescore_lines)
        return int((out["line_matches0"] >= 0).sum())

    assert num_lines(None) >= 34  # the matcher's own line threshold (0.05)
    assert num_lines(0.5) == num_lines(None)
    assert num_lines(0.9) == 0  # a score must exceed the threshold
    with pytest.raises(ValueError, match="guided_line_threshold must be in \\[0, 1\\)"):
        check_conf({**GUIDED, "guided_line_threshold": 2})
    with pytest.raises(ValueError, match="guided_lines needs a matcher that can score its lines again"):
        build_matcher(load_config("weightfree", ["matcher.verification.model=fundamental",
                                                 "matcher.verification.guided_lines=true"]).matcher)


def test_the_pairwise_overlap_test_equals_the_per_pair_one():
    from gluestick_loc.verification import epipolar_overlap_pairwise, fundamental_inliers, homography_inliers

    feats0, feats1, _ = _pair(10, n_true=60, n_wrong=0, n_lines=30, n_wrong_lines=25)
    F, _ = fundamental_inliers(feats0["keypoints"], feats1["keypoints"], check_conf(ON))
    l0, l1 = feats0["lines"], feats1["lines"]
    i, j = np.divmod(np.arange(len(l0) * len(l1)), len(l1))
    for untestable in (True, False):
        every = epipolar_overlap_pairwise(F, l0, l1, 2.0, 0.05, untestable)
        assert every.shape == (55, 55) and 0.05 < every.mean() < 0.95
        assert np.array_equal(every.ravel(), epipolar_overlap(F, l0[i], l1[j], 2.0, 0.05, untestable))
    assert epipolar_overlap_pairwise(F, l0[:0], l1, 2.0).shape == (0, 55)
    # the homography test, every pair at once, equals the per-pair one too
    from gluestick_loc.verification import homography_line_agreement, pairwise_line_consistency

    pf0, pf1, _ = _planar_pair(13, n_true=40, n_wrong=0, n_lines=30)
    H, _ = homography_inliers(pf0["keypoints"], pf1["keypoints"], check_conf(ON))
    d = pf1["lines"][:, 1] - pf1["lines"][:, 0]
    normal = np.stack([-d[:, 1], d[:, 0]], -1) / np.linalg.norm(d, axis=1, keepdims=True)
    shifted = pf1["lines"] + (3.0 * normal * (np.arange(30) % 2)[:, None])[:, None]  # odd ones 3 px off their line
    every = pairwise_line_consistency(None, H, pf0["lines"], shifted, check_conf(ON))
    i, j = np.divmod(np.arange(30 * 30), 30)
    assert np.array_equal(every.ravel(), homography_line_agreement(H, pf0["lines"][i], shifted[j], 2.0))
    assert every[np.arange(0, 30, 2), np.arange(0, 30, 2)].all() and not every[np.arange(1, 30, 2), np.arange(1, 30, 2)].any()


def _guided_points_case(seed: int = 11):
    """80 true point matches of which the network sent the first 30 to another true point
    (raw score 55, the true partner 50; the shipped model's point dustbin scores 29.4)."""
    feats0, feats1, matches = _pair(seed, n_true=80, n_wrong=0)
    n = 80
    wrong = np.roll(np.arange(30), 7)
    raw = np.full((n, n), -5.0, np.float32)
    raw[np.arange(n), np.arange(n)] = 50.0
    raw[np.arange(30), wrong] = 55.0
    m0 = np.arange(n)
    m0[:30] = wrong
    matches.update(matches0=m0, matches1=np.argsort(m0), raw_point_scores=raw)
    return feats0, feats1, matches


def test_guided_point_matching_finds_the_partner_the_geometry_allows():
    matcher = build_matcher(load_config("sift_gluestick").matcher)
    feats0, feats1, matches = _guided_points_case()
    conf = {**ON, "guided_points": True}
    plain = verify_matches(feats0, feats1, matches, ON)
    guided = verify_matches(feats0, feats1, matches, conf, rescore_points=matcher.rescore_points)
    m_plain, m_guided = plain["matches0"], guided["matches0"]
    assert (m_plain[:30] == np.arange(30)).sum() == 0 and (m_plain[30:] == np.arange(30, 80)).all()
    assert (m_guided[:30] == np.arange(30)).sum() >= 26  # their true partners, found again
    assert (m_guided[30:] == np.arange(30, 80)).all()  # verified matches stay
    assert ((m_guided >= 0) & (m_guided != np.arange(80))).sum() <= 2  # a wrong point can sit on the epipolar line
    ok = m_guided >= 0
    assert np.array_equal(guided["matches1"][m_guided[ok]], np.flatnonzero(ok))
    assert (guided["matching_scores0"][~ok] == 0).all() and (guided["matching_scores0"][ok] > 0).all()
    assert "raw_point_scores" not in guided and "raw_point_scores" not in plain  # never passed on


def test_the_pairwise_point_test_is_the_sampson_or_transfer_error():
    from gluestick_loc.verification import fundamental_inliers, pairwise_point_consistency

    feats0, feats1, _ = _pair(12, n_true=60, n_wrong=0)
    kp0, kp1 = feats0["keypoints"], feats1["keypoints"]
    F, _ = fundamental_inliers(kp0, kp1, check_conf(ON))
    every = pairwise_point_consistency(F, None, kp0, kp1, 2.0)
    x0 = np.c_[kp0, np.ones(60)]
    x1 = np.c_[kp1, np.ones(60)]
    for i, j in [(0, 0), (3, 3), (5, 9), (10, 2), (59, 59)]:
        l1, l0 = F @ x0[i], F.T @ x1[j]
        sampson = (x1[j] @ F @ x0[i]) ** 2 / (l1[0] ** 2 + l1[1] ** 2 + l0[0] ** 2 + l0[1] ** 2)
        assert every[i, j] == (sampson <= 4.0)
    assert every[np.arange(60), np.arange(60)].mean() > 0.95 and every.mean() < 0.2
    H = np.array([[1.0, 0.02, 5.0], [0.0, 1.0, -3.0], [0.0, 0.0, 1.0]])
    moved = kp0 @ H[:2, :2].T + H[:2, 2]
    near = pairwise_point_consistency(None, H, kp0, moved + 1.5, 2.0)  # 2.1 px off: fails
    assert np.diag(pairwise_point_consistency(None, H, kp0, moved + 1.0, 2.0)).all() and not np.diag(near).any()


def test_the_default_matcher_guides_its_points_and_passes_no_score_matrix_on():
    from gluestick_loc import Matcher

    m = Matcher("sift_gluestick")
    assert m.matcher.verification["guided_points"]
    off = Matcher("sift_gluestick", ["matcher.verification.guided_points=false"])
    pair = m(ASSETS / "gluestick_pair_img1.jpg", ASSETS / "gluestick_pair_img2.jpg")
    plain = off(ASSETS / "gluestick_pair_img1.jpg", ASSETS / "gluestick_pair_img2.jpg")
    assert "raw_point_scores" not in pair.matches
    kept = plain.matches["matches0"] >= 0
    assert (pair.matches["matches0"][kept] == plain.matches["matches0"][kept]).all()  # verified matches stay
    assert len(pair.point_matches) >= len(plain.point_matches)
    with pytest.raises(ValueError, match="guided_points needs a matcher that can score its points again"):
        build_matcher(load_config("weightfree", ["matcher.verification.model=fundamental",
                                                 "matcher.verification.guided_points=true"]).matcher)
