"""Pose verification by view synthesis: rendering database images into candidate poses and
choosing the candidate whose rendering looks like the query, on a rendered synthetic scene."""

import logging
from pathlib import Path

import numpy as np
import pytest

from gluestick_loc.config import ConfigError
from gluestick_loc.datasets import synthetic
from gluestick_loc.localization import pose_verification as pv
from gluestick_loc.localization.localize import LocalizeConfig, estimate, estimate_verified
from gluestick_loc.datasets.scene import sevenscenes_scene
from gluestick_loc.utils.geometry import Pose
from gluestick_loc.utils.io import read_image

CONF = pv.PoseVerificationConfig()


@pytest.fixture(scope="module")
def stairs(tmp_path_factory) -> object:
    """A small 7-Scenes-layout stairwell: database frames with depth, queries with ground truth."""
    root = tmp_path_factory.mktemp("pv")
    synthetic.generate("7scenes", "stairs", root, seed=0, num_db=12, num_query=3, scale=0.5, hloc=False)
    return sevenscenes_scene(root, "stairs")


def views_of(scene, names):
    load = pv.db_view_loader(scene.image_root, scene.db_geometry, CONF)
    return [load(n) for n in names]


def nearest_db(scene, query, k=4):
    c = scene.gt[query].center
    return sorted(scene.db_names, key=lambda n: np.linalg.norm(scene.db_pose(n).center - c))[:k]


def shifted(pose: Pose, offset) -> Pose:
    """The same orientation with the camera centre moved by ``offset`` (world, metres)."""
    return Pose(pose.R, pose.t - pose.R @ np.asarray(offset, float))


def test_rendering_the_database_at_a_database_pose_gives_back_its_image(stairs):
    name = stairs.db_names[3]
    view = views_of(stairs, [name])[0]
    cam = stairs.query_camera(name)
    rendered, cover = pv.render([view], stairs.db_pose(name).R, stairs.db_pose(name).t, cam, CONF.render_width)
    own = pv.query_values(read_image(stairs.image_root / name), cam, CONF)
    assert rendered.shape == own.shape == (120, 160)
    assert cover.mean() > 0.9  # the whole frame has depth except the random holes
    assert pv.view_score(own, rendered, cover, CONF.min_coverage) < 0.05
    # the same view one step (0.30 m, 0.18 m) further up the stairs does not fit
    away = shifted(stairs.db_pose(name), [0.0, 0.30, 0.18])
    assert pv.view_score(own, *pv.render([view], away.R, away.t, cam, CONF.render_width), CONF.min_coverage) > 0.1


def test_depth_and_xyz_geometry_give_the_same_samples(stairs):
    name = stairs.db_names[0]
    geo = stairs.db_geometry(name)
    image = read_image(stairs.image_root / name)
    H, W = geo["depth"].shape
    K, T = geo["K"], geo["world_from_cam"]
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    z = geo["depth"]
    xyz = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    xyz[~(z > 0)] = np.nan
    a = pv.dense_view(image, geo, step=4, window=9)
    b = pv.dense_view(image, {"xyz": xyz, "T": T}, step=4, window=9)
    np.testing.assert_allclose(a.points, b.points, atol=1e-5)
    np.testing.assert_array_equal(a.values, b.values)


def test_the_true_pose_wins_over_a_step_up_the_stairs(stairs):
    q = stairs.query_names[1]
    gt = stairs.gt[q]
    cam = stairs.query_camera(q)
    dbs = nearest_db(stairs, q)
    wrong = shifted(gt, [0.0, 0.30, 0.18])
    cands = [pv.Hypothesis(p, {}, np.zeros(0, bool), np.zeros(0, bool)) for p in (wrong, gt)]
    k, scores = pv.choose(cands, lambda: views_of(stairs, dbs),
                          lambda: pv.query_values(read_image(stairs.image_root / q), cam, CONF), cam, CONF)
    assert k == 1 and scores[1] < scores[0]


def test_a_single_candidate_is_not_rendered():
    def never():
        raise AssertionError("rendered without a choice to make")

    one = [pv.Hypothesis(Pose(np.eye(3), np.zeros(3)), {}, np.ones(3, bool), np.zeros(0, bool))]
    assert pv.choose(one, never, never, {"width": 64, "height": 48}, CONF) == (0, [])


def test_a_rendering_that_covers_too_little_cannot_win():
    values = np.ones((12, 16), np.float32)
    cover = np.zeros((12, 16), bool)
    cover[:3, :3] = True
    assert pv.view_score(values, values, cover, 0.1) == float("inf")


def correspondences_of(scene, q, dbs, offset=None):
    """2D-3D points of query ``q``: database depth samples seen by the query (ground truth), or,
    with ``offset``, moved so that a pose shifted by ``offset`` explains them."""
    from gluestick_loc.localization.localize import Correspondences

    gt = scene.gt[q]
    views = views_of(scene, dbs)
    X = np.concatenate([v.points for v in views]).astype(np.float64)[::37]
    Xc = X @ gt.R.T + gt.t
    fx, fy, cx, cy = scene.query_camera(q)["params"]
    keep = Xc[:, 2] > 0.2
    X, Xc = X[keep], Xc[keep]
    x = np.c_[fx * Xc[:, 0] / Xc[:, 2] + cx, fy * Xc[:, 1] / Xc[:, 2] + cy] - 0.5
    inside = (x[:, 0] > 0) & (x[:, 0] < 319) & (x[:, 1] > 0) & (x[:, 1] < 239)
    x, X = x[inside], X[inside]
    if offset is not None:
        X = X + np.asarray(offset)
    n = len(X)
    z = np.zeros(0, np.int64)
    return Correspondences(x, X, np.arange(n), np.zeros(n, np.int64), np.ones(n), np.zeros((0, 2, 2)),
                           np.zeros((0, 2, 3)), z, z, np.zeros(0), ["db"], {})


def test_verification_picks_the_hypothesis_the_images_agree_with(stairs):
    """Two consistent sets of correspondences: the larger fits a pose one step off (what
    repeated steps give), the smaller the true pose. RANSAC alone takes the larger."""
    from gluestick_loc.localization.localize import Correspondences

    q = stairs.query_names[1]
    dbs = nearest_db(stairs, q)
    cam = stairs.query_camera(q)
    step = np.array([0.0, 0.30, 0.18])
    right = correspondences_of(stairs, q, dbs)
    wrong = correspondences_of(stairs, q, dbs, offset=step)
    k = len(right.points3D)
    take = np.arange(k)
    corr = Correspondences(np.r_[right.points2D[: k // 2], wrong.points2D],
                           np.r_[right.points3D[: k // 2], wrong.points3D], np.r_[take[: k // 2], take + k],
                           np.zeros(k // 2 + k, np.int64), np.ones(k // 2 + k), right.lines2D, right.lines3D,
                           right.line_query_idx, right.line_db, right.line_scores, ["db"], {})
    conf = LocalizeConfig.make({"use_lines": False})
    plain, _ = estimate(corr, cam, conf)
    assert np.linalg.norm(plain.center - (stairs.gt[q].center + step)) < 0.02  # the larger set wins

    load = pv.db_view_loader(stairs.image_root, stairs.db_geometry, conf.verification())
    pose, info, record = estimate_verified(
        corr, cam, conf, lambda: [load(n) for n in dbs],
        lambda: pv.query_values(read_image(stairs.image_root / q), cam, conf.verification()))
    assert record["chosen"] == 1 and len(record["inliers"]) >= 2
    assert np.linalg.norm(pose.center - stairs.gt[q].center) < 0.02
    assert info["num_inliers_points"] == int(info["inliers_points"].sum()) >= k // 2 - 2


def test_with_one_hypothesis_the_result_is_ransacs_bit_for_bit(stairs):
    q = stairs.query_names[0]
    dbs = nearest_db(stairs, q)
    corr = correspondences_of(stairs, q, dbs)
    conf = LocalizeConfig.make({"use_lines": False})
    cam = stairs.query_camera(q)
    plain, info0 = estimate(corr, cam, conf)
    pose, info, record = estimate_verified(corr, cam, conf, lambda: [], lambda: np.zeros((1, 1)))
    assert record["chosen"] == 0 and record["scores"] == []
    np.testing.assert_array_equal(pose.R, plain.R)
    np.testing.assert_array_equal(pose.t, plain.t)
    np.testing.assert_array_equal(info["inliers_points"], info0["inliers_points"])


def test_a_database_image_without_depth_is_left_out_with_a_warning(stairs, caplog):
    def no_depth(name):
        raise FileNotFoundError(f"depth map not found: {name}.depth.png")

    load = pv.db_view_loader(stairs.image_root, no_depth, CONF)
    with caplog.at_level(logging.WARNING):
        view = load(stairs.db_names[0])
    assert len(view.points) == 0 and "leaves out database image" in caplog.text and stairs.db_names[0] in caplog.text


@pytest.mark.parametrize("key,value", [("num_hypotheses", 0), ("min_inlier_ratio", 0.0), ("min_inlier_ratio", 1.5),
                                       ("min_coverage", 1.0), ("render_width", 8), ("window", 2), ("num_db", 0)])
def test_out_of_range_settings_are_refused_naming_the_key(key, value):
    with pytest.raises(ValueError, match=f"localization.pose_verification.{key}"):
        LocalizeConfig.make({"pose_verification": {key: value}})


def test_unknown_settings_are_refused_with_the_valid_keys():
    with pytest.raises(ConfigError, match="num_hypotheses"):
        LocalizeConfig.make({"pose_verification": {"hypotheses": 3}})


def test_a_query_without_a_pose_reports_ransacs_failure_once(stairs):
    q = stairs.query_names[0]
    corr = correspondences_of(stairs, q, nearest_db(stairs, q))
    few = corr.subset(np.arange(3), np.zeros(0, np.int64))  # too few for any pose
    conf = LocalizeConfig.make({"use_lines": False})
    pose, info, record = estimate_verified(few, stairs.query_camera(q), conf, lambda: [], lambda: np.zeros((1, 1)))
    plain, info0 = estimate(few, stairs.query_camera(q), conf)
    assert pose is None and plain is None and record == {"inliers": [], "scores": [], "chosen": 0}
    assert info["reason"] == info0["reason"] != ""
