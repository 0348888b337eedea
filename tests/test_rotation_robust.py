"""Rotation-robust matching (``rotations=4``): the bundled real pair matches as well when the
second photo is turned by 90, 180 or 270 degrees as when it is upright."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from gluestick_loc.api import Matcher, rotate_coords

DATA = Path(__file__).parent / "data" / "gluestick_pair"
OVERRIDES = ["extractor.resize_max=640"]


def _read(name):
    return cv2.cvtColor(cv2.imread(str(DATA / name)), cv2.COLOR_BGR2RGB)


def _f_inliers(p0, p1) -> int:
    """Inliers of a fundamental matrix fitted by RANSAC (3 px at the photos' full resolution)."""
    if len(p0) < 8:
        return 0
    _, mask = cv2.findFundamentalMat(p0.astype(np.float64), p1.astype(np.float64), cv2.USAC_MAGSAC, 3.0, 0.999, 10000)
    return 0 if mask is None else int(mask.sum())


def _segment_distance(a, b) -> np.ndarray:
    """(M, N) largest endpoint distance between segments a (M, 2, 2) and b (N, 2, 2), best order."""
    d = np.linalg.norm(a[:, None] - b[None], axis=-1).max(-1)
    d_rev = np.linalg.norm(a[:, None] - b[None, :, ::-1], axis=-1).max(-1)
    return np.minimum(d, d_rev)


def _same_line_matches(a0, a1, b0, b1, tol=2.0) -> np.ndarray:
    """(M,) bool: the line match (a0[i], a1[i]) is one of the matches (b0, b1), within tol px."""
    if len(a0) == 0 or len(b0) == 0:
        return np.zeros(len(a0), bool)
    return ((_segment_distance(a0, b0) < tol) & (_segment_distance(a1, b1) < tol)).any(1)


@pytest.fixture(scope="module")
def matcher_pair(request):
    name = request.param
    from gluestick_loc.weights import MissingWeightsError

    try:
        m1 = Matcher(name, OVERRIDES, rotations=1)
    except MissingWeightsError as err:
        pytest.skip(f"{name}: {str(err).splitlines()[0]}")
    return m1, Matcher(name, OVERRIDES, rotations=4)


@pytest.fixture(scope="module")
def images():
    return _read("img1.jpg"), _read("img2.jpg")


@pytest.fixture(scope="module")
def baseline(matcher_pair, images):
    return matcher_pair[0](*images)


@pytest.mark.parametrize("matcher_pair", ["weightfree", "gluestick"], indirect=True)
@pytest.mark.parametrize("k", [1, 2, 3])
def test_rotated_second_photo_matches_as_well(matcher_pair, images, baseline, k):
    img0, img1 = images
    base_pts = baseline.matched_points
    base_lines = baseline.matched_lines
    base_inl = _f_inliers(*base_pts)
    n_base = len(base_pts[0]) + len(base_lines[0])
    assert base_inl >= 10 and len(base_lines[0]) >= 10  # the upright pair matches in the first place

    rotated = np.ascontiguousarray(np.rot90(img1, k))
    res = matcher_pair[1](img0, rotated)
    assert res.rotation == (4 - k) % 4  # the search undid the turn
    assert res.features1["image_size"].tolist() == [rotated.shape[1], rotated.shape[0]]

    # back to the upright photo's pixels to compare with the baseline
    size = (rotated.shape[1], rotated.shape[0])
    p0, p1 = res.matched_points
    p1 = rotate_coords(p1, 4 - k, size)
    l0, l1 = res.matched_lines
    l1 = rotate_coords(l1, 4 - k, size)
    n = len(p0) + len(l0)
    assert abs(n - n_base) <= 0.15 * n_base
    assert _f_inliers(p0, p1) >= 0.8 * base_inl
    # the line matches are the baseline's line matches (same segments in both photos)
    same = _same_line_matches(l0, l1, *base_lines)
    assert same.mean() >= 0.8
