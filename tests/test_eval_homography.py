"""Homography evaluation: fixed warps, point+line RANSAC, corner error, end to end on a real photo."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from gluestick_loc.evaluation import homography as hg

DATA = Path(__file__).parent / "data"
PHOTOS = sorted((DATA / "sacre_coeur").glob("*.jpg"))


def _apply(H, x):
    q = np.concatenate([x, np.ones((len(x), 1))], 1) @ H.T
    return q[:, :2] / q[:, 2:]


def _dot_centroid(img):
    ys, xs = np.nonzero(img > 20)
    w = img[ys, xs].astype(np.float64)
    return np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])


@pytest.mark.parametrize("k", [1, 2, 3])
def test_rot90_matrix_follows_np_rot90(k):
    img = np.zeros((30, 50), np.uint8)
    img[7, 11] = 255
    M, size = hg.rot90_matrix(k, (50, 30))
    rot = np.rot90(img, k)
    assert size == (rot.shape[1], rot.shape[0])
    np.testing.assert_allclose(_apply(M, np.array([[11.0, 7.0]]))[0], _dot_centroid(rot))


def test_sampled_warp_is_covered_by_image0_and_maps_pixels_like_warpPerspective():
    size = (200, 150)
    H = hg.sample_homography(np.random.default_rng([0, 3, 0]), size)
    np.testing.assert_array_equal(H, hg.sample_homography(np.random.default_rng([0, 3, 0]), size))
    back = _apply(np.linalg.inv(H), hg.image_corners(size))  # image-1 corners in image 0
    assert (back >= -0.5 - 1e-6).all() and (back <= np.array(size) - 0.5 + 1e-6).all()
    # a blurred dot lands where H (hloc pixel centres) says
    img = np.zeros((150, 200), np.float32)
    img[60, 90] = 1.0
    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    img = (img / img.max() * 255).astype(np.uint8)
    warped = cv2.warpPerspective(img, H, size, flags=cv2.INTER_LINEAR)
    np.testing.assert_allclose(_dot_centroid(warped), _apply(H, np.array([[90.0, 60.0]]))[0], atol=0.3)


def test_make_pairs_is_fixed_and_rotated_pairs_compose_the_rotation():
    a = hg.make_pairs(PHOTOS[:2], num_warps=1, seed=0, max_size=160)
    b = hg.make_pairs(PHOTOS[:2], num_warps=1, seed=0, max_size=160)
    assert [p["name"] for p in a] == [p["name"] for p in b]
    for p, q in zip(a, b):
        np.testing.assert_array_equal(p["image1"], q["image1"])
        np.testing.assert_array_equal(p["H"], q["H"])
    assert max(a[0]["image0"].shape) == 160
    rot = hg.make_pairs(PHOTOS[:3], seed=0, max_size=160, rotated=True)
    assert [p["rotation"] for p in rot] == [1, 2, 3]
    for p in rot:
        h1, w1 = p["image1"].shape
        # the image-0 centre maps inside the rotated image 1
        c = _apply(p["H"], np.array([[p["image0"].shape[1] / 2, p["image0"].shape[0] / 2]]))[0]
        assert 0 <= c[0] < w1 and 0 <= c[1] < h1


def _random_H():
    return np.array([[0.9, 0.1, 20.0], [-0.05, 1.1, -10.0], [2e-4, -1e-4, 1.0]])


def test_ransac_recovers_the_homography_from_points_lines_and_both():
    rng = np.random.default_rng(0)
    H = _random_H()
    x0 = rng.uniform(0, 400, (120, 2))
    x1 = _apply(H, x0) + rng.normal(0, 0.3, (120, 2))
    x1[:40] = rng.uniform(0, 400, (40, 2))  # outliers
    s0 = rng.uniform(0, 400, (60, 2, 2))
    s1 = np.stack([_apply(H, s0[:, 0]), _apply(H, s0[:, 1])], 1)
    d = s1[:, 1] - s1[:, 0]
    s1 = s1 + rng.uniform(-0.3, 0.3, (60, 2, 1)) * d[:, None]  # endpoints slide along the line
    s1 += rng.normal(0, 0.3, s1.shape)
    s1[:20] = rng.uniform(0, 400, (20, 2, 2))
    none = np.zeros((0, 2))
    for Hest, n_in in [(hg.ransac_homography(x0, x1), 80), (hg.ransac_homography(none, none, s0, s1), 40),
                       (hg.ransac_homography(x0, x1, s0, s1), 120)]:
        H_est, inl = Hest
        assert hg.corner_error(H_est, H, (400, 400)) < 1.0
        assert abs(inl.sum() - n_in) <= 3
    # OpenCV on points agrees
    assert hg.corner_error(hg.opencv_homography(x0, x1), H, (400, 400)) < 1.0


def test_ransac_degenerate_inputs_do_not_crash():
    none = np.zeros((0, 2))
    assert hg.ransac_homography(np.ones((3, 2)), np.ones((3, 2)))[0] is None  # < 4 features
    same = np.ones((10, 2))
    H, inl = hg.ransac_homography(same, same)  # all points identical: no finite model
    assert H is None or np.isfinite(H).all()
    assert hg.corner_error(None, np.eye(3), (10, 10)) == np.inf
    assert hg.corner_error(np.eye(3), np.eye(3), (10, 10)) == 0.0
    assert hg.opencv_homography(none, none) is None


def test_evaluate_pairs_real_photo_with_rotation_search_and_a_degenerate_pair():
    from gluestick_loc.api import Matcher

    m = Matcher("weightfree")
    upright = hg.make_pairs(PHOTOS[1:2], num_warps=1, seed=0, max_size=320)
    rotated = hg.make_pairs(PHOTOS[1:2], seed=0, max_size=320, rotated=True)  # photo index 0 -> 90 deg
    degenerate = [{**upright[0], "name": "singular", "H": np.zeros((3, 3))}]
    r = hg.evaluate_pairs(m, upright + degenerate)
    good, bad = r["per_pair"]
    assert good["corner_error"]["points"] < 3.0 and good["points"]["precision"] > 0.5
    # the same fits without the junction nodes among the points (a junction still counts through its lines)
    assert good["corner_error"]["keypoints"] < 3.0 and good["corner_error"]["keypoints+lines"] < 3.0
    assert good["lines"]["recall"] > 0.1
    assert bad["points"]["recall"] == 0.0 and bad["lines"]["recall"] == 0.0
    assert bad["corner_error"]["points"] == np.inf
    assert 0.0 < r["variants"]["points"]["auc@10"] <= 0.5 + 1e-9  # one of two pairs can count
    m4 = Matcher("weightfree", rotations=4)
    r4 = hg.evaluate_pairs(m4, rotated)
    (p,) = r4["per_pair"]
    assert p["rotation_found"] == (4 - p["rotation_gt"]) % 4
    assert p["corner_error"]["points+lines"] < 3.0
