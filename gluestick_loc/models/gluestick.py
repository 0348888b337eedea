"""GlueStick: joint point and line matching with a graph neural network (Pautrat et al., ICCV 2023).

Weight-compatible re-implementation of the authors' matcher: the parameter names and shapes are
exactly those of their state dict, so their checkpoint loads with ``strict=True``.

Conventions
-----------
* Node ``n`` of an image is a keypoint or a line junction; the junctions come first, so every
  ``lines_junc_idx`` value is ``< 2 * L``. Coordinates are pixels (x, y).
* Image sizes are ``(w, h)`` when given as a ``[B, 2]`` tensor, and a *shape* (last two entries
  ``(h, w)``) when given as a tuple / ``torch.Size`` (as the reference does).
* Descriptors are ``[B, D, N]`` at the interface (reference layout). Inside the fast inference
  path the network works on ``[B, N, D]`` rows so every 1x1 convolution is one GEMM.

Two execution paths compute the same function (``forward`` picks one):
* plain: the reference layout, module by module (``AttentionalGNN.forward``), one image at a
  time. Used whenever gradients are enabled or the model is in training mode (BatchNorm batch
  statistics are per image there, so the two images cannot share a BatchNorm call).
* fused (``GlueStick._gnn_fused``): inference only (eval mode and grad disabled, e.g. under
  ``torch.inference_mode()``). The nodes of both images are concatenated along the node axis
  (exact: eval BatchNorm and 1x1 convs act per node), BatchNorm is folded into the preceding
  convolution, the attention ``merge`` conv is folded into the first layer of the update MLP,
  q/k/v and the node half of that MLP are one GEMM, attention runs through
  ``scaled_dot_product_attention``, and the interleaved heads become contiguous by permuting
  weight rows once. Folded weights are cached and rebuilt when a parameter changes. Outputs
  agree with the plain path to float32 rounding (~1e-6 on log assignments).
"""

from __future__ import annotations

import copy
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

NUM_HEADS = 4  # hard-coded in the reference, not configurable
BN_EPS = 1e-5

DEFAULT_CONF: dict[str, Any] = {
    # keys and values of the reference default conf
    "name": None,
    "trainable": True,
    "freeze_batch_normalization": False,
    "input_dim": 256,
    "descriptor_dim": 256,
    "bottleneck_dim": None,
    "weights": None,
    "keypoint_encoder": [32, 64, 128, 256],
    "GNN_layers": ["self", "cross"] * 9,
    "num_line_iterations": 1,
    "line_attention": False,
    "filter_threshold": 0.2,
    "checkpointed": False,
    "skip_init": False,
    "inter_supervision": None,
    "loss": {
        "nll_weight": 1.0,
        "nll_balancing": 0.5,
        "reward_weight": 0.0,
        "bottleneck_l2_weight": 0.0,
        "dense_nll_weight": 0.0,
        "inter_supervision": [0.3, 0.6],
    },
    # additions of this project
    "allow_pickle": False,  # Python callers only (configs refuse it; CLIs: --allow-pickle): full unpickling
    "mixed_precision": None,  # None | "bf16": bf16 autocast for the GNN GEMMs (inference only)
    # 1x1 conv input_dim -> descriptor_dim before the GNN: None = only when the two differ (the
    # reference has none); True = always (training from init: nn uses it to rescale the input)
    "input_projection": None,
    # line matches: mutual and above this score; None = filter_threshold (the reference's one threshold)
    "line_filter_threshold": None,
}


# --------------------------------------------------------------------------------------------
# Checkpoint loading
# --------------------------------------------------------------------------------------------
def load_checkpoint(path: str | Path, allow_pickle: bool = False) -> dict[str, Tensor]:
    """Read a GlueStick checkpoint and return the matcher's state dict.

    Accepts the two layouts the reference loader accepts:
    * ``{'model': {..., 'matcher.<key>': tensor, ...}, ...}`` (training checkpoint, e.g.
      ``checkpoint_GlueStick_MD.tar``): keep the entries whose key contains ``'matcher.'`` and
      remove every ``'matcher.'`` and ``'module.'`` (DataParallel) from their keys;
    * anything else: the loaded object itself is the state dict.

    The file is read with ``weights_only=True``; ``allow_pickle=True`` permits full unpickling,
    which can run arbitrary code: only for files you trust.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"GlueStick checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=not allow_pickle)
    except pickle.UnpicklingError as err:
        if allow_pickle:
            raise ValueError(f"{path} is not a readable torch checkpoint: {err}") from err
        raise ValueError(
            f"{path} could not be loaded with torch.load(weights_only=True): it contains objects "
            f"other than tensors and plain containers (e.g. a config or optimizer state), or it is "
            f"not a torch file. If you trust this file, run the command with --allow-pickle (or call "
            f"load_checkpoint(..., allow_pickle=True)) to unpickle it fully. Original error: {str(err)[:300]}"
        ) from err
    except (EOFError, RuntimeError, OSError) as err:  # empty, truncated or not a torch file
        reason = "empty file" if path.stat().st_size == 0 else str(err).split(". ")[0]
        raise ValueError(f"{path} is not a readable torch checkpoint (truncated or corrupt?): {reason}") from None
    if isinstance(obj, dict) and "model" in obj:
        model = obj["model"]
        if not isinstance(model, dict):
            raise ValueError(f"{path}: 'model' entry is a {type(model).__name__}, not a state dict")
        state = {k.replace("matcher.", ""): v for k, v in model.items() if "matcher." in k}
        state = {k.replace("module.", ""): v for k, v in state.items()}
    elif isinstance(obj, dict):
        state = obj
    else:
        raise ValueError(f"{path} holds a {type(obj).__name__}, not a state dict")
    return state


def check_state_dict(model: nn.Module, state: dict[str, Any], source: str = "state dict") -> None:
    """Raise ValueError if ``state`` does not fit ``model`` exactly (keys and shapes)."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    mismatched = [
        f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(expected[k].shape)}"
        for k, v in state.items()
        if k in expected and (not isinstance(v, Tensor) or v.shape != expected[k].shape)
    ]
    if not (missing or unexpected or mismatched):
        return
    lines = [f"{source} does not fit the configured GlueStick model."]
    for title, items in (("missing keys", missing), ("unexpected keys", unexpected),
                         ("shape mismatches", mismatched)):
        if items:
            more = f" (+{len(items) - 10} more)" if len(items) > 10 else ""
            lines.append(f"  {len(items)} {title}: {', '.join(items[:10])}{more}")
    hint = ""
    if isinstance(state.get("final_proj.weight"), Tensor):
        n_layers = len({k.split(".")[2] for k in state if k.startswith("gnn.layers.")})
        hint = (f" The checkpoint looks like descriptor_dim={state['final_proj.weight'].shape[0]} "
                f"with {n_layers} GNN layers.")
    if any(k.startswith("input_proj.") for k in missing + unexpected):
        hint += (" The checkpoint " + ("has" if "input_proj.weight" in state else "has no")
                 + " input projection: set input_projection accordingly.")
    lines.append(
        "  Is the config right for these weights (descriptor_dim, input_dim, input_projection, "
        "keypoint_encoder, GNN_layers)? Is this a GlueStick matcher checkpoint at all?" + hint
    )
    raise ValueError("\n".join(lines))


# --------------------------------------------------------------------------------------------
# Small helpers (reference semantics)
# --------------------------------------------------------------------------------------------
def MLP(channels: list[int]) -> nn.Sequential:
    """Conv1d(k=1)/BatchNorm1d/ReLU triples, last Conv1d alone (Sequential indices step by 3)."""
    layers: list[nn.Module] = []
    for i in range(1, len(channels)):
        layers.append(nn.Conv1d(channels[i - 1], channels[i], kernel_size=1, bias=True))
        if i < len(channels) - 1:
            layers.append(nn.BatchNorm1d(channels[i], eps=BN_EPS))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def image_size_wh(data: dict[str, Any], i: int, ref: Tensor) -> Tensor:
    """[B, 2] (w, h) size of image ``i`` from ``image_size{i}`` or ``image{i}`` (see module doc)."""
    size = data.get(f"image_size{i}")
    if size is None:
        if f"image{i}" not in data:
            raise KeyError(f"GlueStick needs 'image_size{i}' or 'image{i}'")
        size = data[f"image{i}"].shape
    if isinstance(size, (tuple, list)):  # a shape: (..., h, w); torch.Size is a tuple
        h, w = size[-2:]
        return ref.new_tensor([[w, h]]).expand(ref.shape[0], 2)
    return size.to(ref).reshape(-1, 2)


def normalize_keypoints(kpts: Tensor, size: Tensor) -> Tensor:
    """[B, N, 2] pixels -> centred at (w/2, h/2) and divided by 0.7 * max(w, h) (same for x, y)."""
    c = size / 2
    f = size.max(1, keepdim=True).values * 0.7
    out = (kpts - c[:, None, :]) / f[:, None, :]
    if out.numel() and not (out.abs() <= 1).all():
        raise ValueError("GlueStick: keypoints or line endpoints lie far outside the image size given")
    return out


def endpoint_inputs(lines: Tensor, line_scores: Tensor) -> Tensor:
    """[B, L, 2, 2] normalised endpoints, [B, L] scores -> [B, 5, 2L] endpoint-encoder input.

    Endpoints are flattened line-major (l0e0, l0e1, l1e0, ...); channels are
    (x, y, dx, dy, s) with (dx, dy) = other endpoint - this endpoint.
    Quirk kept from the reference: s is the [B, L] scores TILED twice (endpoint k gets the score
    of line k mod L), not each line's score repeated for its two endpoints.
    """
    b, n_lines = lines.shape[:2]
    offset = (lines[:, :, 1] - lines[:, :, 0]).unsqueeze(2)  # [B, L, 1, 2]
    offset = torch.cat([offset, -offset], 2).reshape(b, 2 * n_lines, 2)  # [B, 2L, 2]
    s = line_scores.repeat(1, 2)  # [B, 2L], tiled (quirk)
    return torch.cat([lines.flatten(1, 2), offset, s[..., None]], 2).transpose(1, 2)


def log_double_softmax(scores: Tensor, bin_score: Tensor) -> Tensor:
    """[B, M, N] similarities, scalar dustbin -> [B, M+1, N+1] log assignment.

    Inner block: mean of the row- and column-log-softmax (the log of the geometric mean of the
    two softmaxes, no Sinkhorn); last column = row dustbin, last row = column dustbin, corner 0.
    """
    b, m, n = scores.shape
    z = bin_score.to(scores)
    rows = F.log_softmax(torch.cat([scores, z.expand(b, m, 1)], 2), 2)  # [B, M, N+1]
    cols = F.log_softmax(torch.cat([scores, z.expand(b, 1, n)], 1), 1)  # [B, M+1, N]
    out = scores.new_zeros(b, m + 1, n + 1)
    out[:, :m, :n] = (rows[:, :, :n] + cols[:, :m, :]) / 2
    out[:, :m, n] = rows[:, :, n]
    out[:, m, :n] = cols[:, m, :]
    return out


def mutual_matches(log_assignment: Tensor, threshold: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Mutual nearest neighbours on the inner block of a [B, M+1, N+1] log assignment.

    Returns matches0 [B, M], matches1 [B, N] (-1 = none), scores0 [B, M], scores1 [B, N].
    Scores are exp(log-assignment) for mutual pairs, 0 otherwise (not zeroed by the threshold).
    """
    inner = log_assignment[:, :-1, :-1]
    max0, max1 = inner.max(2), inner.max(1)  # first index wins on exact ties, as torch.max
    m0, m1 = max0.indices, max1.indices
    mutual0 = torch.arange(m0.shape[1], device=m0.device)[None] == m1.gather(1, m0)
    mutual1 = torch.arange(m1.shape[1], device=m1.device)[None] == m0.gather(1, m1)
    zero = inner.new_tensor(0)
    scores0 = torch.where(mutual0, max0.values.exp(), zero)
    scores1 = torch.where(mutual1, scores0.gather(1, m1), zero)
    valid0 = mutual0 & (scores0 > threshold)
    valid1 = mutual1 & valid0.gather(1, m1)
    m0 = torch.where(valid0, m0, m0.new_tensor(-1))
    m1 = torch.where(valid1, m1, m1.new_tensor(-1))
    return m0, m1, scores0, scores1


def line_scores_from_nodes(t: Tensor, junc0: Tensor, junc1: Tensor) -> Tensor:
    """Node similarities T [B, 2L0, 2L1], junction indices [B, 2L_i] -> raw line scores [B, L0, L1].

    raw(a, b) = 0.5 * max(T[a0,b0] + T[a1,b1], T[a0,b1] + T[a1,b0]): order-agnostic endpoints.
    T is gathered after the product (as the reference), so lines sharing a junction pair get
    bit-identical rows and their exact ties resolve to the first index.
    """
    b = t.shape[0]
    bidx = torch.arange(b, device=t.device)[:, None, None]
    t = t[bidx, junc0[:, :, None], junc1[:, None, :]]  # [B, 2L0, 2L1]
    t = t.reshape(b, junc0.shape[1] // 2, 2, junc1.shape[1] // 2, 2)
    return 0.5 * torch.maximum(t[:, :, 0, :, 0] + t[:, :, 1, :, 1], t[:, :, 0, :, 1] + t[:, :, 1, :, 0])


# --------------------------------------------------------------------------------------------
# Modules (names mirror the reference state dict; forward = plain reference-layout path)
# --------------------------------------------------------------------------------------------
class KeypointEncoder(nn.Module):
    """[x, y, score] per node -> D channels. MLP [3, *layers, D]."""

    def __init__(self, dim: int, layers: list[int]):
        super().__init__()
        self.encoder = MLP([3, *layers, dim])
        nn.init.constant_(self.encoder[-1].bias, 0.0)

    def forward(self, kpts: Tensor, scores: Tensor) -> Tensor:  # [B,N,2], [B,N] -> [B,D,N]
        return self.encoder(torch.cat([kpts.transpose(1, 2), scores[:, None]], 1))


class EndPtEncoder(nn.Module):
    """[x, y, dx, dy, s] per line endpoint -> D channels. MLP [5, *layers, D]."""

    def __init__(self, dim: int, layers: list[int]):
        super().__init__()
        self.encoder = MLP([5, *layers, dim])
        nn.init.constant_(self.encoder[-1].bias, 0.0)

    def forward(self, lines: Tensor, scores: Tensor) -> Tensor:  # [B,L,2,2], [B,L] -> [B,D,2L]
        return self.encoder(endpoint_inputs(lines, scores))


class MultiHeadedAttention(nn.Module):
    """Reference attention: heads are INTERLEAVED, channel c -> (head c % 4, dim c // 4)."""

    def __init__(self, num_heads: int, dim: int):
        super().__init__()
        self.h, self.dim = num_heads, dim // num_heads
        self.merge = nn.Conv1d(dim, dim, kernel_size=1)
        self.proj = nn.ModuleList([copy.deepcopy(self.merge) for _ in range(3)])

    def forward(self, query: Tensor, key: Tensor, value: Tensor) -> Tensor:  # [B,D,N] -> [B,D,N]
        b = query.shape[0]
        # [B, D, N] -> view [B, d, h, N] -> [B, h, N, d]
        q, k, v = (p(x).view(b, self.dim, self.h, -1).permute(0, 2, 3, 1)
                   for p, x in zip(self.proj, (query, key, value)))
        msg = F.scaled_dot_product_attention(q, k, v)  # scale 1/sqrt(d), softmax over sources
        return self.merge(msg.permute(0, 3, 1, 2).reshape(b, self.dim * self.h, -1))


class AttentionalPropagation(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.attn = MultiHeadedAttention(num_heads, dim)
        self.mlp = MLP([2 * dim, 2 * dim, dim])
        nn.init.constant_(self.mlp[-1].bias, 0.0)

    def forward(self, x: Tensor, source: Tensor) -> Tensor:  # -> delta [B, D, N]
        return self.mlp(torch.cat([x, self.attn(x, source, source)], 1))


class GNNLayer(nn.Module):
    def __init__(self, dim: int, layer_type: str):
        super().__init__()
        if layer_type not in ("self", "cross"):
            raise ValueError(f"GNN layer type must be 'self' or 'cross', got {layer_type!r}")
        self.type = layer_type
        self.update = AttentionalPropagation(dim, NUM_HEADS)

    def forward(self, desc0: Tensor, desc1: Tensor) -> tuple[Tensor, Tensor]:
        src0, src1 = (desc1, desc0) if self.type == "cross" else (desc0, desc1)
        # both deltas from the descriptors before either update
        delta0, delta1 = self.update(desc0, src0), self.update(desc1, src1)
        return desc0 + delta0, desc1 + delta1


class LineLayer(nn.Module):
    """Line message passing: MLP [3D, 2D, D] on (this node, other endpoint's node, edge encoding)."""

    def __init__(self, dim: int, line_attention: bool = False):
        super().__init__()
        if line_attention:
            raise NotImplementedError("line_attention=True is not supported (reference default: False)")
        self.dim = dim
        self.mlp = MLP([3 * dim, 2 * dim, dim])

    def forward(self, desc: Tensor, line_enc: Tensor, junc: Tensor) -> Tensor:
        """desc [B, D, N], line_enc [B, D, 2L], junc [B, 2L] -> updated desc [B, D, N]."""
        b = desc.shape[0]
        idx = junc[:, None].expand(b, self.dim, -1)
        this = desc.gather(2, idx)  # [B, D, 2L]
        other = this.reshape(b, self.dim, -1, 2).flip(-1).flatten(2)  # the line's other endpoint
        message = self.mlp(torch.cat([this, other, line_enc], 1))
        # mean of the messages pointing to each node; nodes without lines get 0
        update = torch.zeros_like(desc).scatter_reduce_(2, idx, message, "mean", include_self=False)
        return desc + update


class AttentionalGNN(nn.Module):
    def __init__(self, dim: int, layer_types: list[str], num_line_iterations: int = 1,
                 line_attention: bool = False):
        super().__init__()
        self.layers = nn.ModuleList([GNNLayer(dim, t) for t in layer_types])
        self.line_layers = nn.ModuleList(
            [LineLayer(dim, line_attention) for _ in range(len(layer_types) // 2)])
        self.num_line_iterations = num_line_iterations

    def forward(self, desc0, desc1, line_enc0, line_enc1, junc0, junc1):
        with_lines = junc0.shape[1] > 0 and junc1.shape[1] > 0
        for i, layer in enumerate(self.layers):
            desc0, desc1 = layer(desc0, desc1)
            if layer.type == "self" and with_lines:  # after every self layer, before the cross layer
                line_layer = self.line_layers[i // 2]
                for _ in range(self.num_line_iterations):
                    desc0, desc1 = (line_layer(desc0, line_enc0, junc0),
                                    line_layer(desc1, line_enc1, junc1))
        return desc0, desc1


# --------------------------------------------------------------------------------------------
# Fused inference weights
# --------------------------------------------------------------------------------------------
def _bn_fold(bn: nn.BatchNorm1d) -> tuple[Tensor, Tensor]:
    """Eval BatchNorm as y = s * x + t."""
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return s, bn.bias - bn.running_mean * s


def _w(conv: nn.Conv1d) -> Tensor:
    return conv.weight[..., 0]  # [out, in, 1] -> [out, in]


def _conv_rows(conv: nn.Conv1d, x: Tensor) -> Tensor:
    """A 1x1 Conv1d applied to rows: [B, N, C_in] -> [B, N, C_out]."""
    return F.linear(x, _w(conv), conv.bias)


def _mlp_rows(mlp: nn.Sequential, x: Tensor) -> Tensor:
    """An eval-mode Conv1d/BatchNorm1d/ReLU MLP applied to rows [B, N, C_in] -> [B, N, C_out]."""
    for layer in mlp:
        if isinstance(layer, nn.Conv1d):
            x = _conv_rows(layer, x)
        elif isinstance(layer, nn.BatchNorm1d):
            s, t = _bn_fold(layer)
            x = torch.addcmul(t, x, s)
        else:
            x = layer(x)
    return x


def _head_major(dim: int, heads: int, device) -> Tensor:
    """perm such that new channel h * d + j is reference channel j * heads + h."""
    d = dim // heads
    return torch.arange(dim, device=device).view(d, heads).t().reshape(-1)


def _fuse_gnn_layer(layer: GNNLayer) -> dict[str, Tensor]:
    attn, mlp = layer.update.attn, layer.update.mlp
    dim = attn.merge.weight.shape[0]
    perm = _head_major(dim, attn.h, attn.merge.weight.device)
    s, t = _bn_fold(mlp[1])
    w1 = _w(mlp[0]) * s[:, None]  # [2D, 2D], BN folded
    w1x, w1m = w1[:, :dim], w1[:, dim:]
    w_qkv = torch.cat([_w(p)[perm] for p in attn.proj])  # [3D, D], heads now contiguous
    b_qkv = torch.cat([p.bias[perm] for p in attn.proj])
    b1 = mlp[0].bias * s + t + w1m @ attn.merge.bias
    return {
        "w_in": torch.cat([w_qkv, w1x]),  # [3D + 2D, D]: q, k, v and the node half of the MLP
        "b_in": torch.cat([b_qkv, b1]),
        "w_msg": w1m @ _w(attn.merge)[:, perm],  # [2D, D]: merge folded into the MLP
        "w2": _w(mlp[3]),
        "b2": mlp[3].bias,
    }


def _fuse_line_layer(layer: LineLayer) -> dict[str, Tensor]:
    dim, mlp = layer.dim, layer.mlp
    s, t = _bn_fold(mlp[1])
    w1 = _w(mlp[0]) * s[:, None]  # [2D, 3D]
    return {
        "w_nodes": w1[:, : 2 * dim],  # on [this ; other] node descriptors
        "w_enc": w1[:, 2 * dim:],  # on the edge encoding
        "b1": mlp[0].bias * s + t,
        "w2": _w(mlp[3]),
        "b2": mlp[3].bias,
    }


# --------------------------------------------------------------------------------------------
# The matcher network
# --------------------------------------------------------------------------------------------
class GlueStick(nn.Module):
    """GlueStick matcher. ``forward(data) -> pred`` with the reference keys (see MANIFEST).

    Inputs (image i in {0, 1}): keypoints{i} [B,N_i,2], keypoint_scores{i} [B,N_i],
    descriptors{i} [B,input_dim,N_i], lines{i} [B,L_i,2,2], lines_junc_idx{i} [B,L_i,2] int64,
    line_scores{i} [B,L_i], image_size{i} [B,2] (w,h) tensor or image{i}.
    Outputs: log_assignment [B,N0+1,N1+1], matches0/1, match_scores0/1, line_log_assignment
    [B,L0+1,L1+1], line_matches0/1, line_match_scores0/1, raw_line_scores [B,L0,L1]
    (edge cases: see ``_empty_prediction`` and ``_match``).

    ``conf`` (dict or OmegaConf) is merged over ``default_conf``; ``weights`` (a path) loads a
    checkpoint at construction, ``weights: None`` keeps the random init. The model is returned
    in eval mode (BatchNorm running statistics); call ``.train()`` to train it.
    """

    default_conf = DEFAULT_CONF

    def __init__(self, conf: dict[str, Any] | None = None):
        super().__init__()
        self.conf = conf = merge_conf(self.default_conf, conf)
        dim = conf["descriptor_dim"]
        if conf["bottleneck_dim"] is not None:
            raise NotImplementedError("bottleneck_dim is not supported (reference default: None)")
        if conf["mixed_precision"] not in (None, "bf16"):
            raise ValueError(f"mixed_precision must be None or 'bf16', got {conf['mixed_precision']!r}")
        if conf["input_projection"] is False and conf["input_dim"] != dim:
            raise ValueError("input_projection: false needs input_dim == descriptor_dim")
        if conf["input_dim"] != dim or conf["input_projection"]:
            self.input_proj = nn.Conv1d(conf["input_dim"], dim, kernel_size=1)
            nn.init.constant_(self.input_proj.bias, 0.0)
        self.kenc = KeypointEncoder(dim, conf["keypoint_encoder"])
        self.lenc = EndPtEncoder(dim, conf["keypoint_encoder"])
        self.gnn = AttentionalGNN(dim, list(conf["GNN_layers"]), conf["num_line_iterations"],
                                  conf["line_attention"])
        self.final_proj = nn.Conv1d(dim, dim, kernel_size=1)
        nn.init.constant_(self.final_proj.bias, 0.0)
        nn.init.orthogonal_(self.final_proj.weight, gain=1)
        self.final_line_proj = nn.Conv1d(dim, dim, kernel_size=1)
        nn.init.constant_(self.final_line_proj.bias, 0.0)
        nn.init.orthogonal_(self.final_line_proj.weight, gain=1)
        self.bin_score = nn.Parameter(torch.tensor(1.0))
        self.line_bin_score = nn.Parameter(torch.tensor(1.0))
        self._fused: tuple[tuple, dict] | None = None
        if conf["weights"] is not None:
            self.load_weights(conf["weights"])
        self.eval()

    def load_weights(self, path: str | Path) -> None:
        """Load a checkpoint (either on-disk layout) with strict key and shape checking."""
        from ..cli import pickle_allowed  # configs cannot allow it, only a command-line flag

        state = load_checkpoint(path, allow_pickle=bool(self.conf["allow_pickle"]) or pickle_allowed())
        check_state_dict(self, state, source=f"Checkpoint {path}")
        self.load_state_dict(state, strict=True)

    # ---------------------------------------------------------------------------------------
    def forward(self, data: dict[str, Tensor]) -> dict[str, Tensor]:
        kpts0, kpts1 = data["keypoints0"], data["keypoints1"]
        b, n0, n1 = kpts0.shape[0], kpts0.shape[1], kpts1.shape[1]
        n_lines0, n_lines1 = data["lines0"].shape[1], data["lines1"].shape[1]
        if n0 == 0 or n1 == 0:
            return self._empty_prediction(b, n0, n1, n_lines0, n_lines1, kpts0.device)
        for i, (n, n_lines) in enumerate(((n0, n_lines0), (n1, n_lines1))):
            junc, top = data[f"lines_junc_idx{i}"], min(n, 2 * n_lines)
            if n_lines and (junc.min() < 0 or junc.max() >= top):
                raise ValueError(f"lines_junc_idx{i} must lie in [0, min(num_nodes, 2 * num_lines)) = "
                                 f"[0, {top}): the junction nodes come first")

        size0 = image_size_wh(data, 0, kpts0)
        size1 = image_size_wh(data, 1, kpts1)
        kpts0, kpts1 = normalize_keypoints(kpts0, size0), normalize_keypoints(kpts1, size1)
        with_lines = n_lines0 > 0 and n_lines1 > 0
        if with_lines:
            lines0 = normalize_keypoints(data["lines0"].flatten(1, 2), size0).reshape(b, n_lines0, 2, 2)
            lines1 = normalize_keypoints(data["lines1"].flatten(1, 2), size1).reshape(b, n_lines1, 2, 2)
        junc0 = data["lines_junc_idx0"].flatten(1, 2)  # [B, 2L0]
        junc1 = data["lines_junc_idx1"].flatten(1, 2)

        desc0, desc1 = data["descriptors0"], data["descriptors1"]
        if hasattr(self, "input_proj"):
            desc0, desc1 = self.input_proj(desc0), self.input_proj(desc1)

        if not self.training and not torch.is_grad_enabled():
            # Inference: both images' nodes as one [B, N0+N1, C] row matrix, so every per-node op
            # (1x1 conv, eval BatchNorm) runs once. The endpoint inputs are built per image so the
            # score tiling quirk stays per image.
            desc = torch.cat([desc0, desc1], 2).transpose(1, 2)  # [B, N, D]
            kin = torch.cat([torch.cat([kpts0, kpts1], 1),
                             torch.cat([data["keypoint_scores0"], data["keypoint_scores1"]], 1)[..., None]], 2)
            x = desc + _mlp_rows(self.kenc.encoder, kin)  # [B, N, D]
            lenc = None
            if with_lines:
                ein = torch.cat([endpoint_inputs(lines0, data["line_scores0"]),
                                 endpoint_inputs(lines1, data["line_scores1"])], 2)  # [B, 5, E]
                lenc = _mlp_rows(self.lenc.encoder, ein.transpose(1, 2))  # [B, E, D], E = 2L0 + 2L1
            x = self._gnn_fused(x, n0, lenc, junc0, junc1)
            rows0, rows1 = x[:, :n0], x[:, n0:]
        else:
            desc0 = desc0 + self.kenc(kpts0, data["keypoint_scores0"])
            desc1 = desc1 + self.kenc(kpts1, data["keypoint_scores1"])
            dim = self.conf["descriptor_dim"]
            if with_lines:
                line_enc0 = self.lenc(lines0, data["line_scores0"])
                line_enc1 = self.lenc(lines1, data["line_scores1"])
            else:
                line_enc0 = desc0.new_zeros(b, dim, 2 * n_lines0)
                line_enc1 = desc1.new_zeros(b, dim, 2 * n_lines1)
            desc0, desc1 = self.gnn(desc0, desc1, line_enc0, line_enc1, junc0, junc1)
            rows0, rows1 = desc0.transpose(1, 2), desc1.transpose(1, 2)
        return self._match(rows0, rows1, junc0, junc1, with_lines)

    # ---------------------------------------------------------------------------------------
    def _fused_weights(self, dtype: torch.dtype) -> dict[str, Any]:
        """Inference weights derived from the parameters, cached until a parameter changes."""
        tensors = [*self.gnn.parameters(), *self.gnn.buffers()]
        # inference tensors (a model built under torch.inference_mode) have no version counter
        key = (dtype, *((t.data_ptr(), -1 if t.is_inference() else t._version, t.dtype) for t in tensors))
        if self._fused is None or self._fused[0] != key:
            with torch.no_grad():
                lines = [_fuse_line_layer(l) for l in self.gnn.line_layers]
                fused = {
                    "layers": [_fuse_gnn_layer(l) for l in self.gnn.layers],
                    "lines": lines,
                    # the edge encodings are fixed across layers: one GEMM for every line layer
                    "w_enc": torch.cat([f["w_enc"] for f in lines]) if lines else None,
                    "b_enc": torch.cat([f["b1"] for f in lines]) if lines else None,
                }
                cast = lambda t: t.to(dtype) if isinstance(t, Tensor) else t  # noqa: E731
                fused = {k: [{kk: cast(vv) for kk, vv in d.items()} for d in v] if isinstance(v, list)
                         else cast(v) for k, v in fused.items()}
            self._fused = (key, fused)
        return self._fused[1]

    def _gnn_fused(self, x: Tensor, n0: int, lenc: Tensor | None, junc0: Tensor,
                   junc1: Tensor) -> Tensor:
        """x [B, N0+N1, D] (image 0 nodes, then image 1), lenc [B, 2L0+2L1, D] or None -> [B, N, D].

        With ``mixed_precision: bf16`` the GEMMs and attention run in bfloat16 while the residual
        stream x stays float32.
        """
        dt = torch.bfloat16 if self.conf["mixed_precision"] == "bf16" else x.dtype
        w = self._fused_weights(dt)
        b, n, dim = x.shape
        heads, d = NUM_HEADS, dim // NUM_HEADS
        if lenc is not None:
            junc = torch.cat([junc0, junc1 + n0], 1)  # [B, E] endpoint -> node in the joint node axis
            pair = torch.stack([junc, junc.view(b, -1, 2).flip(-1).reshape(b, -1)], -1)  # [B, E, 2]
            bidx = torch.arange(b, device=x.device)[:, None, None]
            idx = junc[..., None].expand(b, junc.shape[1], dim)
            count = x.new_zeros(b, n).scatter_add_(1, junc, x.new_ones(junc.shape))
            inv_count = count.gather(1, junc).reciprocal()[..., None]  # [B, E, 1]
            enc = F.linear(lenc.to(dt), w["w_enc"], w["b_enc"])  # [B, E, n_line_layers * 2D]
            enc = enc.reshape(-1, enc.shape[-1]).chunk(len(w["lines"]), -1)  # per layer [B*E, 2D]
        img0, img1 = slice(0, n0), slice(n0, n)
        for i, (layer, lw) in enumerate(zip(self.gnn.layers, w["layers"])):
            y = F.linear(x.to(dt), lw["w_in"], lw["b_in"])  # [B, N, 5D]
            q, k, v, x_part = y.split([dim, dim, dim, 2 * dim], -1)
            q, k, v = (t.view(b, n, heads, d).transpose(1, 2) for t in (q, k, v))  # [B, h, N, d]
            src0, src1 = (img1, img0) if layer.type == "cross" else (img0, img1)
            msg0 = F.scaled_dot_product_attention(q[:, :, img0], k[:, :, src0], v[:, :, src0])
            msg1 = F.scaled_dot_product_attention(q[:, :, img1], k[:, :, src1], v[:, :, src1])
            msg = torch.cat([msg0.transpose(1, 2), msg1.transpose(1, 2)], 1)  # [B, N, h, d], head-major
            hidden = torch.relu_(torch.addmm(x_part.reshape(b * n, 2 * dim), msg.view(b * n, dim),
                                             lw["w_msg"].t()))  # [B*N, 2D]: BN(W1 [x ; merge(msg)])
            # both images' deltas come from the same x: the cross layer's "before update" rule holds
            x = x + F.linear(hidden, lw["w2"], lw["b2"]).view(b, n, dim)
            if layer.type == "self" and lenc is not None:
                ll = w["lines"][i // 2]
                for _ in range(self.conf["num_line_iterations"]):
                    nodes = x[bidx, pair].to(dt).view(-1, 2 * dim)  # [B*E, 2D]: [this ; other end]
                    hidden = torch.relu_(torch.addmm(enc[i // 2], nodes, ll["w_nodes"].t()))
                    msg = F.linear(hidden, ll["w2"], ll["b2"]).view(b, -1, dim)  # [B, E, D]
                    # mean over the endpoints pointing at each node; untouched nodes get 0
                    x = x.scatter_add(1, idx, msg.to(x.dtype) * inv_count)
        return x

    def _match(self, rows0: Tensor, rows1: Tensor, junc0: Tensor, junc1: Tensor,
               with_lines: bool) -> dict[str, Tensor]:
        """Final GNN descriptors as rows [B, N_i, D] -> point and line assignments.

        Always float32, also inside a bf16 autocast region (training): the similarities feed the
        dual-softmax, whose logits (up to ~30) bf16 would round by ~0.1.
        """
        with torch.autocast(rows0.device.type, enabled=False):
            return self._match_fp32(rows0.float(), rows1.float(), junc0, junc1, with_lines)

    def _match_fp32(self, rows0: Tensor, rows1: Tensor, junc0: Tensor, junc1: Tensor,
                    with_lines: bool) -> dict[str, Tensor]:
        dim, thr = self.conf["descriptor_dim"], self.conf["filter_threshold"]
        b, n_lines0, n_lines1 = rows0.shape[0], junc0.shape[1] // 2, junc1.shape[1] // 2
        m0, m1 = _conv_rows(self.final_proj, rows0), _conv_rows(self.final_proj, rows1)
        scores = m0 @ m1.transpose(1, 2) / dim**0.5  # [B, N0, N1]
        log_assignment = log_double_softmax(scores, self.bin_score)
        pred = {"log_assignment": log_assignment}
        pred["matches0"], pred["matches1"], pred["match_scores0"], pred["match_scores1"] = \
            mutual_matches(log_assignment, thr)
        if with_lines:
            # a different projection, on the junction nodes only (rows 0 .. 2L_i - 1)
            l0 = _conv_rows(self.final_line_proj, rows0[:, : 2 * n_lines0])
            l1 = _conv_rows(self.final_line_proj, rows1[:, : 2 * n_lines1])
            t = l0 @ l1.transpose(1, 2) / dim**0.5  # [B, 2L0, 2L1] node similarities
            raw = line_scores_from_nodes(t, junc0, junc1)
            line_log_assignment = log_double_softmax(raw, self.line_bin_score)
            line_thr = self.conf["line_filter_threshold"]
            lm0, lm1, ls0, ls1 = mutual_matches(line_log_assignment, thr if line_thr is None else line_thr)
        else:  # one image without lines: no dustbins, nothing matched
            raw = line_log_assignment = rows0.new_zeros(b, n_lines0, n_lines1)
            lm0, lm1 = junc0.new_full((b, n_lines0), -1), junc0.new_full((b, n_lines1), -1)
            ls0, ls1 = rows0.new_zeros(b, n_lines0), rows0.new_zeros(b, n_lines1)
        pred.update(line_log_assignment=line_log_assignment, line_matches0=lm0, line_matches1=lm1,
                    line_match_scores0=ls0, line_match_scores1=ls1, raw_line_scores=raw)
        return pred

    @staticmethod
    def _empty_prediction(b: int, n0: int, n1: int, n_lines0: int, n_lines1: int,
                          device: torch.device) -> dict[str, Tensor]:
        """Early return when one image has no nodes (reference behaviour, quirks included)."""
        long = {"dtype": torch.int64, "device": device}
        flt = {"dtype": torch.float32, "device": device}
        return {
            "log_assignment": torch.zeros(b, n0, n1, **flt),  # no dustbins
            "matches0": torch.full((b, n0), -1, **long),
            "matches1": torch.full((b, n1), -1, **long),
            "match_scores0": torch.zeros(b, n0, **flt),
            "match_scores1": torch.zeros(b, n1, **flt),
            "line_log_assignment": torch.zeros(b, n_lines0, n_lines1, **flt),
            "line_matches0": torch.full((b, n_lines0), -1, **long),
            "line_matches1": torch.full((b, n_lines1), -1, **long),
            "line_match_scores0": torch.zeros(b, n_lines0, **flt),
            "line_match_scores1": torch.zeros(b, n1, **flt),  # quirk: node count, not line count
            # no raw_line_scores in this branch (as the reference)
        }


def merge_conf(defaults: dict[str, Any], conf: Any) -> dict[str, Any]:
    """Deep-merge a dict / OmegaConf ``conf`` over ``defaults``; unknown keys are an error."""
    if conf is None:
        conf = {}
    elif not isinstance(conf, dict):
        from omegaconf import OmegaConf

        conf = OmegaConf.to_container(conf, resolve=True)
    out = copy.deepcopy(defaults)
    for k, v in conf.items():
        if k not in out:
            raise ValueError(f"Unknown GlueStick conf key {k!r}; known keys: {sorted(out)}")
        out[k] = merge_conf(out[k], v) if isinstance(out[k], dict) and v is not None else copy.deepcopy(v)
    return out


# --------------------------------------------------------------------------------------------
# Matcher protocol wrapper (numpy FeatureDict in, MatchDict out)
# --------------------------------------------------------------------------------------------
class GlueStickMatcher:
    """``GlueStickMatcher(conf)(feats0, feats1) -> MatchDict`` for one image pair (batch 1).

    conf: every GlueStick key plus ``device`` ('cpu' | 'cuda' | 'auto') and
    ``allow_random_weights`` (False: ``weights: None`` means "find the released checkpoint"
    via ``gluestick_loc.weights``; True: keep the random init, for tests and training) and
    ``min_point_matches`` (0: off; k: a pair with fewer than k point matches returns no point
    and no line match, the abstention rule of the shipped configuration).

    FeatureDict fields used: keypoints (N,2), scores (N,), descriptors (D,N), image_size (W,H),
    lines (L,2,2), line_scores (L,), lines_junc_idx (L,2) (the line fields may be absent: no lines).
    Returns matches0/1, matching_scores0/1, line_matches0/1, line_matching_scores0/1 and
    raw_line_scores (L0, L1). Unlike the network's early return, line_matching_scores1 always
    has one entry per image-1 line.
    """

    default_conf: dict[str, Any] = {**DEFAULT_CONF, "device": "auto", "allow_random_weights": False,
                                    "min_point_matches": 0}

    def __init__(self, conf: dict[str, Any] | None = None):
        conf = merge_conf(self.default_conf, conf)
        device = conf.pop("device")
        allow_random = conf.pop("allow_random_weights")
        # minimum support: a pair with fewer point matches than this gets no match at all (as
        # nn_endpoints' min_point_matches; 0 = off, the reference behaviour)
        self.min_point_matches = int(conf.pop("min_point_matches") or 0)
        if conf["weights"] is not None or not allow_random:
            from gluestick_loc.weights import resolve_weights

            # an explicit path is checked too (relative ones also against the project root)
            conf["weights"] = str(resolve_weights("gluestick_md", conf["weights"]))
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.conf = {**conf, "device": device, "allow_random_weights": allow_random,
                     "min_point_matches": self.min_point_matches}
        self.device = torch.device(device)
        self.model = GlueStick(conf).eval().to(self.device)

    def _to_batch(self, feats: dict[str, Any], i: int) -> dict[str, Tensor]:
        for key in ("keypoints", "scores", "descriptors", "image_size"):
            if key not in feats:
                raise KeyError(f"FeatureDict of image {i} lacks {key!r}")
        kpts = np.asarray(feats["keypoints"], np.float32).reshape(-1, 2)
        n = len(kpts)
        desc = np.asarray(feats["descriptors"], np.float32)
        dim = self.model.conf["input_dim"]
        if desc.shape != (dim, n):
            raise ValueError(f"FeatureDict of image {i}: descriptors must be (D={dim}, N={n}), got {desc.shape}")
        lines = np.asarray(feats.get("lines", np.zeros((0, 2, 2))), np.float32).reshape(-1, 2, 2)
        n_lines = len(lines)
        junc = np.asarray(feats.get("lines_junc_idx", np.zeros((0, 2))), np.int64).reshape(-1, 2)
        line_scores = np.asarray(feats.get("line_scores", np.zeros(0)), np.float32).reshape(-1)
        if len(junc) != n_lines or len(line_scores) != n_lines:
            raise ValueError(f"FeatureDict of image {i}: lines {lines.shape}, lines_junc_idx "
                             f"{junc.shape} and line_scores {line_scores.shape} disagree")
        if n_lines and (junc.min() < 0 or junc.max() >= min(n, 2 * n_lines)):
            raise ValueError(f"FeatureDict of image {i}: lines_junc_idx must index the first "
                             f"min(N, 2L) = {min(n, 2 * n_lines)} nodes (junctions first)")
        size = np.asarray(feats["image_size"], np.float32).reshape(2)

        def t(a):
            return torch.from_numpy(np.ascontiguousarray(a))[None].to(self.device)

        return {
            f"keypoints{i}": t(kpts),
            f"keypoint_scores{i}": t(np.asarray(feats["scores"], np.float32).reshape(n)),
            f"descriptors{i}": t(desc),
            f"lines{i}": t(lines),
            f"lines_junc_idx{i}": t(junc),
            f"line_scores{i}": t(line_scores),
            f"image_size{i}": t(size),  # (W, H): a tensor is read as a size
        }

    def __call__(self, feats0: dict[str, Any], feats1: dict[str, Any]) -> dict[str, Any]:
        data = {**self._to_batch(feats0, 0), **self._to_batch(feats1, 1)}
        with torch.inference_mode():
            pred = self.model(data)
        n_lines0, n_lines1 = data["lines0"].shape[1], data["lines1"].shape[1]

        def np_(key, dtype):
            return pred[key][0].cpu().numpy().astype(dtype)

        out = {
            "matches0": np_("matches0", "int64"),
            "matches1": np_("matches1", "int64"),
            "matching_scores0": np_("match_scores0", "float32"),
            "matching_scores1": np_("match_scores1", "float32"),
            "line_matches0": np_("line_matches0", "int64"),
            "line_matches1": np_("line_matches1", "int64"),
            "line_matching_scores0": np_("line_match_scores0", "float32"),
            "line_matching_scores1": np_("line_match_scores1", "float32"),
        }
        if "raw_line_scores" in pred:
            out["raw_line_scores"] = np_("raw_line_scores", "float32")
        else:  # early return (an image without nodes): no lines can match
            out["raw_line_scores"] = np.zeros((n_lines0, n_lines1), np.float32)
            out["line_matching_scores1"] = np.zeros(n_lines1, np.float32)
        if int((out["matches0"] >= 0).sum()) < self.min_point_matches:
            for k in ("matches0", "matches1", "line_matches0", "line_matches1"):
                out[k][:] = -1
            for k in ("matching_scores0", "matching_scores1", "line_matching_scores0", "line_matching_scores1"):
                out[k][:] = 0
        return out
