"""Choosing localization's matcher settings: exact re-thresholding of stored matches, the pick."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np

from gluestick_loc.abstention import SupportConf, SupportedMatcher
from gluestick_loc.evaluation import localization_settings as ls
from gluestick_loc.models.matcher import GlueStickMatcher
from gluestick_loc.models.sift import SIFTWireframe

REPO = Path(__file__).resolve().parents[1]
PHOTOS = REPO / "gluestick_loc" / "assets" / "train_images"
KEYS = ("matches0", "matching_scores0", "line_matches0", "line_matching_scores0")


def test_a_stored_loose_match_set_gives_exactly_the_stricter_candidate(tmp_path):
    ext = SIFTWireframe({"max_num_keypoints": 512, "max_n_lines": 128})
    f0, f1 = (ext(cv2.imread(str(PHOTOS / f"gluestick_pair_img{i}.jpg"), cv2.IMREAD_GRAYSCALE)) for i in (1, 2))
    conf = {"weights": "gluestick_loc/assets/gluestick_sift_small.pt", "device": "cpu", "input_dim": 128,
            "input_projection": True, "descriptor_dim": 128, "keypoint_encoder": [32, 64, 128],
            "GNN_layers": ["self", "cross"] * 4, "line_filter_threshold": 0.05}
    loose = GlueStickMatcher({**conf, "filter_threshold": 0.2})(f0, f1)
    with h5py.File(tmp_path / "loose.h5", "w") as f:
        for k in KEYS:
            f.create_dataset(f"a/b/{k}", data=loose[k])
    for cand in (ls._c("strict", 0.4, 40, 0.5, 0.3), ls._c("abstains", 0.4, 10_000)):
        ls.filter_matches(tmp_path / "loose.h5", tmp_path / "strict.h5", cand)
        direct = SupportedMatcher(GlueStickMatcher({**conf, "filter_threshold": 0.4}), cand.support)(f0, f1)
        with h5py.File(tmp_path / "strict.h5", "r") as f:
            np.testing.assert_array_equal(f["a/b/matches0"][()], direct["matches0"])
            np.testing.assert_array_equal(f["a/b/line_matches0"][()], direct["line_matches0"])
    assert (direct["matches0"] < 0).all()  # the last candidate abstained, in both


def _records(values: dict[str, dict[str, float]]) -> list[dict]:
    return [{"scene": scene, "preset": "hard" if "hard" in scene else "default", "candidate": cand,
             "variant": "points_lines", "recall": r, "num_queries": 20}
            for cand, scenes in values.items() for scene, r in scenes.items()]


def test_pick_takes_the_best_mean_over_default_and_hard_scenes_and_ties_to_the_stricter():
    cands = [ls._c("strict", 0.4, 15), ls._c("loose", 0.2), ls._c("middle", 0.3)]
    recs = _records({"strict": {"a_default": 80, "a_hard": 20}, "loose": {"a_default": 75, "a_hard": 60},
                     "middle": {"a_default": 80, "a_hard": 50}})
    chosen, means = ls.pick(recs, cands)
    assert chosen == "loose" and means["loose"]["hard"] == 60
    tie = _records({"strict": {"a_default": 70, "a_hard": 50}, "loose": {"a_default": 70, "a_hard": 50},
                    "middle": {"a_default": 70, "a_hard": 50}})
    assert ls.pick(tie, cands)[0] == "strict"
    assert "**strict**" in ls.markdown([{**r, "variant": v} for r in tie for v in ("points_lines", "points")],
                                       cands, "strict", ls.pick(tie, cands)[1])
