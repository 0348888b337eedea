"""Pair-level abstention from joint point and line evidence."""

from __future__ import annotations

import numpy as np
import pytest

from gluestick_loc.abstention import SupportConf, SupportedMatcher, abstain, apply, support


def _pair(n_points: int, line_scores: list[float], n0: int = 50, l0: int = 60) -> dict:
    m0 = np.full(n0, -1, np.int64)
    m0[:n_points] = np.arange(n_points)
    lm0 = np.full(l0, -1, np.int64)
    ls0 = np.zeros(l0, np.float32)
    lm0[:len(line_scores)] = np.arange(len(line_scores))
    ls0[:len(line_scores)] = line_scores
    return {"matches0": m0, "matches1": m0.copy(), "matching_scores0": (m0 >= 0).astype(np.float32),
            "matching_scores1": (m0 >= 0).astype(np.float32), "line_matches0": lm0, "line_matches1": lm0.copy(),
            "line_matching_scores0": ls0, "line_matching_scores1": ls0.copy()}


def test_a_pair_with_few_points_and_many_confident_lines_is_a_pair():
    conf = SupportConf(min_support=15, line_weight=0.5, line_threshold=0.3)
    rich_in_lines = _pair(6, [0.8] * 40)
    assert support(rich_in_lines, conf) == 6 + 0.5 * 40
    assert (apply(rich_in_lines, conf)["line_matches0"] >= 0).sum() == 40
    # the same points with weak lines only: abstains, points and lines
    weak = apply(_pair(6, [0.1] * 40), conf)
    assert (weak["matches0"] < 0).all() and (weak["line_matches0"] < 0).all()
    assert not weak["matching_scores1"].any() and not weak["line_matching_scores0"].any()


def test_points_only_rule_and_off():
    points_only = SupportConf(min_support=15, line_weight=0.0)
    assert support(_pair(14, [0.9] * 50), points_only) == 14
    assert (apply(_pair(14, [0.9] * 50), points_only)["line_matches0"] < 0).all()
    off = SupportConf()
    assert not off.active and (apply(_pair(0, [0.9]), off)["line_matches0"] >= 0).sum() == 1


def test_abstain_clears_every_match_in_place():
    m = _pair(5, [0.5])
    assert abstain(m) is m and (m["matches1"] < 0).all() and (m["line_matches1"] < 0).all()


@pytest.mark.parametrize("kw, named", [
    ({"min_support": -1}, "min_support must be >= 0"),
    ({"line_weight": -0.5}, "line_weight must be >= 0"),
    ({"line_threshold": 1.0}, r"line_threshold must be in \[0, 1\)"),
    ({"line_threshold": -0.1}, r"line_threshold must be in \[0, 1\)"),
    ({"min_support": float("inf")}, "min_support must be a finite number"),
])
def test_out_of_range_settings_name_the_key(kw, named):
    with pytest.raises(ValueError, match=named):
        SupportConf.make(kw)


def test_unknown_key_names_the_valid_ones():
    with pytest.raises(ValueError, match="min_support"):
        SupportConf.make({"min_suport": 3})


def test_supported_matcher_wraps_any_matcher_and_delegates():
    class Fixed:
        conf = {"name": "fixed"}

        def __call__(self, f0, f1):
            return _pair(3, [0.9] * 20)

    m = SupportedMatcher(Fixed(), {"min_support": 10, "line_weight": 0.5, "line_threshold": 0.5})
    assert (m(None, None)["line_matches0"] >= 0).sum() == 20 and m.conf["name"] == "fixed"
    strict = SupportedMatcher(Fixed(), {"min_support": 24})  # 3 points + 20 lines at weight 1
    assert (strict(None, None)["matches0"] < 0).all()
