"""Weight-free point + line matcher: nearest neighbours on nodes, endpoint scores on lines.

This is the "SG + Endpts" baseline of the GlueStick paper (Sec. 4) with the SuperGlue network
replaced by plain descriptor matching, so it runs without any weights and for any descriptor
(RootSIFT 128-d, SuperPoint 256-d, ...):

* Points. Every node (junctions first, then plain keypoints; lines share the junction nodes)
  is matched by mutual nearest neighbour on the cosine similarity ``S = d0^T d1``, with Lowe's
  ratio test and an optional absolute distance threshold.
* Lines. Line ``a`` of image 0 with endpoint nodes ``(a0, a1)`` and line ``b`` of image 1 with
  ``(b0, b1)`` get the order-agnostic endpoint score (paper Eq. 3, GlueStick's line assignment)
  ``raw(a, b) = 0.5 * max(S[a0, b0] + S[a1, b1], S[a0, b1] + S[a1, b0])``, in [-1, 1]. A
  dual-softmax with a temperature turns ``raw`` into an assignment; lines are matched by mutual
  nearest neighbour on it with a score threshold.

Everything is vectorised in torch (no loops over points or lines).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from ..config import merge_options

FeatureDict = Mapping[str, Any]
MatchDict = dict[str, np.ndarray]


class NNEndpointsMatcher:
    """Mutual-nearest-neighbour point matcher plus endpoint-score line matcher.

    Configuration (``default_conf``, override any subset with ``NNEndpointsMatcher(conf)``):

    * ``ratio_threshold`` (0.8): Lowe's ratio test on EUCLIDEAN (not squared) descriptor
      distances, ``d_1st < ratio_threshold * d_2nd``, applied in both directions (image 0 -> 1
      and 1 -> 0). Distances are computed from unit-norm descriptors as
      ``d = sqrt(2 - 2 * cos)``; the test is evaluated on squared distances against
      ``ratio_threshold ** 2``, which is the same test. A node whose other image has a single
      node has no second neighbour and passes. ``None`` disables the test.
    * ``distance_threshold`` (None): optional maximum EUCLIDEAN distance ``d_1st`` between the
      unit-norm descriptors of a match (in [0, 2]; e.g. 0.7 is a cosine of 0.755).
    * ``temperature`` (0.01): the raw line score is divided by it before the dual-softmax. Raw
      scores live in [-1, 1] but the spread that matters is small: RootSIFT cosines of unrelated
      descriptors are already ~0.6, so 0.05 flattens the softmax until almost nothing passes.
      0.01 with ``line_threshold`` 0.5 gave the best count/precision trade-off on Sacre-Coeur
      RootSIFT pairs (checked against the epipolar geometry of the point matches); SuperPoint's
      wider similarity spread makes the assignment close to hard mutual nearest neighbours.
    * ``line_dustbin`` (None): without it (default) the dual-softmax has NO dustbin: it is the
      geometric mean of the row softmax and the column softmax of ``raw / temperature``, so a
      line with a single plausible partner scores near 1 whatever its absolute similarity. Set it
      to a raw-score value (e.g. 0.6) to append a dustbin row and column filled with it before the
      softmaxes, GlueStick-style: then a line whose best raw score is below it gets a low score.
    * ``line_threshold`` (0.5): a mutual nearest neighbour line pair is kept when its
      dual-softmax score is strictly greater than this.

    Rejection of lines (a dual-softmax without a dustbin always finds "a best partner", so on
    images of different places it returns many confident lines); each rule is applied after the
    mutual check and threshold above:

    * ``line_ratio_threshold`` (None): Lowe's ratio test on the endpoint score, in both
      directions. The raw score is the mean cosine of the two endpoint pairs, so
      ``d = sqrt(2 - 2 * raw)`` is the Euclidean distance of the stacked endpoint descriptors
      (divided by sqrt 2); a line match needs ``d_best < ratio * d_second`` among the lines of
      the other image, from both sides. Lines with a single candidate pass.
    * ``line_point_consistency`` (False): a line match is dropped when one of its endpoint
      junctions is matched, as a point, to a node that is not an endpoint of the partner line
      (the point and line matches contradict each other).

    Whether a pair abstains is decided after the matcher, from its point and line matches
    together (``matcher.support``, :mod:`gluestick_loc.abstention`).

    Scores (all in [0, 1], and exactly 0 wherever the match is -1):

    * ``matching_scores0[i] = (1 + cos(d0_i, d1_j)) / 2`` for a match ``i -> j`` (the linear map of
      the cosine similarity from [-1, 1] to [0, 1]; equivalently ``1 - d^2 / 4``).
    * ``line_matching_scores0[a]`` = the dual-softmax score of the match.

    Descriptors are L2-normalised again here (a no-op for unit-norm input) so that the cosine and
    distance formulas hold whatever the extractor did.
    """

    default_conf: dict[str, Any] = {
        "ratio_threshold": 0.8,
        "distance_threshold": None,
        "line_threshold": 0.5,
        "temperature": 0.01,
        "line_dustbin": None,
        "line_ratio_threshold": None,
        "line_point_consistency": False,
    }

    def __init__(self, conf: Mapping[str, Any] | None = None):
        self.conf = merge_options(self.default_conf, conf, "NNEndpointsMatcher conf keys")
        if self.conf["temperature"] is None or self.conf["temperature"] <= 0:
            raise ValueError(f"temperature must be > 0, got {self.conf['temperature']}")
        r = self.conf["ratio_threshold"]
        if r is not None and not 0 < r <= 1:
            raise ValueError(f"ratio_threshold must be in (0, 1] or None, got {r}")
        r = self.conf["line_ratio_threshold"]
        if r is not None and not 0 < r <= 1:
            raise ValueError(f"line_ratio_threshold must be in (0, 1] or None, got {r}")

    @torch.no_grad()
    def __call__(self, feats0: FeatureDict, feats1: FeatureDict) -> MatchDict:
        """Match one image pair.

        feats0/feats1: FeatureDicts with ``descriptors`` (D, N) and optionally ``lines_junc_idx``
        (L, 2) (a dict without line keys has zero lines). Returns a MatchDict with
        ``matches0`` (N0,) int64, ``matching_scores0`` (N0,) float32, ``matches1`` (N1,),
        ``matching_scores1`` (N1,), ``line_matches0`` (L0,) int64, ``line_matching_scores0`` (L0,)
        float32, ``line_matches1`` (L1,), ``line_matching_scores1`` (L1,) and
        ``raw_line_scores`` (L0, L1) float32 (zeros when a side has no lines or no nodes).
        """
        desc0 = _descriptors(feats0, "feats0")
        desc1 = _descriptors(feats1, "feats1")
        if desc0.shape[0] != desc1.shape[0] and desc0.shape[1] and desc1.shape[1]:
            raise ValueError(
                f"Descriptor dimensions differ: feats0 has D={desc0.shape[0]}, feats1 has D={desc1.shape[0]}"
            )
        junc0 = _line_nodes(feats0, desc0.shape[1], "feats0")
        junc1 = _line_nodes(feats1, desc1.shape[1], "feats1")
        n0, n1 = desc0.shape[1], desc1.shape[1]
        l0, l1 = junc0.shape[0], junc1.shape[0]

        out: MatchDict = {
            "matches0": np.full(n0, -1, np.int64),
            "matching_scores0": np.zeros(n0, np.float32),
            "matches1": np.full(n1, -1, np.int64),
            "matching_scores1": np.zeros(n1, np.float32),
            "line_matches0": np.full(l0, -1, np.int64),
            "line_matching_scores0": np.zeros(l0, np.float32),
            "line_matches1": np.full(l1, -1, np.int64),
            "line_matching_scores1": np.zeros(l1, np.float32),
            "raw_line_scores": np.zeros((l0, l1), np.float32),
        }
        if n0 == 0 or n1 == 0:
            return out

        d0 = torch.nn.functional.normalize(torch.from_numpy(desc0), dim=0)
        d1 = torch.nn.functional.normalize(torch.from_numpy(desc1), dim=0)
        sim = d0.t() @ d1  # (N0, N1) cosine similarity

        m0, m1, s0, s1 = match_points(
            sim, self.conf["ratio_threshold"], self.conf["distance_threshold"]
        )
        out["matches0"], out["matches1"] = m0.numpy(), m1.numpy()
        out["matching_scores0"], out["matching_scores1"] = s0.numpy(), s1.numpy()

        if l0 == 0 or l1 == 0:
            return out
        raw = endpoint_line_scores(sim, torch.from_numpy(junc0), torch.from_numpy(junc1))
        scores = dual_softmax(raw, self.conf["temperature"], self.conf["line_dustbin"])
        lm0, lm1, ls0, ls1 = mutual_matches(scores, self.conf["line_threshold"])
        keep = lm0 >= 0
        if self.conf["line_ratio_threshold"] is not None:
            keep &= line_ratio_test(raw, lm0, self.conf["line_ratio_threshold"])
        if self.conf["line_point_consistency"]:
            keep &= consistent_with_points(lm0, torch.from_numpy(junc0), torch.from_numpy(junc1), m0)
        lm0, lm1, ls0, ls1 = _drop_line_matches(lm0, lm1, ls0, ls1, keep)
        out["raw_line_scores"] = raw.numpy().astype(np.float32)
        out["line_matches0"], out["line_matches1"] = lm0.numpy(), lm1.numpy()
        out["line_matching_scores0"] = ls0.numpy().astype(np.float32)
        out["line_matching_scores1"] = ls1.numpy().astype(np.float32)
        return out


def match_points(
    sim: torch.Tensor, ratio_threshold: float | None, distance_threshold: float | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours on a cosine-similarity matrix ``sim`` (N0, N1), N0, N1 >= 1.

    The ratio test (Euclidean distances, see NNEndpointsMatcher) and the distance threshold
    are applied in both directions before the mutual check. Returns matches0 (N0,) int64,
    matches1 (N1,) int64 (-1 = unmatched), scores0 (N0,), scores1 (N1,) float32 with
    score = (1 + cos) / 2 for matches and 0 otherwise.
    """
    valid0, nn0 = _nn_with_tests(sim, ratio_threshold, distance_threshold)
    valid1, nn1 = _nn_with_tests(sim.t(), ratio_threshold, distance_threshold)
    idx0 = torch.arange(sim.shape[0])
    mutual0 = valid0 & (nn1[nn0] == idx0) & valid1[nn0]
    matches0 = torch.where(mutual0, nn0, torch.full_like(nn0, -1))
    matches1 = torch.full((sim.shape[1],), -1, dtype=torch.int64)
    matches1[nn0[mutual0]] = idx0[mutual0]
    scores0 = torch.where(mutual0, ((1 + sim[idx0, nn0]) / 2).clamp(0, 1), torch.zeros(()))
    scores1 = torch.zeros(sim.shape[1])
    scores1[nn0[mutual0]] = scores0[mutual0]
    return matches0, matches1, scores0.float(), scores1.float()


def _nn_with_tests(
    sim: torch.Tensor, ratio_threshold: float | None, distance_threshold: float | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Row-wise nearest neighbour of ``sim`` (M, N) and whether it passes the tests."""
    k = min(2, sim.shape[1])
    top, idx = sim.topk(k, dim=1)
    # squared Euclidean distance between unit vectors; clamp rounding below 0
    dist2 = (2 - 2 * top).clamp(min=0)
    valid = torch.ones(sim.shape[0], dtype=torch.bool)
    if ratio_threshold is not None and k == 2:
        valid &= dist2[:, 0] < (ratio_threshold**2) * dist2[:, 1]
    if distance_threshold is not None:
        valid &= dist2[:, 0] <= distance_threshold**2
    return valid, idx[:, 0]


def endpoint_line_scores(
    sim: torch.Tensor, junc0: torch.Tensor, junc1: torch.Tensor
) -> torch.Tensor:
    """Order-agnostic line similarity from node similarities.

    sim: (N0, N1) node similarity; junc0: (L0, 2), junc1: (L1, 2) int64 endpoint node indices.
    Returns raw (L0, L1) = 0.5 * max(S[a0,b0] + S[a1,b1], S[a0,b1] + S[a1,b0]).
    """
    s_rows0 = sim[junc0[:, 0]]  # (L0, N1)
    s_rows1 = sim[junc0[:, 1]]
    same = s_rows0[:, junc1[:, 0]] + s_rows1[:, junc1[:, 1]]
    flipped = s_rows0[:, junc1[:, 1]] + s_rows1[:, junc1[:, 0]]
    return 0.5 * torch.maximum(same, flipped)


def dual_softmax(
    raw: torch.Tensor, temperature: float, dustbin: float | None = None
) -> torch.Tensor:
    """Geometric mean of the row and column softmaxes of ``raw / temperature`` (paper Eq. 2).

    raw: (L0, L1) with L0, L1 >= 1. With ``dustbin`` (in raw units) an extra column and row
    filled with it take part in the row / column softmax respectively; only the inner (L0, L1)
    block is returned. Output in [0, 1].
    """
    logits = raw / temperature
    if dustbin is not None:
        z = dustbin / temperature
        col = torch.full((raw.shape[0], 1), z, dtype=raw.dtype)
        row = torch.full((1, raw.shape[1]), z, dtype=raw.dtype)
        log_row = torch.cat([logits, col], 1).log_softmax(1)[:, :-1]
        log_col = torch.cat([logits, row], 0).log_softmax(0)[:-1]
    else:
        log_row = logits.log_softmax(1)
        log_col = logits.log_softmax(0)
    return (0.5 * (log_row + log_col)).exp()


def mutual_matches(
    scores: torch.Tensor, threshold: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours of an assignment ``scores`` (M, N), kept when score > threshold.

    Ties: first index wins (torch.max). Returns matches0 (M,), matches1 (N,) int64 (-1 =
    unmatched), scores0 (M,), scores1 (N,) with 0 wherever the match is -1.
    """
    best0, nn0 = scores.max(1)
    _, nn1 = scores.max(0)
    idx0 = torch.arange(scores.shape[0])
    keep = (nn1[nn0] == idx0) & (best0 > threshold)
    matches0 = torch.where(keep, nn0, torch.full_like(nn0, -1))
    matches1 = torch.full((scores.shape[1],), -1, dtype=torch.int64)
    matches1[nn0[keep]] = idx0[keep]
    scores0 = torch.where(keep, best0, torch.zeros(()))
    scores1 = torch.zeros(scores.shape[1], dtype=scores.dtype)
    scores1[nn0[keep]] = best0[keep]
    return matches0, matches1, scores0, scores1


def line_ratio_test(raw: torch.Tensor, matches0: torch.Tensor, ratio: float) -> torch.Tensor:
    """Ratio test on endpoint scores (see NNEndpointsMatcher), both directions.

    raw: (L0, L1) raw endpoint scores; matches0: (L0,) int64 partner or -1. Returns (L0,) bool,
    True where line ``a`` is matched and passes from both sides.
    """
    d2 = (2 - 2 * raw).clamp(min=0)  # squared distances
    ok = matches0 >= 0
    a = torch.nonzero(ok, as_tuple=True)[0]
    b = matches0[a]
    out = torch.zeros_like(ok)
    if a.numel() == 0:
        return out

    def second(d: torch.Tensor) -> torch.Tensor:  # (K, M): second smallest per row, inf when M == 1
        if d.shape[1] < 2:
            return torch.full((d.shape[0],), float("inf"), dtype=d.dtype)
        return d.topk(2, dim=1, largest=False).values[:, 1]

    best = d2[a, b]
    pass0 = best < ratio**2 * second(d2[a])
    pass1 = best < ratio**2 * second(d2[:, b].t())
    out[a] = pass0 & pass1
    return out


def consistent_with_points(line_matches0: torch.Tensor, junc0: torch.Tensor, junc1: torch.Tensor,
                           point_matches0: torch.Tensor) -> torch.Tensor:
    """(L0,) bool: matched lines none of whose endpoint nodes is point-matched outside the partner line.

    line_matches0: (L0,) partner line or -1; junc0 (L0, 2), junc1 (L1, 2) endpoint node indices;
    point_matches0: (N0,) partner node or -1.
    """
    ok = line_matches0 >= 0
    b = line_matches0.clamp(min=0)
    ends1 = junc1[b]  # (L0, 2) endpoint nodes of the partner line
    pm = point_matches0[junc0]  # (L0, 2) point partners of the line's endpoints
    contradicts = (pm >= 0) & (pm != ends1[:, :1]) & (pm != ends1[:, 1:])
    return ok & ~contradicts.any(1)


def _drop_line_matches(m0, m1, s0, s1, keep):
    """Unmatch the image-0 lines where ``keep`` is False, and their partners."""
    drop = (m0 >= 0) & ~keep
    if drop.any():
        m1 = m1.clone()
        s1 = s1.clone()
        m1[m0[drop]] = -1
        s1[m0[drop]] = 0
        m0 = torch.where(drop, torch.full_like(m0, -1), m0)
        s0 = torch.where(drop, torch.zeros_like(s0), s0)
    return m0, m1, s0, s1


def _descriptors(feats: FeatureDict, name: str) -> np.ndarray:
    if "descriptors" not in feats:
        raise KeyError(f"{name} has no 'descriptors' (expected float32 (D, N))")
    desc = np.asarray(feats["descriptors"])
    if desc.ndim != 2:
        raise ValueError(f"{name}['descriptors'] must be (D, N), got shape {desc.shape}")
    if "keypoints" in feats and len(feats["keypoints"]) != desc.shape[1]:
        raise ValueError(
            f"{name}: {len(feats['keypoints'])} keypoints but {desc.shape[1]} descriptor columns"
        )
    desc = np.ascontiguousarray(desc, dtype=np.float32)
    if not np.isfinite(desc).all():
        raise ValueError(f"{name}['descriptors'] contains NaN or inf")
    return desc


def _line_nodes(feats: FeatureDict, num_nodes: int, name: str) -> np.ndarray:
    """``lines_junc_idx`` as int64 (L, 2), validated against the node count; (0, 2) if absent."""
    junc = feats.get("lines_junc_idx")
    if junc is None:
        return np.zeros((0, 2), np.int64)
    junc = np.asarray(junc)
    if junc.size == 0:
        return np.zeros((0, 2), np.int64)
    if junc.ndim != 2 or junc.shape[1] != 2:
        raise ValueError(f"{name}['lines_junc_idx'] must be (L, 2), got shape {junc.shape}")
    junc = junc.astype(np.int64)
    if junc.min() < 0 or junc.max() >= num_nodes:
        raise ValueError(
            f"{name}['lines_junc_idx'] references node {int(junc.min()) if junc.min() < 0 else int(junc.max())}"
            f" but there are {num_nodes} nodes"
        )
    return junc


__all__ = [
    "NNEndpointsMatcher",
    "consistent_with_points",
    "line_ratio_test",
    "dual_softmax",
    "endpoint_line_scores",
    "match_points",
    "mutual_matches",
]
