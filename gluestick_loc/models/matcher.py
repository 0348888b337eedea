"""The numpy-facing GlueStick matcher: ``GlueStickMatcher(conf)(feats0, feats1) -> MatchDict``.

It resolves the weights (``gluestick_loc.weights``), converts one pair of FeatureDicts to a
batch of one for ``GlueStick``, and returns numpy matches; ``rescore_lines`` /
``rescore_points`` run the assignment again over allowed pairs only (``assignment``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from .gluestick import DEFAULT_CONF, GlueStick, merge_conf
from .assignment import masked_mutual_matches


class GlueStickMatcher:
    """``GlueStickMatcher(conf)(feats0, feats1) -> MatchDict`` for one image pair (batch 1).

    conf: every GlueStick key plus ``device`` ('cpu' | 'cuda' | 'auto') and
    ``allow_random_weights`` (False: ``weights: None`` means "find the released checkpoint"
    via ``gluestick_loc.weights``; True: keep the random init, for tests and training). Whether
    a pair abstains is decided after it, from its point and line matches together
    (``matcher.support``, :mod:`gluestick_loc.abstention`).

    FeatureDict fields used: keypoints (N,2), scores (N,), descriptors (D,N), image_size (W,H),
    lines (L,2,2), line_scores (L,), lines_junc_idx (L,2) (the line fields may be absent: no lines).
    Returns matches0/1, matching_scores0/1, line_matches0/1, line_matching_scores0/1 and
    raw_line_scores (L0, L1). Unlike the network's early return, line_matching_scores1 always
    has one entry per image-1 line.
    """

    default_conf: dict[str, Any] = {**DEFAULT_CONF, "device": "auto", "allow_random_weights": False}

    def __init__(self, conf: dict[str, Any] | None = None):
        conf = merge_conf(self.default_conf, conf)
        device = conf.pop("device")
        allow_random = conf.pop("allow_random_weights")
        if conf["weights"] is not None or not allow_random:
            from gluestick_loc.weights import resolve_weights

            # an explicit path is checked too (relative ones also against the project root)
            conf["weights"] = str(resolve_weights("gluestick_md", conf["weights"]))
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.conf = {**conf, "device": device, "allow_random_weights": allow_random}
        self.device = torch.device(device)
        self.model = GlueStick(conf, device=self.device).eval().to(self.device)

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

    def _rescore(self, raw: np.ndarray, allowed: np.ndarray, bin_score: Tensor, threshold: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Dual-softmax with ``bin_score`` over the ``allowed`` entries of ``raw`` (M, N) only,
        then mutual matches above ``threshold`` (``masked_mutual_matches``): matches0 (M,),
        matches1 (N,) int64, scores (float32, 0 where unmatched)."""
        return masked_mutual_matches(np.asarray(raw, np.float32), np.asarray(allowed, bool),
                                     float(bin_score.detach().cpu()), threshold)

    def rescore_lines(self, raw_line_scores: np.ndarray, allowed: np.ndarray, threshold: float | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The line assignment again, over the ``allowed`` (L0, L1) pairs only (guided matching).

        raw_line_scores (L0, L1) from a prediction; the other pairs get -inf before the line
        dual-softmax (same dustbin; ``threshold`` None: the line threshold), so a line whose
        candidates were all removed goes to its dustbin. Returns line_matches0 (L0,),
        line_matches1 (L1,) int64 and their scores (float32, 0 where unmatched).
        """
        thr = self.model.conf["line_filter_threshold"] if threshold is None else threshold
        thr = self.model.conf["filter_threshold"] if thr is None else thr
        return self._rescore(raw_line_scores, allowed, self.model.line_bin_score, thr)

    def rescore_points(self, raw_point_scores: np.ndarray, allowed: np.ndarray, threshold: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``rescore_lines`` for the points: raw_point_scores (N0, N1) from ``__call__(...,
        point_scores=True)``, the point dustbin, ``threshold`` None: ``filter_threshold``."""
        thr = self.model.conf["filter_threshold"] if threshold is None else threshold
        return self._rescore(raw_point_scores, allowed, self.model.bin_score, thr)

    def __call__(self, feats0: dict[str, Any], feats1: dict[str, Any], point_scores: bool = False) -> dict[str, Any]:
        """Match one pair; ``point_scores``: also return ``raw_point_scores`` (N0, N1) float32,
        for guided point matching (``rescore_points``)."""
        data = {**self._to_batch(feats0, 0), **self._to_batch(feats1, 1)}
        with torch.inference_mode():
            pred = self.model(data, point_scores=point_scores)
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
        if point_scores:
            out["raw_point_scores"] = (np_("raw_point_scores", "float32") if "raw_point_scores" in pred
                                       else np.zeros((len(out["matches0"]), len(out["matches1"])), np.float32))
        if "adaptive" in pred:  # blocks run, nodes per block, abstained early (models.adaptive)
            out["adaptive"] = pred["adaptive"]
        if "raw_line_scores" in pred:
            out["raw_line_scores"] = np_("raw_line_scores", "float32")
        else:  # early return (an image without nodes): no lines can match
            out["raw_line_scores"] = np.zeros((n_lines0, n_lines1), np.float32)
            out["line_matching_scores1"] = np.zeros(n_lines1, np.float32)
        return out
