"""Two-view use on the bundled real pair, in both configurations."""

import json

import cv2
import numpy as np
import pytest
import torch

from gluestick_loc import Matcher, match_pair
from gluestick_loc.models.gluestick import GlueStick
from gluestick_loc.weights import MissingWeightsError

SMALL = ["extractor.resize_max=640"]


@pytest.fixture(scope="module")
def pair(data_dir):
    return data_dir / "gluestick_pair" / "img1.jpg", data_dir / "gluestick_pair" / "img2.jpg"


def epipolar_inlier_ratio(p0, p1):
    _, mask = cv2.findFundamentalMat(p0.astype(np.float64), p1.astype(np.float64), cv2.USAC_MAGSAC, 2.0, 0.999)
    return float(mask.mean()) if mask is not None else 0.0


def test_weightfree_matches_the_real_facade_pair(pair, tmp_path):
    summary = match_pair.main(*pair, tmp_path, config="weightfree", overrides=SMALL)
    assert (tmp_path / "matches.png").is_file() and (tmp_path / "matches.npz").is_file()
    assert json.loads((tmp_path / "summary.json").read_text())["num_point_matches"] == summary["num_point_matches"]
    # a hard pair for SIFT (repeated facade, 2x zoom): few but correct point matches (17 locations;
    # 28 when SIFT's orientation twins were kept and counted twice), many lines
    assert summary["num_point_matches"] >= 15 and summary["num_line_matches"] >= 15
    npz = np.load(tmp_path / "matches.npz")
    m = npz["matches0"]
    p0, p1 = npz["keypoints0"][m >= 0], npz["keypoints1"][m[m >= 0]]
    assert epipolar_inlier_ratio(p0, p1) > 0.5
    # the figure is a real side-by-side picture
    fig = cv2.imread(str(tmp_path / "matches.png"))
    assert fig.shape[1] > fig.shape[0] and fig.std() > 10


def test_api_returns_numpy_arrays_with_scores(pair):
    res = Matcher("weightfree", SMALL)(*pair)
    (p0, p1), (l0, l1) = res.matched_points, res.matched_lines
    assert p0.shape == p1.shape and p0.shape[1] == 2
    assert l0.shape == l1.shape and l0.shape[1:] == (2, 2)
    assert res.point_scores.shape == (len(p0),) and (res.point_scores > 0).all()
    assert res.line_scores.shape == (len(l0),) and (res.line_scores > 0.2).all()


@pytest.fixture(scope="module")
def official_format_checkpoint(tmp_path_factory):
    """A full-size GlueStick checkpoint in the authors' on-disk layout (random weights)."""
    torch.manual_seed(0)
    model = GlueStick({})
    path = tmp_path_factory.mktemp("ckpt") / "checkpoint_GlueStick_MD.tar"
    torch.save({"model": {f"matcher.{k}": v for k, v in model.state_dict().items()}, "epoch": 1}, path)
    return path


def test_gluestick_configuration_runs_with_weights_present(pair, tmp_path, data_dir, official_format_checkpoint):
    overrides = SMALL + [f"extractor.weights={data_dir / 'superpoint_golden.pt'}",
                         f"matcher.weights={official_format_checkpoint}"]
    summary = match_pair.main(*pair, tmp_path, config="gluestick", overrides=overrides)
    npz = np.load(tmp_path / "matches.npz")
    assert npz["descriptors0"].shape[0] == 256
    assert len(npz["matches0"]) == summary["num_keypoints"][0]
    assert len(npz["line_matches0"]) == summary["num_lines"][0]
    assert (tmp_path / "matches.png").is_file()


def test_missing_weights_say_what_and_where(pair, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("GLUESTICK_LOC_WEIGHTS", raising=False)
    with pytest.raises(MissingWeightsError) as err:
        Matcher("gluestick")
    msg = str(err.value)
    assert "superpoint_v1.pth" in msg and "python -m gluestick_loc.weights download" in msg
    assert "weightfree" in msg and str(tmp_path / "cache") in msg


def test_cli_takes_overrides_after_the_options(pair, tmp_path, capsys):
    match_pair.cli([str(pair[0]), str(pair[1]), "--out", str(tmp_path), "--config", "weightfree",
                    "extractor.resize_max=320", "extractor.max_n_lines=50"])
    summary = json.loads(capsys.readouterr().out)
    assert max(summary["num_lines"]) <= 50
    assert (tmp_path / "matches.png").is_file()
