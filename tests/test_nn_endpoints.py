"""NNEndpointsMatcher on hand-made feature pairs whose correct matches are known."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from gluestick_loc.abstention import SupportedMatcher
from gluestick_loc.models.nn_endpoints import NNEndpointsMatcher, dual_softmax


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=0, keepdims=True)).astype(np.float32)


def _random_desc(rng, dim: int, n: int, kind: str) -> np.ndarray:
    d = rng.standard_normal((dim, n))
    return _unit(np.abs(d) if kind == "rootsift" else d)


def _noisy(rng, desc: np.ndarray, sigma: float, kind: str) -> np.ndarray:
    d = desc + sigma * rng.standard_normal(desc.shape)
    return _unit(np.abs(d) if kind == "rootsift" else d)


def _features(desc: np.ndarray, num_junctions: int, junc_idx: np.ndarray, rng) -> dict:
    n = desc.shape[1]
    kp = rng.uniform(0, 640, (n, 2)).astype(np.float32)
    lines = kp[junc_idx] if len(junc_idx) else np.zeros((0, 2, 2), np.float32)
    return {
        "keypoints": kp,
        "scores": np.ones(n, np.float32),
        "descriptors": desc,
        "image_size": np.array([640, 480]),
        "lines": lines,
        "orig_lines": lines.copy(),
        "line_scores": np.ones(len(junc_idx), np.float32),
        "lines_junc_idx": junc_idx.astype(np.int64).reshape(-1, 2),
        "num_junctions": num_junctions,
    }


def make_pair(
    seed: int = 0,
    kind: str = "superpoint",
    num_junctions: int = 40,
    num_keypoints: int = 60,
    num_lines: int = 30,
    extra_junctions: int = 10,
    extra_keypoints: int = 20,
    extra_lines: int = 6,
    sigma: float = 0.03,
):
    """Image 1 = a permuted, noisy copy of image 0 plus distractor nodes and lines.

    Junction nodes stay first in both images. A third of the lines of image 1 list their
    endpoints in reversed order. Returns (feats0, feats1, gt_nodes0, gt_lines0) where
    gt_*0[i] is the index in image 1 of the counterpart of element i of image 0.
    """
    rng = np.random.default_rng(seed)
    dim = 128 if kind == "rootsift" else 256
    n0 = num_junctions + num_keypoints
    desc0 = _random_desc(rng, dim, n0, kind)
    pairs = np.array([(i, j) for i in range(num_junctions) for j in range(i + 1, num_junctions)])
    junc0 = pairs[rng.choice(len(pairs), num_lines, replace=False)]
    feats0 = _features(desc0, num_junctions, junc0, rng)

    # image 1 node layout: [junctions (copies + distractors, shuffled) | keypoints (likewise)]
    j1 = num_junctions + extra_junctions
    order_j = rng.permutation(j1)  # slot of junction source k (k < num_junctions: copy)
    order_k = j1 + rng.permutation(num_keypoints + extra_keypoints)
    gt_nodes0 = np.concatenate([order_j[:num_junctions], order_k[:num_keypoints]])
    n1 = j1 + num_keypoints + extra_keypoints
    desc1 = np.zeros((dim, n1), np.float32)
    desc1[:, gt_nodes0] = _noisy(rng, desc0, sigma, kind)
    distractor_slots = np.setdiff1d(np.arange(n1), gt_nodes0)
    desc1[:, distractor_slots] = _random_desc(rng, dim, len(distractor_slots), kind)

    copied = gt_nodes0[junc0]  # (L, 2) endpoints in image 1
    flip = rng.random(num_lines) < 1 / 3
    copied[flip] = copied[flip, ::-1]
    extra_j = order_j[num_junctions:]  # distractor lines only between distractor junctions
    extra = np.array([rng.choice(extra_j, 2, replace=False) for _ in range(extra_lines)], np.int64).reshape(-1, 2)
    all_lines = np.concatenate([copied, extra])
    line_order = rng.permutation(len(all_lines))  # line_order[k] = slot of source line k
    junc1 = np.zeros_like(all_lines)
    junc1[line_order] = all_lines
    gt_lines0 = line_order[:num_lines]
    feats1 = _features(desc1, j1, junc1, rng)
    return feats0, feats1, gt_nodes0, gt_lines0


EXPECTED_KEYS = {
    "matches0", "matching_scores0", "matches1", "matching_scores1",
    "line_matches0", "line_matching_scores0", "line_matches1", "line_matching_scores1",
    "raw_line_scores",
}


def _check_consistent(out: dict, n0: int, n1: int, l0: int, l1: int) -> None:
    assert set(out) >= EXPECTED_KEYS
    for key, size, dtype in [
        ("matches0", n0, np.int64), ("matches1", n1, np.int64),
        ("matching_scores0", n0, np.float32), ("matching_scores1", n1, np.float32),
        ("line_matches0", l0, np.int64), ("line_matches1", l1, np.int64),
        ("line_matching_scores0", l0, np.float32), ("line_matching_scores1", l1, np.float32),
    ]:
        assert out[key].shape == (size,), key
        assert out[key].dtype == dtype, key
    assert out["raw_line_scores"].shape == (l0, l1)
    for m0, m1, s0 in [
        (out["matches0"], out["matches1"], out["matching_scores0"]),
        (out["line_matches0"], out["line_matches1"], out["line_matching_scores0"]),
    ]:
        ok = m0 >= 0
        np.testing.assert_array_equal(m1[m0[ok]], np.nonzero(ok)[0])  # matches1 is the inverse
        assert (m1 >= 0).sum() == ok.sum()
        assert np.all(s0[~ok] == 0) and np.all((s0[ok] > 0) & (s0[ok] <= 1))


@pytest.mark.parametrize("kind", ["superpoint", "rootsift"])
def test_recovers_permuted_noisy_copy(kind):
    feats0, feats1, gt_nodes0, gt_lines0 = make_pair(seed=1, kind=kind)
    out = NNEndpointsMatcher()(feats0, feats1)
    n0, n1 = feats0["descriptors"].shape[1], feats1["descriptors"].shape[1]
    l0, l1 = len(feats0["lines_junc_idx"]), len(feats1["lines_junc_idx"])
    _check_consistent(out, n0, n1, l0, l1)

    np.testing.assert_array_equal(out["matches0"], gt_nodes0)
    distractors = np.setdiff1d(np.arange(n1), gt_nodes0)
    assert np.all(out["matches1"][distractors] == -1)
    np.testing.assert_array_equal(out["line_matches0"], gt_lines0)  # reversed lines included
    distractor_lines = np.setdiff1d(np.arange(l1), gt_lines0)
    assert np.all(out["line_matches1"][distractor_lines] == -1)

    # documented score mapping: (1 + cosine) / 2
    cos = np.einsum("di,di->i", feats0["descriptors"], feats1["descriptors"][:, gt_nodes0])
    np.testing.assert_allclose(out["matching_scores0"], (1 + cos) / 2, atol=1e-5)
    np.testing.assert_allclose(out["matching_scores1"][gt_nodes0], out["matching_scores0"])


def test_raw_line_score_formula_and_order_agnostic():
    feats0, feats1, _, gt_lines0 = make_pair(seed=2, num_lines=12, extra_lines=3)
    out = NNEndpointsMatcher()(feats0, feats1)
    s = feats0["descriptors"].T @ feats1["descriptors"]
    j0, j1 = feats0["lines_junc_idx"], feats1["lines_junc_idx"]
    a, b = 3, gt_lines0[3]
    expected = 0.5 * max(
        s[j0[a, 0], j1[b, 0]] + s[j0[a, 1], j1[b, 1]],
        s[j0[a, 0], j1[b, 1]] + s[j0[a, 1], j1[b, 0]],
    )
    assert out["raw_line_scores"][a, b] == pytest.approx(expected, abs=1e-5)
    assert expected > 0.8  # a true pair is near 1 whichever order image 1 lists it in

    reversed1 = dict(feats1, lines_junc_idx=j1[:, ::-1].copy())
    out_rev = NNEndpointsMatcher()(feats0, reversed1)
    np.testing.assert_allclose(out_rev["raw_line_scores"], out["raw_line_scores"], atol=1e-6)
    np.testing.assert_array_equal(out_rev["line_matches0"], out["line_matches0"])


def test_dual_softmax_is_geometric_mean_of_softmaxes():
    rng = np.random.default_rng(3)
    raw = rng.uniform(-1, 1, (5, 7))
    t = 0.1
    e = np.exp(raw / t)
    expected = np.sqrt(e / e.sum(1, keepdims=True) * (e / e.sum(0, keepdims=True)))
    np.testing.assert_allclose(dual_softmax(torch.from_numpy(raw), t).numpy(), expected, rtol=1e-6)

    z = 0.3  # dustbin in raw units
    er = np.concatenate([e, np.full((5, 1), np.exp(z / t))], 1)
    ec = np.concatenate([e, np.full((1, 7), np.exp(z / t))], 0)
    expected_bin = np.sqrt((er / er.sum(1, keepdims=True))[:, :7] * (ec / ec.sum(0, keepdims=True))[:5])
    np.testing.assert_allclose(dual_softmax(torch.from_numpy(raw), t, z).numpy(), expected_bin, rtol=1e-6)


def test_ratio_test_rejects_ambiguous_descriptors():
    feats0, feats1, gt_nodes0, _ = make_pair(seed=4, num_lines=0, extra_lines=0)
    rng = np.random.default_rng(40)
    k = 45  # a plain keypoint of image 0
    # image 1 gets a second, equally close copy of node k's descriptor
    twin = _noisy(rng, feats0["descriptors"][:, [k]], 0.03, "superpoint")
    feats1 = dict(
        feats1,
        descriptors=np.concatenate([feats1["descriptors"], twin], 1),
        keypoints=np.concatenate([feats1["keypoints"], feats1["keypoints"][:1]]),
    )
    with_ratio = NNEndpointsMatcher()(feats0, feats1)
    assert with_ratio["matches0"][k] == -1
    others = np.arange(len(gt_nodes0)) != k
    np.testing.assert_array_equal(with_ratio["matches0"][others], gt_nodes0[others])

    without = NNEndpointsMatcher({"ratio_threshold": None})(feats0, feats1)
    assert without["matches0"][k] in (gt_nodes0[k], feats1["descriptors"].shape[1] - 1)


def test_distance_threshold_rejects_far_matches():
    feats0, feats1, gt_nodes0, _ = make_pair(seed=5, sigma=0.03)
    rng = np.random.default_rng(50)
    far = np.array([41, 50, 77])  # plain keypoints of image 0
    desc1 = feats1["descriptors"].copy()
    desc1[:, gt_nodes0[far]] = _noisy(rng, feats0["descriptors"][:, far], 0.09, "superpoint")
    feats1 = dict(feats1, descriptors=desc1)
    loose = NNEndpointsMatcher({"ratio_threshold": None})(feats0, feats1)
    np.testing.assert_array_equal(loose["matches0"], gt_nodes0)

    dist = np.linalg.norm(feats0["descriptors"] - desc1[:, gt_nodes0], axis=0)
    thr = float(np.sort(dist)[-4])  # between the close copies and the three far ones
    assert dist[far].min() > thr
    strict = NNEndpointsMatcher({"ratio_threshold": None, "distance_threshold": thr})(feats0, feats1)
    assert np.all(strict["matches0"][far] == -1)
    assert np.sum(strict["matches0"] >= 0) == len(gt_nodes0) - 3


def test_dustbin_rejects_lone_unrelated_line():
    rng = np.random.default_rng(6)
    feats0 = _features(_random_desc(rng, 256, 4, "superpoint"), 2, np.array([[0, 1]]), rng)
    feats1 = _features(_random_desc(rng, 256, 5, "superpoint"), 2, np.array([[1, 0]]), rng)
    # one line each side: without a dustbin the dual-softmax score is 1 whatever the similarity
    plain = NNEndpointsMatcher()(feats0, feats1)
    assert plain["line_matches0"][0] == 0
    assert plain["line_matching_scores0"][0] == pytest.approx(1.0)
    assert abs(plain["raw_line_scores"][0, 0]) < 0.5
    binned = NNEndpointsMatcher({"line_dustbin": 0.6})(feats0, feats1)
    assert binned["line_matches0"][0] == -1 and binned["line_matching_scores0"][0] == 0

    # a true copy still matches with the dustbin
    feats0b, feats1b, _, gt_lines0 = make_pair(seed=7)
    out = NNEndpointsMatcher({"line_dustbin": 0.6})(feats0b, feats1b)
    np.testing.assert_array_equal(out["line_matches0"], gt_lines0)


def test_empty_inputs_give_shaped_empty_outputs():
    feats0, feats1, gt_nodes0, _ = make_pair(seed=8)
    n0, l0 = feats0["descriptors"].shape[1], len(feats0["lines_junc_idx"])
    n1, l1 = feats1["descriptors"].shape[1], len(feats1["lines_junc_idx"])
    matcher = NNEndpointsMatcher()
    empty = _features(np.zeros((256, 0), np.float32), 0, np.zeros((0, 2), np.int64), np.random.default_rng(0))

    for a, b, sizes in [(feats0, empty, (n0, 0, l0, 0)), (empty, feats1, (0, n1, 0, l1)), (empty, empty, (0, 0, 0, 0))]:
        out = matcher(a, b)
        _check_consistent(out, *sizes)
        assert np.all(out["matches0"] == -1) and np.all(out["line_matches0"] == -1)
        assert np.all(out["line_matches1"] == -1) and not out["raw_line_scores"].any()

    # zero lines in image 1 only: points still match
    no_lines = dict(feats1, lines=np.zeros((0, 2, 2), np.float32), orig_lines=np.zeros((0, 2, 2), np.float32),
                    line_scores=np.zeros(0, np.float32), lines_junc_idx=np.zeros((0, 2), np.int64))
    out = matcher(feats0, no_lines)
    _check_consistent(out, n0, n1, l0, 0)
    np.testing.assert_array_equal(out["matches0"], gt_nodes0)
    assert np.all(out["line_matches0"] == -1)

    # a point-only FeatureDict (no line keys at all) is treated as zero lines
    points_only = {k: feats1[k] for k in ("keypoints", "scores", "descriptors", "image_size")}
    out = matcher(feats0, points_only)
    _check_consistent(out, n0, n1, l0, 0)


def test_bad_input_gives_clear_errors():
    feats0, feats1, _, _ = make_pair(seed=9)
    bad = dict(feats1, lines_junc_idx=feats1["lines_junc_idx"] + 1000)
    with pytest.raises(ValueError, match="feats1.*lines_junc_idx"):
        NNEndpointsMatcher()(feats0, bad)
    short = dict(feats1, descriptors=feats1["descriptors"][:128])
    with pytest.raises(ValueError, match="Descriptor dimensions differ"):
        NNEndpointsMatcher()(feats0, short)
    with pytest.raises(ValueError, match="Unknown"):
        NNEndpointsMatcher({"ratio": 0.8})


def test_large_pair_matches_like_a_small_one():
    # 2000 nodes (400 junctions) and 500 lines per image (~50 ms on 2 idle cores; no time bound
    # here: a timed test fails on a busy machine, timings belong to the benchmarks)
    feats0, feats1, gt_nodes0, gt_lines0 = make_pair(
        seed=10, num_junctions=400, num_keypoints=1600, num_lines=500,
        extra_junctions=0, extra_keypoints=0, extra_lines=0,
    )
    out = NNEndpointsMatcher()(feats0, feats1)
    assert np.mean(out["matches0"] == gt_nodes0) > 0.99
    assert np.mean(out["line_matches0"] == gt_lines0) > 0.95


def test_built_by_name_from_a_config():
    from gluestick_loc.models import build_matcher

    matcher = build_matcher({"name": "nn_endpoints", "ratio_threshold": 0.9})
    assert isinstance(matcher, NNEndpointsMatcher)
    assert matcher.conf["ratio_threshold"] == 0.9 and matcher.conf["temperature"] == 0.01
    feats0, feats1, gt_nodes0, _ = make_pair(seed=11)
    np.testing.assert_array_equal(matcher(feats0, feats1)["matches0"], gt_nodes0)


def test_minimum_support_abstains_on_an_unrelated_pair():
    feats0, feats1, gt_nodes0, gt_lines0 = make_pair(seed=11)
    rng = np.random.default_rng(12)
    # image 1 replaced by unrelated descriptors: the plain matcher still returns some matches
    other = {**feats1, "descriptors": _random_desc(rng, 256, feats1["descriptors"].shape[1], "superpoint")}
    plain = NNEndpointsMatcher({"ratio_threshold": None})(feats0, other)
    assert (plain["line_matches0"] >= 0).sum() > 0 and (plain["matches0"] >= 0).sum() > 0
    strict = SupportedMatcher(NNEndpointsMatcher({"ratio_threshold": None}), {"min_support": 1000})(feats0, other)
    _check_consistent(strict, *(len(f["keypoints"]) for f in (feats0, other)),
                      *(len(f["lines_junc_idx"]) for f in (feats0, other)))
    assert (strict["matches0"] >= 0).sum() == 0 and (strict["line_matches0"] >= 0).sum() == 0
    # the related pair has the support and keeps every match
    out = SupportedMatcher(NNEndpointsMatcher(), {"min_support": 10, "line_weight": 0.0})(feats0, feats1)
    np.testing.assert_array_equal(out["matches0"], gt_nodes0)
    np.testing.assert_array_equal(out["line_matches0"], gt_lines0)


def test_line_ratio_test_and_point_consistency():
    feats0, feats1, gt_nodes0, gt_lines0 = make_pair(seed=13)
    out = NNEndpointsMatcher({"line_ratio_threshold": 0.9, "line_point_consistency": True})(feats0, feats1)
    np.testing.assert_array_equal(out["line_matches0"], gt_lines0)  # distinct lines pass both rules
    # a duplicated line in image 1 (same endpoints' descriptors) is ambiguous: the ratio test drops it
    j = feats1["lines_junc_idx"]
    dup = {**feats1, "lines_junc_idx": np.concatenate([j, j[gt_lines0[:1]][:, ::-1]]),
           "lines": np.concatenate([feats1["lines"], feats1["lines"][gt_lines0[:1]]]),
           "line_scores": np.ones(len(j) + 1, np.float32)}
    amb = NNEndpointsMatcher({"line_ratio_threshold": 0.9, "line_threshold": 0.0})(feats0, dup)
    assert amb["line_matches0"][0] == -1
    # a line whose endpoint is point-matched elsewhere contradicts the point matches
    from gluestick_loc.models.nn_endpoints import consistent_with_points

    lm0 = torch.tensor([0, 1, -1])
    junc0, junc1 = torch.tensor([[0, 1], [2, 3], [4, 5]]), torch.tensor([[0, 1], [2, 3]])
    pm0 = torch.tensor([1, -1, 3, 0, -1, -1])  # node 3 of image 0 -> node 0 of image 1: not on line 1
    assert consistent_with_points(lm0, junc0, junc1, pm0).tolist() == [True, False, False]
