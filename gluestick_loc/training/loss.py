"""GlueStick training loss: negative log-likelihood of the point and line assignments (paper Eq. 8).

For an assignment matrix ``A`` of shape [M+1, N+1] (last row / column = dustbins) and GT labels
``gt0`` (M,), ``gt1`` (N,) (an index of the other image = MATCHED, ``UNMATCHED`` = -1,
``IGNORE`` = -2, see :mod:`gluestick_loc.gt`):

    NLL(A) = - sum_{(i, j) matched} log A[i, j] - sum_{i unmatched} log A[i, N] - sum_{j unmatched} log A[M, j]

IGNORE features contribute nothing. The sums are turned into means so that the loss does not grow
with the number of features (the reference normalises the same way):

* ``balancing=None``: one mean over all the terms of the three sums;
* ``balancing=b`` (reference ``nll_balancing``): ``b * mean(matched terms) + (1 - b) * mean(dustbin terms)``.

The total loss is ``(NLL(S^p) + NLL(S^l)) / 2`` (Eq. 8); a pair without lines in one image (so
without a line assignment) or without any labelled line uses the point term alone.
A matched label ``j`` must be consistent (``gt1[j] == i``); the matched terms are read from ``gt0``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..gt import IGNORE, UNMATCHED


def nll_terms(log_assignment: Tensor, gt0: Tensor, gt1: Tensor) -> tuple[Tensor, Tensor]:
    """Per-term negative log-likelihoods of one pair.

    Args:
        log_assignment: [M+1, N+1] log assignment (dustbin row and column last).
        gt0: [M] int64 labels of image 0; gt1: [N] int64 labels of image 1.
    Returns:
        matched [K] (``-log A[i, gt0[i]]`` for every matched i) and dustbin [U]
        (``-log A[i, N]`` for unmatched i, then ``-log A[M, j]`` for unmatched j).
    """
    m, n = log_assignment.shape[0] - 1, log_assignment.shape[1] - 1
    if gt0.shape != (m,) or gt1.shape != (n,):
        raise ValueError(f"labels {tuple(gt0.shape)}, {tuple(gt1.shape)} do not fit a "
                         f"{tuple(log_assignment.shape)} assignment (expected ({m},), ({n},))")
    if (gt0 >= n).any() or (gt1 >= m).any():
        raise ValueError("a MATCHED label points past the other image's features")
    i = torch.nonzero(gt0 >= 0, as_tuple=True)[0]
    matched = -log_assignment[i, gt0[i]]
    un0 = torch.nonzero(gt0 == UNMATCHED, as_tuple=True)[0]
    un1 = torch.nonzero(gt1 == UNMATCHED, as_tuple=True)[0]
    dustbin = torch.cat([-log_assignment[un0, n], -log_assignment[m, un1]])
    return matched, dustbin


def nll(log_assignment: Tensor, gt0: Tensor, gt1: Tensor, balancing: float | None = None) -> Tensor | None:
    """Normalised NLL of one assignment (module docstring); None when no feature is labelled."""
    matched, dustbin = nll_terms(log_assignment, gt0, gt1)
    if matched.numel() + dustbin.numel() == 0:
        return None
    if balancing is None:
        return torch.cat([matched, dustbin]).mean()
    parts, weights = [], []
    if matched.numel():
        parts.append(matched.mean())
        weights.append(balancing)
    if dustbin.numel():
        parts.append(dustbin.mean())
        weights.append(1.0 - balancing)
    w = torch.tensor(weights, dtype=log_assignment.dtype, device=log_assignment.device)
    return (torch.stack(parts) * w).sum() / w.sum()


def gluestick_loss(pred: dict[str, Tensor], gt: dict[str, Tensor], balancing: float | None = None
                   ) -> dict[str, Tensor]:
    """Eq. 8 for a batch of one pair.

    Args:
        pred: network output with ``log_assignment`` [1, N0+1, N1+1] and ``line_log_assignment``
            [1, L0+1, L1+1] (or [1, L0, L1] zeros without dustbins when an image has no lines).
        gt: ``gt_matches0`` [N0], ``gt_matches1`` [N1], ``gt_line_matches0`` [L0],
            ``gt_line_matches1`` [L1] (int64, a leading batch axis of 1 is accepted).
    Returns:
        ``total`` (scalar), ``points`` and ``lines`` (scalars; ``lines`` is NaN when unused).
    """
    def lab(key: str) -> Tensor:
        t = gt[key]
        return t[0] if t.dim() == 2 else t

    la = pred["log_assignment"][0]
    g0, g1 = lab("gt_matches0"), lab("gt_matches1")
    if la.shape != (g0.numel() + 1, g1.numel() + 1):  # an image without nodes: no dustbins
        raise ValueError("gluestick_loss needs at least one node in each image")
    points = nll(la, g0, g1, balancing)
    lg0, lg1 = lab("gt_line_matches0"), lab("gt_line_matches1")
    lla = pred["line_log_assignment"][0]
    lines = None
    if lla.shape == (lg0.numel() + 1, lg1.numel() + 1) and lg0.numel() and lg1.numel():
        lines = nll(lla, lg0, lg1, balancing)
    nan = la.new_tensor(float("nan"))
    if points is None and lines is None:
        total = la.sum() * 0.0  # keeps the graph; nothing to learn from this pair
    elif lines is None:
        total = points
    elif points is None:
        total = lines
    else:
        total = (points + lines) / 2
    return {"total": total, "points": nan if points is None else points.detach(),
            "lines": nan if lines is None else lines.detach()}


__all__ = ["nll_terms", "nll", "gluestick_loss", "IGNORE", "UNMATCHED"]
