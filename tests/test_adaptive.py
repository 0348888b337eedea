"""Adaptive depth, width and early abstention (gluestick_loc.models.adaptive) on small random models."""

import logging

import pytest
import torch

from gluestick_loc.datasets.synthetic_inputs import random_pair
from gluestick_loc.models.adaptive import (AdaptiveConf, ConfidenceHeads, AdaptiveState, load_heads, prune,
                                           save_heads, scatter_prediction)
from gluestick_loc.models.gluestick import GlueStick

CONF = {"input_dim": 32, "descriptor_dim": 32, "keypoint_encoder": [8, 16], "GNN_layers": ["self", "cross"] * 3,
        "filter_threshold": 0.01}
KEYS = ("matches0", "matches1", "match_scores0", "match_scores1", "line_matches0", "line_matches1",
        "line_match_scores0", "line_match_scores1", "log_assignment", "line_log_assignment", "raw_line_scores")


def constant_heads(confidence: float, point: float, line: float, dim: int = 32, blocks: int = 3) -> ConfidenceHeads:
    """Heads whose logits are the same for every node: (confidence, point, line)."""
    heads = ConfidenceHeads(dim, blocks)
    for h in heads.heads:
        torch.nn.init.zeros_(h[2].weight)
        h[2].bias.data = torch.tensor([confidence, point, line])
    return heads


def adaptive_model(tmp_path, heads: ConfidenceHeads, **adaptive) -> GlueStick:
    torch.manual_seed(0)
    base = GlueStick(CONF)
    weights = tmp_path / "model.pt"
    torch.save(base.state_dict(), weights)
    save_heads(heads, tmp_path / "model_heads.pt", weights)
    return GlueStick({**CONF, "weights": str(weights), "adaptive": {"enabled": True, **adaptive}})


@pytest.fixture
def pair():
    return random_pair(80, 20, dim=32, seed=1)


def test_off_is_the_network(tmp_path, pair):
    torch.manual_seed(0)
    plain = GlueStick(CONF)(pair)
    torch.manual_seed(0)
    off = GlueStick({**CONF, "adaptive": {"enabled": False}})(pair)
    for k in KEYS:
        assert torch.equal(plain[k], off[k]), k
    assert "adaptive" not in off


def test_heads_that_never_prune_nor_exit_give_the_same_bits(tmp_path, pair):
    torch.manual_seed(0)
    plain = GlueStick(CONF)(pair)
    model = adaptive_model(tmp_path, constant_heads(-20.0, 20.0, 20.0))
    with torch.inference_mode():
        pred = model(pair)
    for k in KEYS:
        assert torch.equal(plain[k], pred[k]), k
    assert pred["adaptive"] == {"blocks": 3, "nodes_per_block": [160, 160, 160], "abstained": False, "exited": False}


def test_abstention_alone_runs_the_heads_once_and_keeps_the_networks_bits(tmp_path, pair):
    """No depth, no width: the heads run after block ``abstain_after`` only, and a pair that is not
    cut gets the non-adaptive network's outputs bit for bit (its confident heads change nothing)."""
    torch.manual_seed(0)
    plain = GlueStick(CONF)(pair)
    model = adaptive_model(tmp_path, constant_heads(20.0, 20.0, 20.0), exit_confidence=None,
                           prune_threshold=None, abstain_below=5.0, abstain_after=2)
    calls = []
    model.confidence_heads.register_forward_hook(lambda *a: calls.append(a[1][2]))  # the block index
    with torch.inference_mode():
        pred = model(pair)
    assert calls == [1]  # after the second block, where abstention decides
    for k in KEYS:
        assert torch.equal(plain[k], pred[k]), k
    assert pred["adaptive"] == {"blocks": 3, "nodes_per_block": [160, 160, 160], "abstained": False, "exited": False}


def test_abstention_alone_cuts_a_weak_pair_after_its_block(tmp_path, pair):
    model = adaptive_model(tmp_path, constant_heads(20.0, -20.0, -20.0), exit_confidence=None,
                           prune_threshold=None, abstain_below=5.0, abstain_after=2)
    with torch.inference_mode():
        pred = model(pair)
    assert pred["adaptive"] == {"blocks": 2, "nodes_per_block": [160, 160], "abstained": True, "exited": False}
    assert (pred["matches0"] == -1).all() and (pred["line_matches0"] == -1).all()


def test_confident_pair_exits_with_the_first_blocks_assignment(tmp_path, pair):
    model = adaptive_model(tmp_path, constant_heads(20.0, 20.0, 20.0))
    with torch.inference_mode():
        pred = model(pair)
        states = model(pair, block_states=True)["block_states"]
        n0 = pair["keypoints0"].shape[1]
        j0, j1 = pair["lines_junc_idx0"].flatten(1, 2), pair["lines_junc_idx1"].flatten(1, 2)
        first = model._match(states[0][:, :n0], states[0][:, n0:], j0, j1, True)
    assert pred["adaptive"]["blocks"] == 1 and pred["adaptive"]["exited"]
    for k in ("matches0", "matches1", "line_matches0", "line_matches1", "log_assignment"):
        assert torch.equal(first[k], pred[k]), k


def test_pruning_keeps_the_lines_and_their_junctions_consistent(tmp_path, pair):
    # points unmatchable, lines matchable: only the junction nodes of the lines stay
    model = adaptive_model(tmp_path, constant_heads(-20.0, -20.0, 20.0))
    with torch.inference_mode():
        pred = model(pair)
    junctions = [set(pair[f"lines_junc_idx{i}"].flatten().tolist()) for i in (0, 1)]
    assert pred["adaptive"]["nodes_per_block"][1] == len(junctions[0]) + len(junctions[1])
    for i in (0, 1):
        m, other = pred[f"matches{i}"][0], pred[f"matches{1 - i}"][0]
        for a in torch.nonzero(m >= 0).flatten().tolist():
            assert a in junctions[i] and int(m[a]) in junctions[1 - i] and int(other[m[a]]) == a
        non_junction = [n for n in range(len(m)) if n not in junctions[i]]
        assert (m[non_junction] == -1).all() and (pred[f"match_scores{i}"][0, non_junction] == 0).all()
    la = pred["log_assignment"][0]
    assert torch.isinf(la[:-1, :-1][[n for n in range(80) if n not in junctions[0]]]).all()


def test_prune_maps_junction_indices_to_the_kept_nodes():
    # image 0: 6 nodes, lines (0, 1) and (2, 3); image 1: 4 nodes, line (0, 1)
    x = torch.arange(10, dtype=torch.float32).view(1, 10, 1)
    state = AdaptiveState(x=x, nodes=[torch.arange(6), torch.arange(4)], lines=[torch.arange(2), torch.arange(1)],
                          junc=[torch.tensor([[0, 1, 2, 3]]), torch.tensor([[0, 1]])])
    p = torch.ones(10, 3)
    p[:4, 1] = 0.0  # image 0's junction nodes are no point matches
    p[[0, 1], 2] = 0.0  # and line (0, 1) no line match
    p[4, 1] = 0.0  # a plain node that is pruned
    enc = [torch.arange(6, dtype=torch.float32).view(1, 6, 1)]  # per endpoint: 4 of image 0, 2 of image 1
    enc = prune(state, p, enc, 0.5)
    assert state.nodes[0].tolist() == [2, 3, 5] and state.nodes[1].tolist() == [0, 1, 2, 3]
    assert state.lines[0].tolist() == [1] and state.junc[0].tolist() == [[0, 1]]
    assert state.x[0, :, 0].tolist() == [2, 3, 5, 6, 7, 8, 9]
    assert enc[0][0, :, 0].tolist() == [2, 3, 4, 5]  # the endpoints of the kept lines


def test_everything_pruned_is_no_match(tmp_path, pair):
    model = adaptive_model(tmp_path, constant_heads(-20.0, -20.0, -20.0))
    with torch.inference_mode():
        pred = model(pair)
    assert pred["adaptive"]["abstained"] and (pred["matches0"] == -1).all() and (pred["line_matches0"] == -1).all()


def test_early_abstention_stops_after_the_first_block(tmp_path, pair):
    model = adaptive_model(tmp_path, constant_heads(-20.0, 20.0, 20.0), abstain_below=1e6)
    with torch.inference_mode():
        pred = model(pair)
    assert pred["adaptive"] == {"blocks": 1, "nodes_per_block": [160], "abstained": True, "exited": False}
    assert (pred["matches0"] == -1).all() and (pred["line_matches1"] == -1).all()
    assert pred["log_assignment"].shape == (1, 81, 81) and (pred["log_assignment"][0, :-1, -1] == 0).all()


def test_no_heads_runs_non_adaptive_with_a_warning(tmp_path, pair, caplog):
    torch.manual_seed(0)
    weights = tmp_path / "model.pt"
    torch.save(GlueStick(CONF).state_dict(), weights)
    with caplog.at_level(logging.WARNING):
        model = GlueStick({**CONF, "weights": str(weights), "adaptive": {"enabled": True}})
    assert model.confidence_heads is None
    assert "no confidence heads at" in caplog.text and "model_heads.pt" in caplog.text
    assert "gluestick_loc.training.heads" in caplog.text
    assert "adaptive" not in model(pair)


def test_heads_of_another_model_size_name_the_keys(tmp_path):
    save_heads(ConfidenceHeads(64, 3), tmp_path / "h.pt", None)
    with pytest.raises(ValueError, match=r"64-d, 3-block .* 32-d with 3 blocks; mismatching keys: heads\.0\.0\.bias: file \(32,\), model \(16,\)"):
        load_heads(tmp_path / "h.pt", 32, 3, None)
    with pytest.raises(ValueError, match="not a readable heads checkpoint"):
        (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
        load_heads(tmp_path / "bad.pt", 32, 3, None)


def test_heads_of_other_weights_warn(tmp_path, caplog):
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    a.write_bytes(b"weights a")
    b.write_bytes(b"weights b")
    save_heads(ConfidenceHeads(32, 3), tmp_path / "h.pt", a)
    with caplog.at_level(logging.WARNING):
        load_heads(tmp_path / "h.pt", 32, 3, b)
    assert "trained on other matcher weights" in caplog.text


@pytest.mark.parametrize("key,value", [("exit_confidence", 0.0), ("exit_share", 1.5), ("prune_threshold", -0.1),
                                       ("abstain_below", -1.0), ("abstain_after", 0), ("enabled", "sometimes")])
def test_bad_settings_are_refused_naming_the_key(key, value):
    with pytest.raises(ValueError, match=rf"adaptive(\.| keys '){key}"):  # a range, or a type
        AdaptiveConf.make({key: value})
    with pytest.raises(ValueError, match=r"Unknown adaptive keys \[.exit_layers.\]"):
        AdaptiveConf.make({"exit_layers": 2})


def test_depth_and_width_switch_off_with_null():
    conf = AdaptiveConf.make({"exit_confidence": None, "prune_threshold": None, "abstain_below": 20.0})
    assert not conf.exits and not conf.prunes
    assert [conf.heads_after(b) for b in (1, 2, 3)] == [True, False, False]
    assert AdaptiveConf.make({"exit_share": None}).exits is False
    assert AdaptiveConf().heads_after(2)  # the defaults prune after every block


def test_a_pair_whose_lines_are_all_pruned_in_one_image_keeps_its_point_matches():
    """Image 1 kept nodes but none of its lines (image 0 kept two): no line layers, no line match,
    and the kept rows' point matches are scattered back to the original indices."""
    torch.manual_seed(0)
    model = GlueStick(CONF).eval()
    x = torch.randn(1, 10, 32)
    state = AdaptiveState(x=x, nodes=[torch.tensor([0, 1, 2, 3, 5, 7]), torch.tensor([0, 2, 3, 4])],
                          lines=[torch.tensor([0, 1]), torch.zeros(0, dtype=torch.int64)],
                          junc=[torch.tensor([[0, 1, 2, 3]]), torch.zeros(1, 0, dtype=torch.int64)])
    with torch.inference_mode():
        sub = model._assign_kept(x[:, :6], x[:, 6:], state.junc[0], state.junc[1], False)
        pred = scatter_prediction(sub, state, (8, 5), (3, 2))
    assert pred["line_matches0"].tolist() == [[-1, -1, -1]] and pred["line_matches1"].tolist() == [[-1, -1]]
    m0 = pred["matches0"][0]
    for i, j in enumerate(sub["matches0"][0].tolist()):  # kept row i -> node nodes0[i]
        assert m0[state.nodes[0][i]] == (state.nodes[1][j] if j >= 0 else -1)
    assert (m0[[4, 6]] == -1).all()  # pruned nodes are unmatched
