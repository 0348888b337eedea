"""Precision/recall/AP helpers, depth-pair selection and the matching_eval command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gluestick_loc.api import TwoViewMatches
from gluestick_loc.evaluation import depth_pairs
from gluestick_loc.evaluation.matching import (
    MatchRecord,
    average_precision,
    classify_matches,
    error_auc,
    pr_curve,
    precision_recall,
    msac,
    ransac_iterations,
)
from gluestick_loc.gt import IGNORE, UNMATCHED


def test_classify_matches_correct_wrong_ignored():
    # image 0 has 5 features; predictions 0->1 (right), 1->0 (wrong), 2->2 (GT ignored in 0),
    # 3->3 (GT ignored in 1), 4 unmatched
    pred0 = np.array([1, 0, 2, 3, -1])
    gt0 = np.array([1, 2, IGNORE, UNMATCHED, 0])
    gt1 = np.array([4, 0, UNMATCHED, IGNORE])
    idx, correct, valid = classify_matches(pred0, gt0, gt1)
    assert idx.tolist() == [0, 1, 2, 3]
    assert correct.tolist() == [True, False, False, False]
    assert valid.tolist() == [True, True, False, False]
    pr = precision_recall(pred0, gt0, gt1)
    assert pr["precision"] == pytest.approx(1 / 2)  # 1 right of the 2 that can be judged
    assert pr["recall"] == pytest.approx(1 / 3)  # GT matches: 0->1, 1->2, 4->0


def test_classify_matches_rejects_out_of_range_index():
    with pytest.raises(ValueError, match="image 1 has 2"):
        classify_matches(np.array([5]), np.array([0]), np.array([0, 1]))


def test_pr_curve_and_average_precision_by_hand():
    scores = np.array([0.6, 0.9, 0.7, 0.8])
    correct = np.array([True, True, True, False])
    p, r, s = pr_curve(scores, correct, num_gt=4)
    assert s.tolist() == [0.9, 0.8, 0.7, 0.6]
    np.testing.assert_allclose(p, [1, 1 / 2, 2 / 3, 3 / 4])
    np.testing.assert_allclose(r, [1 / 4, 1 / 4, 2 / 4, 3 / 4])
    # step rule: 0.25 * 1 + 0 * 0.5 + 0.25 * 2/3 + 0.25 * 3/4
    assert average_precision(p, r) == pytest.approx(0.25 + 0.25 * 2 / 3 + 0.25 * 0.75)


def test_perfect_ranking_ap_equals_recall_and_bad_ranking_is_lower():
    correct = np.array([True] * 6 + [False] * 4)
    good = average_precision(*pr_curve(np.linspace(1, 0, 10), correct, 8)[:2])
    bad = average_precision(*pr_curve(np.linspace(0, 1, 10), correct, 8)[:2])
    assert good == pytest.approx(6 / 8)
    assert bad < good


def test_empty_inputs_give_zero_not_errors():
    assert average_precision(*pr_curve(np.zeros(0), np.zeros(0, bool), 0)[:2]) == 0.0
    pr = precision_recall(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(3, np.int64))
    assert pr["precision"] == 0.0 and pr["recall"] == 0.0
    rec = MatchRecord()
    s = rec.summary()
    assert s["ap"] == 0.0 and s["recall"] == 0.0 and s["num_pairs"] == 0
    assert error_auc([], [1.0]) == {1.0: 0.0}


def test_match_record_splits_by_length_and_overlap():
    rec = MatchRecord()
    # pair A (overlap 0.2): a short line matched right, a long line matched wrong, a long GT
    # line missed
    rec.add(np.array([0, 0, -1]), np.array([0.9, 0.8, 0.0]), np.array([0, 2, 1]), np.array([0, 2, 1]),
            overlap=0.2, lengths0=np.array([20.0, 200.0, 300.0]))
    # pair B (overlap 0.8): a medium line matched right
    rec.add(np.array([0]), np.array([0.5]), np.array([0]), np.array([0]), overlap=0.8, lengths0=np.array([80.0]))
    sp = rec.splits()
    assert sp["all"]["num_gt"] == 4 and sp["all"]["num_correct"] == 2 and sp["all"]["num_pred"] == 3
    assert sp["length/short"]["recall"] == 1.0 and sp["length/short"]["precision"] == 1.0
    assert sp["length/medium"]["recall"] == 1.0
    assert sp["length/long"]["recall"] == 0.0 and sp["length/long"]["num_pred"] == 1
    assert sp["overlap/small"]["num_gt"] == 3 and sp["overlap/small"]["num_pairs"] == 1
    assert sp["overlap/large"]["recall"] == 1.0
    assert sp["overlap/medium"]["num_gt"] == 0 and sp["overlap/medium"]["ap"] == 0.0


def test_error_auc_matches_the_trapezoid_by_hand():
    # recall 1/3 at 0 px, 2/3 at 1 px, a failure: area up to 2 px = 0.5 + 2/3, over 2
    auc = error_auc([0.0, 1.0, np.inf], [2.0, 0.5])
    assert auc[2.0] == pytest.approx((0.5 + 2 / 3) / 2)
    assert auc[0.5] == pytest.approx(1 / 3)  # recall held at 1/3 until the next error
    assert error_auc([0.0, 0.0], [1.0])[1.0] == pytest.approx(1.0)


# ---------------------------------------------------------------------------------------------- depth pairs


def _plane_depth(h=60, w=80, z=2.0):
    return np.full((h, w), z)


K = np.array([[60.0, 0, 40.0], [0, 60.0, 30.0], [0, 0, 1]])


def test_pair_overlap_identity_half_and_none():
    d = _plane_depth()
    assert depth_pairs.pair_overlap(d, d, K, K, np.eye(4), step=4) == pytest.approx(1.0)
    T = np.eye(4)
    T[0, 3] = -40 / 60 * 2.0  # camera moved by half the image width on the plane
    assert depth_pairs.pair_overlap(d, d, K, K, T, step=4) == pytest.approx(0.5, abs=0.06)
    T[0, 3] = 10.0
    assert depth_pairs.pair_overlap(d, d, K, K, T, step=4) == 0.0
    assert depth_pairs.pair_overlap(np.full_like(d, np.nan), d, K, K, np.eye(4), step=4) == 0.0


def test_select_pairs_is_deterministic_and_balanced():
    overlaps = {(f"a{i}", f"b{i}"): o for i, o in enumerate(np.linspace(0.0, 1.0, 41))}
    chosen = depth_pairs.select_pairs(overlaps, 6, 0.1, 0.9)
    assert chosen == depth_pairs.select_pairs(dict(reversed(list(overlaps.items()))), 6, 0.1, 0.9)
    o = np.array([c[2] for c in chosen])
    assert len(chosen) == 6 and o.min() >= 0.1 and o.max() <= 0.9
    assert [((o >= lo) & (o < hi)).sum() for lo, hi in [(0, 0.33), (0.33, 0.66), (0.66, 1.1)]] == [2, 2, 2]
    # a bin without candidates hands its quota to the others
    few = {k: v for k, v in overlaps.items() if v < 0.5}
    assert len(depth_pairs.select_pairs(few, 6, 0.1, 0.9)) == 6


def _two_view(lines0, lines1, line_matches0):
    def feats(lines):
        n = len(lines)
        return {"keypoints": lines.reshape(-1, 2).astype(np.float32), "lines": lines.astype(np.float32),
                "descriptors": np.zeros((4, 2 * n), np.float32), "scores": np.ones(2 * n, np.float32)}

    f0, f1 = feats(lines0), feats(lines1)
    m = {"matches0": np.full(len(f0["keypoints"]), -1), "matching_scores0": np.zeros(len(f0["keypoints"]), np.float32),
         "line_matches0": np.asarray(line_matches0), "line_matching_scores0": np.ones(len(lines0), np.float32)}
    return TwoViewMatches(f0, f1, m)


def test_evaluate_pair_on_a_plane_and_on_missing_depth():
    lines = np.array([[[10.0, 10.0], [60.0, 10.0]], [[10.0, 40.0], [10.0, 55.0]]])
    res = _two_view(lines, lines, [0, -1])
    d = _plane_depth()
    rec_l, rec_p = MatchRecord(), MatchRecord()
    info = depth_pairs.evaluate_pair(res, d, d, K, K, np.eye(4), 1.0, rec_l, rec_p)
    assert info["lines"]["num_correct"] == 1 and info["lines"]["recall"] == pytest.approx(0.5)
    # no valid depth at all: everything IGNORE, so zero recall, no crash
    empty = np.full_like(d, np.nan)
    info = depth_pairs.evaluate_pair(res, empty, d, K, K, np.eye(4), 0.0, rec_l, rec_p)
    assert info["lines"]["recall"] == 0.0 and info["lines"]["num_pred"] == 0
    assert rec_l.summary()["recall"] == pytest.approx(0.5)  # pooled: 1 of the 2 GT matches


# ---------------------------------------------------------------------------------------------- the command


def test_matching_eval_quick_end_to_end(tmp_path):
    from gluestick_loc.evaluation import suite

    out = suite.main(suite.load_eval_config(quick=True), ["weightfree", "gluestick", "opencv_sift"],
                     ["depth", "homography", "rotation", "unrelated"], tmp_path,
                     overrides=["gluestick:extractor.weights=" + str(tmp_path / "absent.pth")], quick=True)
    assert "gluestick" in out["skipped"] and "weightfree" in out["results"]
    # unrelated pairs: every group present, counts consistent with the per-pair records
    for name in ("weightfree", "opencv_sift"):
        u = out["results"][name]["unrelated"]
        assert set(u["groups"]) == {"photo/photo", "photo/synthetic", "room/stairs", "procedural/photo",
                                    "room/room no overlap"}
        pairs = [p for p in u["per_pair"] if p["group"] != "room/room no overlap"]
        assert u["all"]["num_pairs"] == len(pairs) >= 6
        assert u["all"]["points"]["mean_per_pair"] == pytest.approx(np.mean([p["num_points"] for p in pairs]))
        assert sum(u["all"]["points"]["score_hist"]) == sum(p["num_points"] for p in pairs)
        a = out["results"][name]["abstention"]["points"]
        assert a["kept"] == sorted(a["kept"], reverse=True) and a["kept"][0] == 1.0  # higher t abstains more
        assert a["unrelated_per_pair"] == sorted(a["unrelated_per_pair"], reverse=True)
    assert out["results"]["opencv_sift"]["unrelated"]["all"]["lines"]["mean_per_pair"] == 0  # points only
    assert out["results"]["opencv_sift"]["homography"]["upright"]["points"]["precision"] > 0.5
    r = out["results"]["weightfree"]
    assert 0.0 <= r["depth"]["lines"]["all"]["ap"] <= r["depth"]["lines"]["all"]["recall"] + 1e-9
    assert r["depth"]["lines"]["all"]["num_gt"] > 0
    assert set(r["homography"]) == {"upright", "rotated", "rotated_rot4"}
    assert r["homography"]["upright"]["variants"]["points"]["auc@10"] > 0.5  # easy warps at 320 px
    # the first quick rotation pair is textured; the second sees mostly a plain wall
    assert r["rotation"]["per_pair"][0]["rotation_error"]["points"] < 2.0
    assert r["rotation"]["variants"]["points"]["auc@10"] > 0.3
    for f in ("results.md", "results.json", "pr_depth_weightfree.png", "pr_homography_weightfree.png",
              "gt_depth_example.png", "abstention_points.png", "abstention_lines.png"):
        assert (tmp_path / f).is_file(), f
    md = (tmp_path / "results.md").read_text()
    assert "| weightfree |" in md and "`gluestick`: skipped" in md
    assert "## 4. Unrelated pairs" in md and "## 5. Precision-abstention" in md and "| opencv_sift |" in md
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["results"]["weightfree"]["rotation"]["num_pairs"] == 2


def test_evaluate_pair_with_empty_line_sets():
    empty = np.zeros((0, 2, 2))
    res = _two_view(empty, empty, np.zeros(0, np.int64))
    d = _plane_depth()
    rec_l, rec_p = MatchRecord(), MatchRecord()
    info = depth_pairs.evaluate_pair(res, d, d, K, K, np.eye(4), 1.0, rec_l, rec_p)
    assert info["lines"] == {"precision": 0.0, "recall": 0.0, "num_correct": 0, "num_pred": 0, "num_gt": 0}
    assert rec_l.splits()["length/long"]["ap"] == 0.0


def test_ransac_iterations_bounds():
    assert ransac_iterations(0.0, 2, 0.999, 500) == 500
    assert ransac_iterations(1.0, 4, 0.999, 500) == 0
    # 50 % inliers, pairs: log(0.001) / log(0.75) = 24.01 -> 25
    assert ransac_iterations(0.5, 2, 0.999, 500) == 25


def test_msac_finds_the_consensus_model_and_polishes_it():
    rng = np.random.default_rng(0)
    y = np.r_[5.0 + rng.normal(0, 0.01, 60), rng.uniform(-100, 100, 40)]  # a constant with 40 % outliers

    def fit(idx):  # 1-sample model: the value itself, (B, 1)
        return y[idx]

    def residuals(models):
        return np.abs(y[None] - models)

    model, inl = msac(len(y), 1, fit, residuals, 0.05, lambda m: y[m].mean(keepdims=True), 500, 0.999, 0, 64)
    assert abs(model[0] - 5.0) < 0.005 and inl[:60].all() and inl.sum() < 63
    again, _ = msac(len(y), 1, fit, residuals, 0.05, lambda m: y[m].mean(keepdims=True), 500, 0.999, 0, 64)
    assert np.array_equal(model, again)  # the seed is the only randomness
    none, mask = msac(len(y), 1, lambda idx: np.full((len(idx), 1), np.nan), residuals, 0.05,
                      lambda m: y[m].mean(keepdims=True), 100, 0.999, 0, 64)
    assert none is None and not mask.any()  # non-finite models are never kept


def test_a_scene_generated_with_other_settings_or_left_unfinished_is_generated_afresh(tmp_path):
    from gluestick_loc.datasets import synthetic
    from gluestick_loc.evaluation import depth_pairs

    root = depth_pairs.prepare_dataset(tmp_path, "room", 3, num_frames=9, scale=0.25)
    assert len(depth_pairs.load_frames(root)[0]) == 9
    root = depth_pairs.prepare_dataset(tmp_path, "room", 3, num_frames=6, scale=0.25)
    assert len(depth_pairs.load_frames(root)[0]) == 6  # no frame of the 9-frame scene is left
    marker = root / "kept"
    marker.write_text("")
    depth_pairs.prepare_dataset(tmp_path, "room", 3, num_frames=6, scale=0.25)
    assert marker.exists()  # same settings: reused
    (root / synthetic.INCOMPLETE).write_text("generation started, not finished\n")
    depth_pairs.prepare_dataset(tmp_path, "room", 3, num_frames=6, scale=0.25)
    assert not marker.exists() and not (root / synthetic.INCOMPLETE).exists()
    (tmp_path / "stairs").mkdir()  # somebody's folder, not a generated scene
    (tmp_path / "stairs" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="holds no generated dataset"):
        depth_pairs.prepare_dataset(tmp_path, "stairs", 3, num_frames=6, scale=0.25)
