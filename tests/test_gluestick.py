"""GlueStick matcher against the reference's golden outputs (tests/data/gluestick_small*.pt)."""

import argparse
from pathlib import Path

import numpy as np
import pytest
import torch

from gluestick_loc.datasets.synthetic_inputs import random_pair
from gluestick_loc.models.gluestick import GlueStick, conv_rows, endpoint_inputs, load_checkpoint, normalize_keypoints
from gluestick_loc.models.matcher import GlueStickMatcher
from gluestick_loc.models.padding import pad_pairs

DATA = Path(__file__).parent / "data"
CKPT = DATA / "gluestick_small.pt"
IO = torch.load(DATA / "gluestick_small_io.pt")
CASES = IO["cases"]
SMALL_CONF = IO["conf"]  # the reference's full resolved conf, weights None


def tolerance(key: str) -> dict:
    if "scores" in key and "raw" not in key:
        return {"atol": 1e-5, "rtol": 0.0}
    return {"atol": 1e-4, "rtol": 1e-4}


def assert_matches_golden(out: dict, expected: dict) -> None:
    assert set(out) == set(expected)
    for key, ref in expected.items():
        got = out[key]
        assert got.shape == ref.shape and got.dtype == ref.dtype, key
        if ref.dtype == torch.int64:
            assert torch.equal(got, ref), key
        else:
            torch.testing.assert_close(got, ref, **tolerance(key), msg=key)


@pytest.fixture(scope="module")
def small_model() -> GlueStick:
    return GlueStick({**SMALL_CONF, "weights": str(CKPT)}).eval()


# one model definition, run two ways: without and with autograd
PATHS = {"inference": torch.inference_mode, "autograd": torch.enable_grad}


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("case", list(CASES))
def test_golden_outputs(small_model, case, path):
    with PATHS[path]():
        out = small_model(CASES[case]["inputs"])
    assert_matches_golden({k: v.detach() for k, v in out.items()}, CASES[case]["outputs"])


def test_edge_case_shapes(small_model):
    with torch.inference_mode():
        out = small_model(CASES["no_keypoints1"]["inputs"])
    assert "raw_line_scores" not in out
    assert out["log_assignment"].shape == (1, 30, 0)  # no dustbins
    assert out["line_match_scores1"].shape == (1, 0)  # reference quirk: [B, N1]
    with torch.inference_mode():
        out = small_model(CASES["no_lines1"]["inputs"])
    assert out["line_log_assignment"].shape == (1, 7, 0)
    assert (out["line_matches0"] == -1).all()


@pytest.mark.parametrize("case", ["ordinary", "batch2"])
def test_intermediates(small_model, case):
    """Encoders, GNN and final projection on rows [B, N, D] against the reference's [B, D, N]."""
    inp, ref = CASES[case]["inputs"], CASES[case]["intermediates"]
    m = small_model
    tol = {"atol": 1e-4, "rtol": 1e-4}
    kp, ln, enc, desc = {}, {}, {}, {}
    with torch.no_grad():
        for i in range(2):
            size = inp[f"image_size{i}"]
            kp[i] = normalize_keypoints(inp[f"keypoints{i}"], size)
            b, n_lines = inp[f"lines{i}"].shape[:2]
            ln[i] = normalize_keypoints(inp[f"lines{i}"].flatten(1, 2), size).reshape(b, n_lines, 2, 2)
            kenc = m.kenc((kp[i],), (inp[f"keypoint_scores{i}"],))  # [B, N_i, D]
            torch.testing.assert_close(kenc.transpose(1, 2), ref[f"kenc{i}"], **tol)
            enc[i] = m.lenc((ln[i],), (inp[f"line_scores{i}"],))  # [B, 2L_i, D]
            torch.testing.assert_close(enc[i].transpose(1, 2), ref[f"lenc{i}"], **tol)
            desc[i] = (inp[f"descriptors{i}"] + ref[f"kenc{i}"]).transpose(1, 2)
        junc = [inp[f"lines_junc_idx{i}"].flatten(1) for i in range(2)]
        n0 = desc[0].shape[1]
        out = m.gnn(torch.cat([desc[0], desc[1]], 1), (n0, desc[1].shape[1]),
                    torch.cat([enc[0], enc[1]], 1), junc[0], junc[1])
        torch.testing.assert_close(out[:, :n0].transpose(1, 2), ref["gnn_out0"], **tol)
        torch.testing.assert_close(out[:, n0:].transpose(1, 2), ref["gnn_out1"], **tol)
        torch.testing.assert_close(conv_rows(m.final_proj, out[:, :n0]).transpose(1, 2), ref["final_proj0"], **tol)


def test_endpoint_score_tiling_quirk():
    """Endpoint k gets the score of line k mod L (tiled), not of line k // 2."""
    lines = torch.rand(1, 3, 2, 2) - 0.5
    scores = torch.tensor([[0.1, 0.5, 0.9]])
    inputs = endpoint_inputs(lines, scores)  # [1, 5, 6]
    assert torch.equal(inputs[0, 4], torch.tensor([0.1, 0.5, 0.9, 0.1, 0.5, 0.9]))
    assert torch.allclose(inputs[0, 2:4, 0], lines[0, 0, 1] - lines[0, 0, 0])
    assert torch.allclose(inputs[0, 2:4, 1], lines[0, 0, 0] - lines[0, 0, 1])


# ------------------------------------------------------------------------------------------
# Checkpoints
# ------------------------------------------------------------------------------------------
def official_state() -> dict:
    return {k[len("matcher."):]: v for k, v in torch.load(CKPT)["model"].items()}


def run_ordinary(model: GlueStick) -> dict:
    with torch.inference_mode():
        return model(CASES["ordinary"]["inputs"])


@pytest.mark.parametrize("layout", ["raw", "dataparallel"])
def test_checkpoint_layouts(tmp_path, layout):
    state = official_state()
    if layout == "raw":  # a plain state dict
        obj = state
    else:  # training checkpoint with DataParallel prefixes and unrelated entries
        obj = {
            "model": {**{f"module.matcher.{k}": v for k, v in state.items()},
                      "extractor.conv1.weight": torch.zeros(3)},
            "epoch": 7,
        }
    path = tmp_path / f"{layout}.tar"
    torch.save(obj, path)
    loaded = load_checkpoint(path)
    assert set(loaded) == set(state)
    model = GlueStick({**SMALL_CONF, "weights": str(path)})
    assert_matches_golden(run_ordinary(model), CASES["ordinary"]["outputs"])


def test_checkpoint_with_objects_needs_explicit_flag(tmp_path):
    path = tmp_path / "with_conf.tar"
    torch.save({"model": torch.load(CKPT)["model"], "conf": argparse.Namespace(lr=1e-4)}, path)
    with pytest.raises(ValueError, match="allow_pickle"):
        load_checkpoint(path)
    with pytest.raises(ValueError, match="weights_only"):
        GlueStick({**SMALL_CONF, "weights": str(path)})
    model = GlueStick({**SMALL_CONF, "weights": str(path), "allow_pickle": True})
    assert_matches_golden(run_ordinary(model), CASES["ordinary"]["outputs"])


def test_wrong_checkpoint_gives_clear_error(tmp_path):
    # the small checkpoint into the default (256-d) model: shape mismatches and missing layers
    with pytest.raises(ValueError) as err:
        GlueStick({"weights": str(CKPT)})
    msg = str(err.value)
    assert CKPT.name in msg and "descriptor_dim" in msg
    assert "missing keys" in msg and "kenc.encoder.7.weight" in msg
    assert "looks like descriptor_dim=64 with 4 GNN layers" in msg
    assert "shape mismatches" in msg and "kenc.encoder.0.weight: checkpoint (16, 3, 1) vs model (32, 3, 1)" in msg
    # a SuperPoint state dict is no matcher checkpoint at all
    with pytest.raises(ValueError) as err:
        GlueStick({**SMALL_CONF, "weights": str(DATA / "superpoint_golden.pt")})
    msg = str(err.value)
    assert "superpoint_golden.pt" in msg and "unexpected keys" in msg and "missing keys" in msg
    with pytest.raises(FileNotFoundError, match="nope.tar"):
        GlueStick({**SMALL_CONF, "weights": str(tmp_path / "nope.tar")})


def test_default_state_dict_matches_manifest():
    expected = {}
    section7 = False
    for line in (DATA / "MANIFEST-gluestick.txt").read_text().splitlines():
        if line.startswith("# 7."):
            section7 = True
        if section7 and line and not line.startswith("#"):
            key, shape = line.split("\t")
            expected[key] = tuple(int(s) for s in shape.strip("[]").split(",") if s.strip())
    assert len(expected) == 453
    model = GlueStick()
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert got == expected
    assert list(got) == list(expected)  # registration order too
    assert sum(p.numel() for p in model.parameters()) == 16_934_210
    assert GlueStick({"input_dim": 128}).input_proj.weight.shape == (256, 128, 1)
    # project additions: a square input projection on request, none by default (reference layout)
    assert GlueStick({"input_dim": 256, "input_projection": True}).input_proj.weight.shape == (256, 256, 1)
    assert not hasattr(GlueStick({"input_dim": 256}), "input_proj")


def test_a_separate_line_threshold_only_changes_the_line_matches(small_model):
    inputs = CASES[next(iter(CASES))]["inputs"]
    with torch.inference_mode():
        ref = small_model(inputs)
        out = GlueStick({**SMALL_CONF, "weights": str(CKPT), "line_filter_threshold": 0.0})(inputs)
    torch.testing.assert_close(out["matches0"], ref["matches0"])
    kept, more = ref["line_matches0"] >= 0, out["line_matches0"] >= 0
    assert (more | ~kept).all() and (out["line_matches0"][kept] == ref["line_matches0"][kept]).all()
    # threshold 0 keeps every mutual pair: all lines with a non-zero score
    assert torch.equal(more, out["line_match_scores0"] > 0)


def test_unknown_conf_key():
    with pytest.raises(ValueError, match="descriptor_dims"):
        GlueStick({"descriptor_dims": 128})


def test_training_batch_norm_statistics_are_per_image():
    """The reference runs each MLP once per image: in training mode, BatchNorm's batch statistics
    (and running-statistics updates) are per image, also on the joint node axis."""
    torch.manual_seed(0)
    joint, separate = GlueStick(SMALL_CONF).train(), GlueStick(SMALL_CONF).train()
    separate.load_state_dict(joint.state_dict())
    kp = [torch.rand(2, n, 2) - 0.5 for n in (7, 12)]
    sc = [torch.rand(2, n) for n in (7, 12)]
    out = joint.kenc(kp, sc)  # [2, 19, D]
    parts = [separate.kenc((k,), (s,)) for k, s in zip(kp, sc)]  # image by image
    torch.testing.assert_close(out, torch.cat(parts, 1))
    for a, b in zip(joint.kenc.encoder, separate.kenc.encoder):
        if isinstance(a, torch.nn.BatchNorm1d):
            torch.testing.assert_close(a.running_mean, b.running_mean)
            torch.testing.assert_close(a.running_var, b.running_var)


def test_gradients_reach_every_folded_parameter():
    """The derived GEMM weights are differentiable: the attention merge conv, folded into the
    update MLP, still gets gradients."""
    model = GlueStick({**SMALL_CONF, "weights": str(CKPT)}).train()
    out = model(CASES["ordinary"]["inputs"])
    (out["log_assignment"].sum() + out["line_log_assignment"].sum()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert model.gnn.layers[0].update.attn.merge.weight.grad.abs().sum() > 0


# ------------------------------------------------------------------------------------------
# Numpy Matcher wrapper
# ------------------------------------------------------------------------------------------
def feature_dict(inputs: dict, i: int) -> dict:
    return {
        "keypoints": inputs[f"keypoints{i}"][0].numpy(),
        "scores": inputs[f"keypoint_scores{i}"][0].numpy(),
        "descriptors": inputs[f"descriptors{i}"][0].numpy(),
        "image_size": inputs[f"image_size{i}"][0].numpy(),
        "lines": inputs[f"lines{i}"][0].numpy(),
        "line_scores": inputs[f"line_scores{i}"][0].numpy(),
        "lines_junc_idx": inputs[f"lines_junc_idx{i}"][0].numpy(),
    }


@pytest.fixture(scope="module")
def matcher() -> GlueStickMatcher:
    return GlueStickMatcher({**SMALL_CONF, "weights": str(CKPT), "device": "cpu"})


def test_matcher_wrapper(matcher):
    inputs, ref = CASES["ordinary"]["inputs"], CASES["ordinary"]["outputs"]
    out = matcher(feature_dict(inputs, 0), feature_dict(inputs, 1))
    pairs = {"matches0": "matches0", "matches1": "matches1", "matching_scores0": "match_scores0",
             "matching_scores1": "match_scores1", "line_matches0": "line_matches0",
             "line_matches1": "line_matches1", "line_matching_scores0": "line_match_scores0",
             "line_matching_scores1": "line_match_scores1", "raw_line_scores": "raw_line_scores"}
    assert set(out) == set(pairs)
    for ours, theirs in pairs.items():
        exp = ref[theirs][0].numpy()
        assert out[ours].dtype == exp.dtype and out[ours].shape == exp.shape, ours
        if exp.dtype == np.int64:
            np.testing.assert_array_equal(out[ours], exp, err_msg=ours)
        else:
            np.testing.assert_allclose(out[ours], exp, **tolerance(theirs), err_msg=ours)
    assert (out["matches0"] >= 0).sum() == 9 and (out["line_matches0"] >= 0).sum() == 6


def test_matcher_wrapper_edge_cases(matcher):
    inputs = CASES["no_keypoints1"]["inputs"]
    f0, f1 = feature_dict(inputs, 0), feature_dict(inputs, 1)
    out = matcher(f0, f1)
    assert out["line_matching_scores1"].shape == (0,) and out["raw_line_scores"].shape == (7, 0)
    assert (out["matches0"] == -1).all() and (out["line_matches0"] == -1).all()
    # point-only features (no line fields): lines are simply absent
    point_only = {k: f0[k] for k in ("keypoints", "scores", "descriptors", "image_size")}
    out = matcher(point_only, f0)
    assert out["line_matches0"].shape == (0,) and out["line_matches1"].shape == (7,)
    with pytest.raises(ValueError, match="descriptors must be"):
        matcher({**f0, "descriptors": f0["descriptors"].T}, f0)
    with pytest.raises(ValueError, match="lines_junc_idx"):
        matcher({**f0, "lines_junc_idx": f0["lines_junc_idx"] + 100}, f0)


def test_matcher_without_weights(tmp_path, monkeypatch):
    from gluestick_loc.weights import MissingWeightsError

    monkeypatch.setenv("GLUESTICK_LOC_WEIGHTS", str(tmp_path))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    with pytest.raises(MissingWeightsError):
        GlueStickMatcher({**SMALL_CONF, "device": "cpu"})
    m = GlueStickMatcher({**SMALL_CONF, "device": "cpu", "allow_random_weights": True})
    assert m.conf["weights"] is None


def test_bf16_mode_agrees_with_golden_matches(monkeypatch):
    # The numerics are checked on every CPU: where bf16 is not native (torch emulates it, slowly)
    # the model would refuse "bf16", so the check of the device is bypassed here.
    import gluestick_loc.models.precision as precision

    if not precision.native_bf16("cpu")[0]:
        monkeypatch.setattr(precision, "native_bf16", lambda device="cpu": (True, "forced by the test"))
    model = GlueStick({**SMALL_CONF, "weights": str(CKPT), "mixed_precision": "bf16"})
    for case in ("ordinary", "batch2"):
        ref = CASES[case]["outputs"]
        with torch.inference_mode():
            out = model(CASES[case]["inputs"])
        assert out["log_assignment"].dtype == torch.float32
        torch.testing.assert_close(out["log_assignment"], ref["log_assignment"], atol=0.1, rtol=0.0)
        for key in ("matches0", "line_matches0"):
            matched = ref[key] >= 0
            agree = (out[key] == ref[key])[matched].float().mean()
            assert agree >= 0.9, (case, key, agree)


def test_training_step_under_bf16_autocast():
    """Training with a bf16 autocast region runs through the same code (in-place GEMMs included)."""
    model = GlueStick({**SMALL_CONF, "weights": str(CKPT)}).train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(CASES["ordinary"]["inputs"])
    (out["log_assignment"].float().sum() + out["line_log_assignment"].float().sum()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_unfused_model_follows_parameter_updates():
    model = GlueStick(SMALL_CONF)  # random weights
    before = run_ordinary(model)["log_assignment"]
    model.load_state_dict(official_state())  # in-place copies: the derived weights follow
    after = run_ordinary(model)
    assert not torch.allclose(before, after["log_assignment"], atol=1e-3)
    assert_matches_golden(after, CASES["ordinary"]["outputs"])


def test_junction_indices_must_point_at_junction_nodes(small_model):
    inputs = dict(CASES["ordinary"]["inputs"])
    inputs["lines_junc_idx1"] = inputs["lines_junc_idx1"].clone()
    inputs["lines_junc_idx1"][0, 0, 0] = 20  # 10 lines: junctions are nodes 0..19
    with torch.inference_mode(), pytest.raises(ValueError, match="lines_junc_idx1"):
        small_model(inputs)


def test_image_tensors_instead_of_sizes(small_model):
    """image{i} tensors are read as a shape: their last two dims are (h, w)."""
    inputs = dict(CASES["ordinary"]["inputs"])
    for i in range(2):
        w, h = (int(v) for v in inputs.pop(f"image_size{i}")[0])
        inputs[f"image{i}"] = torch.zeros(1, 1, h, w)
    with torch.inference_mode():
        out = small_model(inputs)
    assert_matches_golden(out, CASES["ordinary"]["outputs"])


# ------------------------------------------------------------------------------------------
# mixed_precision
# ------------------------------------------------------------------------------------------
def test_mixed_precision_auto_follows_the_cpu(caplog, monkeypatch):
    import gluestick_loc.models.precision as precision

    native, why = precision.native_bf16("cpu")
    with caplog.at_level("INFO", logger="gluestick_loc.models.precision"):
        model = GlueStick({**SMALL_CONF, "mixed_precision": "auto"})
    assert model.compute_dtype == (torch.bfloat16 if native else torch.float32)
    assert f"mixed_precision auto: {'bf16' if native else 'fp32'} ({why})" in caplog.text
    # a CPU without native bf16: auto is fp32, an explicit bf16 is refused with one clear message
    monkeypatch.setattr(precision, "native_bf16", lambda device="cpu": (False, "CPU has neither AMX nor AVX512-BF16"))
    assert GlueStick({**SMALL_CONF, "mixed_precision": "auto"}).compute_dtype == torch.float32
    with pytest.raises(ValueError, match="bf16 needs native bfloat16 .*neither AMX"):
        GlueStick({**SMALL_CONF, "mixed_precision": "bf16"})


def test_unknown_mixed_precision_is_refused():
    with pytest.raises(ValueError, match="mixed_precision must be one of null, 'bf16', 'auto'; got 'fp16'"):
        GlueStick({**SMALL_CONF, "mixed_precision": "fp16"})


# ---------------------------------------------------------------------------------------------
# Padded batches (pairs of different sizes in one forward)
# ---------------------------------------------------------------------------------------------
def split_pairs(tensors: dict, b: int = 2) -> list[dict]:
    """Inputs or outputs of a batch of b pairs of equal size -> b batches of one."""
    return [{k: v[j:j + 1] for k, v in tensors.items()} for j in range(b)]


def real_block(la: torch.Tensor, m: int, n: int) -> torch.Tensor:
    """The [m+1, n+1] assignment of a pair out of its padded [M+1, N+1] one (dustbins last)."""
    rows = torch.cat([la[:m], la[-1:]])
    return torch.cat([rows[:, :n], rows[:, -1:]], 1)


def test_a_padded_batch_gives_every_pair_its_golden_prediction(small_model):
    pairs = [CASES["ordinary"], CASES["no_lines1"], *[{"inputs": p, "outputs": o} for p, o in zip(
        split_pairs(CASES["batch2"]["inputs"]), split_pairs(CASES["batch2"]["outputs"]))]]
    batch = pad_pairs([p["inputs"] for p in pairs])
    assert batch["mask0"].shape == (4, 41) and batch["line_mask1"].shape == (4, 12)
    for model in (small_model,):
        with torch.inference_mode():
            out = model(batch)
        for j, pair in enumerate(pairs):
            exp, inp = pair["outputs"], pair["inputs"]
            n0, n1 = inp["keypoints0"].shape[1], inp["keypoints1"].shape[1]
            l0, l1 = inp["lines0"].shape[1], inp["lines1"].shape[1]
            torch.testing.assert_close(real_block(out["log_assignment"][j], n0, n1), exp["log_assignment"][0],
                                       **tolerance("log_assignment"))
            assert torch.equal(out["matches0"][j, :n0], exp["matches0"][0])
            assert torch.equal(out["matches1"][j, :n1], exp["matches1"][0])
            assert (out["matches0"][j, n0:] == -1).all() and (out["match_scores0"][j, n0:] == 0).all()
            if l1:
                torch.testing.assert_close(real_block(out["line_log_assignment"][j], l0, l1),
                                           exp["line_log_assignment"][0], **tolerance("line_log_assignment"))
                assert torch.equal(out["line_matches0"][j, :l0], exp["line_matches0"][0])
            else:  # no line in image 1: no line layers and no line match, as on its own
                assert (out["line_matches0"][j] == -1).all()
            assert (out["line_matches0"][j, l0:] == -1).all()


def test_padding_leaves_training_batch_norm_statistics_to_the_real_nodes():
    torch.manual_seed(0)
    alone, padded = GlueStick(SMALL_CONF).train(), GlueStick(SMALL_CONF).train()
    padded.load_state_dict(alone.state_dict())
    pair = CASES["ordinary"]["inputs"]
    bigger = random_pair(60, 20, dim=SMALL_CONF["input_dim"], seed=3)
    batch = {k: v[:1] for k, v in pad_pairs([pair, bigger]).items()}  # the pair, padded to 60 nodes / 20 lines
    a, b = alone(pair), padded(batch)
    n0, n1 = pair["keypoints0"].shape[1], pair["keypoints1"].shape[1]
    torch.testing.assert_close(real_block(b["log_assignment"][0], n0, n1), a["log_assignment"][0])
    for x, y in zip(alone.modules(), padded.modules()):
        if isinstance(x, torch.nn.BatchNorm1d):
            torch.testing.assert_close(x.running_mean, y.running_mean)
            torch.testing.assert_close(x.running_var, y.running_var)


def test_a_padded_pair_without_nodes_or_with_a_wrong_mask_is_refused(small_model):
    batch = pad_pairs([CASES["ordinary"]["inputs"], CASES["no_lines1"]["inputs"]])
    batch["mask1"][1] = False
    with pytest.raises(ValueError, match=r"pairs \[1\] of the padded batch have no real node in image 1"):
        small_model(batch)
    batch = pad_pairs([CASES["ordinary"]["inputs"]])
    batch["line_mask0"] = batch["line_mask0"][:, :3]
    with pytest.raises(ValueError, match=r"line_mask0 has shape \(1, 3\), expected \(1, 15\)"):
        small_model(batch)
    with pytest.raises(ValueError, match="at least one pair"):
        pad_pairs([])


# ------------------------------------------------------------------------------------------
# Guided matching: the dual-softmax over allowed entries only equals the dense masked form
# ------------------------------------------------------------------------------------------
def _dense_masked(raw, allowed, z, threshold):
    import math

    from gluestick_loc.models.gluestick import log_double_softmax, mutual_matches

    scores = torch.from_numpy(raw)[None].masked_fill(~torch.from_numpy(allowed)[None], -math.inf)
    m0, m1, s0, s1 = mutual_matches(log_double_softmax(scores, torch.tensor(z)), threshold)
    m0, m1 = m0[0].numpy().astype(np.int64), m1[0].numpy().astype(np.int64)
    return m0, m1, np.where(m0 >= 0, s0[0].numpy(), 0), np.where(m1 >= 0, s1[0].numpy(), 0)


@pytest.mark.parametrize("density", [0.0, 0.003, 0.02, 0.2, 1.0])
def test_masked_mutual_matches_equals_the_dense_masked_dual_softmax(density):
    from gluestick_loc.models.assignment import masked_mutual_matches

    rng = np.random.default_rng(int(density * 1000))
    M, N = 300, 260
    raw = rng.normal(0, 3, (M, N)).astype(np.float32)
    raw[np.arange(120), np.arange(120)] += 9  # true matches to find
    raw[5] = raw[4]  # exact ties: two identical rows, as lines sharing junctions give
    raw[:, 7] = raw[:, 6]
    allowed = rng.random((M, N)) < density
    allowed[np.arange(0, 120, 2), np.arange(0, 120, 2)] = density > 0
    allowed[5], allowed[:, 7] = allowed[4], allowed[:, 6]
    allowed[200:] = False  # rows without a candidate go to the dustbin
    got, want = masked_mutual_matches(raw, allowed, 1.3, 0.2), _dense_masked(raw, allowed, 1.3, 0.2)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[2], want[2], atol=1e-6)
    np.testing.assert_allclose(got[3], want[3], atol=1e-6)
    assert got[0].dtype == np.int64 and got[2].dtype == np.float32
    if density > 0:
        assert (got[0] >= 0).sum() >= 40
    else:
        assert (got[0] < 0).all() and (got[1] < 0).all()


# ------------------------------------------------------------------------------------------
# Inference reuses the derived GEMM weights while the parameters stay as they are
# ------------------------------------------------------------------------------------------
def test_reused_derived_weights_are_exact_and_follow_every_change():
    torch.manual_seed(0)
    model = GlueStick({"GNN_layers": ["self", "cross"]}).eval()
    data = random_pair(120, 30)

    def run(grad: bool):
        with torch.set_grad_enabled(grad):
            return {k: v.detach() for k, v in model(data).items() if torch.is_tensor(v)}

    def same(a, b):
        return all(torch.equal(a[k], b[k]) for k in a)

    fresh = run(grad=True)  # autograd on: derived on every call
    assert same(run(grad=False), fresh) and same(run(grad=False), fresh)  # derived once, reused
    layer = next(m for m in model.modules() if hasattr(m, "derive") and m.KEYS)
    assert "_derived" in layer.__dict__
    with torch.no_grad():  # an in-place update (as an optimizer step) bumps the version
        next(layer.parameters()).mul_(1.5)
    changed = run(grad=False)
    assert same(changed, run(grad=True)) and not same(changed, fresh)
    model.load_state_dict({k: v.clone() for k, v in model.state_dict().items()})  # new tensors
    assert same(run(grad=False), changed)
    model.train()  # BatchNorm on batch statistics: nothing folded, nothing reused from eval
    train_out = run(grad=False)  # (which also moves the running statistics, in place)
    assert same(train_out, run(grad=True)) and not same(train_out, changed)
    model.eval()
    after = run(grad=False)
    assert same(after, run(grad=True)) and not same(after, changed)


def test_names_that_moved_beside_the_network_still_import_from_it_with_a_warning():
    from gluestick_loc.models import gluestick, matcher, padding

    with pytest.warns(DeprecationWarning, match="models.matcher"):
        assert gluestick.GlueStickMatcher is matcher.GlueStickMatcher
    with pytest.warns(DeprecationWarning, match="models.padding"):
        assert gluestick.pad_pairs is padding.pad_pairs
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        gluestick.nothing


def test_conf_mistakes_name_the_key_and_allow_pickle_stays_for_python_callers():
    from gluestick_loc.config import ConfigError

    with pytest.raises(ConfigError, match=r"Unknown GlueStick conf keys \['filter_treshold'\]"):
        GlueStick({"filter_treshold": 0.2})
    assert GlueStick({"allow_pickle": True}).conf["allow_pickle"] is True
    assert GlueStick().conf["allow_pickle"] is False
