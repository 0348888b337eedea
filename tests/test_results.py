"""hloc results files: round trip, fallback poses for failed queries, bad lines."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gluestick_loc.localization.results import (
    Pose, ResultsFormatError, fill_fallback, qvec_to_rotmat, read_results, rotmat_to_qvec, write_results)


def random_pose(seed: int) -> Pose:
    rng = np.random.default_rng(seed)
    return Pose(Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3))


def test_quaternion_round_trip_matches_scipy():
    for seed in range(50):
        R = Rotation.random(random_state=seed).as_matrix()
        q = rotmat_to_qvec(R)
        assert q[0] >= 0
        np.testing.assert_allclose(qvec_to_rotmat(q), R, atol=1e-12)
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        np.testing.assert_allclose(q, np.sign(w) * np.array([w, x, y, z]), atol=1e-9)


def test_write_read_round_trip_keeps_order_and_world_to_camera(tmp_path):
    poses = {f"seq-0{i}/frame-00000{i}.color.png": random_pose(i) for i in range(1, 5)}
    order = list(poses)[::-1]
    path = write_results(tmp_path / "results.txt", poses, order)
    lines = path.read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == order
    back = read_results(path)
    assert list(back) == order
    for n, p in poses.items():
        np.testing.assert_allclose(back[n].R, p.R, atol=1e-12)
        np.testing.assert_allclose(back[n].t, p.t, atol=1e-12)
    # The line holds the world-to-camera translation, not the camera centre.
    first = poses[order[0]]
    np.testing.assert_allclose([float(v) for v in lines[0].split()[5:]], first.t)


def test_cam_pose_conversions():
    p = random_pose(3)
    np.testing.assert_allclose(Pose.from_world_from_cam(np.linalg.inv(p.matrix())).t, p.t, atol=1e-12)
    np.testing.assert_allclose(p.center, -p.R.T @ p.t)
    assert np.allclose(Pose.from_any((p.R, p.t)).matrix(), p.matrix())


def test_failed_queries_get_the_top1_database_pose(tmp_path):
    db = {"db/a.png": random_pose(1), "db/b.png": random_pose(2)}
    est = {"q1": random_pose(5), "q2": None}
    poses, fallbacks = fill_fallback(est, ["q1", "q2", "q3"], {"q1": "db/a.png", "q2": "db/b.png"}, db)
    assert fallbacks == ["q2", "q3"]
    np.testing.assert_allclose(poses["q2"].matrix(), db["db/b.png"].matrix())
    np.testing.assert_allclose(poses["q3"].matrix(), np.eye(4))  # no retrieval at all: identity
    np.testing.assert_allclose(poses["q1"].matrix(), est["q1"].matrix())


@pytest.mark.parametrize("line, what", [
    ("q.png 1 0 0 0 1 2", "expected"),
    ("q.png 1 0 0 0 1 2 x", "could not convert"),
    ("q.png 0 0 0 0 1 2 3", "zero quaternion"),
    ("q.png nan 0 0 0 1 2 3", "non-finite"),
])
def test_bad_lines_name_file_and_line(tmp_path, line, what):
    path = tmp_path / "results.txt"
    path.write_text("good.png 1 0 0 0 0 0 0\n" + line + "\n")
    with pytest.raises(ResultsFormatError, match=rf"results.txt:2: .*{what}"):
        read_results(path)


def test_missing_pose_and_whitespace_names_are_rejected(tmp_path):
    with pytest.raises(KeyError, match="No pose"):
        write_results(tmp_path / "r.txt", {"a": random_pose(0)}, ["a", "b"])
    with pytest.raises(ValueError, match="whitespace"):
        write_results(tmp_path / "r.txt", {"a b": random_pose(0)})
    with pytest.raises(FileNotFoundError):
        read_results(tmp_path / "nope.txt")


# ------------------------------------------------------------------------------ hloc's logs


def test_hloc_logs_have_the_layout_hlocs_visualize_loc_reads(tmp_path):
    """visualize_loc without a reconstruction reads, per query: db (names), PnP_ret['inlier_mask'],
    keypoints_query, keypoints_db and indices_db (one entry per correspondence, COLMAP +0.5)."""
    import pycolmap

    from gluestick_loc.localization.localize import gather
    from gluestick_loc.localization.results import hloc_loc_entry, read_hloc_logs, write_hloc_logs

    rng = np.random.default_rng(0)
    q = {"keypoints": rng.uniform(0, 100, (6, 2)), "lines": rng.uniform(0, 100, (2, 2, 2))}
    dbs = {"db/a.png": rng.uniform(0, 100, (5, 2)), "db/b.png": rng.uniform(0, 100, (4, 2))}
    m_a = {"matches0": np.array([3, -1, 0, -1, -1, -1]), "matching_scores0": np.ones(6),
           "line_matches0": np.array([1, -1]), "line_matching_scores0": np.ones(2)}
    m_b = {"matches0": np.array([-1, 2, -1, -1, 1, -1]), "matching_scores0": np.ones(6),
           "line_matches0": np.array([-1, -1]), "line_matching_scores0": np.ones(2)}
    lifted = {name: {"points3D": rng.normal(size=(len(k), 3)), "points_valid": np.ones(len(k), bool),
                     "lines3D": rng.normal(size=(2, 2, 3)), "lines_valid": np.ones(2, bool)} for name, k in dbs.items()}
    corr = gather(q, [("db/a.png", m_a, lifted["db/a.png"]), ("db/b.png", m_b, lifted["db/b.png"])],
                  {"min_matches": 1, "query_line_key": "lines"})
    assert corr.num_points == 4 and corr.num_lines == 1
    info = {"inliers_points": np.array([True, False, True, True]), "inliers_lines": np.array([True])}
    pose = random_pose(3)
    entry = hloc_loc_entry(corr, info, pose, {"db/a.png": m_a, "db/b.png": m_b}, dbs)
    assert entry["db"] == corr.db_names
    for i, (qi, k) in enumerate(zip(corr.point_query_idx, entry["indices_db"])):
        db = entry["db"][k]
        m = (m_a if db == "db/a.png" else m_b)["matches0"][qi]
        np.testing.assert_allclose(entry["keypoints_db"][i], dbs[db][m] + 0.5)
        np.testing.assert_allclose(entry["keypoints_query"][i], q["keypoints"][qi] + 0.5)
    np.testing.assert_array_equal(entry["PnP_ret"]["inlier_mask"], info["inliers_points"])
    assert entry["PnP_ret"]["num_inliers"] == 4 and entry["lines_query"].shape == (1, 2, 2)
    T = entry["PnP_ret"]["cam_from_world"]
    assert isinstance(T, pycolmap.Rigid3d)
    np.testing.assert_allclose(T.matrix(), np.c_[pose.R, pose.t], atol=1e-9)
    # a failed query still has an entry visualize_loc can read
    failed = hloc_loc_entry(corr, {}, None, {"db/a.png": m_a, "db/b.png": m_b}, dbs)
    assert failed["PnP_ret"]["success"] is False and not failed["PnP_ret"]["inlier_mask"].any()

    results = tmp_path / "results.txt"
    path = write_hloc_logs(results, {"seq-03/frame-000000.color.png": entry}, "f.h5", "m.h5", "pairs.txt")
    assert path.name == "results.txt_logs.pkl"
    logs = read_hloc_logs(results)
    assert sorted(logs) == ["features", "loc", "matches", "retrieval"]
    loaded = logs["loc"]["seq-03/frame-000000.color.png"]
    np.testing.assert_array_equal(loaded["keypoints_db"], entry["keypoints_db"])
    assert str(loaded["PnP_ret"]["cam_from_world"]) == str(T)


def test_hloc_logs_are_collected_from_entries_kept_per_query(tmp_path):
    from gluestick_loc.localization.results import collect_hloc_logs, read_hloc_logs, save_loc_entry

    kept = tmp_path / "hloc_loc"
    save_loc_entry(kept, "seq-03/frame-000001.color.png", {"db": ["b"], "num_matches": 1})
    save_loc_entry(kept, "seq-03/frame-000000.color.png", {"db": ["a"], "num_matches": 0})
    assert not list(kept.rglob("*.tmp"))
    collect_hloc_logs(tmp_path / "results.txt", kept, ["seq-03/frame-000000.color.png", "missing.png",
                                                       "seq-03/frame-000001.color.png"], "f.h5", "m.h5", "p.txt")
    loc = read_hloc_logs(tmp_path / "results.txt")["loc"]
    assert list(loc) == ["seq-03/frame-000000.color.png", "seq-03/frame-000001.color.png"]
    assert loc["seq-03/frame-000001.color.png"]["db"] == ["b"]
