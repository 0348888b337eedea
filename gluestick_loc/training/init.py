"""Start GlueStick as the nearest-neighbour matcher on its input descriptors (``init: nn``).

A randomly initialised GlueStick first has to learn what plain descriptor matching already
knows, which takes far more steps than a CPU budget allows (docs/model_card.md). With ``init: nn``
the network starts as the weight-free matcher and training only learns what context adds:

* every residual branch outputs zero: the last 1x1 convolution of the keypoint encoder, of each
  GNN layer's update MLP and of each line layer's MLP gets zero weights and bias, so the node
  descriptors leave the GNN unchanged (``x + 0``). Their gradients are not zero (they depend on
  the hidden activations), so the branches start learning at the first step;
* the input projection (``input_projection: true``) is ``sqrt(D) * I`` (``sqrt(D) * [I; 0]``, an
  isometric embedding, when the network is wider than its input descriptors): unit-norm descriptors
  enter the residual stream with entries of order 1, the scale a randomly initialised network
  works at, so Adam's steps of ``lr`` stay small relative to the features (with entries of order
  ``1 / sqrt(D)`` the first steps of lr 1e-4 already wreck the matching);
* ``final_proj`` and ``final_line_proj`` are ``s * I`` with ``s`` such that the point
  similarities are ``t * cos(d0, d1)`` and the raw line scores are ``t`` times the endpoint
  score of the heuristic matcher (:mod:`gluestick_loc.models.nn_endpoints`);
* the inverse temperatures ``t`` (points, lines) and dustbin scores (``bin_score = t * c``, ``c``
  a cosine level) are calibrated on training pairs by minimising the loss of Eq. 8, which at this
  point is a function of these four numbers only.

Only the initial values differ from a random init; the layout is the reference one plus the
``input_proj`` convolution. Needs ``input_dim <= descriptor_dim`` with an input projection (the
descriptors then enter the first ``input_dim`` channels, the others start at zero), or
``input_dim == descriptor_dim`` without one (the descriptors enter unscaled).
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from ..models.gluestick import GlueStick, line_scores_from_nodes, log_double_softmax
from .loss import nll


def zero_residual_branches(model: GlueStick) -> None:
    """Zero the last convolution of every residual branch (module docstring)."""
    convs = [model.kenc.encoder[-1]]
    convs += [layer.update.mlp[-1] for layer in model.gnn.layers]
    convs += [layer.mlp[-1] for layer in model.gnn.line_layers]
    with torch.no_grad():
        for conv in convs:
            conv.weight.zero_()
            conv.bias.zero_()


def _cosines(pairs: Sequence[tuple[Mapping, Mapping, Mapping]]) -> list[dict[str, Tensor]]:
    """Per pair: point cosines [N0, N1], raw endpoint line scores [L0, L1] and the labels."""
    out = []
    for f0, f1, lab in pairs:
        if len(f0["keypoints"]) == 0 or len(f1["keypoints"]) == 0:
            continue
        d0 = torch.nn.functional.normalize(torch.as_tensor(np.asarray(f0["descriptors"], np.float32)), dim=0)
        d1 = torch.nn.functional.normalize(torch.as_tensor(np.asarray(f1["descriptors"], np.float32)), dim=0)
        cos = d0.t() @ d1  # [N0, N1]
        item = {"cos": cos, "g0": torch.as_tensor(np.asarray(lab["gt_matches0"], np.int64)),
                "g1": torch.as_tensor(np.asarray(lab["gt_matches1"], np.int64))}
        j0 = torch.as_tensor(np.asarray(f0["lines_junc_idx"], np.int64)).reshape(1, -1)
        j1 = torch.as_tensor(np.asarray(f1["lines_junc_idx"], np.int64)).reshape(1, -1)
        if j0.numel() and j1.numel():
            item["raw"] = line_scores_from_nodes(cos[None], j0, j1)[0]  # [L0, L1]
            item["lg0"] = torch.as_tensor(np.asarray(lab["gt_line_matches0"], np.int64))
            item["lg1"] = torch.as_tensor(np.asarray(lab["gt_line_matches1"], np.int64))
        out.append(item)
    return out


def calibrate(sims: Sequence[Tensor], labels: Sequence[tuple[Tensor, Tensor]], iters: int = 150,
              t0: float = 50.0, c0: float = 0.8) -> tuple[float, float]:
    """(t, c) minimising the mean NLL of ``log_double_softmax(t * sim, t * c)`` over the pairs.

    sims: per pair a [M, N] similarity matrix (cosines or raw line scores); labels: (gt0 [M], gt1 [N]).
    Adam on (log t, c), deterministic; t is kept in [1, 1000].
    """
    log_t = torch.tensor(math.log(t0), requires_grad=True)
    c = torch.tensor(float(c0), requires_grad=True)
    opt = torch.optim.Adam([log_t, c], lr=0.05)
    for _ in range(iters):
        t = log_t.clamp(0.0, math.log(1000.0)).exp()
        losses = [nll(log_double_softmax(t * s[None], t * c)[0], g0, g1) for s, (g0, g1) in zip(sims, labels)]
        losses = [x for x in losses if x is not None]
        if not losses:
            break
        loss = torch.stack(losses).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(log_t.detach().clamp(0.0, math.log(1000.0)).exp()), float(c.detach())


def nn_init(model: GlueStick, pairs: Sequence[tuple[Mapping, Mapping, Mapping]]) -> dict[str, float]:
    """Initialise ``model`` in place as a calibrated nearest-neighbour matcher (module docstring).

    Args:
        model: a GlueStick with ``input_dim <= descriptor_dim`` and an input projection, or
            ``input_dim == descriptor_dim``.
        pairs: calibration pairs ``(features0, features1, labels)`` as :func:`cache.unpack_pair`
            returns them (descriptors [D, N], ``lines_junc_idx`` [L, 2], GT labels).
    Returns:
        the calibrated values ``{point_t, point_c, line_t, line_c}`` (similarity = t * cos,
        dustbin = t * c).
    """
    dim, in_dim = model.conf["descriptor_dim"], model.conf["input_dim"]
    projected = hasattr(model, "input_proj")
    if in_dim > dim or (in_dim != dim and not projected):
        raise ValueError("init: nn needs input_dim <= descriptor_dim with input_projection: true, or "
                         "input_dim == descriptor_dim (the descriptors must reach the GNN unchanged); got "
                         f"input_dim={in_dim}, descriptor_dim={dim}, input_projection={projected}")
    items = _cosines(pairs)
    if not items:
        raise ValueError("init: nn needs at least one calibration pair with keypoints in both images")
    pt, pc = calibrate([i["cos"] for i in items], [(i["g0"], i["g1"]) for i in items])
    with_lines = [i for i in items if "raw" in i]
    lt, lc = calibrate([i["raw"] for i in with_lines], [(i["lg0"], i["lg1"]) for i in with_lines]) \
        if with_lines else (pt, pc)
    zero_residual_branches(model)
    eye = torch.eye(dim)[..., None]
    a = 1.0  # scale of the residual stream: x = a * d
    with torch.no_grad():
        if projected:
            a = math.sqrt(dim)
            model.input_proj.weight.copy_(a * eye[:, :in_dim])  # [D, input_dim, 1]: [I; 0]
            model.input_proj.bias.zero_()
        for proj, t in ((model.final_proj, pt), (model.final_line_proj, lt)):
            # (s a d0) . (s a d1) / sqrt(D) = t cos  =>  s = sqrt(t sqrt(D)) / a
            proj.weight.copy_(math.sqrt(t * math.sqrt(dim)) / a * eye)
            proj.bias.zero_()
        model.bin_score.fill_(pt * pc)
        model.line_bin_score.fill_(lt * lc)
    return {"point_t": pt, "point_c": pc, "line_t": lt, "line_c": lc}


__all__ = ["nn_init", "calibrate", "zero_residual_branches"]
