"""Training: the NLL loss, the training pairs, the cache, the loop, resume after SIGKILL, bad input.

The loop tests use a tiny GlueStick on tiny procedural homography pairs so that the whole file
runs in well under a minute on two cores.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from gluestick_loc.gt import IGNORE, UNMATCHED
from gluestick_loc.models.gluestick import GlueStick, load_checkpoint
from gluestick_loc.models.matcher import GlueStickMatcher
from gluestick_loc.models.sift import SIFTWireframe
from gluestick_loc.training import data as tdata
from gluestick_loc.training.cache import build_cache, pack_pair, read_cache
from gluestick_loc.training.loss import gluestick_loss, nll, nll_terms
from gluestick_loc.models import precision as precision_module
from gluestick_loc.training import trainer as trainer_module
from gluestick_loc.training.trainer import ResumeError, Trainer, to_batch, to_padded_batch

REPO = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"

TINY_MODEL = {"input_dim": 128, "descriptor_dim": 32, "keypoint_encoder": [16, 32], "GNN_layers": ["self", "cross"]}


def tiny_conf(tmp: Path, steps: int = 40, model: dict | None = None) -> dict:
    pool = {"kind": "homography", "images": None, "procedural_fraction": 1.0, "num_pairs": 6,
            "crop_size": [160, 120], "difficulty": [0.0, 0.6]}
    return {
        "seed": 3, "threads": 1, "workers": 1, "device": "cpu",
        "output_dir": str(tmp / "run"), "cache_dir": str(tmp / "cache"),
        "max_nodes": 128, "extractor": {"max_num_keypoints": 96, "max_n_lines": 32},
        "model": model or TINY_MODEL,
        "data": {"hom": pool},
        "val": {"every": 20, "pools": {"hom_val": {**pool, "num_pairs": 2, "seed": 11}}},
        "train": {"steps": steps, "lr": 1e-3, "log_every": 5, "checkpoint_every": 5, "curriculum": [0.5, 0.5]},
    }


def run_trainer(conf: dict) -> dict:
    """``Trainer(conf).run()`` in this process, leaving torch's thread count as it found it (the
    trainer sets it from the conf)."""
    threads = torch.get_num_threads()
    try:
        return Trainer(conf, progress=False).run()
    finally:
        torch.set_num_threads(threads)


# ----------------------------------------------------------------------------------------------
# Loss
# ----------------------------------------------------------------------------------------------


def test_nll_on_a_hand_made_assignment():
    # M = 2 rows, N = 3 columns, dustbins last. Row 0 <-> column 1, row 1 unmatched,
    # column 0 ignored, column 2 unmatched.
    p = torch.tensor([[0.1, 0.5, 0.2, 0.2],
                      [0.3, 0.1, 0.1, 0.5],
                      [0.2, 0.6, 0.125, 1.0]])
    la = p.log()
    gt0 = torch.tensor([1, UNMATCHED])
    gt1 = torch.tensor([IGNORE, 0, UNMATCHED])
    matched, dustbin = nll_terms(la, gt0, gt1)
    assert torch.allclose(matched, torch.tensor([math.log(2.0)]))
    assert torch.allclose(dustbin, torch.tensor([math.log(2.0), math.log(8.0)]))  # -log A[1, N], -log A[M, 2]
    # mean over the three terms
    assert nll(la, gt0, gt1).item() == pytest.approx((math.log(2) + math.log(2) + math.log(8)) / 3)
    # balanced: 0.5 * matched mean + 0.5 * dustbin mean
    assert nll(la, gt0, gt1, balancing=0.5).item() == pytest.approx(
        0.5 * math.log(2) + 0.5 * (math.log(2) + math.log(8)) / 2)


def test_total_loss_is_the_mean_of_the_point_and_line_terms():
    la = torch.log(torch.tensor([[[0.25, 0.75], [0.5, 1.0]]]))  # 1 x 1 nodes, matched
    lla = torch.log(torch.tensor([[[0.5, 0.5], [0.125, 1.0]]]))  # 1 x 1 lines, both unmatched
    gt = {"gt_matches0": torch.tensor([0]), "gt_matches1": torch.tensor([0]),
          "gt_line_matches0": torch.tensor([UNMATCHED]), "gt_line_matches1": torch.tensor([UNMATCHED])}
    out = gluestick_loss({"log_assignment": la, "line_log_assignment": lla}, gt)
    points, lines = math.log(4), (math.log(2) + math.log(8)) / 2
    assert out["points"].item() == pytest.approx(points)
    assert out["lines"].item() == pytest.approx(lines)
    assert out["total"].item() == pytest.approx((points + lines) / 2)
    # without lines (no dustbins in the line assignment): points alone
    out = gluestick_loss({"log_assignment": la, "line_log_assignment": torch.zeros(1, 0, 3)},
                         {**gt, "gt_line_matches0": torch.zeros(0, dtype=torch.int64),
                          "gt_line_matches1": torch.full((3,), UNMATCHED)})
    assert out["total"].item() == pytest.approx(points) and math.isnan(out["lines"].item())


def test_ignored_features_do_not_touch_the_loss_or_its_gradient():
    torch.manual_seed(0)
    scores = torch.randn(5, 6, requires_grad=True)  # M = 4, N = 5
    la = torch.log_softmax(scores.flatten(), 0).view(5, 6)
    gt0 = torch.tensor([2, IGNORE, UNMATCHED, IGNORE])
    gt1 = torch.tensor([IGNORE, UNMATCHED, 0, IGNORE, IGNORE])
    loss = nll(la, gt0, gt1)
    loss.backward()
    # only three terms: A[0, 2], A[2, N], A[M, 1]; the ignored rows and columns never appear
    expected = -(la[0, 2] + la[2, 5] + la[4, 1]) / 3
    assert loss.item() == pytest.approx(expected.item())
    la2 = la.detach().clone()
    la2[1, :] = -50.0  # an ignored row
    la2[:4, 3] = -50.0  # an ignored column (not the dustbin row)
    assert nll(la2, gt0, gt1).item() == pytest.approx(loss.item())
    # the gradient reaches the ignored rows only through the shared softmax normaliser
    la3 = la.detach().clone().requires_grad_(True)
    nll(la3, gt0, gt1).backward()
    assert torch.all(la3.grad[1] == 0) and torch.all(la3.grad[3] == 0)
    with pytest.raises(ValueError, match="do not fit"):
        nll(la.detach(), gt0[:3], gt1)


# ----------------------------------------------------------------------------------------------
# Data and cache
# ----------------------------------------------------------------------------------------------


def test_homography_pairs_are_deterministic_and_labelled():
    conf = {"procedural_fraction": 1.0, "crop_size": [200, 150], "difficulty": [0.0, 1.0]}
    a = tdata.homography_sample(3, 10, conf, [], seed=5)
    b = tdata.homography_sample(3, 10, conf, [], seed=5)
    c = tdata.homography_sample(4, 10, conf, [], seed=5)
    assert np.array_equal(a["image0"], b["image0"]) and np.allclose(a["H"], b["H"])
    assert not np.array_equal(a["image0"], c["image0"])
    assert c["difficulty"] > a["difficulty"]
    ext = SIFTWireframe({"max_num_keypoints": 200, "max_n_lines": 40})
    f0, f1 = ext(a["image0"]), ext(a["image1"])
    lab = tdata.homography_labels(f0, f1, a["H"])
    m = np.flatnonzero(lab["gt_matches0"] >= 0)
    assert m.size > 10
    # matched keypoints really are related by H (within the 3 px radius)
    p = np.c_[f0["keypoints"][m], np.ones(m.size)] @ a["H"].T
    err = np.linalg.norm(p[:, :2] / p[:, 2:] - f1["keypoints"][lab["gt_matches0"][m]], axis=1)
    assert err.max() < 3.0
    assert (lab["gt_line_matches0"] >= 0).sum() > 3


def test_cap_features_keeps_junctions_and_lines():
    img = tdata.procedural_image(np.random.default_rng(0), (240, 180))
    f = SIFTWireframe({"max_num_keypoints": 300, "max_n_lines": 30})(img)
    nj = int(f["num_junctions"])
    capped = tdata.cap_features(f, nj + 5)
    assert len(capped["keypoints"]) == min(len(f["keypoints"]), nj + 5)
    assert capped["descriptors"].shape == (128, len(capped["keypoints"]))
    assert np.array_equal(capped["keypoints"][:nj], f["keypoints"][:nj])
    assert capped["lines_junc_idx"].max() < nj


def test_feature_cache_round_trip_and_corrupt_file_rebuilt(tmp_path, caplog):
    ext = SIFTWireframe({"max_num_keypoints": 64, "max_n_lines": 16})
    conf = {"procedural_fraction": 1.0, "crop_size": [160, 120]}

    def make():
        def fn(i):
            s = tdata.homography_sample(i, 2, conf, [], seed=0)
            f0, f1 = ext(s["image0"]), ext(s["image1"])
            return pack_pair(f0, f1, tdata.homography_labels(f0, f1, s["H"]))
        return fn

    path = tmp_path / "pool.h5"
    entries = build_cache(path, 2, make)
    again = read_cache(path, ["000000", "000001"])
    assert np.array_equal(entries[1]["1_keypoints"], again[1]["1_keypoints"])
    assert again[0]["0_descriptors"].dtype == np.float16
    path.write_bytes(b"not an hdf5 file at all")
    rebuilt = build_cache(path, 2, make)  # not trusted: said, then extracted again
    assert "pool.h5 cannot be read" in caplog.text
    assert np.array_equal(rebuilt[1]["1_keypoints"], entries[1]["1_keypoints"])


# ----------------------------------------------------------------------------------------------
# Loop
# ----------------------------------------------------------------------------------------------


def test_a_few_steps_reduce_the_loss_on_a_fixed_pair():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny GEMMs: one thread is faster on a shared machine
    torch.manual_seed(0)
    s = tdata.homography_sample(0, 1, {"procedural_fraction": 1.0, "crop_size": [200, 150]}, [], seed=1)
    ext = SIFTWireframe({"max_num_keypoints": 64, "max_n_lines": 24})
    f0, f1 = ext(s["image0"]), ext(s["image1"])
    data, gt = to_batch(f0, f1, tdata.homography_labels(f0, f1, s["H"]), torch.device("cpu"))
    model = GlueStick(TINY_MODEL).train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    try:
        for _ in range(15):
            loss = gluestick_loss(model(data), gt)["total"]
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
    finally:
        torch.set_num_threads(threads)
    assert np.mean(losses[-3:]) < 0.7 * np.mean(losses[:3])


def test_the_loss_of_a_padded_batch_is_the_mean_of_the_pairs_losses():
    ext = SIFTWireframe({"max_num_keypoints": 64, "max_n_lines": 24})
    pairs = []
    for k, crop in enumerate(([200, 150], [160, 120], [120, 100])):
        s = tdata.homography_sample(0, 1, {"procedural_fraction": 1.0, "crop_size": crop}, [], seed=k)
        f0, f1 = ext(s["image0"]), ext(s["image1"])
        pairs.append((f0, f1, tdata.homography_labels(f0, f1, s["H"])))
    f0, f1, lab = pairs[2]  # the third pair without lines in image 1: its loss is the point term alone
    f1 = {**f1, "lines": np.zeros((0, 2, 2), np.float32), "lines_junc_idx": np.zeros((0, 2), np.int64),
          "line_scores": np.zeros(0, np.float32)}
    pairs[2] = (f0, f1, {**lab, "gt_line_matches1": np.zeros(0, np.int64)})
    assert len({len(p[0]["keypoints"]) for p in pairs}) == 3  # three sizes: padding is exercised
    torch.manual_seed(0)
    model = GlueStick(TINY_MODEL).eval()
    cpu = torch.device("cpu")
    one_by_one = [gluestick_loss(model(d), g) for d, g in (to_batch(*p, cpu) for p in pairs)]
    assert not torch.isfinite(one_by_one[2]["lines"])
    data, gt = to_padded_batch(pairs, cpu)
    assert (gt["gt_line_matches0"][2] == IGNORE).all()
    batched = gluestick_loss(model(data), gt)
    torch.testing.assert_close(batched["total"], torch.stack([r["total"] for r in one_by_one]).mean())
    torch.testing.assert_close(batched["lines"], torch.stack([r["lines"] for r in one_by_one[:2]]).mean())
    batched["total"].backward()  # the -inf of the padding leaves the gradient finite
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_training_with_batches_of_pairs_and_resume_with_another_batch_size_refused(tmp_path):
    conf = tiny_conf(tmp_path, steps=6)
    conf["train"]["batch_size"] = 3
    result = run_trainer(conf)
    assert result["step"] == 6
    recs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs if r["type"] == "train"] == [5]
    assert all(np.isfinite(r["loss"]) for r in recs if r["type"] == "train")
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=True)["batch_size"] == 3
    conf["train"] = {**conf["train"], "batch_size": 2, "steps": 8}
    with pytest.raises(ResumeError, match=r"train.batch_size=3.*asks for 2"):
        Trainer(conf, progress=False)


def _run_train(conf_path: Path, wait: bool = True) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen([sys.executable, "-m", "pipelines.train", "--config", str(conf_path), "--no-progress"],
                         cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if wait:
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 0, out.decode()[-2000:]
    return p


def test_resume_after_sigkill_matches_an_uninterrupted_run(tmp_path):
    conf = tiny_conf(tmp_path, steps=40)
    conf["val"]["every"] = 100  # validation at step 0 and 40 only
    # the uninterrupted reference runs in this process (and builds the shared cache)
    run_trainer({**conf, "output_dir": str(tmp_path / "full")})
    ref = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    assert ref["step"] == 40

    killed = tmp_path / "killed.yaml"
    killed.write_text(yaml.safe_dump({**conf, "output_dir": str(tmp_path / "killed")}))
    p = _run_train(killed, wait=False)
    log = tmp_path / "killed" / "metrics.jsonl"
    deadline = time.time() + 90
    while time.time() < deadline and p.poll() is None:
        if log.is_file() and '"step": 10' in log.read_text():
            break
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.wait()
    p.stdout.close()
    mid = torch.load(tmp_path / "killed" / "last.pt", weights_only=True)
    assert 0 < mid["step"] < 40, "the run was not interrupted mid-way"
    _run_train(killed)
    res = torch.load(tmp_path / "killed" / "last.pt", weights_only=True)
    assert res["step"] == 40
    for k, v in ref["model"].items():
        assert torch.allclose(v.float(), res["model"][k].float(), atol=1e-6), k
    steps = [json.loads(line)["step"] for line in log.read_text().splitlines()
             if json.loads(line)["type"] == "train"]
    assert steps == sorted(set(steps)) and steps[-1] == 40  # no duplicated records after resume
    # the exported model is in the official layout and loads into the numpy matcher
    raw = torch.load(tmp_path / "killed" / "model.pt", weights_only=True)
    assert all(k.startswith("matcher.") for k in raw["model"])
    mconf = json.loads((tmp_path / "killed" / "model_conf.json").read_text())
    matcher = GlueStickMatcher({**mconf, "weights": str(tmp_path / "killed" / "model.pt"), "device": "cpu"})
    assert set(load_checkpoint(tmp_path / "killed" / "model.pt")) == set(matcher.model.state_dict())


def test_bad_inputs_fail_before_any_work(tmp_path):
    conf = tiny_conf(tmp_path, steps=5)
    bad = {**conf, "data": {"hom": {**conf["data"]["hom"], "images": str(tmp_path / "nowhere")}}}
    with pytest.raises(tdata.MissingDataError, match="nowhere"):
        Trainer(bad, progress=False)
    bad_depth = {**conf, "data": {"d": {"kind": "depth", "data_dir": str(tmp_path / "no_rgbd"), "generate": False,
                                        "scenes": [{"name": "room", "seed": 1}]}}}
    with pytest.raises(tdata.MissingDataError, match="no_rgbd"):
        Trainer(bad_depth, progress=False)
    Trainer(conf, progress=False).run()
    # the run's curves: one validation row per validation, and a drawn figure
    from gluestick_loc.training.report import join_runs, val_table
    from gluestick_loc.viz.curves import draw_curves

    recs = join_runs([tmp_path / "run"])
    assert [r["gstep"] for r in val_table(recs)] == [0, 5]
    img = draw_curves(recs, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").is_file() and (img < 128).any()
    # the same run twice, overlaid as runs on different data: one panel row per validation pool
    from gluestick_loc.training import report

    report.main(["--compare", f"a={tmp_path / 'run'}", f"b={tmp_path / 'run'}", "--out", str(tmp_path / "cmp.png")])
    assert (tmp_path / "cmp.png").is_file()
    with pytest.raises(SystemExit):
        report.main(["--compare", "no-label", "--out", str(tmp_path / "x.png")])
    bigger = {**conf, "model": {**TINY_MODEL, "descriptor_dim": 64}}
    with pytest.raises(ResumeError, match="descriptor_dim"):
        Trainer(bigger, progress=False)


def test_shipped_model_is_loaded_by_the_default_configuration(tmp_path, monkeypatch):
    import cv2
    from gluestick_loc.api import Matcher
    from gluestick_loc.config import DEFAULT_CONFIG, load_config

    assert DEFAULT_CONFIG == "sift_gluestick"
    asset = REPO / "gluestick_loc" / "assets" / "gluestick_sift_small.pt"
    raw = torch.load(asset, map_location="cpu", weights_only=True)  # official layout, plain tensors
    assert set(raw) == {"model"} and all(k.startswith("matcher.") for k in raw["model"])
    assert asset.stat().st_size < 5 * 2**20
    shipped = json.loads(asset.with_name("gluestick_sift_small_conf.json").read_text())
    conf = load_config(DEFAULT_CONFIG)
    defaults = GlueStick.default_conf
    for key, value in shipped.items():  # the config states the size, or relies on a matching default
        assert conf.matcher.get(key, defaults[key]) == value, key
    monkeypatch.chdir(tmp_path)  # the relative weights path is found from any working directory
    matcher = Matcher()  # no config named, no weights given: the shipped model
    assert isinstance(matcher.matcher.model, GlueStick)
    state = load_checkpoint(asset)
    assert all(torch.equal(v, state[k].float()) for k, v in matcher.matcher.model.state_dict().items())
    img0 = cv2.imread(str(DATA / "gluestick_pair" / "img1.jpg"), cv2.IMREAD_GRAYSCALE)
    img1 = cv2.imread(str(DATA / "gluestick_pair" / "img2.jpg"), cv2.IMREAD_GRAYSCALE)
    img0, img1 = (cv2.resize(i, None, fx=0.3, fy=0.3, interpolation=cv2.INTER_AREA) for i in (img0, img1))
    res = matcher(img0, img1)
    assert (res.matches["matches0"] >= 0).sum() > 40  # after geometric verification (48 here)
    assert (res.matches["line_matches0"] >= 0).sum() > 10


def test_learning_rate_warms_up_then_follows_a_cosine(tmp_path):
    conf = tiny_conf(tmp_path, steps=100)
    conf["train"].update(lr=1e-3, lr_schedule="cosine", lr_min_factor=0.1, warmup_steps=10)
    t = Trainer(conf, progress=False)
    lrs = [t.lr_at(s, 100) for s in range(1, 101)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)  # linear warm-up
    assert lrs[10] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-4)  # cosine down to 0.1 lr
    assert all(a >= b for a, b in zip(lrs[9:], lrs[10:]))
    with pytest.raises(ValueError, match="lr_schedule"):
        Trainer({**conf, "train": {**conf["train"], "lr_schedule": "step"}}, progress=False)


def test_threshold_sweep_on_the_validation_pools(tmp_path):
    t = Trainer(tiny_conf(tmp_path), progress=False)
    t.setup()
    recs = t.sweep_thresholds([0.0, 0.2, 0.9], [0.0, 0.5], [0, 10**6])
    assert [(r["point_threshold"], r["line_threshold"], r["min_point_matches"]) for r in recs][:4] == [
        (0.0, 0.0, 0), (0.0, 0.0, 10**6), (0.0, 0.5, 0), (0.0, 0.5, 10**6)]
    base = [r for r in recs if r["min_point_matches"] == 0 and r["line_threshold"] == 0.0]
    recall = [r["point_recall"] for r in base]
    assert recall == sorted(recall, reverse=True)  # a higher threshold never adds matches
    assert recall[0] > recall[-1]  # and the thresholds are applied
    assert all(0.0 <= r["line_ap"] <= 1.0 for r in recs)
    # minimum support: no pair has a million matches, so everything abstains
    assert all(r["points_per_pair"] == 0 and r["lines_per_pair"] == 0 for r in recs if r["min_point_matches"])
    assert any(r["points_per_pair"] > 0 for r in base)


def test_depth_labels_without_the_ignore_ring(tmp_path):
    from gluestick_loc.evaluation import depth_pairs

    root = depth_pairs.prepare_dataset(tmp_path, "room", 3, num_frames=6, scale=0.5)
    (a, b, _), = depth_pairs.find_pairs(root, 1, 0.3, 0.95)
    s = tdata.depth_sample(root, a, b)
    ext = SIFTWireframe({"max_num_keypoints": 256, "max_n_lines": 64})
    f0, f1 = ext(s["image0"]), ext(s["image1"])
    ring, strict = tdata.depth_labels(f0, f1, s), tdata.depth_labels(f0, f1, s, ignore_radius=None)
    g, h = ring["gt_matches0"], strict["gt_matches0"]
    assert (g >= 0).sum() > 10 and np.array_equal(g[g >= 0], h[g >= 0])  # the same matches
    # the ring's IGNORE keypoints become UNMATCHED; IGNORE stays only where depth cannot decide
    assert (h == IGNORE).sum() < (g == IGNORE).sum()
    assert ((g == IGNORE) & (h == UNMATCHED)).any() and not ((g == UNMATCHED) & (h != UNMATCHED)).any()
    assert np.array_equal(ring["gt_line_matches0"], strict["gt_line_matches0"])


# ---------------------------------------------------------------------------------------------- negatives


def _entry(n: int, lines: int, source: str) -> dict:
    f = {"keypoints": np.zeros((n, 2), np.float32), "scores": np.ones(n, np.float32),
         "descriptors": np.zeros((128, n), np.float32), "lines": np.zeros((lines, 2, 2), np.float32),
         "line_scores": np.ones(lines, np.float32), "lines_junc_idx": np.zeros((lines, 2), np.int64),
         "image_size": np.array([64, 48])}
    labels = {"gt_matches0": np.arange(n), "gt_matches1": np.arange(n), "gt_line_matches0": np.arange(lines),
              "gt_line_matches1": np.arange(lines)}
    return {**pack_pair(f, f, labels), "source": np.asarray(source.encode())}


def test_negative_pairs_join_different_places_with_every_label_unmatched():
    sources = {"a": [_entry(5, 2, "room_seed1"), _entry(6, 3, "room_seed1")], "b": [_entry(7, 1, "sacre_coeur")]}
    neg = tdata.negative_pairs(sources, 20, seed=0)
    assert len(neg) == 20
    for e in neg:
        a, b = str(e["source"]).split("|")
        assert a != b
        f0, f1, lab = __import__("gluestick_loc.training.cache", fromlist=["unpack_pair"]).unpack_pair(e)
        assert lab["gt_matches0"].shape == (len(f0["keypoints"]),) and np.all(lab["gt_matches0"] == UNMATCHED)
        assert np.all(lab["gt_matches1"] == UNMATCHED) and np.all(lab["gt_line_matches0"] == UNMATCHED)
        assert lab["gt_line_matches1"].shape == (len(f1["lines"]),)
    again = tdata.negative_pairs(sources, 20, seed=0)
    assert [str(e["source"]) for e in again] == [str(e["source"]) for e in neg]  # deterministic
    with pytest.raises(tdata.MissingDataError, match="two places"):
        tdata.negative_pairs({"a": sources["a"]}, 3, seed=0)


def test_photo_places_come_from_the_file_names():
    assert tdata.photo_place("x/sacre_coeur_02928139_3448003521.jpg") == "sacre_coeur"
    assert tdata.photo_place("x/gluestick_pair_img1.jpg") == "gluestick_pair"
    assert tdata.photo_place("photos/sacre_coeur/02928139_3448003521.jpg") == "sacre_coeur"


def test_occluded_features_are_unmatched():
    conf = {"procedural_fraction": 1.0, "crop_size": [200, 150], "occlusion": 1.0}
    s = tdata.homography_sample(0, 1, conf, [], seed=2)
    mask = s["occlusion_mask"]
    assert mask is not None and 0.25 < mask.mean() < 0.8
    plain = tdata.homography_sample(0, 1, {**conf, "occlusion": 0.0}, [], seed=2)
    assert np.array_equal(plain["image0"], s["image0"]) and plain["occlusion_mask"] is None
    ext = SIFTWireframe({"max_num_keypoints": 200, "max_n_lines": 48})
    f0, f1 = ext(s["image0"]), ext(s["image1"])
    lab = tdata.homography_labels(f0, f1, s["H"], occlusion_mask=mask)
    ref = tdata.homography_labels(f0, f1, s["H"])
    kp1 = np.round(f1["keypoints"]).astype(int)
    under = mask[kp1[:, 1].clip(0, mask.shape[0] - 1), kp1[:, 0].clip(0, mask.shape[1] - 1)]
    assert under.any() and np.all(lab["gt_matches1"][under] == UNMATCHED)
    matched = lab["gt_matches0"] >= 0
    assert np.all(lab["gt_matches1"][lab["gt_matches0"][matched]] == np.flatnonzero(matched))  # consistent
    assert (lab["gt_matches0"] >= 0).sum() < (ref["gt_matches0"] >= 0).sum()
    assert (lab["gt_line_matches0"] >= 0).sum() <= (ref["gt_line_matches0"] >= 0).sum()


def test_negative_pool_bad_input_fails_before_any_work(tmp_path):
    conf = tiny_conf(tmp_path, steps=5)
    empty = {**conf, "data": {**conf["data"], "neg": {"kind": "negative", "sources": [], "num_pairs": 4}}}
    with pytest.raises(tdata.MissingDataError, match="zero images"):
        Trainer(empty, progress=False)
    unknown = {**conf, "data": {**conf["data"], "neg": {"kind": "negative", "sources": ["nope"], "num_pairs": 4}}}
    with pytest.raises(tdata.MissingDataError, match="nope"):
        Trainer(unknown, progress=False)
    place = tmp_path / "one_place"  # two photos of one place (crops of a procedural image; not reserved)
    place.mkdir()
    img = tdata.procedural_image(np.random.default_rng(0), (320, 240))
    for i in (1, 2):
        cv2.imwrite(str(place / f"hall_{i}.png"), img[:, 10 * i: 10 * i + 280])
    one_place = {**conf, "data": {"hom": {**conf["data"]["hom"], "images": str(place),
                                          "procedural_fraction": 0.0},
                                  "neg": {"kind": "negative", "sources": ["hom"], "num_pairs": 4}}}
    with pytest.raises(tdata.MissingDataError, match="two different places"):
        Trainer(one_place, progress=False)
    assert not (tmp_path / "cache").exists()  # nothing was extracted


def test_training_with_negatives_and_bf16_mixed_precision_then_resume_checks(tmp_path, monkeypatch):
    # the bf16 path is checked on every CPU: the native-bf16 check is bypassed (emulated is only slower)
    monkeypatch.setattr(precision_module, "native_bf16", lambda device: (True, "bypassed"))
    conf = tiny_conf(tmp_path, steps=10)
    conf["mixed_precision"] = "bf16"
    conf["data"]["neg"] = {"kind": "negative", "sources": ["hom"], "num_pairs": 8, "weight": 0.5}
    conf["val"]["pools"]["hom_src"] = {**conf["val"]["pools"]["hom_val"], "score": False, "seed": 13}
    conf["val"]["pools"]["neg_val"] = {"kind": "negative", "sources": ["hom_val", "hom_src"], "num_pairs": 2,
                                       "seed": 5}
    conf["val"]["every"] = 10
    result = run_trainer(conf)
    assert result["step"] == 10
    assert set(result["val"]) == {"hom_val", "neg_val"}  # hom_src only feeds the negative pool
    neg = result["val"]["neg_val"]
    assert neg["point_recall"] == 0.0 and neg["points_per_pair"] >= 0  # no GT match exists on negatives
    recs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) for r in recs if r["type"] == "train")
    other_frontend = {**conf, "extractor": {**conf["extractor"], "max_num_keypoints": 64}}
    with pytest.raises(ResumeError, match="front-end"):
        Trainer(other_frontend, progress=False)
    with pytest.raises(ValueError, match="mixed_precision"):
        Trainer({**conf, "output_dir": str(tmp_path / "other"), "mixed_precision": "float16"}, progress=False)


def test_mixed_precision_bf16_is_refused_where_emulated_and_auto_takes_it_only_where_native(monkeypatch):
    cpu = torch.device("cpu")
    assert trainer_module.use_bf16(None, cpu) is False
    monkeypatch.setattr(precision_module, "native_bf16", lambda device: (False, "CPU has neither AMX nor AVX512-BF16"))
    with pytest.raises(ValueError, match=r"mixed_precision: bf16 needs native bfloat16.*neither AMX.*'auto'"):
        trainer_module.use_bf16("bf16", cpu)
    assert trainer_module.use_bf16("auto", cpu) is False
    monkeypatch.setattr(precision_module, "native_bf16", lambda device: (True, "CPU has AMX"))
    assert trainer_module.use_bf16("auto", cpu) is True
    assert trainer_module.use_bf16("bf16", cpu) is True


def test_validation_score_counts_fabricated_matches_on_negative_pools():
    from gluestick_loc.training.trainer import validation_score

    pos = {"line_ap": 0.5, "point_precision": 0.9}
    assert validation_score({"p": pos}) == pytest.approx(1.4)
    clean = {"points_per_pair": 0.0, "lines_per_pair": 0.0}
    noisy = {"points_per_pair": 30.0, "lines_per_pair": 7.5}
    assert validation_score({"p": pos, "n": clean}, ["n"]) == pytest.approx((1.4 + 2.0) / 2)
    assert validation_score({"p": pos, "n": noisy}, ["n"]) == pytest.approx((1.4 + 0.5) / 2)


def test_shallower_model_starts_from_the_first_blocks_of_the_shipped_one(tmp_path):
    asset = REPO / "gluestick_loc" / "assets" / "gluestick_sift_small.pt"
    shipped = json.loads(asset.with_name("gluestick_sift_small_conf.json").read_text())
    two_blocks = {**shipped, "GNN_layers": ["self", "cross", "self", "cross"]}
    conf = {**tiny_conf(tmp_path, steps=1), "model": two_blocks, "init_from": str(asset)}
    # without init_from_prefix the deeper checkpoint is refused, naming the keys that do not fit
    t = Trainer(conf, progress=False)
    with pytest.raises(ValueError, match=r"unexpected keys: gnn\.layers\.4\."):
        t.setup()
    t = Trainer({**conf, "init_from_prefix": True}, progress=False)
    t.setup()
    state = load_checkpoint(asset)
    model = t.model.state_dict()
    assert len(model) < len(state) and all(torch.equal(v, state[k].float()) for k, v in model.items())
    # and the reverse: the shipped 4-block config cannot load a 2-block checkpoint
    from gluestick_loc.training.trainer import export_model

    export_model(t.model.state_dict(), t.model_conf, tmp_path / "two.pt")
    with pytest.raises(ValueError, match=r"missing keys: gnn\.layers\.4\."):
        GlueStickMatcher({**shipped, "weights": str(tmp_path / "two.pt"), "device": "cpu"})


def test_glue_stick_matcher_abstains_below_the_minimum_support():
    from gluestick_loc.abstention import SupportedMatcher
    from gluestick_loc.models.matcher import GlueStickMatcher

    asset = REPO / "gluestick_loc" / "assets" / "gluestick_sift_small.pt"
    shipped = json.loads(asset.with_name("gluestick_sift_small_conf.json").read_text())
    ext = SIFTWireframe({"max_num_keypoints": 256, "max_n_lines": 64})
    s = tdata.homography_sample(0, 1, {"procedural_fraction": 1.0, "crop_size": [240, 180]}, [], seed=4)
    f0, f1 = ext(s["image0"]), ext(s["image1"])
    conf = {**shipped, "weights": str(asset), "device": "cpu", "line_filter_threshold": 0.05}
    plain = GlueStickMatcher(conf)(f0, f1)
    n = int((plain["matches0"] >= 0).sum())
    assert n > 5 and (plain["line_matches0"] >= 0).sum() > 0
    points_only = {"line_weight": 0.0}
    same = SupportedMatcher(GlueStickMatcher(conf), {**points_only, "min_support": n})(f0, f1)
    assert all(np.array_equal(same[k], plain[k]) for k in ("matches0", "line_matches0", "line_matching_scores0"))
    none = SupportedMatcher(GlueStickMatcher(conf), {**points_only, "min_support": n + 1})(f0, f1)
    assert (none["matches0"] == -1).all() and (none["matches1"] == -1).all()
    assert (none["line_matches0"] == -1).all() and (none["line_matches1"] == -1).all()
    assert not none["matching_scores0"].any() and not none["line_matching_scores1"].any()


def test_a_finished_cache_is_read_while_another_run_holds_its_lock(tmp_path):
    from gluestick_loc.utils.h5 import H5Store

    def entries(i):
        return {**pack_pair(*(2 * [{"keypoints": np.zeros((1, 2)), "scores": np.ones(1), "descriptors": np.zeros((4, 1)),
                                    "lines": np.zeros((0, 2, 2)), "line_scores": np.zeros(0),
                                    "lines_junc_idx": np.zeros((0, 2)), "image_size": np.array([4, 4])}]),
                            {"gt_matches0": [i], "gt_matches1": [0], "gt_line_matches0": [], "gt_line_matches1": []})}

    path = tmp_path / "pool.h5"
    first = build_cache(path, 3, lambda: entries)
    with H5Store(path):  # another run writing to (or merging into) the same output holds the lock
        again = build_cache(path, 3, lambda: entries)
    assert [int(e["gt_matches0"][0]) for e in again] == [int(e["gt_matches0"][0]) for e in first] == [0, 1, 2]


def test_config_mistakes_fail_before_any_work(tmp_path, capsys):
    from gluestick_loc.config import ConfigError
    from gluestick_loc.pipelines import train

    conf = tiny_conf(tmp_path, steps=5)
    typo = {**conf, "data": {"hom": {**conf["data"]["hom"], "procedural_fraktion": 1.0}}}
    with pytest.raises(ConfigError, match="data.hom.procedural_fraktion.*procedural_fraction"):
        Trainer(typo, progress=False)
    with pytest.raises(ConfigError, match="train.steps"):
        Trainer({**conf, "train": {**conf["train"], "steps": "many"}}, progress=False)
    conf_path = tmp_path / "conf.yaml"
    conf_path.write_text(yaml.safe_dump(conf))
    with pytest.raises(SystemExit) as exc:
        train.main(["--config", str(conf_path), "--no-progress", "data.hom.num_pair=3"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "data.hom.num_pair" in err[0] and "num_pairs" in err[0]
    assert not (tmp_path / "cache").exists() and not (tmp_path / "run").exists()  # nothing extracted or trained


def test_prepare_builds_the_caches_and_trains_nothing(tmp_path):
    t = Trainer(tiny_conf(tmp_path), progress=False)
    assert t.prepare() == {"hom": 6, "hom_val": 2}
    assert len(list((tmp_path / "cache").glob("*.h5"))) == 2 and not (tmp_path / "run" / "last.pt").exists()


def test_sweep_scores_the_trained_model_and_the_heuristic(tmp_path):
    conf = tiny_conf(tmp_path, steps=5)
    Trainer(conf, progress=False).run()
    recs = Trainer(conf, progress=False).sweep([0.1, 0.5], [0.2], [0])
    gnn = [r for r in recs if "matcher" not in r]
    heuristic = [r for r in recs if r.get("matcher") == "nn_endpoints"]
    assert [(r["pool"], r["point_threshold"]) for r in gnn] == [("hom_val", 0.1), ("hom_val", 0.5)]
    assert gnn[0]["points_per_pair"] >= gnn[1]["points_per_pair"]  # a higher threshold keeps fewer
    assert len(heuristic) == 1 and heuristic[0]["line_threshold"] == 0.2 and heuristic[0]["pool"] == "hom_val"
    with pytest.raises(FileNotFoundError):
        Trainer({**conf, "output_dir": str(tmp_path / "untrained")}, progress=False).sweep([0.1], [0.2])


def test_a_configuration_reading_reserved_images_is_refused_before_any_work(tmp_path, caplog):
    """Evaluation images (assets/corpus_reserved.json) never train or validate: the same bytes, or a
    re-encoded, resized copy, in any pool's folder stops the trainer naming the pool key and the file."""
    conf = tiny_conf(tmp_path, steps=5)
    photos = tmp_path / "photos"
    photos.mkdir()
    shutil.copy(DATA / "gluestick_pair" / "img1.jpg", photos / "facade_a.jpg")  # a held-out photo, as is
    with pytest.raises(tdata.ReservedImageError, match=r"data\.hom\.images: .*facade_a\.jpg is project:tests/data/gluestick_pair/img1\.jpg"):
        Trainer({**conf, "data": {"hom": {**conf["data"]["hom"], "images": str(photos)}}}, progress=False)
    (photos / "facade_a.jpg").unlink()
    copy = cv2.resize(cv2.imread(str(DATA / "sacre_coeur" / "44120379_8371960244.jpg")), None, fx=0.5, fy=0.5)
    cv2.imwrite(str(photos / "x_1.jpg"), copy, [cv2.IMWRITE_JPEG_QUALITY, 80])  # held-out photo 6, re-encoded
    val = {**conf["val"], "pools": {"hom_val": {**conf["val"]["pools"]["hom_val"], "images": str(photos)}}}
    with pytest.raises(tdata.ReservedImageError, match=r"val\.pools\.hom_val\.images: .*x_1\.jpg is .*44120379_8371960244\.jpg \(near copy"):
        Trainer({**conf, "val": val}, progress=False)
    assert not (tmp_path / "cache").exists()  # nothing was extracted
    with caplog.at_level(logging.WARNING):  # the shipped model's configurations say so and only warn
        Trainer({**conf, "val": val, "reserved_images": "allow"}, progress=False)
    assert "reserved_images: allow" in caplog.text and "x_1.jpg" in caplog.text
