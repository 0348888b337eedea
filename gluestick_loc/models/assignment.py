"""The dual-softmax assignment of GlueStick's point and line heads, and mutual matches on it.

Dense in torch for the network (``log_double_softmax``, ``mutual_matches``), and over a sparse
set of allowed pairs in numpy for guided matching: ``masked_mutual_matches(raw, allowed,
bin_score, threshold)`` gives the decisions of ``mutual_matches(log_double_softmax(raw with
-inf where not allowed))`` while touching only the allowed entries (a few per row), so a pair's
raw (M, N) scores can be rescored after verification without running the network again.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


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


def _masked(matches: tuple[Tensor, Tensor, Tensor, Tensor], valid: tuple[Tensor, Tensor] | None
            ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``mutual_matches`` output with padded entries set to no match (-1) and score 0."""
    if valid is None:
        return matches
    m0, m1, s0, s1 = matches
    return (m0.masked_fill(~valid[0], -1), m1.masked_fill(~valid[1], -1),
            s0.masked_fill(~valid[0], 0.0), s1.masked_fill(~valid[1], 0.0))


def _runs(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted keys (K,) -> start of each run of equal keys, and each entry's run number."""
    new = np.empty(len(keys), bool)
    new[0] = True
    np.not_equal(keys[1:], keys[:-1], out=new[1:])
    return np.flatnonzero(new), np.cumsum(new) - 1


def _log_normaliser(v: np.ndarray, starts: np.ndarray, run: np.ndarray, z: float) -> np.ndarray:
    """log(exp(z) + sum of exp(v) over each run): the log-softmax denominator with the dustbin."""
    mx = np.maximum(np.maximum.reduceat(v, starts), z)
    return mx + np.log(np.add.reduceat(np.exp(v - mx[run]), starts) + np.exp(z - mx))


def masked_mutual_matches(raw: np.ndarray, allowed: np.ndarray, bin_score: float, threshold: float
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``mutual_matches(log_double_softmax(raw with -inf where not allowed, bin_score), threshold)``
    computed over the allowed entries only (guided matching allows a few per row).

    raw (M, N) float, allowed (M, N) bool. Returns matches0 (M,), matches1 (N,) int64 (-1 = none)
    and their scores (float32, 0 where unmatched). Same decisions as the dense form, exact ties
    to the first index included; the log-softmaxes run in float64, so scores agree to float32
    rounding (tested).
    """
    M, N = allowed.shape
    m0, m1 = np.full(M, -1, np.int64), np.full(N, -1, np.int64)
    s0, s1 = np.zeros(M, np.float32), np.zeros(N, np.float32)
    i, j = np.nonzero(allowed)  # row-major: rows ascending, columns ascending within a row
    if not len(i):
        return m0, m1, s0, s1
    v = np.asarray(raw)[i, j].astype(np.float64)
    z = float(bin_score)
    order = np.argsort(j, kind="stable")  # column-major, rows ascending within a column
    row_starts, row_run = _runs(i)
    col_starts, col_run_sorted = _runs(j[order])
    col_run = np.empty_like(col_run_sorted)
    col_run[order] = col_run_sorted
    a = ((v - _log_normaliser(v, row_starts, row_run, z)[row_run])
         + (v - _log_normaliser(v[order], col_starts, col_run_sorted, z)[col_run])) / 2
    # Best column of each row and best row of each column, the first index on exact ties.
    row_max = np.maximum.reduceat(a, row_starts)
    best_j = np.minimum.reduceat(np.where(a == row_max[row_run], j, N), row_starts)
    a_c = a[order]
    col_max = np.maximum.reduceat(a_c, col_starts)
    best_i_of = np.full(N, -1, np.int64)
    best_i_of[j[order][col_starts]] = np.minimum.reduceat(
        np.where(a_c == col_max[col_run_sorted], i[order], M), col_starts)
    rows, score = i[row_starts], np.exp(row_max)
    ok = (best_i_of[best_j] == rows) & (score > threshold)
    rows, cols, score = rows[ok], best_j[ok], score[ok].astype(np.float32)
    m0[rows], s0[rows] = cols, score
    m1[cols], s1[cols] = rows, score
    return m0, m1, s0, s1


def empty_prediction(b: int, n0: int, n1: int, n_lines0: int, n_lines1: int,
                     device: torch.device) -> dict[str, Tensor]:
    """GlueStick's prediction when one image of the pair has no nodes (the reference's early
    return, quirks included): nothing matched, no dustbins."""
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
