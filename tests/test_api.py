"""gluestick_loc.Matcher: the colour order of array inputs, and the keypoint matches for geometry."""

import cv2
import numpy as np
import pytest

from gluestick_loc import Matcher
from gluestick_loc.config import PACKAGE_DIR

PAIR = [PACKAGE_DIR / "assets" / "train_images" / f"gluestick_pair_img{i}.jpg" for i in (1, 2)]


def _point_set(res) -> set[tuple]:
    a, b = res.matched_points
    return {tuple(np.round(np.concatenate([p, q])).astype(int)) for p, q in zip(a, b)}


@pytest.fixture(scope="module")
def matcher():
    return Matcher("sift_gluestick")


@pytest.fixture(scope="module")
def from_paths(matcher):
    return matcher(*PAIR)


def test_cv2_imread_arrays_with_bgr_match_as_the_paths(matcher, from_paths):
    bgr = [cv2.imread(str(p)) for p in PAIR]
    res = matcher(*bgr, color_order="bgr")
    # The path is decoded straight to grayscale (libjpeg's luma); a colour decode converted
    # afterwards differs by a few grey levels on 0.1 % of the pixels: nearly all matches agree.
    ref, got = _point_set(from_paths), _point_set(res)
    assert len(ref & got) >= 0.9 * max(len(ref), len(got)), (len(ref), len(got), len(ref & got))
    assert abs(len(res.line_matches) - len(from_paths.line_matches)) <= 0.1 * len(from_paths.line_matches)
    # The same arrays in RGB order give exactly what BGR with color_order="bgr" gives.
    rgb = matcher(*[np.ascontiguousarray(b[..., ::-1]) for b in bgr])
    assert _point_set(rgb) == got and np.array_equal(rgb.line_matches, res.line_matches)
    # bgr read as rgb (the old silent mistake) is a different grey image altogether
    wrong = matcher(*bgr)
    assert len(_point_set(wrong) & ref) < len(ref & got)


def test_color_order_is_checked(matcher):
    with pytest.raises(ValueError, match="color_order must be 'rgb' or 'bgr'"):
        Matcher("sift_gluestick", color_order="BGRA")
    with pytest.raises(ValueError, match="color_order must be 'rgb' or 'bgr'"):
        matcher.extract(np.zeros((8, 8, 3), np.uint8), color_order="hsv")


def test_matcher_default_color_order_applies_to_every_call():
    bgr = [cv2.imread(str(p)) for p in PAIR]
    m = Matcher("sift_gluestick", color_order="bgr")
    a, b = m(*bgr), m(*bgr, color_order="bgr")
    assert np.array_equal(a.point_matches, b.point_matches)


def test_keypoint_matches_leave_out_the_junction_nodes(from_paths):
    res = from_paths
    pm, km = res.point_matches, res.keypoint_matches
    j0, j1 = res.features0["num_junctions"], res.features1["num_junctions"]
    # the first num_junctions nodes are the wireframe's junctions: every line endpoint is one of them
    assert res.features0["lines_junc_idx"].max() < j0 and res.features1["lines_junc_idx"].max() < j1
    junction = (pm[:, 0] < j0) | (pm[:, 1] < j1)
    assert junction.sum() > 0 and (~junction).sum() > 0  # this pair matches both kinds
    np.testing.assert_array_equal(km, pm[~junction])
    a, b = res.matched_keypoints
    np.testing.assert_array_equal(a, res.features0["keypoints"][km[:, 0]])
    np.testing.assert_array_equal(b, res.features1["keypoints"][km[:, 1]])
