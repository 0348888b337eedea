"""Adaptive depth, adaptive width and early abstention for GlueStick (after LightGlue, Sec. 3.3).

The matcher's blocks (one self layer, the line layer, one cross layer) run one after the other;
after every block but the last, the final projections and the dual-softmax run on the current
states (the assignment the network would output if it stopped here), and small confidence heads
read each node's state [N, D] with four numbers from that assignment (``assignment_features``:
the log probability of its best match and of its dustbin, the best log probability among the
lines through it, whether it is a junction) and give three probabilities per node:

* ``confidence``: that the node's assignment, if the final projections and the dual-softmax ran on
  the states of this block, would already equal its assignment after the last block;
* ``point``: that the node ends up in a point match (at threshold 0.2, the loosest one used);
* ``line``: for a junction node, that a line through it ends up in a line match.

From them, per block (``AdaptiveConf``):

* **early abstention** (after block ``abstain_after``): the expected support, the sum of the
  point probabilities of image 0 plus ``line_weight`` times the sum over its lines of the smaller
  line probability of their two endpoints, below ``abstain_below``: the pair stops and gets no
  match at all (what pair-level abstention would have decided after all blocks; the matches of
  that block's assignment are a far worse guess of the final count);
* **adaptive depth**: at least ``exit_share`` of the remaining nodes have confidence above
  ``exit_confidence``: the blocks stop, and that block's assignment is the output;
* **adaptive width**: a node whose point probability is below ``prune_threshold`` leaves the next
  blocks, unless it is an endpoint of a kept line; a line whose two endpoints both have line
  probabilities below it leaves with them. Pruned nodes and lines are unmatched.

``exit_confidence`` / ``exit_share`` and ``prune_threshold`` set to None switch depth and width
off. With both off, the heads run once, after block ``abstain_after``, and only to decide early
abstention: a pair that is not cut runs every block at full width and gets the network's
assignment, bit for bit the non-adaptive output, so the only change is the pairs cut.

The heads are trained with the matcher frozen (``gluestick_loc.training.heads``), so with
``enabled: false`` the network's outputs are exactly the non-adaptive ones; they are stored beside
the matcher's weights (``<weights stem>_heads.pt``) with the model size and the digest of the
weights they were trained on.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import torch
from torch import Tensor, nn

logger = logging.getLogger(__name__)

HEADS_FORMAT = "gluestick_loc.confidence_heads/1"
PROBS = ("confidence", "point", "line")


@dataclass(frozen=True)
class AdaptiveConf:
    """``matcher.adaptive`` settings (``enabled: false`` is the non-adaptive network)."""

    enabled: bool = False
    heads: str | None = None  # heads checkpoint; None: <weights stem>_heads.pt beside the weights
    exit_confidence: float | None = 0.9  # a node is confident above this (null: no early exit)
    exit_share: float | None = 0.95  # stop after a block when this share of the remaining nodes is confident
    prune_threshold: float | None = 0.02  # point / line probability below which a node / line is pruned (null: none)
    abstain_below: float = 0.0  # expected support after abstain_after blocks under which the pair stops (0: off)
    abstain_after: int = 1  # blocks run before the abstention decision
    line_weight: float = 0.5  # what a line counts in the expected support (as support.line_weight)

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"adaptive.enabled must be true or false, got {self.enabled!r}")
        if self.heads is not None and not isinstance(self.heads, str):
            raise ValueError(f"adaptive.heads must be a path or null, got {self.heads!r}")
        for name in ("exit_confidence", "exit_share", "prune_threshold"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < v <= 1.0:
                raise ValueError(f"adaptive.{name} must be in (0, 1] or null (off), got {v!r}")
        for name in ("abstain_below", "line_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"adaptive.{name} must be a finite number >= 0, got {v!r}")
        if isinstance(self.abstain_after, bool) or not isinstance(self.abstain_after, int) or self.abstain_after < 1:
            raise ValueError(f"adaptive.abstain_after must be an integer >= 1, got {self.abstain_after!r}")

    @classmethod
    def make(cls, conf: "AdaptiveConf | Mapping[str, Any] | bool | None") -> "AdaptiveConf":
        """From None / False (off), True (on, defaults), an instance or a mapping of its keys, through
        the project's one merger (``config.merge_options``: an unknown key or a wrong type is a
        ConfigError naming it)."""
        if conf is None or conf is False:
            return cls()
        if conf is True:
            return cls(enabled=True)
        from ..config import merge_options

        return merge_options(cls, conf, "adaptive keys")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def exits(self) -> bool:
        """Adaptive depth is on (``exit_confidence`` and ``exit_share`` both set)."""
        return self.exit_confidence is not None and self.exit_share is not None

    @property
    def prunes(self) -> bool:
        """Adaptive width is on (``prune_threshold`` set)."""
        return self.prune_threshold is not None

    def heads_after(self, block: int) -> bool:
        """Whether the heads run after block ``block`` (1-based) of a pair: after every block
        with adaptive depth or width, else only where early abstention decides. With neither
        depth nor width, a pair that is not cut runs the network's blocks unchanged."""
        return self.exits or self.prunes or (self.abstain_below > 0 and block == self.abstain_after)


NUM_FEATURES = 4  # see assignment_features
LOG_FLOOR = -30.0  # log probabilities are clamped here (-inf for a node without lines)


class ConfidenceHeads(nn.Module):
    """One MLP [D + 4, D/2, 3] per block but the last: node rows [N, D] and their assignment
    features [N, 4] -> logits [N, 3] (``PROBS`` order: confidence, point, line)."""

    def __init__(self, dim: int, num_blocks: int):
        super().__init__()
        self.dim, self.num_blocks = dim, num_blocks
        self.heads = nn.ModuleList(
            [nn.Sequential(nn.Linear(dim + NUM_FEATURES, dim // 2), nn.ReLU(), nn.Linear(dim // 2, len(PROBS)))
             for _ in range(num_blocks - 1)])

    def forward(self, x: Tensor, features: Tensor, block: int) -> Tensor:
        return self.heads[block](torch.cat([x.float(), features.float()], -1))


def assignment_features(pred: dict[str, Tensor], junc0: Tensor, junc1: Tensor, with_lines: bool) -> Tensor:
    """Per node of both images (image 0 first) [N0+N1, 4], from an assignment of a batch of one
    (``GlueStick._match`` output): log probability of the node's best point match, of its
    dustbin, the best log probability of a line match among the lines through it (LOG_FLOOR
    without lines), and 1 for a junction node. junc_i [1, 2L_i]."""
    la = pred["log_assignment"][0]  # [N0+1, N1+1]
    n0, n1 = la.shape[0] - 1, la.shape[1] - 1
    inner = la[:-1, :-1]
    best = torch.cat([inner.max(1).values, inner.max(0).values]) if n0 and n1 else la.new_full((n0 + n1,), LOG_FLOOR)
    dust = torch.cat([la[:-1, -1], la[-1, :-1]])
    line_best = la.new_full((n0 + n1,), LOG_FLOOR)
    junction = la.new_zeros(n0 + n1)
    if with_lines:
        ll = pred["line_log_assignment"][0, :-1, :-1]  # [L0, L1]
        for i, (j, per_line) in enumerate(((junc0[0], ll.max(1).values), (junc1[0] + n0, ll.max(0).values))):
            line_best.scatter_reduce_(0, j, per_line.clamp(min=LOG_FLOOR).repeat_interleave(2), reduce="amax")
            junction[j] = 1.0
    return torch.stack([best.clamp(min=LOG_FLOOR), dust.clamp(min=LOG_FLOOR), line_best, junction], 1)


def expected_support(p: Tensor, n0: int, junc0: Tensor, line_weight: float) -> float:
    """Expected support of a pair from the head probabilities p [N, 3] (rows of image 0 first):
    the point probabilities of image 0 plus ``line_weight`` times, per line of image 0 (junc0
    [1, 2K0]), the smaller line probability of its two endpoints."""
    points = float(p[:n0, 1].sum())
    if junc0.numel() == 0:
        return points
    return points + line_weight * float(p[:n0, 2][junc0.view(-1, 2)].min(1).values.sum())


def weights_digest(path: str | Path) -> str:
    """sha256 of a checkpoint file (the weights a set of heads was trained on)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def default_heads_path(weights: str | Path) -> Path:
    weights = Path(weights)
    return weights.with_name(weights.stem + "_heads.pt")


def save_heads(heads: ConfidenceHeads, path: str | Path, weights: str | Path | None, meta: dict | None = None) -> None:
    """Write the heads with their model size and the digest of the matcher weights (atomic)."""
    from ..utils.fs import atomic_write

    blob = {"format": HEADS_FORMAT, "dim": heads.dim, "num_blocks": heads.num_blocks,
                "weights_sha256": None if weights is None else weights_digest(weights),
                "meta": meta or {}, "state_dict": {k: v.detach().cpu() for k, v in heads.state_dict().items()}}
    atomic_write(path, lambda f: torch.save(blob, f))


def load_heads(path: str | Path, dim: int, num_blocks: int, weights: str | Path | None) -> ConfidenceHeads:
    """Heads for a matcher of ``dim`` channels and ``num_blocks`` blocks. A file for another model
    size raises ValueError naming the mismatching keys; heads trained on other weights are loaded
    with a warning (their confidences are then not calibrated for these weights)."""
    path = Path(path)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file gets one line naming it
        raise ValueError(f"Confidence heads {path}: not a readable heads checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(blob, dict) or blob.get("format") != HEADS_FORMAT:
        raise ValueError(f"Confidence heads {path}: not a {HEADS_FORMAT} file")
    heads = ConfidenceHeads(dim, num_blocks)
    want = {k: tuple(v.shape) for k, v in heads.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in blob["state_dict"].items()}
    bad = sorted(k for k in want.keys() | got.keys() if want.get(k) != got.get(k))
    if bad:
        detail = ", ".join(f"{k}: file {got.get(k, 'missing')}, model {want.get(k, 'none')}" for k in bad[:6])
        raise ValueError(f"Confidence heads {path} were trained for a {blob.get('dim')}-d, {blob.get('num_blocks')}-block "
                         f"matcher, this one is {dim}-d with {num_blocks} blocks; mismatching keys: {detail}"
                         + (f" (+{len(bad) - 6} more)" if len(bad) > 6 else ""))
    heads.load_state_dict(blob["state_dict"])
    trained_on = blob.get("weights_sha256")
    if weights is not None and trained_on and trained_on != weights_digest(weights):
        logger.warning("Confidence heads %s were trained on other matcher weights than %s: their confidences "
                       "may not fit (train heads for these weights: python -m gluestick_loc.training.heads)",
                       path, weights)
    return heads.eval()


# --------------------------------------------------------------------------------------------
# The adaptive pass over the GNN blocks
# --------------------------------------------------------------------------------------------
@dataclass
class AdaptiveState:
    """What survives the blocks: node rows x [1, M0+M1, D], the original index of every kept node
    (``nodes[i]`` [M_i]) and line (``lines[i]`` [K_i]), the kept lines' junction indices into the
    kept nodes (``junc[i]`` [1, 2K_i]), and per-pair statistics."""

    x: Tensor
    nodes: list[Tensor]
    lines: list[Tensor]
    junc: list[Tensor]
    blocks: int = 0  # blocks run
    nodes_per_block: list[int] | None = None  # nodes that entered each block run
    abstained: bool = False
    exited: bool = False
    pruned: bool = False  # adaptive width ran (the kept rows may be fewer than the pair's)

    @property
    def sizes(self) -> tuple[int, int]:
        return len(self.nodes[0]), len(self.nodes[1])

    def stats(self) -> dict[str, Any]:
        return {"blocks": self.blocks, "nodes_per_block": list(self.nodes_per_block or []),
                "abstained": self.abstained, "exited": self.exited}


def prune(state: AdaptiveState, p: Tensor, enc: list[Tensor] | None, threshold: float) -> list[Tensor] | None:
    """Remove from ``state`` the nodes and lines whose probabilities p [N, 3] fall below
    ``threshold`` (see the module doc); returns the kept endpoints' edge encodings (None without
    lines). Node order is kept, so the junction nodes stay in front of the others."""
    n0 = state.sizes[0]
    keep_nodes, keep_lines = [], []
    offsets = (0, n0)
    for i in (0, 1):
        pi = p[offsets[i]: offsets[i] + state.sizes[i]]
        keep = pi[:, 1] >= threshold  # [M_i]
        junc = state.junc[i].view(-1, 2)  # [K_i, 2]
        if junc.numel():
            line_keep = (pi[:, 2][junc] >= threshold).any(1)  # [K_i]: one endpoint may match
            keep[junc[line_keep].flatten()] = True
        else:
            line_keep = torch.zeros(0, dtype=torch.bool, device=p.device)
        keep_nodes.append(keep)
        keep_lines.append(line_keep)
    if enc is not None:
        endpoint_keep = torch.cat([k.repeat_interleave(2) for k in keep_lines])
        enc = [e[:, endpoint_keep] for e in enc]
    state.x = state.x[:, torch.cat(keep_nodes)]
    for i in (0, 1):
        new_index = torch.cumsum(keep_nodes[i].long(), 0) - 1  # old row -> new row of image i
        state.junc[i] = new_index[state.junc[i].view(-1, 2)[keep_lines[i]]].view(1, -1)
        state.nodes[i] = state.nodes[i][keep_nodes[i]]
        state.lines[i] = state.lines[i][keep_lines[i]]
    if enc is not None and (state.junc[0].numel() == 0 or state.junc[1].numel() == 0):
        enc = None  # one image has no line left: no line layers (as a pair with no lines)
    return enc


def run_blocks(gnn: Any, heads: ConfidenceHeads, conf: AdaptiveConf, assign: Callable, x: Tensor,
               sizes: tuple[int, int], line_enc: Tensor | None, junc0: Tensor, junc1: Tensor,
               dtype: torch.dtype) -> tuple[AdaptiveState, dict[str, Tensor] | None]:
    """The GNN blocks of one pair (batch of one, unpadded), adaptively (see the module doc).

    x [1, N0+N1, D]; line_enc [1, 2L0+2L1, D] or None; junc_i [1, 2L_i]. ``assign(rows0, rows1,
    junc0, junc1, with_lines)``: the network's assignment (``GlueStick._match``) on kept rows.
    Returns the state and, when the pair exited early, the assignment of its last block (else
    None: the caller assigns on ``state.x``). The last block never has heads.
    """
    dev = x.device
    state = AdaptiveState(x=x, nodes=[torch.arange(sizes[0], device=dev), torch.arange(sizes[1], device=dev)],
                          lines=[torch.arange(junc0.shape[1] // 2, device=dev), torch.arange(junc1.shape[1] // 2, device=dev)],
                          junc=[junc0, junc1], nodes_per_block=[])
    enc = gnn.line_encodings(line_enc, dtype) if line_enc is not None else None
    if enc is None:  # no line layers: no line of this pair can match
        state.lines = [state.lines[0][:0], state.lines[1][:0]]
        state.junc = [junc0[:, :0], junc1[:, :0]]
    num_blocks = gnn.num_blocks
    for k in range(num_blocks):
        n = state.sizes
        lines = None if enc is None else gnn.line_context(state.x, n[0], state.junc[0], state.junc[1], enc)
        state.nodes_per_block.append(n[0] + n[1])
        for i in (2 * k, 2 * k + 1):
            state.x = gnn.layer(i, state.x, n, lines, dtype)
        state.blocks = k + 1
        if k == num_blocks - 1 or not conf.heads_after(k + 1):
            continue
        sub = assign(state.x[:, :n[0]], state.x[:, n[0]:], state.junc[0], state.junc[1], enc is not None)
        p = torch.sigmoid(heads(state.x[0], assignment_features(sub, state.junc[0], state.junc[1], enc is not None), k))
        if conf.abstain_below > 0 and k + 1 == conf.abstain_after \
                and expected_support(p, n[0], state.junc[0], conf.line_weight) < conf.abstain_below:
            state.abstained = True
            return state, None
        if conf.exits and float((p[:, 0] > conf.exit_confidence).float().mean()) >= conf.exit_share:
            state.exited = True
            return state, sub
        if not conf.prunes:
            continue
        state.pruned = True
        enc = prune(state, p, enc, conf.prune_threshold)
        if min(state.sizes) == 0:  # nothing of one image can match: the pair has no match
            state.abstained = True
            return state, None
    return state, None


def scatter_prediction(sub: dict[str, Tensor], state: AdaptiveState, n: tuple[int, int],
                       n_lines: tuple[int, int]) -> dict[str, Tensor]:
    """The prediction on the kept nodes and lines -> the full-size reference outputs: a pruned
    node or line is unmatched (score 0), its similarities are -inf and its dustbin probability 1."""
    dev = state.x.device
    out: dict[str, Tensor] = {}
    for kind, index, total in (("", state.nodes, n), ("line_", state.lines, n_lines)):
        for i in (0, 1):
            other = index[1 - i]
            m = sub[f"{kind}matches{i}"][0]
            full = torch.full((1, total[i]), -1, dtype=torch.int64, device=dev)
            if other.numel():  # kept index of the match in the other image -> its original index
                m = torch.where(m >= 0, other[m.clamp(min=0)], m)
            full[0, index[i]] = m  # (the other image kept nothing of this kind: all unmatched)
            out[f"{kind}matches{i}"] = full
            score = torch.zeros(1, total[i], device=dev)
            score[0, index[i]] = sub[f"{kind}match_scores{i}"][0]
            out[f"{kind}match_scores{i}"] = score
        raw_key = "raw_point_scores" if kind == "" else "raw_line_scores"
        raw = torch.full((1, total[0], total[1]), -math.inf, device=dev)
        la = torch.full((1, total[0] + 1, total[1] + 1), -math.inf, device=dev)
        la[0, :-1, -1] = 0.0
        la[0, -1, :-1] = 0.0
        la[0, -1, -1] = 0.0
        sub_la = sub["log_assignment" if kind == "" else "line_log_assignment"][0]
        if index[0].numel() and index[1].numel() and sub_la.shape == (len(index[0]) + 1, len(index[1]) + 1):
            rows, cols = index[0][:, None], index[1][None, :]
            raw[0, rows, cols] = sub[raw_key][0]
            la[0, rows, cols] = sub_la[:-1, :-1]
            la[0, index[0], -1] = sub_la[:-1, -1]
            la[0, -1, index[1]] = sub_la[-1, :-1]
        out[raw_key] = raw
        out["log_assignment" if kind == "" else "line_log_assignment"] = la
    return out


def no_match_prediction(n: tuple[int, int], n_lines: tuple[int, int], device: torch.device) -> dict[str, Tensor]:
    """An abstained pair: every node and line unmatched, all similarities -inf (dustbins certain)."""
    empty = AdaptiveState(x=torch.zeros(1, 0, 1, device=device),
                          nodes=[torch.zeros(0, dtype=torch.int64, device=device)] * 2,
                          lines=[torch.zeros(0, dtype=torch.int64, device=device)] * 2,
                          junc=[torch.zeros(1, 0, dtype=torch.int64, device=device)] * 2)
    sub: dict[str, Tensor] = {}
    for kind in ("", "line_"):
        for i in (0, 1):
            sub[f"{kind}matches{i}"] = torch.zeros(1, 0, dtype=torch.int64, device=device)
            sub[f"{kind}match_scores{i}"] = torch.zeros(1, 0, device=device)
    return scatter_prediction(sub | {"log_assignment": torch.zeros(1, 0, 0), "line_log_assignment": torch.zeros(1, 0, 0),
                                     "raw_point_scores": torch.zeros(1, 0, 0), "raw_line_scores": torch.zeros(1, 0, 0)},
                              empty, n, n_lines)


# ------------------------------------------------------------------------------ the model's side
def heads_for(model: Any) -> ConfidenceHeads | None:
    """The confidence heads of a ``GlueStick`` with ``adaptive.enabled``, or None (it runs
    non-adaptive) with a warning saying what is missing; a heads file for another model size
    raises (``load_heads``)."""
    types = [layer.type for layer in model.gnn.layers]
    if types != ["self", "cross"] * (len(types) // 2) or len(types) < 4:
        logger.warning("adaptive: true needs alternating self/cross layers (2 blocks or more); running non-adaptive")
        return None
    path = model.adaptive.heads
    if path is None and model.conf["weights"] is not None:
        path = default_heads_path(model.conf["weights"])
    if path is None or not Path(path).is_file():
        where = f"at {path}" if path is not None else "(random weights, no adaptive.heads given)"
        logger.warning("adaptive: true, but there are no confidence heads %s: running non-adaptive "
                       "(train heads for these weights: python -m gluestick_loc.training.heads, "
                       "or set matcher.adaptive.heads; adaptive.enabled: false turns adaptivity off, "
                       "e.g. localization_matcher.adaptive.enabled=false for configs/localization/inloc.yaml)", where)
        return None
    return load_heads(path, model.conf["descriptor_dim"], model.gnn.num_blocks, model.conf["weights"])


def adaptive_forward(model: Any, x: Tensor, sizes: tuple[int, int], lenc: Tensor | None, junc0: Tensor,
                     junc1: Tensor, with_lines: bool, n_lines: tuple[int, int]) -> dict[str, Tensor]:
    """A ``GlueStick``'s blocks run adaptively on one unpadded pair (x [1, N0+N1, D] after the
    encoders), then its assignment on what is left (``model._assign_kept``), scattered back to
    the full-size outputs; ``pred["adaptive"]``: the pair's statistics (``AdaptiveState.stats``)."""
    state, sub = run_blocks(model.gnn, model.confidence_heads, model.adaptive, model._assign_kept, x, sizes, lenc,
                            junc0, junc1, model.compute_dtype)
    if state.abstained:
        pred = no_match_prediction(sizes, n_lines, x.device)
    else:
        if sub is None and not state.pruned:  # every block at full width: the network's own output
            pred = model._match(state.x[:, :sizes[0]], state.x[:, sizes[0]:], junc0, junc1, with_lines)
            pred["adaptive"] = state.stats()
            return pred
        if sub is None:  # ran every block: assign on the last block's states
            m0 = state.sizes[0]
            sub = model._assign_kept(state.x[:, :m0], state.x[:, m0:], state.junc[0], state.junc[1],
                                     with_lines and state.junc[0].numel() > 0 and state.junc[1].numel() > 0)
        pred = scatter_prediction(sub, state, sizes, n_lines)
    if not with_lines:  # as the non-adaptive network: no dustbins, nothing matched
        z = x.new_zeros(1, *n_lines)
        pred.update(line_log_assignment=z, raw_line_scores=z)
    pred["adaptive"] = state.stats()
    return pred
