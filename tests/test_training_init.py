"""``init: nn``: GlueStick starts as the calibrated nearest-neighbour matcher and still learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gluestick_loc.models.gluestick import GlueStick, line_scores_from_nodes, log_double_softmax
from gluestick_loc.models.sift import SIFTWireframe
from gluestick_loc.training import data as tdata
from gluestick_loc.training.init import calibrate, nn_init
from gluestick_loc.training.loss import gluestick_loss, nll
from gluestick_loc.training.trainer import Trainer, to_batch

MODEL = {"input_dim": 128, "descriptor_dim": 128, "keypoint_encoder": [16, 32], "GNN_layers": ["self", "cross"] * 2,
         "input_projection": True}


@pytest.fixture(scope="module")
def pair():
    s = tdata.homography_sample(0, 1, {"procedural_fraction": 1.0, "crop_size": [240, 180]}, [], seed=2)
    ext = SIFTWireframe({"max_num_keypoints": 128, "max_n_lines": 40})
    f0, f1 = ext(s["image0"]), ext(s["image1"])
    return f0, f1, tdata.homography_labels(f0, f1, s["H"])


@pytest.mark.parametrize("width", [128, 192], ids=["same width", "wider than the descriptors"])
def test_the_initialised_network_is_the_nearest_neighbour_matcher(pair, width):
    f0, f1, lab = pair
    torch.manual_seed(0)
    model = GlueStick({**MODEL, "descriptor_dim": width})  # 192: the descriptors enter as [d; 0]
    values = nn_init(model, [pair])
    assert 1 <= values["point_t"] <= 1000 and 1 <= values["line_t"] <= 1000
    d0, d1 = (torch.as_tensor(f["descriptors"]) for f in (f0, f1))
    cos = d0.t() @ d1
    data, _ = to_batch(f0, f1, lab, torch.device("cpu"))
    junc0, junc1 = data["lines_junc_idx0"].flatten(1), data["lines_junc_idx1"].flatten(1)
    expected = log_double_softmax(values["point_t"] * cos[None], torch.tensor(values["point_t"] * values["point_c"]))
    raw = line_scores_from_nodes(cos[None], junc0, junc1)
    expected_lines = log_double_softmax(values["line_t"] * raw, torch.tensor(values["line_t"] * values["line_c"]))
    for mode in ("train", "eval"):  # plain path (training) and fused inference path
        getattr(model, mode)()
        with torch.inference_mode(mode == "eval"):
            pred = model(data)
        assert torch.allclose(pred["log_assignment"], expected, atol=1e-4), mode
        assert torch.allclose(pred["line_log_assignment"], expected_lines, atol=1e-4), mode
    # points: the mutual best of the calibrated dual softmax above the threshold, which are
    # (nearly always: the column softmax can prefer a runner-up) mutual nearest neighbours of cos
    inner = expected[0, :-1, :-1].numpy()
    best01, best10 = inner.argmax(1), inner.argmax(0)
    rows = np.arange(len(best01))
    keep = (best10[best01] == rows) & (np.exp(inner[rows, best01]) > model.conf["filter_threshold"])
    m0 = pred["matches0"][0].numpy()
    np.testing.assert_array_equal(m0, np.where(keep, best01, -1))
    nn01, nn10 = cos.argmax(1).numpy(), cos.argmax(0).numpy()
    i = np.flatnonzero(m0 >= 0)
    assert len(i) > 10 and np.mean((nn01[i] == m0[i]) & (nn10[m0[i]] == i)) >= 0.9


def test_the_initialised_network_learns_from_the_first_steps(pair):
    f0, f1, lab = pair
    torch.manual_seed(0)
    model = GlueStick(MODEL)
    nn_init(model, [pair])
    model.train()
    data, gt = to_batch(f0, f1, lab, torch.device("cpu"))
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    losses = []
    for _ in range(6):
        loss = gluestick_loss(model(data), gt)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]
    assert model.gnn.layers[0].update.mlp[-1].weight.abs().sum() > 0  # the zeroed branches moved
    assert model.gnn.line_layers[0].mlp[-1].weight.abs().sum() > 0


def test_calibration_lowers_the_loss_of_separable_similarities():
    rng = np.random.default_rng(0)
    sims, labels = [], []
    for _ in range(4):
        s = rng.uniform(0.4, 0.7, (30, 30)).astype(np.float32)
        g0 = np.full(30, -1)
        g0[:20] = rng.permutation(30)[:20]
        s[np.arange(20), g0[:20]] = rng.uniform(0.85, 0.98, 20)
        g1 = np.full(30, -1)
        g1[g0[:20]] = np.arange(20)
        sims.append(torch.as_tensor(s))
        labels.append((torch.as_tensor(g0), torch.as_tensor(g1)))
    t, c = calibrate(sims, labels)

    def loss(t, c):
        return float(np.mean([nll(log_double_softmax(t * s[None], torch.tensor(t * c))[0], *g).item()
                              for s, g in zip(sims, labels)]))
    assert loss(t, c) < 0.5 * loss(50.0, 0.8)
    assert 0.6 < c < 0.9  # the dustbin sits between wrong and right similarities


def test_init_nn_configuration_errors_come_before_any_work(tmp_path):
    conf = {"output_dir": str(tmp_path / "run"), "cache_dir": str(tmp_path / "cache"), "init": "nn",
            "model": {**MODEL, "descriptor_dim": 64},  # narrower than RootSIFT
            "data": {"hom": {"kind": "homography", "images": None, "procedural_fraction": 1.0, "num_pairs": 2}}}
    with pytest.raises(ValueError, match="descriptor_dim == model.input_dim"):
        Trainer(conf, progress=False)
    wider_unprojected = {**MODEL, "descriptor_dim": 192, "input_projection": False}
    with pytest.raises(ValueError, match="input_projection: true"):
        Trainer({**conf, "model": wider_unprojected}, progress=False)
    with pytest.raises(ValueError, match="'random' or 'nn'"):
        Trainer({**conf, "model": MODEL, "init": "identity"}, progress=False)
    assert not (tmp_path / "cache").exists()
