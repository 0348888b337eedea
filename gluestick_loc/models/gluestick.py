"""GlueStick: joint point and line matching with a graph neural network (Pautrat et al., ICCV 2023).

Weight-compatible re-implementation of the authors' matcher: the parameter names and shapes are
exactly those of their state dict, so their checkpoint loads with ``strict=True``.

Conventions
-----------
* Node ``n`` of an image is a keypoint or a line junction; the junctions come first, so every
  ``lines_junc_idx`` value is ``< 2 * L``. Coordinates are pixels (x, y).
* Image sizes are ``(w, h)`` when given as a ``[B, 2]`` tensor, and a *shape* (last two entries
  ``(h, w)``) when given as a tuple / ``torch.Size`` (as the reference does).
* Descriptors are ``[B, D, N]`` at the interface (reference layout). Inside, the network works
  on node *rows*: both images' nodes concatenated along one axis, ``[B, N0 + N1, D]`` (image 0
  first). Every 1x1 convolution is then one GEMM for both images (exact: 1x1 convs and eval
  BatchNorm act per node); attention and the training-mode BatchNorm statistics stay per image.

One definition, for training and inference. Each GNN layer runs the reference function in fewer
GEMMs (q/k/v with the node half of the update MLP, the merge conv folded into the MLP, heads
made contiguous by permuting weight rows; see ``AttentionalPropagation``), with weights derived
from the parameters: on every call while autograd records, else reused while the parameters
stay as they are (see ``DerivedWeights``).

Beside this file: checkpoint I/O (``gluestick_io``), bf16 probing (``precision``), padded
batches (``padding``), the numpy-facing matcher (``matcher.GlueStickMatcher``) and the
dual-softmax assignment, dense and over allowed pairs only for guided matching (``assignment``). Their names stay importable from here.
"""


from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# checkpoint I/O, bf16 probing and the assignment live beside the network; their names stay importable here
from .gluestick_io import check_state_dict, load_checkpoint
from .precision import native_bf16, resolve_mixed_precision  # noqa: F401
from .assignment import _masked, empty_prediction, log_double_softmax, masked_mutual_matches, mutual_matches  # noqa: F401
from .adaptive import AdaptiveConf, adaptive_forward, heads_for
from .padding import image_size_wh, padding_masks  # noqa: F401  (image_size_wh: also for callers)
from ..config import merge_options
from ..utils.moved import moved_name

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
    # None (fp32) | "bf16": the GNN's GEMMs and attention in bfloat16 (needs native bf16 on a
    # CPU) | "auto": bf16 where the device has native bf16, else fp32 (see resolve_mixed_precision)
    "mixed_precision": None,
    # 1x1 conv input_dim -> descriptor_dim before the GNN: None = only when the two differ (the
    # reference has none); True = always (training from init: nn uses it to rescale the input)
    "input_projection": None,
    # line matches: mutual and above this score; None = filter_threshold (the reference's one threshold)
    "line_filter_threshold": None,
    # adaptive depth / width and early abstention with confidence heads (models.adaptive); off: the
    # network as above, bit for bit
    "adaptive": AdaptiveConf().to_dict(),
}

# --------------------------------------------------------------------------------------------
# Small helpers (reference semantics)
# --------------------------------------------------------------------------------------------
def normalize_keypoints(kpts: Tensor, size: Tensor) -> Tensor:
    """[B, N, 2] pixels -> centred at (w/2, h/2) and divided by 0.7 * max(w, h) (same for x, y)."""
    c = size / 2
    f = size.max(1, keepdim=True).values * 0.7
    out = (kpts - c[:, None, :]) / f[:, None, :]
    if out.numel() and not (out.abs() <= 1).all():
        raise ValueError("GlueStick: keypoints or line endpoints lie far outside the image size given")
    return out


def endpoint_inputs(lines: Tensor, line_scores: Tensor, num_lines: Tensor | None = None) -> Tensor:
    """[B, L, 2, 2] normalised endpoints, [B, L] scores -> [B, 5, 2L] endpoint-encoder input.

    Endpoints are flattened line-major (l0e0, l0e1, l1e0, ...); channels are
    (x, y, dx, dy, s) with (dx, dy) = other endpoint - this endpoint.
    Quirk kept from the reference: s is the [B, L] scores TILED twice (endpoint k gets the score
    of line k mod L), not each line's score repeated for its two endpoints. In a padded batch
    ``num_lines`` [B] holds each pair's real L, so that the tiling is each pair's own.
    """
    b, n_lines = lines.shape[:2]
    offset = (lines[:, :, 1] - lines[:, :, 0]).unsqueeze(2)  # [B, L, 1, 2]
    offset = torch.cat([offset, -offset], 2).reshape(b, 2 * n_lines, 2)  # [B, 2L, 2]
    if num_lines is None:
        s = line_scores.repeat(1, 2)  # [B, 2L], tiled (quirk)
    else:
        k = torch.arange(2 * n_lines, device=lines.device)[None] % num_lines.clamp(min=1)[:, None]
        s = line_scores.gather(1, k)
    return torch.cat([lines.flatten(1, 2), offset, s[..., None]], 2).transpose(1, 2)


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
# Modules (names mirror the reference state dict; every forward works on node rows [B, M, C])
# --------------------------------------------------------------------------------------------
def conv_rows(conv: nn.Conv1d, x: Tensor) -> Tensor:
    """A 1x1 Conv1d applied to rows: [B, M, C_in] -> [B, M, C_out] (one GEMM)."""
    return F.linear(x, conv.weight[..., 0], conv.bias)


_conv_rows = conv_rows  # the name earlier versions used


def norm_rows(layer: nn.Module, x: Tensor, sizes: Sequence[int] | None = None,
              valid: Tensor | None = None) -> Tensor:
    """A BatchNorm1d on rows [B, M, C].

    In training mode the batch statistics are taken per image, as in the reference (which runs
    every MLP once per image): ``sizes`` splits the M rows into images, normalised one after the
    other so the running statistics see the same updates in the same order. ``valid`` [B, M]
    (a padded batch): the statistics see the real rows only; padded rows come out as 0.
    """
    if not isinstance(layer, nn.BatchNorm1d):
        return layer(x)
    b, m, c = x.shape
    if layer.training and valid is not None:
        splits = list(sizes) if sizes is not None else [m]
        outs = []
        for p, v in zip(x.split(splits, 1), valid.split(splits, 1)):
            outs.append(p.new_zeros(p.shape).index_put((v,), layer(p[v])))
        return torch.cat(outs, 1)
    if layer.training and sizes is not None and len(sizes) > 1:
        parts = x.split(list(sizes), 1)
        return torch.cat([layer(p.reshape(-1, c)).view(b, -1, c) for p in parts], 1)
    return layer(x.reshape(-1, c)).view(b, m, c)


class MLP(nn.Sequential):
    """Conv1d(k=1)/BatchNorm1d/ReLU triples, last Conv1d alone (Sequential indices step by 3).

    ``forward(x [B, M, C_in], sizes, valid) -> [B, M, C_out]`` on rows; ``sizes``, ``valid`` as
    in ``norm_rows``.
    """

    def __init__(self, channels: list[int]):
        layers: list[nn.Module] = []
        for i in range(1, len(channels)):
            layers.append(nn.Conv1d(channels[i - 1], channels[i], kernel_size=1, bias=True))
            if i < len(channels) - 1:
                layers.append(nn.BatchNorm1d(channels[i], eps=BN_EPS))
                layers.append(nn.ReLU())
        super().__init__(*layers)

    def forward(self, x: Tensor, sizes: Sequence[int] | None = None, valid: Tensor | None = None) -> Tensor:
        for layer in self:
            x = conv_rows(layer, x) if isinstance(layer, nn.Conv1d) else norm_rows(layer, x, sizes, valid)
        return x


class KeypointEncoder(nn.Module):
    """[x, y, score] per node -> D channels. MLP [3, *layers, D]."""

    def __init__(self, dim: int, layers: list[int]):
        super().__init__()
        self.encoder = MLP([3, *layers, dim])
        nn.init.constant_(self.encoder[-1].bias, 0.0)

    def forward(self, kpts: Sequence[Tensor], scores: Sequence[Tensor], valid: Tensor | None = None) -> Tensor:
        """Per image [B, N_i, 2] normalised keypoints and [B, N_i] scores -> rows [B, sum N_i, D].
        ``valid`` [B, sum N_i]: the real nodes of a padded batch."""
        x = torch.cat([torch.cat([k, s[..., None]], 2) for k, s in zip(kpts, scores)], 1)
        return self.encoder(x, [k.shape[1] for k in kpts], valid)


class EndPtEncoder(nn.Module):
    """[x, y, dx, dy, s] per line endpoint -> D channels. MLP [5, *layers, D]."""

    def __init__(self, dim: int, layers: list[int]):
        super().__init__()
        self.encoder = MLP([5, *layers, dim])
        nn.init.constant_(self.encoder[-1].bias, 0.0)

    def forward(self, lines: Sequence[Tensor], scores: Sequence[Tensor], valid: Tensor | None = None) -> Tensor:
        """Per image [B, L_i, 2, 2] normalised lines and [B, L_i] scores -> rows [B, sum 2L_i, D].

        The endpoint inputs are built per image, so the score tiling quirk stays per image.
        ``valid`` [B, sum 2L_i]: the real endpoints of a padded batch.
        """
        if valid is None:
            counts = [None] * len(lines)
        else:  # the real lines of each pair: half its real endpoints
            counts = [v.sum(1) // 2 for v in valid.split([2 * l.shape[1] for l in lines], 1)]
        x = torch.cat([endpoint_inputs(l, s, c) for l, s, c in zip(lines, scores, counts)], 2).transpose(1, 2)
        return self.encoder(x, [2 * l.shape[1] for l in lines], valid)


def heads_first(t: Tensor, heads: int, dim: int = 0) -> Tensor:
    """Reorder channels along ``dim`` from the reference's interleaved heads (channel
    j * heads + h) to contiguous heads (channel h * d + j). A strided copy."""
    shape = t.shape
    t = t.unflatten(dim, (shape[dim] // heads, heads)).transpose(dim, dim + 1)
    return t.reshape(shape)


class MultiHeadedAttention(nn.Module):
    """Reference attention weights: heads are INTERLEAVED, channel c -> (head c % 4, dim c // 4).

    Its projections are applied by ``AttentionalPropagation`` (one GEMM with the MLP's node half).
    """

    def __init__(self, num_heads: int, dim: int):
        super().__init__()
        self.h, self.dim = num_heads, dim // num_heads
        self.merge = nn.Conv1d(dim, dim, kernel_size=1)
        self.proj = nn.ModuleList([copy.deepcopy(self.merge) for _ in range(3)])


class DerivedWeights(nn.Module):
    """A module whose forward runs on GEMM weights derived from its parameters (``derive``).

    They are derived on every call while autograd records (training), and without it
    (inference) once per state of the parameters: the last derivation is reused while no
    parameter, buffer or train/eval flag of the module has changed (in-place updates bump a
    tensor's version), so the weights are those ``derive`` gives, bit for bit.
    """

    KEYS: tuple[str, ...] = ()

    def derive(self) -> dict[str, Tensor]:
        raise NotImplementedError

    def _state_key(self, dtype: torch.dtype) -> tuple | None:
        """What the derived weights depend on; None where it cannot be known (parameters made
        inside ``torch.inference_mode`` carry no version counter)."""
        tensors = [*self.parameters(), *self.buffers()]
        if any(t.is_inference() for t in tensors):
            return None
        return (dtype, tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in tensors),
                tuple(m.training for m in self.modules()))

    def weights(self, dtype: torch.dtype) -> dict[str, Tensor]:
        key = None if torch.is_grad_enabled() else self._state_key(dtype)
        if key is None:
            return {k: v.to(dtype) for k, v in self.derive().items()}
        cached = self.__dict__.get("_derived")
        if cached is None or cached[0] != key:
            cached = (key, {k: v.to(dtype) for k, v in self.derive().items()})
            self.__dict__["_derived"] = cached
        return cached[1]


def eval_bn_fold(conv: nn.Conv1d, bn: nn.Module) -> tuple[Tensor, Tensor]:
    """Weight [out, in] and bias of ``conv`` followed by ``bn`` where that BatchNorm is a fixed
    affine map (eval mode, running statistics); otherwise the conv's own. Differentiable."""
    w, b = conv.weight[..., 0], conv.bias
    if isinstance(bn, nn.BatchNorm1d) and not bn.training and bn.running_mean is not None:
        s = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
        w, b = w * s[:, None], (b - bn.running_mean) * s + bn.bias
    return w, b


def batch_norm_in_forward(layer: nn.Module) -> bool:
    """True where a BatchNorm must run as such (training: batch statistics), not folded."""
    return isinstance(layer, nn.BatchNorm1d) and not (not layer.training and layer.running_mean is not None)


class AttentionalPropagation(DerivedWeights):
    """delta = MLP([x ; merge(attention(q(x), k(src), v(src)))]), MLP [2D, 2D, D].

    The same function in fewer GEMMs on the joint node axis: q, k, v are one [3D, D] GEMM
    whose rows are permuted so heads are contiguous (no copy before or after attention); the
    merge conv is folded into the MLP's message half (``w_msg = W1m @ W_merge``); an eval
    BatchNorm is folded into the MLP's first conv. See ``DerivedWeights``.
    """

    KEYS = ("w_qkv", "b_qkv", "w_x", "b_x", "w_msg", "w2", "b2")

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.attn = MultiHeadedAttention(num_heads, dim)
        self.mlp = MLP([2 * dim, 2 * dim, dim])
        nn.init.constant_(self.mlp[-1].bias, 0.0)

    def derive(self) -> dict[str, Tensor]:
        attn, mlp = self.attn, self.mlp
        dim = attn.merge.weight.shape[0]
        w1, b1 = eval_bn_fold(mlp[0], mlp[1])  # [2D, 2D] on [x ; merged message]
        w1x, w1m = w1[:, :dim], w1[:, dim:]
        return {
            "w_qkv": torch.cat([heads_first(p.weight[..., 0], attn.h) for p in attn.proj]),  # [3D, D]
            "b_qkv": torch.cat([heads_first(p.bias, attn.h) for p in attn.proj]),
            "w_x": w1x,  # [2D, D]
            "b_x": b1 + w1m @ attn.merge.bias,
            "w_msg": w1m @ heads_first(attn.merge.weight[..., 0], attn.h, 1),  # [2D, D], heads first
            "w2": mlp[3].weight[..., 0],
            "b2": mlp[3].bias,
        }

    def forward(self, x: Tensor, sizes: tuple[int, int], cross: bool, dtype: torch.dtype,
                valid: Tensor | None = None) -> Tensor:
        """x [B, N0+N1, D] (image 0 rows, then image 1) -> delta [B, N0+N1, D] (float ``dtype``).

        ``valid`` [B, N0+N1] (a padded batch): padded nodes are no source of attention; their own
        rows are computed but meaningless.
        """
        w = self.weights(dtype)
        b, n, dim = x.shape
        heads, d = self.attn.h, self.attn.dim
        xd = x.to(dtype)
        q, k, v = (F.linear(xd, w["w_qkv"], w["b_qkv"]).view(b, n, 3, heads, d)
                   .permute(2, 0, 3, 1, 4))  # each [B, h, N, d], views
        hidden = F.linear(xd, w["w_x"], w["b_x"])  # [B, N, 2D]: the x half of the MLP's first conv
        img = (slice(0, sizes[0]), slice(sizes[0], n))
        # in-place below: operands in hidden's dtype (bf16 under a training autocast region)
        w_msg = w["w_msg"].t().to(hidden.dtype).expand(b, dim, 2 * dim)
        for i, src in ((0, 1 if cross else 0), (1, 0 if cross else 1)):
            # softmax over the sources, scale 1/sqrt(d); the output is laid out [B, N_i, h, d]
            mask = None if valid is None else valid[:, None, None, img[src]]  # [B, 1, 1, N_src]
            msg = F.scaled_dot_product_attention(q[:, :, img[i]], k[:, :, img[src]], v[:, :, img[src]],
                                                 attn_mask=mask)
            hidden[:, img[i]].baddbmm_(msg.transpose(1, 2).reshape(b, -1, dim).to(hidden.dtype), w_msg)
        if batch_norm_in_forward(self.mlp[1]):
            hidden = norm_rows(self.mlp[1], hidden, sizes, valid)
        return F.linear(torch.relu_(hidden), w["w2"], w["b2"])


class GNNLayer(nn.Module):
    def __init__(self, dim: int, layer_type: str):
        super().__init__()
        if layer_type not in ("self", "cross"):
            raise ValueError(f"GNN layer type must be 'self' or 'cross', got {layer_type!r}")
        self.type = layer_type
        self.update = AttentionalPropagation(dim, NUM_HEADS)

    def forward(self, x: Tensor, sizes: tuple[int, int], dtype: torch.dtype, valid: Tensor | None = None) -> Tensor:
        # both images' deltas come from x before either update (reference rule for cross layers)
        return x + self.update(x, sizes, self.type == "cross", dtype, valid)


class LineLayer(DerivedWeights):
    """Line message passing: MLP [3D, 2D, D] on (this node, other endpoint's node, edge encoding)."""

    KEYS = ("w_nodes", "w_enc", "b1", "w2", "b2")

    def __init__(self, dim: int, line_attention: bool = False):
        super().__init__()
        if line_attention:
            raise NotImplementedError("line_attention=True is not supported (reference default: False)")
        self.dim = dim
        self.mlp = MLP([3 * dim, 2 * dim, dim])

    def derive(self) -> dict[str, Tensor]:
        w1, b1 = eval_bn_fold(self.mlp[0], self.mlp[1])  # [2D, 3D] on [this ; other ; encoding]
        return {"w_nodes": w1[:, : 2 * self.dim], "w_enc": w1[:, 2 * self.dim:], "b1": b1,
                "w2": self.mlp[3].weight[..., 0], "b2": self.mlp[3].bias}

    def forward(self, x: Tensor, enc: Tensor, pair: Tensor, inv_count: Tensor,
                sizes: tuple[int, int], dtype: torch.dtype, valid: Tensor | None = None) -> Tensor:
        """Updated x [B, N, D].

        enc [B, E, 2D]: this layer's edge-encoding term W_enc e + b1 (E = 2L0 + 2L1 endpoints);
        pair [B, E, 2]: node of each endpoint and of the other endpoint of its line;
        inv_count [B, E, 1]: 1 / number of endpoints on the endpoint's node (0 for a padded
        endpoint, whose message is then 0); valid [B, E]: the real endpoints (padded batch).
        """
        w = self.weights(dtype)
        b, e = pair.shape[:2]
        nodes = x[torch.arange(b, device=x.device)[:, None, None], pair].to(dtype).view(b, e, 2 * self.dim)
        hidden = F.linear(nodes, w["w_nodes"])  # [B, E, 2D]
        hidden.add_(enc.to(hidden.dtype))
        if batch_norm_in_forward(self.mlp[1]):
            hidden = norm_rows(self.mlp[1], hidden, sizes, valid)
        msg = F.linear(torch.relu_(hidden), w["w2"], w["b2"]).to(x.dtype) * inv_count  # [B, E, D]
        # mean of the messages pointing at each node; nodes without lines get 0
        return x.scatter_add(1, pair[..., :1].expand(b, e, self.dim), msg)


class AttentionalGNN(nn.Module):
    def __init__(self, dim: int, layer_types: list[str], num_line_iterations: int = 1,
                 line_attention: bool = False):
        super().__init__()
        self.layers = nn.ModuleList([GNNLayer(dim, t) for t in layer_types])
        self.line_layers = nn.ModuleList(
            [LineLayer(dim, line_attention) for _ in range(len(layer_types) // 2)])
        self.num_line_iterations = num_line_iterations

    @property
    def num_blocks(self) -> int:
        """Blocks of one self and one cross layer (with the line layer after the self layer)."""
        return len(self.layers) // 2

    def line_encodings(self, line_enc: Tensor, dtype: torch.dtype) -> list[Tensor]:
        """Endpoint encodings [B, E, D] -> each line layer's edge term W_enc e + b1 [B, E, 2D].
        The encodings are the same for every line layer: one GEMM for all of them."""
        lw = [ll.weights(dtype) for ll in self.line_layers]
        return list(F.linear(line_enc.to(dtype), torch.cat([w["w_enc"] for w in lw]),
                             torch.cat([w["b1"] for w in lw])).chunk(len(lw), -1))

    @staticmethod
    def line_context(x: Tensor, n0: int, junc0: Tensor, junc1: Tensor, enc: list[Tensor],
                     endpoint_valid: Tensor | None = None) -> tuple:
        """What every line layer needs: (enc, pair [B, E, 2], inv_count [B, E, 1], line sizes,
        endpoint_valid); see ``LineLayer.forward``. x [B, N0+N1, D] gives the node count."""
        b = x.shape[0]
        junc = torch.cat([junc0, junc1 + n0], 1)  # [B, E] endpoint -> row of the joint node axis
        pair = torch.stack([junc, junc.view(b, -1, 2).flip(-1).reshape(b, -1)], -1)  # [B, E, 2]
        if endpoint_valid is None:
            count = x.new_zeros(b, x.shape[1]).scatter_add_(1, junc, x.new_ones(junc.shape))
            inv_count = count.gather(1, junc).reciprocal()[..., None]  # [B, E, 1]
        else:
            ev = endpoint_valid.to(x.dtype)
            count = x.new_zeros(b, x.shape[1]).scatter_add_(1, junc, ev)
            inv_count = (ev / count.gather(1, junc).clamp(min=1))[..., None]
        return enc, pair, inv_count, (junc0.shape[1], junc1.shape[1]), endpoint_valid

    def layer(self, i: int, x: Tensor, sizes: tuple[int, int], lines: tuple | None,
              dtype: torch.dtype, valid: Tensor | None = None) -> Tensor:
        """GNN layer ``i``, then the line layer after a self layer (``lines``: ``line_context``,
        None: no line layers)."""
        layer = self.layers[i]
        x = layer(x, sizes, dtype, valid)
        if layer.type == "self" and lines is not None:  # after every self layer
            enc, pair, inv_count, line_sizes, endpoint_valid = lines
            for _ in range(self.num_line_iterations):
                x = self.line_layers[i // 2](x, enc[i // 2], pair, inv_count, line_sizes, dtype, endpoint_valid)
        return x

    def forward(self, x: Tensor, sizes: tuple[int, int], line_enc: Tensor | None, junc0: Tensor,
                junc1: Tensor, dtype: torch.dtype = torch.float32, valid: Tensor | None = None,
                endpoint_valid: Tensor | None = None, states: list[Tensor] | None = None) -> Tensor:
        """x [B, N0+N1, D] rows of both images -> [B, N0+N1, D].

        line_enc [B, 2L0+2L1, D] endpoint encodings (None: no line layers, as when an image has
        no lines); junc_i [B, 2L_i] node of every endpoint of image i. ``dtype``: the GEMMs' and
        attention's dtype (bf16 for mixed precision); the residual stream keeps x's dtype.
        A padded batch: ``valid`` [B, N0+N1] real nodes, ``endpoint_valid`` [B, 2L0+2L1] real
        line endpoints (padded lines send no message). ``states``: a list that receives x after
        every block (a self and a cross layer), for training the confidence heads.
        """
        lines = None
        if line_enc is not None:
            lines = self.line_context(x, sizes[0], junc0, junc1, self.line_encodings(line_enc, dtype),
                                      endpoint_valid)
        for i in range(len(self.layers)):
            x = self.layer(i, x, sizes, lines, dtype, valid)
            if states is not None and i % 2 == 1:
                states.append(x)
        return x


# --------------------------------------------------------------------------------------------
# The matcher network
# --------------------------------------------------------------------------------------------
class GlueStick(nn.Module):
    """GlueStick matcher. ``forward(data) -> pred`` with the reference keys (see MANIFEST).

    Inputs (image i in {0, 1}): keypoints{i} [B,N_i,2], keypoint_scores{i} [B,N_i],
    descriptors{i} [B,input_dim,N_i], lines{i} [B,L_i,2,2], lines_junc_idx{i} [B,L_i,2] int64,
    line_scores{i} [B,L_i], image_size{i} [B,2] (w,h) tensor or image{i}.
    A padded batch of pairs of different sizes (``pad_pairs``) adds mask{i} [B,N_i] and
    line_mask{i} [B,L_i] (bool, True = real; padded lines point at node 0); padded entries of
    the outputs are -1 (matches), 0 (scores) or -inf (log assignments).
    Outputs: log_assignment [B,N0+1,N1+1], matches0/1, match_scores0/1, line_log_assignment
    [B,L0+1,L1+1], line_matches0/1, line_match_scores0/1, raw_line_scores [B,L0,L1]
    (edge cases: see ``assignment.empty_prediction`` and ``_match``); with ``forward(data,
    point_scores=True)`` also raw_point_scores [B,N0,N1].

    ``device``: where the model will run, for ``mixed_precision`` (see ``resolve_mixed_precision``).
    ``conf`` (dict or OmegaConf) is merged over ``default_conf``; ``weights`` (a path) loads a
    checkpoint at construction, ``weights: None`` keeps the random init. The model is returned
    in eval mode (BatchNorm running statistics); call ``.train()`` to train it.
    """

    default_conf = DEFAULT_CONF

    def __init__(self, conf: dict[str, Any] | None = None, device: str | torch.device = "cpu"):
        super().__init__()
        self.conf = conf = merge_conf(self.default_conf, conf)
        dim = conf["descriptor_dim"]
        if conf["bottleneck_dim"] is not None:
            raise NotImplementedError("bottleneck_dim is not supported (reference default: None)")
        # None or "bf16" from here on, decided for the device the model will run on
        self.mixed_precision = resolve_mixed_precision(conf["mixed_precision"], device)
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
        if conf["weights"] is not None:
            self.load_weights(conf["weights"])
        self.adaptive = AdaptiveConf.make(conf["adaptive"])
        # not a submodule: the state dict stays the reference's (heads live in their own file)
        object.__setattr__(self, "confidence_heads", heads_for(self) if self.adaptive.enabled else None)
        self.eval()

    def _apply(self, fn, *args, **kwargs):
        super()._apply(fn, *args, **kwargs)
        heads = self.__dict__.get("confidence_heads")
        if heads is not None:
            heads._apply(fn, *args, **kwargs)
        return self

    def load_weights(self, path: str | Path) -> None:
        """Load a checkpoint (either on-disk layout) with strict key and shape checking."""
        from ..cli import pickle_allowed  # configs cannot allow it, only a command-line flag

        state = load_checkpoint(path, allow_pickle=bool(self.conf["allow_pickle"]) or pickle_allowed())
        check_state_dict(self, state, source=f"Checkpoint {path}")
        self.load_state_dict(state, strict=True)

    # ---------------------------------------------------------------------------------------
    def forward(self, data: dict[str, Tensor], point_scores: bool = False,
                block_states: bool = False) -> dict[str, Tensor]:
        """``point_scores``: also return ``raw_point_scores`` [B, N0, N1], the similarities before
        the point dual-softmax (not a reference output; for guided matching). ``block_states``:
        also return ``block_states``, the node rows [B, N0+N1, D] after every block (non-adaptive
        pass; for training the confidence heads)."""
        kpts0, kpts1 = data["keypoints0"], data["keypoints1"]
        b, n0, n1 = kpts0.shape[0], kpts0.shape[1], kpts1.shape[1]
        n_lines0, n_lines1 = data["lines0"].shape[1], data["lines1"].shape[1]
        if n0 == 0 or n1 == 0:
            return empty_prediction(b, n0, n1, n_lines0, n_lines1, kpts0.device)
        for i, (n, n_lines) in enumerate(((n0, n_lines0), (n1, n_lines1))):
            junc, top = data[f"lines_junc_idx{i}"], min(n, 2 * n_lines)
            if n_lines and (junc.min() < 0 or junc.max() >= top):
                raise ValueError(f"lines_junc_idx{i} must lie in [0, min(num_nodes, 2 * num_lines)) = "
                                 f"[0, {top}): the junction nodes come first")

        valid, line_valid = padding_masks(data, b, (n0, n1), (n_lines0, n_lines1), kpts0.device)
        size0 = image_size_wh(data, 0, kpts0)
        size1 = image_size_wh(data, 1, kpts1)
        kpts0, kpts1 = normalize_keypoints(kpts0, size0), normalize_keypoints(kpts1, size1)
        with_lines = n_lines0 > 0 and n_lines1 > 0
        if with_lines:
            lines0 = normalize_keypoints(data["lines0"].flatten(1, 2), size0).reshape(b, n_lines0, 2, 2)
            lines1 = normalize_keypoints(data["lines1"].flatten(1, 2), size1).reshape(b, n_lines1, 2, 2)
        junc0 = data["lines_junc_idx0"].flatten(1, 2)  # [B, 2L0]
        junc1 = data["lines_junc_idx1"].flatten(1, 2)

        desc = torch.cat([data["descriptors0"], data["descriptors1"]], 2).transpose(1, 2)  # [B, N, C]
        if hasattr(self, "input_proj"):
            desc = conv_rows(self.input_proj, desc)
        sizes = (n0, n1)
        nodes = None if valid is None else torch.cat(valid, 1)  # [B, N0+N1]
        endpoints = None if line_valid is None else torch.cat([v.repeat_interleave(2, 1) for v in line_valid], 1)
        x = desc + self.kenc((kpts0, kpts1), (data["keypoint_scores0"], data["keypoint_scores1"]), nodes)
        lenc = self.lenc((lines0, lines1), (data["line_scores0"], data["line_scores1"]), endpoints) \
            if with_lines else None
        states: list[Tensor] | None = [] if block_states else None
        if self.confidence_heads is not None and b == 1 and valid is None and not self.training and not block_states:
            pred = adaptive_forward(self, x, sizes, lenc, junc0, junc1, with_lines, (n_lines0, n_lines1))
        else:
            x = self.gnn(x, sizes, lenc, junc0, junc1, self.compute_dtype, nodes, endpoints, states)
            pred = self._match(x[:, :n0], x[:, n0:], junc0, junc1, with_lines, valid, line_valid)
            if states is not None:
                pred["block_states"] = states
        if not point_scores:
            pred.pop("raw_point_scores")
        return pred

    def _assign_kept(self, rows0: Tensor, rows1: Tensor, junc0: Tensor, junc1: Tensor, with_lines: bool
                     ) -> dict[str, Tensor]:
        """``_match`` on the kept rows of the adaptive pass (junction nodes first, but not 2 L_i of them)."""
        with_lines = with_lines and junc0.numel() > 0 and junc1.numel() > 0
        line_rows = (int(junc0.max()) + 1, int(junc1.max()) + 1) if with_lines else None
        return self._match(rows0, rows1, junc0, junc1, with_lines, line_rows=line_rows)

    # ---------------------------------------------------------------------------------------
    @property
    def compute_dtype(self) -> torch.dtype:
        """dtype of the GNN's GEMMs and attention: bfloat16 with ``mixed_precision: bf16``, else
        the parameters' dtype."""
        return torch.bfloat16 if self.mixed_precision == "bf16" else self.bin_score.dtype

    def _match(self, rows0: Tensor, rows1: Tensor, junc0: Tensor, junc1: Tensor,
               with_lines: bool, valid: tuple[Tensor, Tensor] | None = None,
               line_valid: tuple[Tensor, Tensor] | None = None,
               line_rows: tuple[int, int] | None = None) -> dict[str, Tensor]:
        """Final GNN descriptors as rows [B, N_i, D] -> point and line assignments.

        Always float32, also inside a bf16 autocast region (training): the similarities feed the
        dual-softmax, whose logits (up to ~30) bf16 would round by ~0.1. ``valid`` /
        ``line_valid``: the padding masks of a padded batch (see ``forward``). ``line_rows``: how
        many leading rows hold the junction nodes (None: 2 L_i, the reference's layout).
        """
        with torch.autocast(rows0.device.type, enabled=False):
            return self._match_fp32(rows0.float(), rows1.float(), junc0, junc1, with_lines, valid, line_valid,
                                    line_rows)

    def _match_fp32(self, rows0: Tensor, rows1: Tensor, junc0: Tensor, junc1: Tensor,
                    with_lines: bool, valid: tuple[Tensor, Tensor] | None = None,
                    line_valid: tuple[Tensor, Tensor] | None = None,
                    line_rows: tuple[int, int] | None = None) -> dict[str, Tensor]:
        dim, thr = self.conf["descriptor_dim"], self.conf["filter_threshold"]
        b, n_lines0, n_lines1 = rows0.shape[0], junc0.shape[1] // 2, junc1.shape[1] // 2
        m0, m1 = conv_rows(self.final_proj, rows0), conv_rows(self.final_proj, rows1)
        scores = m0 @ m1.transpose(1, 2) / dim**0.5  # [B, N0, N1]
        if valid is not None:  # padded rows and columns take no part in either softmax
            scores = scores.masked_fill(~(valid[0][:, :, None] & valid[1][:, None, :]), -math.inf)
        log_assignment = log_double_softmax(scores, self.bin_score)
        pred = {"log_assignment": log_assignment, "raw_point_scores": scores}
        pred["matches0"], pred["matches1"], pred["match_scores0"], pred["match_scores1"] = \
            _masked(mutual_matches(log_assignment, thr), valid)
        if with_lines:
            # a different projection, on the junction nodes only (rows 0 .. 2L_i - 1)
            r0, r1 = (2 * n_lines0, 2 * n_lines1) if line_rows is None else line_rows
            l0 = conv_rows(self.final_line_proj, rows0[:, :r0])
            l1 = conv_rows(self.final_line_proj, rows1[:, :r1])
            t = l0 @ l1.transpose(1, 2) / dim**0.5  # [B, 2L0, 2L1] node similarities
            raw = line_scores_from_nodes(t, junc0, junc1)
            if line_valid is not None:
                raw = raw.masked_fill(~(line_valid[0][:, :, None] & line_valid[1][:, None, :]), -math.inf)
            line_log_assignment = log_double_softmax(raw, self.line_bin_score)
            line_thr = self.conf["line_filter_threshold"]
            lm0, lm1, ls0, ls1 = _masked(mutual_matches(line_log_assignment, thr if line_thr is None else line_thr),
                                         line_valid)
        else:  # one image without lines: no dustbins, nothing matched
            raw = line_log_assignment = rows0.new_zeros(b, n_lines0, n_lines1)
            lm0, lm1 = junc0.new_full((b, n_lines0), -1), junc0.new_full((b, n_lines1), -1)
            ls0, ls1 = rows0.new_zeros(b, n_lines0), rows0.new_zeros(b, n_lines1)
        pred.update(line_log_assignment=line_log_assignment, line_matches0=lm0, line_matches1=lm1,
                    line_match_scores0=ls0, line_match_scores1=ls1, raw_line_scores=raw)
        return pred


def merge_conf(defaults: dict[str, Any], conf: Any) -> dict[str, Any]:
    """``conf`` (None, a dict or a DictConfig) over ``defaults``, through the project's one merger
    (:func:`gluestick_loc.config.merge_options`: unknown keys and wrong types are a ConfigError
    naming them). ``allow_pickle`` is for Python callers only (no config may set it), so it is taken
    out before and put back after."""
    if conf is not None and not isinstance(conf, dict):
        from omegaconf import OmegaConf

        conf = OmegaConf.to_container(conf, resolve=True)
    given = dict(conf or {})
    allow_pickle = given.pop("allow_pickle", defaults.get("allow_pickle", False))
    out = merge_options(defaults, given, "GlueStick conf keys")
    if "allow_pickle" in defaults:
        out["allow_pickle"] = allow_pickle
    return out


def __getattr__(name: str) -> Any:
    """Names that moved beside the network, still importable from here for a deprecation period:
    ``GlueStickMatcher`` (``gluestick_loc.models.matcher``), ``pad_pairs`` and ``PAD_KEYS``
    (``models.padding``). Looked up by name (:func:`~gluestick_loc.utils.moved.moved_name`): the
    matcher imports this module, never the reverse."""
    new = {"GlueStickMatcher": "matcher", "pad_pairs": "padding", "PAD_KEYS": "padding"}.get(name)
    if new is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return moved_name(__name__, f"gluestick_loc.models.{new}", name)
