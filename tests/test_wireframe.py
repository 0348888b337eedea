"""Endpoint merging, wireframe assembly and the SuperPoint front-end against the reference."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from gluestick_loc.models.wireframe import SuperPointWireframe, build_wireframe, merge_endpoints
from gluestick_loc.weights import MissingWeightsError

DATA = Path(__file__).parent / "data"
WEIGHTS = str(DATA / "superpoint_golden.pt")


@pytest.fixture(scope="module")
def golden():
    return torch.load(DATA / "wireframe_golden_io.pt", weights_only=True)


def extractor_for(reference_conf: dict, **extra) -> SuperPointWireframe:
    sp = reference_conf["sp_params"]
    return SuperPointWireframe({
        "sp": {"weights": WEIGHTS, "max_num_keypoints": sp["max_num_keypoints"], "nms_radius": sp["nms_radius"],
               "detection_threshold": sp["detection_threshold"], "remove_borders": sp["remove_borders"],
               "force_num_keypoints": sp["force_num_keypoints"]},
        "max_n_lines": reference_conf["max_n_lines"], "min_length": reference_conf["min_length"],
        "merge_radius": reference_conf["wireframe_params"]["nms_radius"], **extra})


# ------------------------------------------------------------------ merge_endpoints


def test_merge_at_exactly_radius_and_first_occurrence_numbering():
    lines = np.array([
        [[100, 100], [0, 0]],  # endpoint 0 alone first; endpoint 1 joins line 2's end
        [[50, 50], [53, 50]],  # its two ends are exactly 3 apart: merged into one junction
        [[200, 0], [0, 3]],  # (0, 3) is exactly 3 from (0, 0)
    ], np.float32)
    scores = np.array([1.0, 0.5, 0.25], np.float32)
    junctions, junc_scores, idx, merged = merge_endpoints(lines, scores, radius=3.0)
    np.testing.assert_array_equal(idx, [[0, 1], [2, 2], [3, 1]])
    np.testing.assert_allclose(junctions, [[100, 100], [0, 1.5], [51.5, 50], [200, 0]])
    np.testing.assert_allclose(junc_scores, [1.0, (1.0 + 0.25) / 2, 0.5, 0.25])
    np.testing.assert_array_equal(merged, junctions[idx])
    assert junctions.dtype == np.float32 and idx.dtype == np.int64


def test_chain_of_short_steps_merges_far_points():
    # Five lines whose first endpoints form a chain with 2.9 px steps: one junction 11.6 px long.
    starts = np.stack([np.arange(5) * 2.9, np.zeros(5)], axis=1)
    ends = starts + [0.0, 100.0 + 0.0]
    ends[:, 0] += np.arange(5) * 10.0  # far apart from each other
    lines = np.stack([starts, ends], axis=1).astype(np.float32)
    junctions, _, idx, _ = merge_endpoints(lines, np.ones(5, np.float32), radius=3.0)
    assert np.all(idx[:, 0] == 0)
    assert len(junctions) == 1 + 5
    np.testing.assert_allclose(junctions[0], [2 * 2.9, 0.0], atol=1e-5)
    # Just above the radius the chain breaks apart.
    split, _, _, _ = merge_endpoints(lines * np.float32(3.01 / 2.9), np.ones(5, np.float32), radius=3.0)
    assert len(split) == 10


def test_merge_matches_bruteforce_single_linkage():
    rng = np.random.default_rng(1)
    lines = rng.uniform(0, 40, size=(60, 2, 2)).astype(np.float32)
    scores = rng.uniform(0.1, 1, size=60).astype(np.float32)
    junctions, junc_scores, idx, _ = merge_endpoints(lines, scores, 3.0)
    pts = lines.reshape(-1, 2).astype(np.float64)
    adjacency = np.linalg.norm(pts[:, None] - pts[None], axis=-1) <= 3.0
    labels = -np.ones(len(pts), int)  # flood fill in endpoint order = first-occurrence numbering
    for seed in range(len(pts)):
        if labels[seed] < 0:
            new, frontier = labels.max() + 1, [seed]
            labels[seed] = new
            while frontier:
                nxt = np.flatnonzero(adjacency[frontier].any(0) & (labels < 0))
                labels[nxt] = new
                frontier = list(nxt)
    np.testing.assert_array_equal(idx.reshape(-1), labels)
    for j in range(labels.max() + 1):
        np.testing.assert_allclose(junctions[j], pts[labels == j].mean(0), atol=1e-4)
        np.testing.assert_allclose(junc_scores[j], np.repeat(scores, 2)[labels == j].mean(), atol=1e-6)


# ------------------------------------------------------------------ build_wireframe


def test_build_wireframe_removal_is_strict_and_node_order():
    lines = np.array([[[10, 10], [60, 10]]], np.float32)
    kpts = np.array([[10, 14], [13.9, 10], [30, 30], [60, 6.01]], np.float32)  # 4.0, 3.9, far, 3.99
    desc = np.eye(4, dtype=np.float32)
    feats = build_wireframe(kpts, np.array([0.1, 0.2, 0.3, 0.4], np.float32), desc, lines,
                            np.array([2.0], np.float32), lambda j: np.full((4, len(j)), 0.5, np.float32),
                            image_size=(80, 40), removal_radius=4.0)
    assert feats["num_junctions"] == 2
    np.testing.assert_array_equal(feats["keypoints"], [[10, 10], [60, 10], [10, 14], [30, 30]])
    np.testing.assert_allclose(feats["scores"], [1.0, 1.0, 0.1, 0.3], atol=1e-6)
    np.testing.assert_array_equal(feats["descriptors"][:, 2:], desc[:, [0, 2]])
    np.testing.assert_array_equal(feats["lines_junc_idx"], [[0, 1]])
    np.testing.assert_array_equal(feats["image_size"], [80, 40])


def test_build_wireframe_without_lines():
    kpts = np.array([[5, 5], [6, 7]], np.float32)
    feats = build_wireframe(kpts, np.ones(2, np.float32), np.ones((3, 2), np.float32),
                            np.zeros((0, 2, 2), np.float32), np.zeros(0, np.float32),
                            lambda j: pytest.fail("no junctions to sample"), image_size=(10, 10))
    assert feats["num_junctions"] == 0
    np.testing.assert_array_equal(feats["keypoints"], kpts)
    assert feats["lines"].shape == (0, 2, 2) and feats["orig_lines"].shape == (0, 2, 2)
    assert feats["lines_junc_idx"].shape == (0, 2) and feats["line_scores"].shape == (0,)


# ------------------------------------------------------------------ the front-end vs the reference


def compare_to_reference(feats: dict, out: dict, plain_in_order: bool) -> None:
    nj = int(out["num_junctions"][0])
    assert feats["num_junctions"] == nj
    assert len(feats["keypoints"]) == out["keypoints"].shape[1]
    for key in ("lines", "orig_lines"):
        np.testing.assert_allclose(feats[key], out[key][0].numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(feats["line_scores"], out["line_scores"][0].numpy(), atol=1e-6, rtol=0)
    np.testing.assert_array_equal(feats["lines_junc_idx"], out["lines_junc_idx"][0].numpy())
    # Junction block: in order.
    np.testing.assert_allclose(feats["keypoints"][:nj], out["keypoints"][0, :nj].numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(feats["scores"][:nj], out["keypoint_scores"][0, :nj].numpy(), atol=1e-6, rtol=0)
    np.testing.assert_allclose(feats["descriptors"][:, :nj], out["descriptors"][0, :, :nj].numpy(), atol=1e-5)
    # Plain keypoints: near-tied top-k scores make the reference's own order unstable (README).
    ours, ref = feats["keypoints"][nj:], out["keypoints"][0, nj:].numpy()
    if plain_in_order:
        a, b = np.arange(len(ours)), np.arange(len(ref))
    else:
        a, b = np.lexsort((ours[:, 1], ours[:, 0])), np.lexsort((ref[:, 1], ref[:, 0]))
    np.testing.assert_array_equal(ours[a], ref[b])
    np.testing.assert_allclose(feats["scores"][nj:][a], out["keypoint_scores"][0, nj:].numpy()[b], atol=1e-5)
    np.testing.assert_allclose(feats["descriptors"][:, nj:][:, a], out["descriptors"][0, :, nj:].numpy()[:, b],
                               atol=1e-5)


def check_feature_dict(feats: dict, dim: int) -> None:
    n = len(feats["keypoints"])
    assert feats["keypoints"].dtype == np.float32 and feats["keypoints"].shape == (n, 2)
    assert feats["scores"].dtype == np.float32 and feats["scores"].shape == (n,)
    assert feats["descriptors"].dtype == np.float32 and feats["descriptors"].shape == (dim, n)
    n_lines = len(feats["lines"])
    for key in ("lines", "orig_lines"):
        assert feats[key].dtype == np.float32 and feats[key].shape == (n_lines, 2, 2)
    assert feats["line_scores"].dtype == np.float32 and feats["line_scores"].shape == (n_lines,)
    assert feats["lines_junc_idx"].dtype == np.int64 and feats["lines_junc_idx"].shape == (n_lines, 2)
    assert isinstance(feats["num_junctions"], int) and feats["num_junctions"] <= n
    if n_lines:
        assert feats["lines_junc_idx"].max() < feats["num_junctions"]
        np.testing.assert_array_equal(feats["lines"], feats["keypoints"][feats["lines_junc_idx"]])


def test_runpy_case(golden):
    case = golden["cases"]["runpy"]
    feats = extractor_for(case["conf"])(golden["image_uint8"].numpy())
    check_feature_dict(feats, 256)
    compare_to_reference(feats, case["outputs"], plain_in_order=False)
    np.testing.assert_array_equal(feats["image_size"], [320, 240])


def test_small_budget_case_in_order(golden):
    case = golden["cases"]["small_budget"]
    feats = extractor_for(case["conf"])(golden["image_uint8"].numpy())
    check_feature_dict(feats, 256)
    compare_to_reference(feats, case["outputs"], plain_in_order=True)


def test_no_lines_case(golden):
    case = golden["no_lines"]
    feats = extractor_for(case["conf"])(case["image_uint8"].numpy())
    check_feature_dict(feats, 256)
    assert feats["num_junctions"] == 0 and feats["lines"].shape == (0, 2, 2)
    compare_to_reference(feats, case["outputs"], plain_in_order=True)


def test_resize_max_maps_coordinates_back(golden):
    image = golden["image_uint8"].numpy()  # 240 x 320
    conf = golden["cases"]["runpy"]["conf"]
    feats = extractor_for(conf, resize_max=160)(image)
    small = cv2.resize(image, (160, 120), interpolation=cv2.INTER_AREA)
    direct = extractor_for(conf)(small)
    np.testing.assert_array_equal(feats["image_size"], [320, 240])
    for key in ("keypoints", "lines", "orig_lines"):
        np.testing.assert_allclose(feats[key], (direct[key] + 0.5) * 2.0 - 0.5, atol=1e-4)
    np.testing.assert_array_equal(feats["descriptors"], direct["descriptors"])


def test_conf_from_omegaconf_and_unknown_keys():
    conf = OmegaConf.create({"name": "superpoint_wireframe", "sp": {"weights": WEIGHTS, "max_num_keypoints": 10},
                             "max_n_lines": 5, "lsd_scales": [0.5, 1.0]})
    extractor = SuperPointWireframe(conf)
    assert extractor.conf["sp"]["max_num_keypoints"] == 10 and extractor.conf["sp"]["nms_radius"] == 4
    assert extractor.conf["merge_radius"] == 3 and extractor.conf["max_n_lines"] == 5
    image = np.full((64, 96), 40, np.uint8)
    image[16:48, 24:72] = 200
    feats = extractor(image)
    check_feature_dict(feats, 256)
    assert 0 < len(feats["lines"]) <= 5 and len(feats["keypoints"]) - feats["num_junctions"] <= 10
    with pytest.raises(ValueError, match="max_n_line"):
        SuperPointWireframe({"max_n_line": 5, "sp": {"weights": WEIGHTS}})


def test_missing_weights_error(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("GLUESTICK_LOC_WEIGHTS", raising=False)
    with pytest.raises(MissingWeightsError, match="superpoint_v1.pth"):
        SuperPointWireframe()
    with pytest.raises(MissingWeightsError):
        SuperPointWireframe({"sp": {"weights": str(tmp_path / "nope.pth")}})


def test_bad_images_raise_value_error():
    extractor = SuperPointWireframe({"sp": {"weights": WEIGHTS}})
    for bad, pattern in [(np.zeros((32, 32, 3), np.uint8), r"\(H, W\)"), (np.zeros((32, 32), np.float32), "uint8"),
                         (np.zeros((0, 32), np.uint8), "empty"), ([[0, 1]], "numpy")]:
        with pytest.raises(ValueError, match=pattern):
            extractor(bad)
