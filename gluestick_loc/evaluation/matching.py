"""Precision, recall and average precision of point and line matches against GT labels.

GT labels follow :mod:`gluestick_loc.gt`: an index ``>= 0`` of the true partner in the other
image (MATCHED), ``-1`` (UNMATCHED) or ``-2`` (IGNORE). A predicted match ``i -> j`` is

* *ignored* (left out of every count) when ``gt0[i]`` or ``gt1[j]`` is IGNORE: the GT cannot
  tell whether it is right (no depth, occluded, outside the other image);
* *correct* when ``gt0[i] == j``;
* *wrong* otherwise.

Recall divides the correct matches by the number of GT matches (``gt0 >= 0``); precision by the
number of non-ignored predictions. The line PR curve orders all predictions (pooled over the
pairs of a dataset, as the paper's ETH3D curves) by decreasing match score; AP is the area under
that curve with the step rule ``AP = sum_k (R_k - R_{k-1}) P_k`` (non-interpolated, the rule of
scikit-learn's ``average_precision_score``), so it is bounded by the final recall.

Per-pair results are gathered in a :class:`MatchRecord` of flat arrays, one entry per prediction
and one per GT match, each tagged with the line length (in image 0) and the pair overlap, so any
split (by length, by overlap) is a boolean filter of the same record.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np

IGNORE = -2

# Line length bins (pixels, image 0) and overlap bins of the paper's supplementary.
LENGTH_BINS: dict[str, tuple[float, float]] = {"short": (0.0, 50.0), "medium": (50.0, 150.0),
                                               "long": (150.0, np.inf)}
OVERLAP_BINS: dict[str, tuple[float, float]] = {"small": (0.0, 0.33), "medium": (0.33, 0.66),
                                                "large": (0.66, 1.0 + 1e-9)}


def _as_labels(x, name: str) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 1 or not (x.size == 0 or np.issubdtype(x.dtype, np.integer)):
        raise ValueError(f"{name} must be a 1-D integer array, got {x.dtype} {x.shape}")
    return x.astype(np.int64)


def classify_matches(pred0: np.ndarray, gt0: np.ndarray, gt1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Label the predicted matches of one pair.

    Args:
        pred0: (N0,) predicted partner index in image 1 or -1 (``matches0`` / ``line_matches0``).
        gt0, gt1: (N0,), (N1,) GT labels.
    Returns:
        idx0 (K,) int64 indices in image 0 of the predictions, correct (K,) bool and
        valid (K,) bool (False = ignored).
    """
    pred0 = _as_labels(pred0, "pred0")
    gt0 = _as_labels(gt0, "gt0")
    gt1 = _as_labels(gt1, "gt1")
    if pred0.shape != gt0.shape:
        raise ValueError(f"pred0 {pred0.shape} and gt0 {gt0.shape} must have the same shape")
    idx0 = np.flatnonzero(pred0 >= 0)
    j = pred0[idx0]
    if j.size and j.max() >= gt1.size:
        raise ValueError(f"pred0 points to index {j.max()} but image 1 has {gt1.size} features")
    valid = (gt0[idx0] != IGNORE) & (gt1[j] != IGNORE)
    correct = valid & (gt0[idx0] == j)
    return idx0, correct, valid


def precision_recall(pred0: np.ndarray, gt0: np.ndarray, gt1: np.ndarray) -> dict[str, float]:
    """Precision, recall and counts of one pair (0/0 precision or recall reported as 0)."""
    _, correct, valid = classify_matches(pred0, gt0, gt1)
    num_gt = int((_as_labels(gt0, "gt0") >= 0).sum())
    tp, npred = int(correct.sum()), int(valid.sum())
    return {"precision": tp / npred if npred else 0.0, "recall": tp / num_gt if num_gt else 0.0,
            "num_correct": tp, "num_pred": npred, "num_gt": num_gt}


def pr_curve(scores: np.ndarray, correct: np.ndarray, num_gt: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision and recall after each prediction, ordered by decreasing score.

    Args:
        scores: (K,) match scores of the non-ignored predictions.
        correct: (K,) bool.
        num_gt: number of GT matches (recall denominator).
    Returns:
        precision (K,), recall (K,), sorted scores (K,). Ties are broken by a stable sort.
    """
    scores = np.asarray(scores, np.float64).reshape(-1)
    correct = np.asarray(correct, bool).reshape(-1)
    order = np.argsort(-scores, kind="stable")
    tp = np.cumsum(correct[order])
    k = np.arange(1, scores.size + 1)
    precision = tp / k
    recall = tp / num_gt if num_gt > 0 else np.zeros(scores.size)
    return precision, recall, scores[order]


def average_precision(precision: np.ndarray, recall: np.ndarray) -> float:
    """Step-rule area under a PR curve (arrays as returned by :func:`pr_curve`)."""
    if len(recall) == 0:
        return 0.0
    dr = np.diff(np.concatenate([[0.0], np.asarray(recall, np.float64)]))
    return float((dr * np.asarray(precision, np.float64)).sum())


def line_lengths(lines: np.ndarray) -> np.ndarray:
    """(L, 2, 2) segments -> (L,) lengths in pixels."""
    lines = np.asarray(lines, np.float64).reshape(-1, 2, 2)
    return np.linalg.norm(lines[:, 1] - lines[:, 0], axis=-1)


@dataclass
class MatchRecord:
    """Flat per-prediction and per-GT-match arrays pooled over the pairs of one evaluation.

    Prediction arrays (one entry per non-ignored prediction): ``scores``, ``correct``,
    ``length`` (image-0 line length, NaN for points), ``overlap`` (pair overlap), ``pair``.
    GT arrays (one entry per GT match ``gt0 >= 0``): ``gt_length``, ``gt_overlap``, ``gt_pair``.
    """

    scores: list = field(default_factory=list)
    correct: list = field(default_factory=list)
    length: list = field(default_factory=list)
    overlap: list = field(default_factory=list)
    pair: list = field(default_factory=list)
    gt_length: list = field(default_factory=list)
    gt_overlap: list = field(default_factory=list)
    gt_pair: list = field(default_factory=list)
    pair_overlap: list = field(default_factory=list)
    num_pairs: int = 0

    def _count_pairs(self, overlap_range: tuple[float, float] | None) -> int:
        if overlap_range is None:
            return self.num_pairs
        o = np.asarray(self.pair_overlap, np.float64)
        return int(((o >= overlap_range[0]) & (o < overlap_range[1])).sum())

    def add(self, pred0: np.ndarray, scores0: np.ndarray, gt0: np.ndarray, gt1: np.ndarray,
            overlap: float = np.nan, lengths0: np.ndarray | None = None) -> dict[str, float]:
        """Add one pair; returns its :func:`precision_recall`.

        ``scores0`` (N0,) are the per-feature match scores of image 0 (``matching_scores0`` /
        ``line_matching_scores0``); ``lengths0`` (N0,) the line lengths, None for points.
        """
        idx0, correct, valid = classify_matches(pred0, gt0, gt1)
        gt0 = _as_labels(gt0, "gt0")
        scores0 = np.asarray(scores0, np.float64).reshape(-1)
        if scores0.shape != gt0.shape:
            raise ValueError(f"scores0 {scores0.shape} and gt0 {gt0.shape} must have the same shape")
        lengths0 = np.full(gt0.shape, np.nan) if lengths0 is None else np.asarray(lengths0, np.float64)
        keep = idx0[valid]
        pid = self.num_pairs
        self.scores.append(scores0[keep])
        self.correct.append(correct[valid])
        self.length.append(lengths0[keep])
        self.overlap.append(np.full(keep.size, overlap, np.float64))
        self.pair.append(np.full(keep.size, pid, np.int64))
        gt_idx = np.flatnonzero(gt0 >= 0)
        self.gt_length.append(lengths0[gt_idx])
        self.gt_overlap.append(np.full(gt_idx.size, overlap, np.float64))
        self.gt_pair.append(np.full(gt_idx.size, pid, np.int64))
        self.pair_overlap.append(float(overlap))
        self.num_pairs += 1
        num_gt, tp, npred = gt_idx.size, int(correct.sum()), int(valid.sum())
        return {"precision": tp / npred if npred else 0.0, "recall": tp / num_gt if num_gt else 0.0,
                "num_correct": tp, "num_pred": npred, "num_gt": int(num_gt)}

    def arrays(self) -> dict[str, np.ndarray]:
        """All fields concatenated (empty arrays when nothing was added)."""
        out = {}
        for name in ("scores", "correct", "length", "overlap", "pair", "gt_length", "gt_overlap", "gt_pair"):
            parts = getattr(self, name)
            dtype = bool if name == "correct" else (np.int64 if "pair" in name else np.float64)
            out[name] = np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)
        return out

    def summary(self, length_range: tuple[float, float] | None = None,
                overlap_range: tuple[float, float] | None = None) -> dict:
        """Pooled precision, recall, AP and the PR curve, optionally restricted to lines whose
        image-0 length and pairs whose overlap lie in the half-open ranges ``[lo, hi)``."""
        a = self.arrays()
        sel, gsel = np.ones(a["scores"].size, bool), np.ones(a["gt_length"].size, bool)
        if length_range is not None:
            lo, hi = length_range
            sel &= (a["length"] >= lo) & (a["length"] < hi)
            gsel &= (a["gt_length"] >= lo) & (a["gt_length"] < hi)
        if overlap_range is not None:
            lo, hi = overlap_range
            sel &= (a["overlap"] >= lo) & (a["overlap"] < hi)
            gsel &= (a["gt_overlap"] >= lo) & (a["gt_overlap"] < hi)
        num_gt = int(gsel.sum())
        p, r, s = pr_curve(a["scores"][sel], a["correct"][sel], num_gt)
        tp = int(a["correct"][sel].sum())
        npred = int(sel.sum())
        return {
            "precision": tp / npred if npred else 0.0,
            "recall": tp / num_gt if num_gt else 0.0,
            "ap": average_precision(p, r),
            "num_correct": tp, "num_pred": npred, "num_gt": num_gt,
            "num_pairs": self._count_pairs(overlap_range),
            "curve": {"precision": p, "recall": r, "scores": s},
        }

    def splits(self) -> dict[str, dict]:
        """Summaries overall, per length bin and per overlap bin (keys ``all``, ``length/short``,
        ..., ``overlap/large``); curves included."""
        out = {"all": self.summary()}
        for name, rng in LENGTH_BINS.items():
            out[f"length/{name}"] = self.summary(length_range=rng)
        for name, rng in OVERLAP_BINS.items():
            out[f"overlap/{name}"] = self.summary(overlap_range=rng)
        return out


def strip_curves(summaries: dict) -> dict:
    """A copy of nested summaries without the ``curve`` arrays (for tables and JSON)."""
    if isinstance(summaries, dict):
        return {k: strip_curves(v) for k, v in summaries.items() if k != "curve"}
    return summaries


def error_auc(errors: Sequence[float] | np.ndarray, thresholds: Iterable[float]) -> dict[float, float]:
    """Area under the cumulative error curve up to each threshold, normalised to [0, 1].

    The recall at error e is the fraction of ALL pairs with error <= e (failures count as inf
    errors, so they lower every AUC); the curve is integrated with the trapezoid rule from 0 to
    the threshold, as SuperGlue's pose and homography AUC.
    """
    errors = np.sort(np.nan_to_num(np.asarray(errors, np.float64).reshape(-1), nan=np.inf))
    n = errors.size
    out = {}
    for t in thresholds:
        t = float(t)
        if n == 0:
            out[t] = 0.0
            continue
        recall = np.arange(1, n + 1) / n
        e = np.concatenate([[0.0], errors])
        r = np.concatenate([[0.0], recall])
        last = int(np.searchsorted(e, t, side="right"))
        ee = np.concatenate([e[:last], [t]])
        rr = np.concatenate([r[:last], [r[last - 1]]])
        out[t] = float(np.trapezoid(rr, ee) / t) if hasattr(np, "trapezoid") else float(np.trapz(rr, ee) / t)
    return out


# ----------------------------------------------------------------------------------------------
# Figures (OpenCV only)
# ----------------------------------------------------------------------------------------------

def ransac_iterations(inlier_ratio: float, sample_size: int, confidence: float, max_iters: int) -> int:
    """Iterations for ``confidence`` of drawing one all-inlier sample; ``max_iters`` at zero inliers."""
    p_good = float(inlier_ratio) ** sample_size
    if p_good <= 0.0:
        return int(max_iters)
    if p_good >= 1.0:
        return 0
    return int(min(max_iters, np.ceil(np.log(1.0 - confidence) / np.log(1.0 - p_good))))


def msac(n: int, sample_size: int, fit: Callable[[np.ndarray], np.ndarray],
         residuals: Callable[[np.ndarray], np.ndarray], threshold: float, refit: Callable[[np.ndarray], np.ndarray],
         max_iters: int, confidence: float, seed: int, batch: int) -> tuple[np.ndarray | None, np.ndarray]:
    """Batched MSAC with adaptive stopping and a least-squares polish: the loop the geometric
    evaluations share (homography, pure rotation); the models are theirs.

    Args:
        n: number of correspondences; sample_size: minimal sample.
        fit: (B, sample_size) indices -> (B, ...) models (non-finite ones are discarded).
        residuals: (B, ...) models -> (B, n) residuals (inf for unusable ones).
        threshold: inlier threshold on the residuals; MSAC cost = sum of min(r, threshold)^2.
        refit: (n,) inlier mask -> one model fitted to those inliers (two rounds, each kept only
            when it still has ``sample_size`` inliers).
        max_iters, confidence: sample budget and stopping confidence (:func:`ransac_iterations`);
        seed: the only source of randomness; batch: models hypothesised per step.
    Returns:
        the model (None when no sample gave ``sample_size`` inliers) and the inlier mask (n,).
    """
    rng = np.random.default_rng(seed)
    best_cost, best, best_inl = np.inf, None, np.zeros(n, bool)
    needed, it = max_iters, 0
    while it < min(needed, max_iters):
        b = min(batch, max_iters - it)
        # distinct correspondences per sample: argsort of random keys picks them without a loop
        idx = np.argsort(rng.random((b, n)), axis=1)[:, :sample_size]
        models = fit(idx)
        res = residuals(models)
        cost = (np.minimum(res, threshold) ** 2).sum(1)
        cost[~np.isfinite(models.reshape(b, -1)).all(1)] = np.inf
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best_cost, best, best_inl = cost[k], models[k], res[k] < threshold
            needed = ransac_iterations(best_inl.mean(), sample_size, confidence, max_iters)
        it += b
    if best is None or best_inl.sum() < sample_size:
        return None, np.zeros(n, bool)
    model, inl = best, best_inl
    for _ in range(2):
        cand = refit(inl)
        if not np.all(np.isfinite(cand)):
            break
        r = residuals(cand[None])[0]
        if (r < threshold).sum() < sample_size:
            break
        model, inl = cand, r < threshold
    return model, inl


def matched_segments(res, key: str = "orig_lines") -> tuple[np.ndarray, np.ndarray]:
    """Matched segments (M, 2, 2) of a TwoViewMatches in both images for geometry.

    Geometric estimation uses the sub-pixel LSD endpoints ``orig_lines`` by default: snapping to
    junctions (``lines``) moves endpoints by up to a few pixels off the detected edge. Falls back
    to ``lines`` when a FeatureDict has no ``key``.
    """
    lm = res.line_matches
    f0, f1 = res.features0, res.features1
    k = key if key in f0 and key in f1 else "lines"
    return np.asarray(f0[k])[lm[:, 0]].reshape(-1, 2, 2), np.asarray(f1[k])[lm[:, 1]].reshape(-1, 2, 2)
