"""Per-query localization from point and line matches to lifted database images, the
points-only baseline and the database lifting stage, on synthetic data with known pose."""

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gluestick_loc.evaluation.localization import pose_error
from gluestick_loc.localization import baseline
from gluestick_loc.stages import lift as lift_db
from gluestick_loc.localization.localize import LocalizeConfig, deduplicate, gather, localize
from gluestick_loc.utils.geometry import Pose
from gluestick_loc.utils.h5 import H5Store, open_h5

CAMERA = {"model": "PINHOLE", "width": 640, "height": 480, "params": [500.0, 500.0, 320.0, 240.0]}
K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
GT = Pose(Rotation.from_euler("xyz", [5, -10, 3], degrees=True).as_matrix(), np.array([0.1, -0.2, 0.3]))


def project_hloc(X):
    """World points -> hloc pixels (COLMAP pixels - 0.5) of the GT query camera."""
    Xc = X @ GT.R.T + GT.t
    return (Xc[:, :2] / Xc[:, 2:]) @ np.diag([500.0, 500.0]) + [320 - 0.5, 240 - 0.5]


def make_world(seed=0, n_points=300, n_lines=60):
    rng = np.random.default_rng(seed)
    Xc = np.c_[rng.uniform(-2, 2, (n_points, 2)), rng.uniform(3, 6, n_points)]
    X = (Xc - GT.t) @ GT.R  # camera -> world
    a = np.c_[rng.uniform(-2, 2, (n_lines, 2)), rng.uniform(3, 6, n_lines)]
    b = a + rng.normal(size=(n_lines, 3)) * 0.6
    L = np.stack([(a - GT.t) @ GT.R, (b - GT.t) @ GT.R], axis=1)
    query = {"keypoints": project_hloc(X).astype(np.float32),
             "orig_lines": project_hloc(L.reshape(-1, 3)).reshape(-1, 2, 2).astype(np.float32)}
    return X, L, query


def db_entry(X, L, rng, perm_p, perm_l, outlier_ratio, n_unlifted=0):
    """A lifted db image holding the world structure in permuted order, plus its matches.

    Returns (matches, lifted) where matches0[i] is the db index of query keypoint i (or a wrong
    one for outliers) and line_matches0 likewise."""
    n, m = len(X), len(L)
    lifted = {"points3D": np.empty((n, 3)), "points_valid": np.ones(n, bool),
              "lines3D": np.empty((m, 2, 3)), "lines_valid": np.ones(m, bool)}
    lifted["points3D"][perm_p] = X
    lifted["lines3D"][perm_l] = L[:, ::-1]  # db endpoints may come in the other order
    m0 = perm_p.copy()
    lm0 = perm_l.copy()
    bad_p = rng.random(n) < outlier_ratio
    bad_l = rng.random(m) < outlier_ratio
    m0[bad_p] = rng.integers(0, n, bad_p.sum())
    lm0[bad_l] = rng.integers(0, m, bad_l.sum())
    lifted["points_valid"][perm_p[:n_unlifted]] = False
    scores = rng.uniform(0.5, 1.0, n)
    matches = {"matches0": m0, "matching_scores0": scores, "line_matches0": lm0,
               "line_matching_scores0": rng.uniform(0.5, 1.0, m)}
    return matches, lifted


@pytest.fixture()
def scene():
    X, L, query = make_world()
    rng = np.random.default_rng(1)
    items = []
    for k in range(2):
        pp, pl = rng.permutation(len(X)), rng.permutation(len(L))
        items.append((f"db{k}.png", *db_entry(X, L, rng, pp, pl, outlier_ratio=0.3, n_unlifted=20)))
    return X, L, query, items


def test_gather_maps_query_features_to_lifted_db_structure(scene):
    X, L, query, items = scene
    corr = gather(query, items, {"dedup": "none"})
    assert corr.db_names == ["db0.png", "db1.png"]
    # Every correspondence pairs query keypoint i with the db node it was matched to.
    for k, (name, m, lifted) in enumerate(items):
        sel = corr.point_db == k
        qi = corr.point_query_idx[sel]
        np.testing.assert_allclose(corr.points3D[sel], lifted["points3D"][m["matches0"][qi]])
        np.testing.assert_allclose(corr.points2D[sel], query["keypoints"][qi])
        assert lifted["points_valid"][m["matches0"][qi]].all()  # unlifted db nodes are dropped
    n_valid = sum(int(lifted["points_valid"][m["matches0"]].sum()) for _, m, lifted in items)
    assert corr.num_points == n_valid
    assert corr.db_counts["db0.png"][1] == len(L)


def test_dedup_best_keeps_one_structure_per_query_feature_with_the_best_score(scene):
    X, L, query, items = scene
    full = gather(query, items, {"dedup": "none"})
    best = deduplicate(full, "best")
    assert len(np.unique(best.point_query_idx)) == best.num_points
    assert len(np.unique(full.point_query_idx)) == best.num_points
    for i in best.point_query_idx[:50]:
        cand = full.point_scores[full.point_query_idx == i]
        assert best.point_scores[best.point_query_idx == i][0] == cand.max()
    assert len(np.unique(best.line_query_idx)) == best.num_lines < full.num_lines


def test_database_images_with_too_few_matches_are_skipped(scene):
    X, L, query, items = scene
    name, m, lifted = items[1]
    sparse = dict(m, matches0=np.where(np.arange(len(X)) < 3, m["matches0"], -1),
                  line_matches0=np.full(len(L), -1))
    corr = gather(query, [items[0], (name, sparse, lifted)], {"min_matches": 10})
    assert corr.db_names == ["db0.png"]
    assert corr.db_counts["db1.png"] == [int(lifted["points_valid"][m["matches0"][:3]].sum()), 0]
    assert gather(query, items, {"num_db": 1}).db_names == ["db0.png"]  # top-k only


@pytest.mark.parametrize("use_points, use_lines", [(True, True), (True, False), (False, True)])
def test_localize_recovers_the_pose_with_outliers(scene, use_points, use_lines):
    X, L, query, items = scene
    conf = {"use_points": use_points, "use_lines": use_lines, "ransac": {"seed": 0}}
    pose, log, corr, info = localize("q.png", query, CAMERA, items, conf)
    assert log["success"], log["reason"]
    dt, dr = pose_error(pose, GT)
    assert dt < 1e-3 and dr < 0.05
    assert (log["num_inliers_points"] > 0) == use_points
    assert (log["num_inliers_lines"] > 0) == use_lines
    used = {s for s, c in log["solver_counts"].items() if c}
    assert used <= ({"p3p", "p2p1l", "p1p2l", "p3l"} if use_points and use_lines else
                    {"p3p"} if use_points else {"p3l"})
    np.testing.assert_allclose(Pose.from_qt(log["qvec"], log["tvec"]).matrix(), pose.matrix(), atol=1e-9)
    assert log["time_ransac_ms"] > 0 and log["num_db_used"] == 2


def test_points_only_variant_sees_the_same_database_images_and_points(scene):
    X, L, query, items = scene
    both = gather(query, items, LocalizeConfig.make({}))
    points = gather(query, items, LocalizeConfig.make({"use_lines": False}))
    assert points.db_names == both.db_names and points.num_lines == 0
    np.testing.assert_array_equal(points.point_query_idx, both.point_query_idx)


def test_query_without_matches_fails_cleanly(scene):
    X, L, query, items = scene
    name, m, lifted = items[0]
    none = dict(m, matches0=np.full(len(X), -1), line_matches0=np.full(len(L), -1))
    pose, log, corr, info = localize("q.png", query, CAMERA, [(name, none, lifted)])
    assert pose is None and not log["success"] and log["reason"]
    assert log["num_db_used"] == 0 and "qvec" not in log
    pose, log, *_ = localize("q.png", query, CAMERA, [])
    assert pose is None and log["num_db_retrieved"] == 0


def test_pycolmap_baseline_on_the_same_point_matches(scene):
    X, L, query, items = scene
    corr = gather(query, items)
    pose, info = baseline.estimate(corr, CAMERA, max_error=5.0)
    assert info["success"]
    dt, dr = pose_error(pose, GT)
    assert dt < 1e-3 and dr < 0.05
    assert info["inliers_points"].shape == (corr.num_points,)
    assert baseline.estimate_points_only(corr.points2D[:3] + 0.5, corr.points3D[:3], CAMERA)[0] is None


def test_bad_options_are_rejected():
    with pytest.raises(ValueError, match="Unknown localization options"):
        LocalizeConfig.make({"top_k": 3})
    with pytest.raises(ValueError, match="dedup"):
        LocalizeConfig.make({"dedup": "mean"})
    with pytest.raises(ValueError, match="use_points"):
        LocalizeConfig.make({"use_points": False, "use_lines": False})


def test_threshold_width_scales_the_pixel_thresholds_to_the_query_width(scene):
    """InLoc's config: hloc's 48 px at 4032 px is 12 px at the synthetic 1008 px queries, and the
    same localization as 12 px given directly."""
    conf = LocalizeConfig.make({"threshold_width": 4032, "ransac": {"point_threshold": 48.0, "line_threshold": 48.0}})
    for width, px in ((4032, 48.0), (1008, 12.0), (1600, 48.0 * 1600 / 4032)):
        r = conf.ransac_conf({"width": width, "height": 3 * width // 4})
        assert r["point_threshold"] == pytest.approx(px) and r["line_threshold"] == pytest.approx(px)
    assert conf.ransac["point_threshold"] == 48.0  # the config itself is unchanged
    X, L, query, items = scene
    camera = dict(CAMERA)
    direct = {"ransac": {"seed": 0, "point_threshold": camera["width"] / 4032 * 48.0,
                         "line_threshold": camera["width"] / 4032 * 48.0}}
    scaled = {"threshold_width": 4032, "ransac": {"seed": 0, "point_threshold": 48.0, "line_threshold": 48.0}}
    a, b = localize("q.png", query, camera, items, direct), localize("q.png", query, camera, items, scaled)
    assert a[1]["success"] and a[1]["qvec"] == b[1]["qvec"] and a[1]["tvec"] == b[1]["tvec"]
    assert a[1]["num_inliers_points"] == b[1]["num_inliers_points"]


@pytest.mark.parametrize("conf, message", [
    ({"threshold_width": 0, "ransac": {"point_threshold": 1.0, "line_threshold": 1.0}}, "positive number"),
    ({"threshold_width": "4032", "ransac": {"point_threshold": 1.0, "line_threshold": 1.0}}, "positive number"),
    ({"threshold_width": 4032, "ransac": {"point_threshold": 48.0}}, "ransac.line_threshold"),
])
def test_bad_threshold_width_is_rejected(conf, message):
    with pytest.raises(ValueError, match=message):
        LocalizeConfig.make(conf)


# ---------------------------------------------------------------------------- lifting stage


def plane_depth(h=48, w=64, z=2.0):
    return np.full((h, w), z)


def db_feats(h=48, w=64):
    kp = np.array([[10.0, 10.0], [30.5, 20.25], [50.0, 40.0]], np.float32)
    lines = np.array([[[5.0, 5.0], [55.0, 8.0]], [[8.0, 40.0], [9.0, 12.0]]], np.float32)
    return {"keypoints": kp, "scores": np.ones(3, np.float32), "descriptors": np.zeros((4, 3), np.float32),
            "image_size": np.array([w, h]), "lines": lines, "orig_lines": lines, "line_scores": np.ones(2, np.float32),
            "lines_junc_idx": np.zeros((2, 2), np.int64), "num_junctions": np.array(1)}


def test_lift_image_puts_points_on_the_depth_plane():
    Kd = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    entry = lift_db.lift_image(db_feats(), {"depth": plane_depth(), "K": Kd, "world_from_cam": T})
    assert entry["points_valid"].all() and entry["lines_valid"].all()
    np.testing.assert_allclose(entry["points3D"][:, 2], 5.0, atol=1e-5)  # z = 2 m + 3 m offset
    np.testing.assert_allclose(entry["lines3D"][..., 2], 5.0, atol=1e-4)
    with pytest.raises(lift_db.GeometryError, match="depth.png: depth map has shape"):
        lift_db.lift_image(db_feats(), {"depth": plane_depth(24, 32), "K": Kd, "world_from_cam": T,
                                        "source": "seq-01/frame-000000.depth.png"})
    bad = T.copy()
    bad[0, 0] = 3.0
    with pytest.raises(lift_db.GeometryError, match="pose.txt: pose is not a rigid"):
        lift_db.lift_image(db_feats(), {"depth": plane_depth(), "K": Kd, "world_from_cam": bad, "source": "f.pose.txt"})


def test_lift_stage_continues_past_bad_geometry_and_resumes(tmp_path, caplog):
    features = tmp_path / "features.h5"
    with H5Store(features) as store:
        for n in ("a.png", "b.png", "c.png"):
            store.write(n, db_feats())
    Kd = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    calls = []

    def geometry(name):
        calls.append(name)
        if name == "b.png":
            raise FileNotFoundError("Depth file not found: /data/b.depth.png")
        depth = plane_depth() if name == "a.png" else np.full((48, 64), np.nan)
        return {"depth": depth, "K": Kd, "world_from_cam": np.eye(4)}

    with caplog.at_level(logging.WARNING):
        stats = lift_db.main(features, tmp_path / "lifted.h5", ["a.png", "b.png", "c.png"], geometry)
    assert "b.depth.png" in caplog.text and "c.png: nothing lifted" in caplog.text
    assert stats["num_failed_images"] == 1 and "b.png" in stats["errors"]
    assert stats["points"] == 9 and stats["points_lifted"] == 3
    assert stats["num_lines"] == 6 and stats["num_lifted"] == 2
    with open_h5(tmp_path / "lifted.h5") as h5:
        assert not h5["b.png"]["points_valid"][()].any()
    calls.clear()
    again = lift_db.main(features, tmp_path / "lifted.h5", ["a.png", "b.png", "c.png"], geometry)
    assert calls == [] and again["points_lifted"] == 3  # resumed: nothing recomputed


def test_depth_in_another_unit_is_refused_naming_the_file():
    """Issue 28: depth in metres read as millimetres (0.002 m) or raw millimetres (2000 m)."""
    Kd = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    for factor in (1e-3, 1e3):
        with pytest.raises(lift_db.GeometryError, match=r"frame\.depth\.png: median depth .* another unit"):
            lift_db.lift_image(db_feats(), {"depth": plane_depth() * factor, "K": Kd, "world_from_cam": np.eye(4),
                                            "source": "frame.depth.png"})


def test_lift_stage_lifts_again_exactly_the_images_whose_depth_changed(tmp_path, caplog):
    """Issue 28 item 1: a replaced depth map or pose kept its old lifted points."""
    features = tmp_path / "features.h5"
    with H5Store(features) as store:
        for n in ("a.png", "b.png"):
            store.write(n, db_feats())
    Kd = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    depth_files = {n: tmp_path / f"{n}.depth.npy" for n in ("a.png", "b.png")}
    for f in depth_files.values():
        np.save(f, plane_depth())
    calls = []

    def geometry(name):
        calls.append(name)
        return {"depth": np.load(depth_files[name]), "K": Kd, "world_from_cam": np.eye(4)}

    def run():
        return lift_db.main(features, tmp_path / "lifted.h5", ["a.png", "b.png"], geometry,
                            geometry_files=lambda n: [depth_files[n]])

    run()
    calls.clear()
    np.save(depth_files["b.png"], plane_depth() * 2)
    with caplog.at_level(logging.WARNING):
        run()
    assert calls == ["b.png"] and "1 database images of" in caplog.text and "b.png" in caplog.text
    with open_h5(tmp_path / "lifted.h5") as h5:
        assert np.nanmax(h5["b.png"]["points3D"][()][:, 2]) > np.nanmax(h5["a.png"]["points3D"][()][:, 2]) * 1.5


def test_depth_holes_are_filled_with_the_foreground_depth_for_lines():
    depth = np.full((20, 20), 3.0)
    depth[:, 10:] = 1.0  # an occluder on the right
    depth[:, 9:11] = np.nan  # no depth along its edge
    depth[0, 0] = 0.0
    filled = lift_db.fill_depth_holes(depth, 2)
    np.testing.assert_array_equal(filled[:, 9:11], 1.0)  # the smallest depth nearby: the occluder
    assert filled[0, 0] == 3.0
    np.testing.assert_array_equal(filled[:, :9][1:], depth[:, :9][1:])  # valid depth untouched
    far = np.full((20, 20), np.nan)
    far[0, 0] = 2.0
    assert np.isnan(lift_db.fill_depth_holes(far, 2)[10, 10])  # only holes near valid depth
    # A line along the edge: dropped with the raw depth, lifted with filled depth.
    Kd = np.array([[20.0, 0, 10], [0, 20, 10], [0, 0, 1]])
    feats = dict(db_feats(20, 20), orig_lines=np.array([[[9.5, 1.0], [9.5, 18.0]]], np.float32),
                 lines=np.array([[[9.5, 1.0], [9.5, 18.0]]], np.float32), line_scores=np.ones(1, np.float32),
                 lines_junc_idx=np.zeros((1, 2), np.int64))
    geo = {"depth": depth, "K": Kd, "world_from_cam": np.eye(4)}
    assert not lift_db.lift_image(feats, geo)["lines_valid"][0]
    entry = lift_db.lift_image(feats, geo, line_fill_px=2)
    assert entry["lines_valid"][0]
    np.testing.assert_allclose(entry["lines3D"][0, :, 2], 1.0, atol=1e-5)
