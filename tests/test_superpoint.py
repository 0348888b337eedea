"""SuperPoint against the reference implementation's golden outputs (seeded random weights)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from gluestick_loc.models.superpoint import (
    SuperPoint,
    _simple_nms_torch,
    max_pool_2x2,
    sample_descriptors,
    simple_nms,
)

DATA = Path(__file__).parent / "data"
WEIGHTS = DATA / "superpoint_golden.pt"


@pytest.fixture(scope="module")
def golden():
    return torch.load(DATA / "superpoint_golden_io.pt", weights_only=True)


def to_tensor(image_u8: torch.Tensor) -> torch.Tensor:
    """Reference conversion: uint8 -> float64 / 255 -> float32, [1, 1, H, W]."""
    return torch.from_numpy(image_u8.numpy().astype(np.float64) / 255.0).float()[None, None]


def golden_cases(golden):
    for name, case in golden["cases"].items():
        yield name, golden["image_uint8"], case
    for name, case in golden["odd_size"]["cases"].items():
        yield "odd_size/" + name, golden["odd_size"]["image_uint8"], case


def test_image_conversion_matches_reference(golden):
    assert torch.equal(to_tensor(golden["image_uint8"]), golden["image"])
    assert torch.equal(to_tensor(golden["odd_size"]["image_uint8"]), golden["odd_size"]["image"])


def test_golden_all_cases_in_stored_order(golden):
    names = []
    for name, image_u8, case in golden_cases(golden):
        names.append(name)
        model = SuperPoint(case["conf"], weights=WEIGHTS)
        pred = model(to_tensor(image_u8))
        out = case["outputs"]
        # Integer keypoints: identical and in the stored order (top-k by score or row-major).
        assert pred["keypoints"].shape == out["keypoints"].shape, name
        assert torch.equal(pred["keypoints"], out["keypoints"]), name
        torch.testing.assert_close(pred["keypoint_scores"], out["keypoint_scores"], atol=1e-5, rtol=0)
        torch.testing.assert_close(pred["descriptors"], out["descriptors"], atol=1e-5, rtol=0)
        torch.testing.assert_close(pred["dense_descriptors"], out["dense_descriptors"], atol=1e-5, rtol=0)
        torch.testing.assert_close(pred["dense_score"], out["dense_scores"], atol=1e-5, rtol=0)
        assert pred["all_descriptors"] is pred["dense_descriptors"]
    assert names == ["default", "top50", "nms2_thr0.01_border8", "odd_size/default"]


def test_odd_size_score_map_is_floor_of_eighths(golden):
    model = SuperPoint({"return_all": True}, weights=WEIGHTS)
    pred = model(to_tensor(golden["odd_size"]["image_uint8"]))  # 100 x 150
    assert pred["dense_score"].shape == (1, 96, 144)
    assert pred["dense_descriptors"].shape == (1, 256, 12, 18)
    kp = pred["keypoints"][0]
    assert kp[:, 0].max() < 144 - 4 and kp[:, 1].max() < 96 - 4 and kp.min() >= 4


def test_top_k_sorted_by_descending_score(golden):
    pred = SuperPoint({"max_num_keypoints": 50}, weights=WEIGHTS)(golden["image"])
    scores = pred["keypoint_scores"][0]
    assert len(scores) == 50 and torch.all(scores[:-1] >= scores[1:])
    assert "dense_score" not in pred  # return_all off by default


def test_weights_round_trip_and_state_dict_keys(tmp_path):
    model = SuperPoint(weights=WEIGHTS)
    state = torch.load(WEIGHTS, weights_only=True)
    assert set(model.state_dict()) == set(state) and len(state) == 24
    for key, value in state.items():
        assert torch.equal(model.state_dict()[key], value), key


def test_not_a_superpoint_state_dict_lists_keys(tmp_path):
    state = torch.load(WEIGHTS, weights_only=True)
    bad = {("module." + k if k.startswith("conv1") else k): v for k, v in state.items()}
    bad["extra.weight"] = torch.zeros(3)
    path = tmp_path / "renamed.pth"
    torch.save(bad, path)
    with pytest.raises(ValueError) as err:
        SuperPoint(weights=path)
    msg = str(err.value)
    assert "conv1a.weight" in msg and "module.conv1a.weight" in msg and "extra.weight" in msg
    assert str(path) in msg


def test_wrapped_checkpoint_and_wrong_shape_rejected(tmp_path):
    state = torch.load(WEIGHTS, weights_only=True)
    wrapped = tmp_path / "wrapped.pth"
    torch.save({"model": state}, wrapped)
    with pytest.raises(ValueError, match="not a flat state dict"):
        SuperPoint(weights=wrapped)
    state["convPb.bias"] = torch.zeros(64)
    reshaped = tmp_path / "shape.pth"
    torch.save(state, reshaped)
    with pytest.raises(ValueError, match="convPb.bias"):
        SuperPoint(weights=reshaped)


def test_opencv_nms_equals_torch_max_pool_nms():
    gen = torch.Generator().manual_seed(0)
    for radius in (0, 1, 2, 4):
        scores = torch.rand((2, 37, 53), generator=gen) ** 4
        # Plateaus of exactly equal values and a zero region exercise the tie rules.
        scores[0, 10:13, 10:13] = 2.0
        scores[1, :, :20] = 0.0
        ours = simple_nms(scores, radius)
        assert torch.equal(ours, _simple_nms_torch(scores, radius)), radius


def test_nms_keeps_equal_neighbouring_maxima():
    scores = torch.zeros((1, 20, 20))
    scores[0, 8, 8] = scores[0, 8, 9] = 0.5  # tie: both kept
    scores[0, 8, 11] = 0.3  # dominated by the pair
    out = simple_nms(scores, 4)
    assert out[0, 8, 8] == 0.5 and out[0, 8, 9] == 0.5 and out[0, 8, 11] == 0


def test_sample_descriptors_convention():
    """Pixel 3.5 maps to coarse cell 0 and pixel 8*Wc - 1 to cell Wc - 1 (reference)."""
    hc, wc = 4, 5
    dense = torch.zeros((1, 2, hc, wc))
    dense[0, 0] = torch.arange(wc, dtype=torch.float32)[None, :] + 1.0  # channel 0: column + 1
    dense[0, 1] = torch.arange(hc, dtype=torch.float32)[:, None] + 1.0  # channel 1: row + 1
    kpts = torch.tensor([[[3.5, 3.5], [8 * wc - 1.0, 8 * hc - 1.0], [10.0, 13.0]]])
    raw = sample_descriptors(kpts, dense, 8)
    # Expected cell coordinates u = (x - 3.5) * (Wc - 1) / (8 Wc - 4.5).
    u = (kpts[0, :, 0] - 3.5) * (wc - 1) / (8 * wc - 4.5)
    v = (kpts[0, :, 1] - 3.5) * (hc - 1) / (8 * hc - 4.5)
    expected = torch.stack([u + 1, v + 1])
    expected = expected / expected.norm(dim=0, keepdim=True)
    torch.testing.assert_close(raw[0], expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(u[:2], torch.tensor([0.0, wc - 1.0]))


def test_force_num_keypoints_is_seedable(golden):
    model = SuperPoint({"max_num_keypoints": 400, "force_num_keypoints": True}, weights=WEIGHTS)
    image = golden["image"]
    a = model(image, generator=torch.Generator().manual_seed(3))
    b = model(image, generator=torch.Generator().manual_seed(3))
    found = len(golden["cases"]["default"]["outputs"]["keypoints"][0])  # 274 < 400
    assert a["keypoints"].shape == (1, 400, 2) and a["descriptors"].shape == (1, 256, 400)
    assert torch.equal(a["keypoints"], b["keypoints"])
    assert torch.all(a["keypoint_scores"][0, found:] == 0)
    filled = a["keypoints"][0, found:]
    assert filled.min() >= 0 and filled[:, 0].max() <= 159 and filled[:, 1].max() <= 119


def test_zero_budget_batch_and_bad_input(golden):
    image = golden["image"]
    pred = SuperPoint({"max_num_keypoints": 0}, weights=WEIGHTS)(image)
    assert pred["keypoints"].shape == (1, 0, 2) and pred["descriptors"].shape == (1, 256, 0)
    batch = SuperPoint(weights=WEIGHTS)(torch.cat([image, image.flip(-1)]))
    assert isinstance(batch["keypoints"], list) and len(batch["keypoints"]) == 2
    with pytest.raises(ValueError, match="Unknown SuperPoint conf"):
        SuperPoint({"nms_radus": 3})
    with pytest.raises(ValueError, match=r"\[B, 1 or 3, H, W\]"):
        SuperPoint()(image[0])


@pytest.mark.parametrize("shape", [(1, 64, 48, 64), (2, 3, 7, 9), (1, 128, 15, 20)])
def test_max_pool_2x2_equals_max_pool2d(shape):
    torch.manual_seed(0)
    x = torch.randn(shape).contiguous(memory_format=torch.channels_last)
    x[0, 0, 0, :4] = torch.tensor([float("nan"), 1.0, -float("inf"), 2.0])  # NaN and -inf as max_pool2d
    got = max_pool_2x2(x)
    want = torch.nn.functional.max_pool2d(x, 2, 2)
    assert got.shape == want.shape
    assert torch.equal(torch.nan_to_num(got, nan=7.0), torch.nan_to_num(want, nan=7.0))
    assert torch.isnan(got).equal(torch.isnan(want))


def test_superpoint_weights_with_nan_are_refused_naming_the_tensor(tmp_path):
    from gluestick_loc.models.superpoint import load_superpoint_state_dict

    state = load_superpoint_state_dict(Path(__file__).parent / "data" / "superpoint_golden.pt")
    key = sorted(k for k, v in state.items() if v.is_floating_point())[0]
    state[key] = state[key].clone()
    state[key].view(-1)[0] = float("nan")
    torch.save(state, tmp_path / "nan.pth")
    with pytest.raises(ValueError, match=rf"nan.pth: tensor '{key}' holds 1 NaN"):
        load_superpoint_state_dict(tmp_path / "nan.pth")
