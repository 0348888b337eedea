"""The unrelated-pairs evaluation's helpers and the OpenCV SIFT baseline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gluestick_loc import gt as gtlib
from gluestick_loc.evaluation import unrelated
from gluestick_loc.evaluation.homography import load_gray, make_pairs
from gluestick_loc.evaluation.sift_baseline import SIFTRatioMatcher
from gluestick_loc.training.data import procedural_image

DATA = Path(__file__).resolve().parent / "data"


def test_sift_baseline_matches_a_warped_photo_and_is_one_to_one():
    pair = make_pairs([DATA / "sacre_coeur" / "02928139_3448003521.jpg"], 1, seed=0, max_size=320)[0]
    res = SIFTRatioMatcher()(pair["image0"], pair["image1"])
    m0, m1 = res.matches["matches0"], res.matches["matches1"]
    i = np.flatnonzero(m0 >= 0)
    assert len(i) > 30 and np.all(m1[m0[i]] == i)  # one-to-one, both directions agree
    assert len(res.line_matches) == 0 and res.features0["lines"].shape == (0, 2, 2)
    g0, g1 = gtlib.point_gt_homography(res.features0["keypoints"], res.features1["keypoints"], pair["H"],
                                       pair["image1"].shape[::-1], radius=3.0)
    assert (g0[i] == m0[i]).mean() > 0.7
    s = res.point_scores
    assert s.min() > 0.2 - 1e-6 and s.max() <= 1.0  # 1 - ratio with ratio < 0.8
    with pytest.raises(ValueError, match="ratio"):
        SIFTRatioMatcher(ratio=1.5)


def test_sift_baseline_on_an_image_without_texture():
    flat = np.full((120, 160), 128, np.uint8)
    res = SIFTRatioMatcher()(flat, flat)
    assert res.matches["matches0"].shape == (0,) and len(res.point_matches) == 0


def test_abstention_curve_counts_what_each_threshold_keeps():
    scores = np.array([0.9, 0.8, 0.3, 0.1])
    correct = np.array([True, True, False, False])
    u = np.array([0.95, 0.2, 0.2, 0.05])
    c = unrelated.abstention_curve(scores, correct, u, num_unrelated=2, thresholds=[0.0, 0.25, 0.5, 0.99])
    assert c["precision"][:3] == [0.5, pytest.approx(2 / 3), 1.0] and np.isnan(c["precision"][3])
    assert c["kept"] == [1.0, 0.75, 0.5, 0.0]
    assert c["unrelated_per_pair"] == [2.0, 0.5, 0.5, 0.0]


def test_unrelated_summary_per_group():
    class Fixed:  # returns 20 point matches on procedural images, none otherwise
        def __call__(self, a, b):
            from gluestick_loc.api import TwoViewMatches

            n = 20 if a.shape == (384, 512) else 0
            m = np.full(30, -1)
            m[:n] = np.arange(n)
            s = np.where(m >= 0, 0.75, 0.0).astype(np.float32)
            empty = np.zeros(0, np.int64)
            return TwoViewMatches({}, {}, {"matches0": m, "matching_scores0": s, "line_matches0": empty,
                                           "line_matching_scores0": np.zeros(0, np.float32)})

    photo = load_gray(DATA / "sacre_coeur" / "02928139_3448003521.jpg", 320)
    proc = procedural_image(np.random.default_rng(0), (512, 384))
    pairs = [{"group": "photo/photo", "name": "a", "image0": photo, "image1": photo},
             {"group": "procedural/photo", "name": "b", "image0": proc, "image1": photo}]
    r = unrelated.evaluate(Fixed(), pairs)
    assert r["all"]["points"]["mean_per_pair"] == 10.0 and r["all"]["points"]["share_pairs_ge15"] == 0.5
    assert r["all"]["points"]["num_above_0.5"] == 20 and r["all"]["points"]["num_above_0.9"] == 0
    assert r["all"]["points"]["score_hist"][7] == 20
    assert r["groups"]["photo/photo"]["points"]["max_per_pair"] == 0
