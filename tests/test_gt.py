"""Ground-truth point and line labels on hand-built scenes whose correct labels are known."""

import time
import warnings

import cv2
import numpy as np
import pytest

from gluestick_loc.gt import (
    IGNORE,
    MATCHED,
    UNMATCHED,
    label_masks,
    line_gt_depth,
    line_gt_homography,
    pair_gt_depth,
    point_gt_depth,
    point_gt_homography,
    segment_distances,
)
from gluestick_loc.viz.line_gt import draw_line_gt

W, H = 320, 240
F = 250.0


def intrinsics(f: float = F) -> np.ndarray:
    """COLMAP-convention K of a centred camera."""
    return np.array([[f, 0.0, W / 2], [0.0, f, H / 2], [0.0, 0.0, 1.0]])


K = intrinsics()


def cam_from_world_translation(center) -> np.ndarray:
    """Camera with identity rotation at ``center`` (world = camera-0 frame)."""
    T = np.eye(4)
    T[:3, 3] = -np.asarray(center, float)
    return T


def project(X_cam: np.ndarray, K_: np.ndarray = K) -> np.ndarray:
    """Camera-frame points (..., 3) -> hloc pixels (..., 2) through a COLMAP-convention K."""
    x = X_cam @ K_.T
    return x[..., :2] / x[..., 2:] - 0.5


def render_depth(K_: np.ndarray, center, wall_z: float, boxes=()) -> np.ndarray:
    """Ray-cast z-depth for an identity-rotation camera at ``center``: a wall z = wall_z (world)
    and axis-aligned boxes ((xmin, ymin, zmin), (xmax, ymax, zmax))."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack(
        [(u + 0.5 - K_[0, 2]) / K_[0, 0], (v + 0.5 - K_[1, 2]) / K_[1, 1], np.ones((H, W))], -1
    )
    o = np.asarray(center, float)
    t = (wall_z - o[2]) / d[..., 2]  # ray parameter = z-depth since d_z = 1
    for lo, hi in boxes:
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = (np.asarray(lo) - o) / d
            t1 = (np.asarray(hi) - o) / d
        t_near = np.minimum(t0, t1).max(-1)
        t_far = np.maximum(t0, t1).min(-1)
        hit = (t_near <= t_far) & (t_far > 0)
        t = np.where(hit & (t_near < t), t_near, t)
    return t


# Pure-translation pair looking at a fronto-parallel wall 3 m away: disparity f * 0.3 / 3 = 25 px.
Z = 3.0
BASELINE = 0.3
T_10 = cam_from_world_translation([BASELINE, 0, 0])
DEPTH = np.full((H, W), Z)


def to_cam1(X: np.ndarray) -> np.ndarray:
    return X @ T_10[:3, :3].T + T_10[:3, 3]


def wall_points(xy) -> np.ndarray:
    xy = np.asarray(xy, float)
    return np.concatenate([xy, np.full((*xy.shape[:-1], 1), Z)], -1)


# ----------------------------------------------------------------------------------------------
# Points
# ----------------------------------------------------------------------------------------------


def test_points_on_a_plane_match_by_reprojection():
    rng = np.random.default_rng(0)
    X = wall_points(rng.uniform([-1.0, -1.2], [1.5, 1.2], (40, 2)))
    X = X[np.argsort(X[:, 0])]
    X = X[np.r_[True, np.diff(X[:, 0]) > 0.05]]  # keep keypoints well separated
    kp0 = project(X)
    perm = rng.permutation(len(X))
    kp1 = project(to_cam1(X))[perm] + rng.uniform(-0.7, 0.7, (len(X), 2))
    gt0, gt1 = point_gt_depth(kp0, kp1, DEPTH, DEPTH, K, K, T_10)
    assert gt0.dtype == np.int64 and gt1.shape == (len(X),)
    # kp1[j] is the image of X[perm[j]].
    np.testing.assert_array_equal(gt1, perm)
    np.testing.assert_array_equal(gt0[perm], np.arange(len(X)))


def test_unmatched_out_of_image_and_missing_depth_points():
    depth0 = DEPTH.copy()
    depth0[200:, :50] = np.nan
    kp0 = np.array(
        [
            [100.0, 100.0],  # has a partner
            [150.0, 60.0],  # reprojects onto empty space in image 1
            [10.0, 100.0],  # reprojects to x = -15: out of image 1
            [20.0, 220.0],  # no depth
            [200.0, 50.0],  # partner is 4 px away: beyond the 3 px radius
        ]
    )
    kp1 = np.array([[75.0, 100.0], [175.0, 54.0], [300.0, 230.0]])
    gt0, gt1 = point_gt_depth(kp0, kp1, depth0, DEPTH, K, K, T_10)
    np.testing.assert_array_equal(gt0, [0, UNMATCHED, IGNORE, IGNORE, UNMATCHED])
    # kp1[2] reprojects to x = 325 in image 0 (width 320): IGNORE.
    np.testing.assert_array_equal(gt1, [0, UNMATCHED, IGNORE])
    # With a negative margin, the near miss becomes IGNORE instead of UNMATCHED.
    gt0, gt1 = point_gt_depth(kp0, kp1, depth0, DEPTH, K, K, T_10, ignore_radius=6.0)
    np.testing.assert_array_equal(gt0, [0, UNMATCHED, IGNORE, IGNORE, IGNORE])
    np.testing.assert_array_equal(gt1, [0, IGNORE, IGNORE])


def test_matches_are_mutual_nearest_neighbours():
    kp0 = np.array([[100.0, 100.0], [101.5, 100.0]])  # both reproject within 3 px of kp1[0]
    kp1 = np.array([[75.0, 100.0]])
    gt0, gt1 = point_gt_depth(kp0, kp1, DEPTH, DEPTH, K, K, T_10)
    np.testing.assert_array_equal(gt0, [0, UNMATCHED])
    np.testing.assert_array_equal(gt1, [0])


def test_colmap_principal_point_is_converted():
    # Image 1 zooms in 3x: a half-pixel principal point error becomes a 1 px reprojection error.
    K1 = intrinsics(3 * F)
    X = wall_points([[0.1, 0.05], [-0.1, 0.2], [0.3, -0.1]])
    kp0 = project(X)
    kp1 = project(to_cam1(X), K1)
    gt0, _ = point_gt_depth(kp0, kp1, DEPTH, DEPTH, K, K1, T_10, radius=0.3)
    np.testing.assert_array_equal(gt0, [0, 1, 2])
    # Treating COLMAP intrinsics as if they used integer pixel centres breaks the matches.
    gt0_wrong, _ = point_gt_depth(
        kp0, kp1, DEPTH, DEPTH, K, K1, T_10, radius=0.3, k_convention="hloc"
    )
    assert (gt0_wrong == UNMATCHED).all()


def test_point_occlusion_check():
    box = ((0.0, -0.2, 2.0), (0.4, 0.2, 2.1))
    depth0 = render_depth(K, [0, 0, 0], Z, [box])
    center1 = [0.6, 0, 0]
    depth1 = render_depth(K, center1, Z, [box])
    T = cam_from_world_translation(center1)
    X = wall_points([[-0.25, 0.0]])  # visible in view 0, behind the box from view 1
    kp0 = project(X)
    kp1 = project(X + T[:3, 3])  # where the hidden point would be: a keypoint on the box
    # The box point seen at kp1 reprojects elsewhere in view 0, so no match either way; the
    # occlusion test additionally keeps the hidden kp0 out of the loss.
    gt0, gt1 = point_gt_depth(kp0, kp1, depth0, depth1, K, K, T)
    np.testing.assert_array_equal(gt0, [UNMATCHED])
    np.testing.assert_array_equal(gt1, [UNMATCHED])
    gt0, gt1 = point_gt_depth(kp0, kp1, depth0, depth1, K, K, T, t_occlusion=0.1)
    np.testing.assert_array_equal(gt0, [IGNORE])
    np.testing.assert_array_equal(gt1, [UNMATCHED])  # the box is visible from view 0


def test_point_gt_homography():
    Hm = np.array([[1.2, 0.05, 10.0], [-0.03, 1.1, -5.0], [1e-4, 0.0, 1.0]])
    rng = np.random.default_rng(1)
    kp0 = rng.uniform([0, 0], [W - 1, H - 1], (30, 2))
    kp0 = kp0[np.argsort(kp0[:, 0])][::3]
    warped = np.concatenate([kp0, np.ones((len(kp0), 1))], 1) @ Hm.T
    warped = warped[:, :2] / warped[:, 2:]
    inside = (warped[:, 0] <= W - 0.5) & (warped[:, 1] <= H - 0.5) & (warped >= -0.5).all(1)
    assert 0 < inside.sum() < len(kp0)
    # Image 1 keypoints: the visible images of kp0, one point near (0, 0) that maps to x < 0
    # in image 0 and one with no partner.
    kp1 = np.concatenate([warped[inside], [[2.0, 2.0], [150.0, 3.0]]])
    gt0, gt1 = point_gt_homography(kp0, kp1, Hm, (W, H), radius=3.0, image_size0=(W, H))
    expected0 = np.full(len(kp0), IGNORE)
    expected0[inside] = np.arange(inside.sum())
    np.testing.assert_array_equal(gt0, expected0)
    np.testing.assert_array_equal(gt1, np.r_[np.flatnonzero(inside), IGNORE, UNMATCHED])
    # Singular homography: nothing can be labelled.
    gt0, gt1 = point_gt_homography(kp0, kp1, np.zeros((3, 3)), (W, H))
    assert (gt0 == IGNORE).all() and (gt1 == IGNORE).all()
    # No image 0 keypoints: the rest are UNMATCHED; without image_size0 only the negative
    # coordinates show that kp1[-2] leaves image 0.
    gt0, gt1 = point_gt_homography(np.zeros((0, 2)), kp1, Hm, (W, H))
    assert gt0.shape == (0,)
    np.testing.assert_array_equal(gt1, np.r_[np.full(inside.sum(), UNMATCHED), IGNORE, UNMATCHED])


def test_points_without_valid_depth_or_overlap_are_ignored():
    kp = np.array([[10.0, 10.0], [200.0, 100.0]])
    nan_depth = np.full((H, W), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gt0, gt1 = point_gt_depth(kp, kp, nan_depth, nan_depth, K, K, T_10)
    assert (gt0 == IGNORE).all() and (gt1 == IGNORE).all()
    # Camera 1 turned around: everything seen by camera 0 is behind it.
    T_back = np.diag([-1.0, 1.0, -1.0, 1.0])
    gt0, gt1 = point_gt_depth(kp, kp, DEPTH, DEPTH, K, K, T_back)
    assert (gt0 == IGNORE).all() and (gt1 == IGNORE).all()
    gt0, gt1 = point_gt_depth(np.zeros((0, 2)), np.zeros((0, 2)), DEPTH, DEPTH, K, K, T_10)
    assert gt0.shape == (0,) and gt1.shape == (0,)


# ----------------------------------------------------------------------------------------------
# Lines: fronto-parallel wall, pure translation
# ----------------------------------------------------------------------------------------------


def wall_lines(segments_xy) -> np.ndarray:
    """(L, 2, 3) wall points from (L, 2, 2) metric (x, y) endpoints."""
    return wall_points(np.asarray(segments_xy, float))


WALL_SEGMENTS = wall_lines(
    [
        [[-0.8, -0.6], [0.2, -0.6]],
        [[0.0, -0.3], [0.0, 0.6]],
        [[-0.5, 0.5], [0.6, 0.1]],
        [[0.3, 0.2], [1.2, 0.8]],
        [[-1.0, 0.9], [-0.2, 0.7]],
    ]
)


def test_lines_on_a_plane_map_exactly():
    lines0 = project(WALL_SEGMENTS)
    perm = np.array([3, 0, 4, 1, 2])
    lines1 = project(to_cam1(WALL_SEGMENTS))[perm]
    extra1 = project(to_cam1(wall_lines([[[0.5, -0.8], [1.1, -0.4]]])))  # only detected in view 1
    lines1 = np.concatenate([lines1, extra1])
    gt0, gt1 = line_gt_depth(lines0, lines1, DEPTH, DEPTH, K, K, T_10)
    np.testing.assert_array_equal(gt1, np.r_[perm, UNMATCHED])
    np.testing.assert_array_equal(gt0[perm], np.arange(5))
    # The paper's K = 50 gives the same labels.
    gt0_50, gt1_50 = line_gt_depth(lines0, lines1, DEPTH, DEPTH, K, K, T_10, num_samples=50)
    np.testing.assert_array_equal(gt0_50, gt0)
    np.testing.assert_array_equal(gt1_50, gt1)


def test_lines_leaving_the_other_image():
    # View-0 x = -1.8..-1.5 m projects to u = 10..35 px; in view 1 to u = -15..10: 60 % outside.
    mostly_out = wall_lines([[[-1.8, 0.0], [-1.5, 0.0]]])
    # x = -1.6..-1.2 m: u = 26..59 in view 0, u = 1..34 in view 1: all inside.
    inside = wall_lines([[[-1.6, 0.5], [-1.2, 0.5]]])
    lines0 = project(np.concatenate([mostly_out, inside]))
    lines1 = project(to_cam1(np.concatenate([mostly_out, inside])))
    lines1[0] = np.clip(lines1[0], 0, None)  # the detector only sees the visible part
    gt0, gt1 = line_gt_depth(lines0, lines1, DEPTH, DEPTH, K, K, T_10)
    np.testing.assert_array_equal(gt0, [IGNORE, 1])
    # The visible stub in view 1 reprojects inside view 0 but its partner is ignored.
    np.testing.assert_array_equal(gt1, [UNMATCHED, 1])


def test_split_line_matches_one_fragment():
    # One 200 px segment in view 0; view 1 detects it as two halves.
    long_line = wall_lines([[[-0.6, 0.1], [1.8, 0.1]]])
    lines0 = project(long_line)
    l1 = project(to_cam1(long_line))[0]
    mid = 0.5 * (l1[0] + l1[1])
    gap = (l1[1] - l1[0]) / np.linalg.norm(l1[1] - l1[0]) * 2.0
    halves = np.stack([[l1[0], mid - gap], [mid + gap, l1[1]]])
    gt0, gt1 = line_gt_depth(lines0, halves, DEPTH, DEPTH, K, K, T_10)
    assert gt0[0] in (0, 1)
    assert gt1[gt0[0]] == 0 and gt1[1 - gt0[0]] == UNMATCHED
    # Unequal fragments: the Hungarian maximises C^A * C^B, so the longer one wins.
    cut = l1[0] + 0.65 * (l1[1] - l1[0])
    fragments = np.stack([[l1[0], cut - gap], [cut + gap, l1[1]]])
    gt0, gt1 = line_gt_depth(lines0, fragments, DEPTH, DEPTH, K, K, T_10)
    np.testing.assert_array_equal(gt0, [0])
    np.testing.assert_array_equal(gt1, [0, UNMATCHED])


def test_overlap_threshold():
    long_line = wall_lines([[[-0.6, 0.1], [1.8, 0.1]]])  # 200 px, K = 10 samples every 22.2 px
    lines0 = project(long_line)
    l1 = project(to_cam1(long_line))[0]
    direction = (l1[1] - l1[0]) / np.linalg.norm(l1[1] - l1[0])
    step = np.linalg.norm(l1[1] - l1[0]) / 9
    # A fragment spanning samples 0..2 of the long line: C^B = 3 of 10.
    fragment = np.stack([l1[0], l1[0] + 2 * step * direction])[None]
    gt0, gt1 = line_gt_depth(lines0, fragment, DEPTH, DEPTH, K, K, T_10, t_overlap=0.2)
    np.testing.assert_array_equal(gt0, [0])
    gt0, gt1 = line_gt_depth(lines0, fragment, DEPTH, DEPTH, K, K, T_10, t_overlap=0.4)
    np.testing.assert_array_equal(gt0, [UNMATCHED])
    np.testing.assert_array_equal(gt1, [UNMATCHED])


def test_collinear_disjoint_segments_do_not_match():
    a = wall_lines([[[-1.0, 0.0], [-0.4, 0.0]]])
    b = wall_lines([[[0.4, 0.0], [1.0, 0.0]]])  # same infinite line, no overlap
    gt0, gt1 = line_gt_depth(project(a), project(to_cam1(b)), DEPTH, DEPTH, K, K, T_10)
    np.testing.assert_array_equal(gt0, [UNMATCHED])
    np.testing.assert_array_equal(gt1, [UNMATCHED])


# ----------------------------------------------------------------------------------------------
# Lines: a box in front of a wall
# ----------------------------------------------------------------------------------------------

WALL_Z = 4.0
BOX = ((0.85, -0.1, 2.0), (1.4, 0.5, 2.1))
CENTER_B = [1.0, 0.0, 0.0]


def occluder_scene():
    depth_a = render_depth(K, [0, 0, 0], WALL_Z, [BOX])
    depth_b = render_depth(K, CENTER_B, WALL_Z, [BOX])
    T_ba = cam_from_world_translation(CENTER_B)
    return depth_a, depth_b, T_ba


def world(points_xyz) -> np.ndarray:
    return np.asarray(points_xyz, float)


def test_occluded_line_is_ignored_and_partial_occlusion_still_matches():
    depth_a, depth_b, T_ba = occluder_scene()
    to_b = lambda X: X + T_ba[:3, 3]  # noqa: E731
    hidden = world([[0.8, 0.4, WALL_Z], [1.6, 0.4, WALL_Z]])  # behind the box seen from B
    partial = world([[0.0, 0.0, WALL_Z], [1.2, 0.0, WALL_Z]])  # 40 % behind the box from B
    visible = world([[0.2, -0.4, WALL_Z], [1.0, -0.4, WALL_Z]])
    box_line = world([[0.95, 0.05, 2.0], [1.25, 0.05, 2.0]])  # on the box front face
    box_line_b_only = world([[0.95, 0.3, 2.0], [1.25, 0.3, 2.0]])
    lines_a = project(np.stack([hidden, partial, visible, box_line]))
    partial_visible_b = world([[0.05, 0.0, WALL_Z], [0.65, 0.0, WALL_Z]])
    lines_b = project(to_b(np.stack([visible, box_line, partial_visible_b, box_line_b_only])))

    gt_a, gt_b = line_gt_depth(lines_a, lines_b, depth_a, depth_b, K, K, T_ba)
    np.testing.assert_array_equal(gt_a, [IGNORE, 2, 0, 1])
    np.testing.assert_array_equal(gt_b, [2, 3, 1, UNMATCHED])

    # Without the occlusion test (huge tolerance) the hidden line is wrongly kept as valid.
    gt_a, _ = line_gt_depth(lines_a, lines_b, depth_a, depth_b, K, K, T_ba, t_occlusion=1e9)
    assert gt_a[0] == UNMATCHED


def test_lines_without_valid_depth_or_overlap():
    lines0 = project(WALL_SEGMENTS)
    lines1 = project(to_cam1(WALL_SEGMENTS))
    nan_depth = np.full((H, W), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gt0, gt1 = line_gt_depth(lines0, lines1, nan_depth, DEPTH, K, K, T_10)
    assert (gt0 == IGNORE).all()
    # Image 1 samples reproject into image 0 but find no depth there: occlusion test impossible.
    assert (gt1 == IGNORE).all()
    T_back = np.diag([-1.0, 1.0, -1.0, 1.0])
    gt0, gt1 = line_gt_depth(lines0, lines1, DEPTH, DEPTH, K, K, T_back)
    assert (gt0 == IGNORE).all() and (gt1 == IGNORE).all()


def test_empty_line_sets():
    lines = project(WALL_SEGMENTS)
    gt0, gt1 = line_gt_depth(np.zeros((0, 2, 2)), lines, DEPTH, DEPTH, K, K, T_10)
    assert gt0.shape == (0,) and gt0.dtype == np.int64
    assert gt1.shape == (5,) and set(gt1.tolist()) <= {UNMATCHED, IGNORE}
    gt0, gt1 = line_gt_depth(np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), DEPTH, DEPTH, K, K, T_10)
    assert gt0.shape == (0,) and gt1.shape == (0,)
    gt0, gt1 = line_gt_homography(lines, np.zeros((0, 2, 2)), np.eye(3), (W, H), (W, H))
    assert gt0.shape == (5,) and (gt0 == UNMATCHED).all() and gt1.shape == (0,)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="lines0"):
        line_gt_depth(np.zeros((3, 3)), np.zeros((0, 2, 2)), DEPTH, DEPTH, K, K, T_10)
    with pytest.raises(ValueError, match="T_1_from_0"):
        line_gt_depth(np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), DEPTH, DEPTH, K, K, np.eye(3))
    with pytest.raises(ValueError, match="depth1"):
        point_gt_depth(np.zeros((1, 2)), np.zeros((1, 2)), DEPTH, DEPTH[None], K, K, T_10)


# ----------------------------------------------------------------------------------------------
# Lines: homographies
# ----------------------------------------------------------------------------------------------


def test_line_gt_homography():
    Hm = np.array([[0.9, 0.1, 20.0], [-0.05, 1.05, 10.0], [2e-4, -1e-4, 1.0]])
    lines0 = np.array(
        [
            [[20.0, 30.0], [150.0, 40.0]],
            [[60.0, 200.0], [70.0, 80.0]],
            [[200.0, 150.0], [300.0, 220.0]],
            [[100.0, 100.0], [180.0, 180.0]],
        ]
    )
    homog = np.concatenate([lines0, np.ones((4, 2, 1))], -1) @ Hm.T
    lines1 = (homog[..., :2] / homog[..., 2:])[[2, 0, 3, 1]]
    gt0, gt1 = line_gt_homography(lines0, lines1, Hm, (W, H), (W, H))
    np.testing.assert_array_equal(gt1, [2, 0, 3, 1])
    np.testing.assert_array_equal(gt0, [1, 3, 0, 2])
    # A translation pushing everything out of image 1: all IGNORE.
    shift = np.array([[1.0, 0.0, 1000.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    gt0, gt1 = line_gt_homography(lines0, lines1, shift, (W, H), (W, H))
    assert (gt0 == IGNORE).all() and (gt1 == IGNORE).all()
    # Degenerate homographies.
    rank2 = np.array([[1.0, 2, 3], [2, 4, 6], [0, 0, 1]])
    for bad in (np.zeros((3, 3)), np.full((3, 3), np.nan), rank2):
        gt0, gt1 = line_gt_homography(lines0, lines1, bad, (W, H), (W, H))
        assert (gt0 == IGNORE).all() and (gt1 == IGNORE).all()


def test_many_lines_are_fast():
    rng = np.random.default_rng(5)
    ends = rng.uniform([-1.7, -1.3], [1.7, 1.3], (300, 2, 2))
    segs = wall_lines(ends)
    lines0 = project(segs)
    lines1 = project(to_cam1(segs)) + rng.normal(0, 0.5, (300, 2, 2))
    start = time.perf_counter()
    gt0, gt1 = line_gt_depth(lines0, lines1, DEPTH, DEPTH, K, K, T_10, num_samples=50)
    assert time.perf_counter() - start < 10.0
    matched, unmatched, ignored = label_masks(gt0)
    assert matched.sum() > 200
    # Random segments cross each other, but every match must be a true one or its near twin.
    d = np.linalg.norm(lines1[gt0[matched]] - project(to_cam1(segs))[matched], axis=-1).max(-1)
    assert np.median(d) < 2.0
    assert (gt1[gt0[matched]] == np.flatnonzero(matched)).all()
    assert MATCHED == 0 and not (matched & (unmatched | ignored)).any()


# ----------------------------------------------------------------------------------------------
# Figure
# ----------------------------------------------------------------------------------------------


def test_draw_line_gt_writes_a_side_by_side_png(tmp_path):
    image = np.full((H, W), 128, np.uint8)
    lines0 = np.array([[[10.0, y], [100.0, y]] for y in (10.0, 50.0, 90.0)])
    gt0 = np.array([0, UNMATCHED, IGNORE])
    gt1 = np.array([0, IGNORE])
    path = tmp_path / "fig" / "gt.png"
    canvas = draw_line_gt(image, image, lines0, lines0[:2], gt0, gt1, path)
    png = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert png.shape == canvas.shape == (H, 2 * W + 10, 3)
    np.testing.assert_array_equal(png, canvas)
    assert tuple(png[10, 50]) == (0, 200, 0)  # matched: green
    assert tuple(png[50, 50]) == (230, 0, 0)  # unmatched: red
    assert tuple(png[90, 50]) == (0, 90, 255)  # ignored: blue
    assert tuple(png[50, W + 10 + 50]) == (0, 90, 255)
    paired = draw_line_gt(image, image, lines0, lines0[:2], gt0, gt1, path, color_pairs=True)
    assert tuple(paired[10, 50]) == tuple(paired[10, W + 10 + 50]) != (0, 200, 0)


def test_segment_distance_is_to_the_segment_not_the_infinite_line():
    seg = np.array([[[0.0, 0.0], [10.0, 0.0]], [[5.0, 5.0], [5.0, 5.0]]])
    pts = np.array([[5.0, 3.0], [13.0, 4.0], [-6.0, 0.0]])
    expected = np.array([[3.0, 2.0], [5.0, np.hypot(8, 1)], [6.0, np.hypot(11, 5)]])
    np.testing.assert_allclose(segment_distances(pts, seg), expected, atol=1e-12)


def test_blocked_closeness_equals_single_block(monkeypatch):
    import gluestick_loc.gt as gt_module

    rng = np.random.default_rng(6)
    segs = wall_lines(rng.uniform([-1.7, -1.3], [1.7, 1.3], (80, 2, 2)))
    lines0 = project(segs)
    lines1 = project(to_cam1(segs)) + rng.normal(0, 0.5, (80, 2, 2))
    whole = line_gt_depth(lines0, lines1, DEPTH, DEPTH, K, K, T_10, num_samples=20)
    monkeypatch.setattr(gt_module, "_BLOCK", 500)  # forces many small blocks
    blocked = line_gt_depth(lines0, lines1, DEPTH, DEPTH, K, K, T_10, num_samples=20)
    np.testing.assert_array_equal(whole[0], blocked[0])
    np.testing.assert_array_equal(whole[1], blocked[1])
    assert (whole[0] >= 0).sum() > 40


def test_non_finite_and_degenerate_segments_do_not_crash():
    lines0 = project(WALL_SEGMENTS)
    lines1 = project(to_cam1(WALL_SEGMENTS))
    lines0[1, 0, 0] = np.nan
    lines1[2] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gt0, gt1 = line_gt_depth(lines0, lines1, DEPTH, DEPTH, K, K, T_10)
    assert gt0[1] == IGNORE and gt1[2] == IGNORE
    np.testing.assert_array_equal(gt0[[0, 3, 4]], [0, 3, 4])


def test_pair_gt_depth_labels_feature_dicts():
    X = wall_points([[0.1, 0.05], [-0.4, 0.3], [0.6, -0.2]])
    feats0 = {"keypoints": project(X).astype(np.float32), "lines": project(WALL_SEGMENTS)}
    feats1 = {"keypoints": project(to_cam1(X))[::-1].astype(np.float32)}
    gt = pair_gt_depth(feats0, feats1, DEPTH, DEPTH, K, K, T_10)
    np.testing.assert_array_equal(gt["gt_matches0"], [2, 1, 0])
    np.testing.assert_array_equal(gt["gt_matches1"], [2, 1, 0])
    assert gt["gt_line_matches0"].shape == (5,) and gt["gt_line_matches1"].shape == (0,)
    assert (gt["gt_line_matches0"] == UNMATCHED).all()
