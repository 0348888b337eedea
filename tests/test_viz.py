"""Figures: one module per kind, every one written as a PNG that reads back as drawn."""

import cv2
import numpy as np
import pytest

from gluestick_loc.evaluation.matching import pr_curve
from gluestick_loc.utils.geometry import Pose
from gluestick_loc.viz.canvas import match_colors, place, side_by_side, to_bgr, write_png
from gluestick_loc.viz.matches import draw_matches
from gluestick_loc.viz.pr_curves import draw_pr_curves
from gluestick_loc.viz.reprojection import draw_reprojection, project


def test_side_by_side_scales_to_one_height_and_maps_pixel_centres():
    a, b = np.zeros((100, 50), np.uint8), np.zeros((200, 80, 3), np.uint8)
    canvas, (t0, t1) = side_by_side(a, b, max_height=100, gap=10)
    assert canvas.shape == (100, 50 + 10 + 40, 3)
    assert t0 == (1.0, 0) and t1 == (0.5, 60)
    # the centre of pixel (0, 0) of b (area [0, 1]^2) lands at the centre of the area [0, 0.5]^2
    np.testing.assert_allclose(place([[0.0, 0.0]], t1), [[60 - 0.25, -0.25]])
    kept, (_, (s, off)) = side_by_side(a, b, max_height=None, gap=10)
    assert kept.shape == (200, 50 + 10 + 80, 3) and s == 1.0 and off == 60
    assert (kept[100:, :50] == 255).all()  # top-aligned, white below the shorter image


def test_colours_and_conversion():
    colors = match_colors(5)
    assert colors.shape == (5, 3) and len({tuple(c) for c in colors}) == 5
    assert match_colors(0).shape == (0, 3)
    rgb = np.zeros((2, 2, 3), np.float32)
    rgb[..., 0] = 1.0  # red in [0, 1]
    assert tuple(to_bgr(rgb)[0, 0]) == (0, 0, 255)
    with pytest.raises(ValueError, match="shape"):
        to_bgr(np.zeros((2, 2, 2)))


def test_write_png_names_the_path_it_cannot_write(tmp_path):
    (tmp_path / "x.png").mkdir()  # a folder where the file should go
    with pytest.raises(OSError, match="Could not write figure .*x.png"):
        write_png(tmp_path / "x.png", np.zeros((4, 4, 3), np.uint8))
    assert write_png(tmp_path / "a" / "y.png", np.zeros((4, 4, 3), np.uint8)).is_file()


def test_matches_figure_draws_each_line_match_in_its_colour(tmp_path):
    img = np.full((120, 160, 3), 128, np.uint8)
    lines = np.array([[[20.0, 30.0], [140.0, 30.0]]])
    fig = draw_matches(img, img, np.array([[80.0, 90.0]]), np.array([[80.0, 90.0]]), lines, lines,
                       tmp_path / "m.png", title="1 point / 1 line matches")
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "m.png")), fig)
    colour = match_colors(1)[0]
    assert np.abs(fig[30, 80].astype(int) - colour).max() < 40  # the line, in image 0
    assert np.abs(fig[30, 170 + 80].astype(int) - colour).max() < 40  # and in image 1


def test_reprojection_figure_puts_projected_points_where_the_camera_sees_them():
    camera = {"model": "PINHOLE", "width": 160, "height": 120, "params": [100.0, 100.0, 80.0, 60.0]}
    pose = Pose()  # identity
    X = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0]])
    uv, front = project(X, pose, camera)
    np.testing.assert_allclose(uv[0], [79.5, 59.5])  # COLMAP centre (80, 60) is hloc pixel (79.5, 59.5)
    assert front.tolist() == [True, False]
    fig = draw_reprojection(np.zeros((120, 160), np.uint8), pose, camera, uv[:1], X[:1],
                            np.zeros((0, 2, 2)), np.zeros((0, 2, 3)), "t")
    assert fig.shape == (120, 160, 3)
    assert fig[60, 80, 2] > 150 and fig[60, 80, 1] < 100  # red: the projection


def test_pr_figure_is_drawn(tmp_path):
    p, r, _ = pr_curve(np.array([0.9, 0.5]), np.array([True, False]), 2)
    canvas = draw_pr_curves([("a", r, p), ("empty", np.zeros(0), np.zeros(0))], tmp_path / "pr.png", title="t")
    assert (tmp_path / "pr.png").is_file()
    assert canvas.shape == (520, 640, 3) and (canvas != 255).any()
