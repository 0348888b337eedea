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
    """Eq. 8, the mean over the pairs of a batch.

    Args:
        pred: network output with ``log_assignment`` [B, N0+1, N1+1] and ``line_log_assignment``
            [B, L0+1, L1+1] (or [B, L0, L1] zeros without dustbins when an image has no lines).
            A padded batch (``pad_pairs``) has the padded sizes, its dustbins last.
        gt: ``gt_matches0`` [B, N0], ``gt_matches1`` [B, N1], ``gt_line_matches0`` [B, L0],
            ``gt_line_matches1`` [B, L1] (int64; padded entries IGNORE; with B = 1 the batch
            axis may be left out).
    Returns:
        ``total`` (scalar, the mean of the pairs' losses), ``points`` and ``lines`` (scalars,
        means over the pairs that have the term; NaN when none has).
    """
    la_all, lla_all = pred["log_assignment"], pred["line_log_assignment"]
    if la_all.dim() == 2:
        raise ValueError("gluestick_loss needs at least one node in each image")

    def lab(key: str, b: int) -> Tensor:
        t = gt[key]
        return t[b] if t.dim() == 2 else t

    totals, points, lines = [], [], []
    for b in range(la_all.shape[0]):
        total, p, l = pair_loss(la_all[b], lab("gt_matches0", b), lab("gt_matches1", b), lla_all[b],
                                lab("gt_line_matches0", b), lab("gt_line_matches1", b), balancing)
        totals.append(total)
        points.append(p)
        lines.append(l)
    nan = la_all.new_tensor(float("nan"))

    def mean(terms: list) -> Tensor:
        terms = [t.detach() for t in terms if t is not None]
        return torch.stack(terms).mean() if terms else nan
    return {"total": torch.stack(totals).mean(), "points": mean(points), "lines": mean(lines)}


def pair_loss(la: Tensor, g0: Tensor, g1: Tensor, lla: Tensor, lg0: Tensor, lg1: Tensor,
              balancing: float | None = None) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """Eq. 8 for one pair: (total, point NLL or None, line NLL or None).

    la [N0+1, N1+1] and lla [L0+1, L1+1] (or [L0, L1] without dustbins) assignments, labels as
    in :func:`gluestick_loss` for one pair.
    """
    if la.shape != (g0.numel() + 1, g1.numel() + 1):  # an image without nodes: no dustbins
        raise ValueError("gluestick_loss needs at least one node in each image")
    points = nll(la, g0, g1, balancing)
    lines = None
    if lla.shape == (lg0.numel() + 1, lg1.numel() + 1) and lg0.numel() and lg1.numel():
        lines = nll(lla, lg0, lg1, balancing)
    if points is None and lines is None:
        total = la[-1, -1] * 0.0  # keeps the graph (the finite corner: padding is -inf); nothing to learn
    elif lines is None:
        total = points
    elif points is None:
        total = lines
    else:
        total = (points + lines) / 2
    return total, points, lines


__all__ = ["nll_terms", "nll", "gluestick_loss", "pair_loss", "IGNORE", "UNMATCHED"]
