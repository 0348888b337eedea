"""Evaluation 4: pairs that share nothing -- every match a matcher returns on them is wrong.

A retrieval list always holds wrong images; a matcher that fabricates confident matches on
them makes localization pick the wrong place. This evaluation measures abstention.

Data (:func:`make_pairs`, deterministic in ``seed``). Four groups of image pairs, every image
of a pair from a different place:

* ``photo/photo``: each held-out landmark photo (the homography evaluation's photos) against
  each photo of another place (``other_photos``, the facade pair);
* ``photo/synthetic``: each held-out photo against a rendered frame of the synthetic room or
  stairs of seed ``seed`` (alternating);
* ``room/stairs``: frame ``k`` of the synthetic room against frame ``k`` of the synthetic stairs
  (different scenes, same renderer);
* ``procedural/photo``: a procedural image (:func:`gluestick_loc.training.data.procedural_image`,
  generator ``default_rng([seed, 4242, k])``) against a held-out photo.

A fifth group, ``room/room no overlap``, holds frame pairs of the same synthetic room whose image
overlap (:func:`~.depth_pairs.pair_overlap`) is exactly 0: the same textures and layout, no
common surface. It is reported separately (repeated structure can make such matches look right)
and is not part of the ``all`` row.

Metrics per configuration: mean point / line matches per pair, the share of pairs with >= 15
point (line) matches, the score distribution of the returned matches (histogram over ten bins
of [0, 1], counts above 0.5 and 0.9), per group and over all groups; every match score is kept
for the precision-abstention view (:func:`abstention_curve`), which sets these false matches
against the precision on the homography pairs at the same score thresholds.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

MANY = 15  # a pair with this many matches or more would pass a typical localization inlier check
GROUPS = ("photo/photo", "photo/synthetic", "room/stairs", "procedural/photo")
NO_OVERLAP = "room/room no overlap"
HIST_BINS = np.linspace(0.0, 1.0, 11)


def _frames(root: Path, count: int) -> list[tuple[str, np.ndarray]]:
    """``count`` frames evenly spaced over a generated scene, grayscale."""
    from ..datasets import sevenscenes
    from .depth_pairs import load_frames

    names = load_frames(root)[0]
    idx = np.unique(np.linspace(0, len(names) - 1, min(count, len(names))).round().astype(int))
    out = []
    for i in idx:
        img = cv2.imread(str(sevenscenes.color_path(root, names[i])), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise FileNotFoundError(f"Could not read synthetic frame {sevenscenes.color_path(root, names[i])}")
        out.append((names[i], img))
    return out


def no_overlap_pairs(root: Path, count: int) -> list[tuple[str, str]]:
    """Up to ``count`` frame pairs of one scene with zero image overlap, evenly spaced in name order."""
    from .depth_pairs import camera_matrix, load_frames, pair_overlap, read_depth_or_empty, relative_pose

    names, camera, poses = load_frames(root)
    K = camera_matrix(camera)
    size = (camera["width"], camera["height"])
    depths = {n: read_depth_or_empty(root, n, size) for n in names}
    cands = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]
             if pair_overlap(depths[a], depths[b], K, K, relative_pose(poses[a], poses[b])) == 0.0
             and pair_overlap(depths[b], depths[a], K, K, relative_pose(poses[b], poses[a])) == 0.0]
    if not cands:
        return []
    idx = np.unique(np.linspace(0, len(cands) - 1, min(count, len(cands))).round().astype(int))
    return [cands[i] for i in idx]


def make_pairs(photos: Sequence[str | Path], other_photos: Sequence[str | Path], room_root: Path,
               stairs_root: Path, seed: int = 0, max_size: int = 512, num_synthetic: int = 6,
               num_procedural: int = 4, num_no_overlap: int = 8) -> list[dict]:
    """The fixed unrelated pairs (module docstring). Returns dicts ``name``, ``group``, ``image0``, ``image1``."""
    from ..training.data import procedural_image
    from .homography import load_gray

    held = [(Path(p).stem, load_gray(p, max_size)) for p in sorted(map(str, photos))]
    other = [(Path(p).stem, load_gray(p, max_size)) for p in sorted(map(str, other_photos))]
    room = _frames(room_root, num_synthetic)
    stairs = _frames(stairs_root, num_synthetic)
    if not held:
        raise FileNotFoundError("unrelated evaluation: no held-out photo")
    pairs = []
    for n0, a in held:
        for n1, b in other:
            pairs.append({"group": "photo/photo", "name": f"{n0}|{n1}", "image0": a, "image1": b})
    for k, (n0, a) in enumerate(held):
        n1, b = (room if k % 2 == 0 else stairs)[k // 2 % len(room)]
        pairs.append({"group": "photo/synthetic", "name": f"{n0}|{'room' if k % 2 == 0 else 'stairs'}/{n1}",
                      "image0": a, "image1": b})
    for (n0, a), (n1, b) in zip(room, stairs):
        pairs.append({"group": "room/stairs", "name": f"room/{n0}|stairs/{n1}", "image0": a, "image1": b})
    for k in range(num_procedural):
        proc = procedural_image(np.random.default_rng([seed, 4242, k]), (512, 384))
        n1, b = held[k % len(held)]
        pairs.append({"group": "procedural/photo", "name": f"procedural{k}|{n1}", "image0": proc, "image1": b})
    if num_no_overlap:
        from ..datasets import sevenscenes

        for a, b in no_overlap_pairs(room_root, num_no_overlap):
            pairs.append({"group": NO_OVERLAP, "name": f"room/{a}|room/{b}",
                          "image0": cv2.imread(str(sevenscenes.color_path(room_root, a)), cv2.IMREAD_GRAYSCALE),
                          "image1": cv2.imread(str(sevenscenes.color_path(room_root, b)), cv2.IMREAD_GRAYSCALE)})
    return pairs


def _summary(per_pair: list[dict]) -> dict:
    if not per_pair:
        return {"num_pairs": 0}
    out: dict = {"num_pairs": len(per_pair)}
    for kind in ("points", "lines"):
        n = np.array([p[f"num_{kind}"] for p in per_pair], np.float64)
        s = np.concatenate([p[f"{kind}_scores"] for p in per_pair]) if per_pair else np.zeros(0)
        out[kind] = {"mean_per_pair": float(n.mean()), "max_per_pair": int(n.max()),
                     f"share_pairs_ge{MANY}": float((n >= MANY).mean()),
                     "num_above_0.5": int((s > 0.5).sum()), "num_above_0.9": int((s > 0.9).sum()),
                     "score_hist": np.histogram(np.clip(s, 0, 1), HIST_BINS)[0].tolist(),
                     "score_median": float(np.median(s)) if s.size else None}
    return out


def evaluate(matcher: Callable, pairs: Sequence[dict]) -> dict:
    """Match every pair; ``{"groups": {group: summary}, "all": summary, "per_pair": [...], "time_s"}``.

    ``all`` pools the groups of :data:`GROUPS` (not :data:`NO_OVERLAP`). A summary holds, for
    ``points`` and ``lines``: ``mean_per_pair``, ``max_per_pair``, ``share_pairs_ge15``,
    ``num_above_0.5``, ``num_above_0.9``, ``score_hist`` (counts over :data:`HIST_BINS`),
    ``score_median``. Per pair: ``num_points``, ``num_lines`` and the scores of the matches.
    """
    t = time.time()
    per_pair = []
    for pair in pairs:
        res = matcher(pair["image0"], pair["image1"])
        per_pair.append({"name": pair["name"], "group": pair["group"],
                         "num_points": int(len(res.point_matches)), "num_lines": int(len(res.line_matches)),
                         "points_scores": np.asarray(res.point_scores, np.float64),
                         "lines_scores": np.asarray(res.line_scores, np.float64)})
    groups = {g: _summary([p for p in per_pair if p["group"] == g])
              for g in (*GROUPS, NO_OVERLAP) if any(p["group"] == g for p in per_pair)}
    return {"groups": groups, "all": _summary([p for p in per_pair if p["group"] in GROUPS]),
            "per_pair": per_pair, "time_s": time.time() - t}


def abstention_curve(scores: np.ndarray, correct: np.ndarray, unrelated_scores: np.ndarray, num_unrelated: int,
                     thresholds: Sequence[float]) -> dict[str, list[float]]:
    """Precision-abstention view at score thresholds (a match is kept when its score > t).

    Args:
        scores, correct: (K,) scores and correctness of the non-ignored matches of the
            homography pairs (pooled, :class:`~.matching.MatchRecord`).
        unrelated_scores: (U,) scores of every match on the unrelated pairs (all wrong).
        num_unrelated: number of unrelated pairs.
    Returns:
        per threshold: ``precision`` of the kept homography matches, ``kept`` (their share of
        all matches; 1 - kept is the share abstained) and ``unrelated_per_pair`` (kept false
        matches per unrelated pair).
    """
    scores, correct = np.asarray(scores, np.float64), np.asarray(correct, bool)
    u = np.asarray(unrelated_scores, np.float64)
    out = {"threshold": [], "precision": [], "kept": [], "unrelated_per_pair": []}
    for t in thresholds:
        k = scores > t
        out["threshold"].append(float(t))
        out["precision"].append(float(correct[k].mean()) if k.any() else float("nan"))
        out["kept"].append(float(k.mean()) if scores.size else 0.0)
        out["unrelated_per_pair"].append(float((u > t).sum() / max(1, num_unrelated)))
    return out


def draw_abstention(curves: dict[str, dict], path: str | Path, title: str) -> None:
    """Homography precision (y) against the share of matches abstained (x), one curve per config."""
    from ..viz.pr_curves import draw_pr_curves

    out = []
    for name, c in curves.items():
        x, y = 1 - np.asarray(c["kept"]), np.asarray(c["precision"])
        ok = np.isfinite(y)  # no match kept: no precision
        out.append((name, x[ok], y[ok]))
    draw_pr_curves(out, path, title=title, xlabel="share abstained (score <= t)")
