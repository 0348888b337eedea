"""Localize one query from its point and line matches to lifted database images.

For a query and its retrieved database images (best first), every point match
``query node i -> db node j`` whose db node was lifted gives a 2D-3D point correspondence
(query keypoint i, ``points3D[j]`` of that db image), and every line match
``query line a -> db line b`` with a lifted db line a 2D-3D line correspondence (query segment
a, ``lines3D[b]``). Only the top ``num_db`` database images are used, and one with fewer than
``min_matches`` usable correspondences (points + lines) is skipped: its few matches are mostly
wrong and only slow RANSAC down.

Deduplication (``dedup``): the same query keypoint (or line) is usually matched in several
database images, each giving its own 3D point (the same scene point seen in several depth
maps, or different ones when the matches disagree).

* ``"best"`` (default): keep one 3D point per query keypoint / one 3D line per query line,
  the one with the highest matching score (ties go to the better-ranked database image).
  RANSAC then scores distinct observations, so inlier counts are not inflated by repeats and it
  runs on a few times fewer correspondences.
* ``"none"``: keep them all (hloc's choice for points): a wrong match in one database image can
  be outvoted by right ones in others, at the price of a longer RANSAC.

2D coordinates handed to the estimators follow COLMAP (hloc keypoints + 0.5). Query lines use
the detector's sub-pixel segments (``orig_lines``) by default.

The stage, like hloc's ``localize_sfm.main``: :func:`main` localizes every query of a scene
from files (features.h5, pairs, matches.h5, lifted.h5) into an output folder::

    logs.jsonl     one JSON line per query (see :func:`localize`), query order
    results.txt    hloc format, world-to-camera; a failed query gets its top-1 database pose
    results.txt_logs.pkl  hloc's logs (what its ``visualize_loc`` reads), from ``hloc_loc/``:
                   one entry per query, kept before the query is journaled
    metrics.json   failures, timings, and with ground truth the errors and recalls
    figures/       reprojection figures of the named queries and of the first N of the scene,
                   when localized (drawn before the query is journaled: a resumed run has
                   every figure an uninterrupted run has)

The queries run through :mod:`gluestick_loc.executors` (``executor``: in this process, on
Dask, or one shard ``I/N`` of a job array whose entries go to ``logs.jsonl.parts/`` until a run
without a shard merges them). One run writes an output folder at a time (``logs.jsonl.lock``).

It resumes an interrupted run (queries already in ``logs.jsonl`` are kept) and recomputes
everything when the provenance of its inputs or settings changed
(:mod:`gluestick_loc.provenance`). Each log entry keeps the digest of its query's inputs
(``inputs``: its features, its retrieved images with their matches and lifted entries); a query
whose inputs changed is localized again alone, and the log names it. Matches whose indices do
not fit the features are refused (:class:`CorruptInputError`, naming the file and the pair).

A resumed run gives the same bits as an uninterrupted one: each query's RANSAC is seeded by
``ransac.seed`` alone, and so is the C library's ``rand()``, which PoseLib's line solvers
(p2p1ll, p1p2ll, p3ll: the re3q3 rotation solver) use for a random preconditioning rotation.
Without that reseed (:func:`~gluestick_loc.localization.solvers.seed_c_rand`, done by
:func:`~gluestick_loc.localization.hybrid_ransac.estimate_pose`) a query's pose depended, by 1-2 ulp, on how many
solver calls the process had made before it.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .. import executors, provenance
from ..config import merge_options
from ..utils.fs import Journal, read_journal, write_jsonl
from ..utils.geometry import Pose
from ..utils.io import read_image
from . import pose_verification
from .hybrid_ransac import estimate_pose, normalize_pixels, parse_camera
from .hybrid_ransac import check_conf as check_ransac_conf
from .pose_verification import PoseVerificationConfig
from .scoring import ScoringData, line_errors, point_errors
from .results import collect_hloc_logs, hloc_loc_entry_from_files, save_loc_entry

logger = logging.getLogger(__name__)
# The code whose edits change this stage's outputs (provenance.code_digest).
CODE = ("localization", "utils.geometry", "features", "match", "datasets.pairs")
METHODS = ("hybrid", "pycolmap")
HLOC_LOC_DIR = "hloc_loc"  # per-query hloc log entries, collected into results.txt_logs.pkl

DEDUP_MODES = ("best", "none")


@dataclass
class LocalizeConfig:
    """Options of :func:`localize`; ``ransac`` goes to the hybrid RANSAC's ``estimate_pose``."""

    num_db: int = 10  # top-k retrieved database images used per query
    min_matches: int = 10  # skip a database image with fewer usable correspondences
    min_match_score: float = 0.0  # drop matches scoring below
    use_points: bool = True
    use_lines: bool = True
    dedup: str = "best"
    query_line_key: str = "orig_lines"
    ransac: dict = field(default_factory=dict)
    # ransac.point_threshold / line_threshold are pixels of a query this wide and scale with the
    # query's width (InLoc: hloc's 48 px at the iPhone's 4032 px is 12 px at 1008 px); None: the
    # thresholds are pixels of every query as it is.
    threshold_width: Any = None  # a positive int or None, checked by make() (the config schema types it Any too)
    # choose among RANSAC hypotheses by rendering the database into each (:mod:`.pose_verification`)
    pose_verification: dict = field(default_factory=dict)

    @classmethod
    def make(cls, conf: "LocalizeConfig | Mapping[str, Any] | None") -> "LocalizeConfig":
        out = merge_options(cls, conf, "localization options")
        out.verification()  # checked here, not at the first query
        if out.dedup not in DEDUP_MODES:
            raise ValueError(f"dedup must be one of {DEDUP_MODES}, got {out.dedup!r}")
        if not (out.use_points or out.use_lines):
            raise ValueError("At least one of use_points / use_lines must be true")
        if out.threshold_width is not None:
            if isinstance(out.threshold_width, bool) or not isinstance(out.threshold_width, int) \
                    or out.threshold_width <= 0:
                raise ValueError(f"localization.threshold_width must be a positive number of pixels or null, "
                                 f"got {out.threshold_width!r}")
            missing = [k for k in ("point_threshold", "line_threshold") if k not in out.ransac]
            if missing:
                raise ValueError(f"localization.threshold_width scales ransac.{' and ransac.'.join(missing)}, "
                                 f"which the config does not set")
        return out

    def verification(self) -> PoseVerificationConfig:
        return merge_options(PoseVerificationConfig, self.pose_verification,
                             "localization.pose_verification options").check()

    def ransac_conf(self, camera: Mapping | None = None) -> dict:
        """RANSAC options with the solvers restricted to the enabled correspondence types and,
        with ``threshold_width``, the pixel thresholds scaled to the query ``camera``'s width."""
        conf = dict(self.ransac)
        if self.threshold_width is not None:
            if camera is None or "width" not in camera:
                raise ValueError("localization.threshold_width needs the query camera's width")
            factor = float(camera["width"]) / float(self.threshold_width)
            for key in ("point_threshold", "line_threshold"):
                conf[key] = float(conf[key]) * factor
        solvers = list(conf.get("solvers", ["p3p", "p2p1l", "p1p2l", "p3l"]))
        if not self.use_lines:
            solvers = [s for s in solvers if s == "p3p"]
        if not self.use_points:
            solvers = [s for s in solvers if s == "p3l"]
        conf["solvers"] = solvers
        return conf


@dataclass
class Correspondences:
    """2D-3D correspondences of one query, gathered over its database images.

    points2D (N, 2) hloc pixels of the query keypoints; points3D (N, 3) world; point_query_idx
    (N,) query node index; point_db (N,) index into ``db_names``; point_scores (N,).
    lines2D (M, 2, 2) hloc pixels of query segments; lines3D (M, 2, 3) world endpoints, endpoint
    k lifted from db endpoint k (matched lines may be flipped: the estimators treat lines as
    infinite); line_query_idx, line_db, line_scores (M,). db_names: the images used;
    db_counts {name: [points, lines]} for every retrieved image looked at.
    """

    points2D: np.ndarray
    points3D: np.ndarray
    point_query_idx: np.ndarray
    point_db: np.ndarray
    point_scores: np.ndarray
    lines2D: np.ndarray
    lines3D: np.ndarray
    line_query_idx: np.ndarray
    line_db: np.ndarray
    line_scores: np.ndarray
    db_names: list[str]
    db_counts: dict[str, list[int]]

    @property
    def num_points(self) -> int:
        return len(self.points3D)

    def subset(self, points: np.ndarray, lines: np.ndarray) -> "Correspondences":
        """The correspondences selected by ``points`` / ``lines`` (bool masks or indices)."""
        return Correspondences(
            self.points2D[points], self.points3D[points], self.point_query_idx[points], self.point_db[points],
            self.point_scores[points], self.lines2D[lines], self.lines3D[lines], self.line_query_idx[lines],
            self.line_db[lines], self.line_scores[lines], self.db_names, self.db_counts)

    @property
    def num_lines(self) -> int:
        return len(self.lines3D)


def _usable(m0: np.ndarray, s0: np.ndarray, lifted_valid: np.ndarray, min_score: float) -> np.ndarray:
    """Query indices whose match (index into the db features, -1 = none) scores at least
    ``min_score`` and lands on a lifted db feature."""
    if len(m0) == 0:
        return np.zeros(0, np.int64)
    i = np.flatnonzero((m0 >= 0) & (s0 >= min_score))
    i = i[m0[i] < len(lifted_valid)]
    return i[lifted_valid[m0[i]]]


def _empty() -> Correspondences:
    z = np.zeros(0, np.int64)
    return Correspondences(np.zeros((0, 2)), np.zeros((0, 3)), z, z, np.zeros(0), np.zeros((0, 2, 2)),
                           np.zeros((0, 2, 3)), z, z, np.zeros(0), [], {})


def gather(query_feats: Mapping[str, np.ndarray], db_items: Sequence[tuple[str, Mapping, Mapping]],
           conf: LocalizeConfig | Mapping | None = None) -> Correspondences:
    """Collect correspondences of a query.

    Args:
        query_feats: FeatureDict of the query.
        db_items: ``(db_name, matches, lifted)`` best retrieved first; ``matches`` a MatchDict
            indexed by the query (``matches0`` into the db nodes, ``line_matches0`` into the db
            lines), ``lifted`` a :mod:`.lift_db` entry of the db image.
    """
    conf = LocalizeConfig.make(conf)
    kq = np.asarray(query_feats["keypoints"], np.float64)
    lq = np.asarray(query_feats[conf.query_line_key], np.float64).reshape(-1, 2, 2)
    P2, P3, Pq, Pd, Ps, L2, L3, Lq, Ld, Ls = ([] for _ in range(10))
    used: list[str] = []
    counts: dict[str, list[int]] = {}
    for name, m, lifted in db_items[: conf.num_db]:
        m0 = np.asarray(m["matches0"], np.int64)
        s0 = np.asarray(m["matching_scores0"], np.float64)
        if len(m0) != len(kq):
            raise ValueError(f"Matches with {name} have {len(m0)} query entries, the query has {len(kq)} nodes")
        ip = _usable(m0, s0, np.asarray(lifted["points_valid"], bool), conf.min_match_score)
        lm0 = np.asarray(m.get("line_matches0", np.zeros(0)), np.int64)
        ls0 = np.asarray(m.get("line_matching_scores0", np.zeros(0)), np.float64)
        if len(lm0) and len(lm0) != len(lq):
            raise ValueError(f"Line matches with {name} have {len(lm0)} query entries, the query has {len(lq)} lines")
        il = _usable(lm0, ls0, np.asarray(lifted["lines_valid"], bool), conf.min_match_score)
        counts[name] = [int(len(ip)), int(len(il))]
        # The database images are chosen on all usable matches whatever the variant uses, so
        # points-only, lines-only and points+lines runs see the same images and point matches.
        if len(ip) + len(il) < conf.min_matches:
            continue
        if not conf.use_points:
            ip = ip[:0]
        if not conf.use_lines:
            il = il[:0]
        k = len(used)
        used.append(name)
        P2.append(kq[ip]); P3.append(np.asarray(lifted["points3D"], np.float64)[m0[ip]])
        Pq.append(ip); Pd.append(np.full(len(ip), k)); Ps.append(s0[ip])
        L2.append(lq[il]); L3.append(np.asarray(lifted["lines3D"], np.float64)[lm0[il]])
        Lq.append(il); Ld.append(np.full(len(il), k)); Ls.append(ls0[il])
    if not used:
        c = _empty()
        c.db_counts = counts
        return c
    corr = Correspondences(
        np.concatenate(P2).reshape(-1, 2), np.concatenate(P3).reshape(-1, 3), np.concatenate(Pq).astype(np.int64),
        np.concatenate(Pd).astype(np.int64), np.concatenate(Ps),
        np.concatenate(L2).reshape(-1, 2, 2), np.concatenate(L3).reshape(-1, 2, 3), np.concatenate(Lq).astype(np.int64),
        np.concatenate(Ld).astype(np.int64), np.concatenate(Ls), used, counts)
    return deduplicate(corr, conf.dedup)


def _keep_best(query_idx: np.ndarray, db_rank: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Indices keeping, per query index, the highest score (then the best db rank)."""
    if len(query_idx) == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort((db_rank, -scores, query_idx))
    q = query_idx[order]
    first = np.r_[True, q[1:] != q[:-1]]
    return np.sort(order[first])


def deduplicate(corr: Correspondences, mode: str = "best") -> Correspondences:
    """Apply a ``dedup`` mode (see the module doc) to gathered correspondences."""
    if mode == "none":
        return corr
    if mode != "best":
        raise ValueError(f"dedup must be one of {DEDUP_MODES}, got {mode!r}")
    return corr.subset(_keep_best(corr.point_query_idx, corr.point_db, corr.point_scores),
                       _keep_best(corr.line_query_idx, corr.line_db, corr.line_scores))


def estimate(corr: Correspondences, camera: Mapping, conf: LocalizeConfig | Mapping | None = None
             ) -> tuple[Pose | None, dict]:
    """Hybrid RANSAC on gathered correspondences. Returns (pose or None on failure, info).
    Deterministic given ``ransac.seed`` (see :func:`~gluestick_loc.localization.solvers.seed_c_rand`)."""
    conf = LocalizeConfig.make(conf)
    pts = corr.points2D + 0.5 if conf.use_points else np.zeros((0, 2))
    P3 = corr.points3D if conf.use_points else np.zeros((0, 3))
    lns = corr.lines2D + 0.5 if conf.use_lines else np.zeros((0, 2, 2))
    L3 = corr.lines3D if conf.use_lines else np.zeros((0, 2, 3))
    if len(P3) + len(L3) == 0:
        return None, {"success": False, "reason": "no correspondences", "num_inliers_points": 0,
                      "num_inliers_lines": 0, "iterations": 0, "solver_counts": {},
                      "inliers_points": np.zeros(0, bool), "inliers_lines": np.zeros(0, bool)}
    pose, info = estimate_pose(pts, P3, lns, L3, dict(camera), conf.ransac_conf(camera))
    return (Pose.from_any(pose) if info.get("success") else None), info


def _inliers_at(pose: Pose, corr: Correspondences, camera: Mapping, conf: LocalizeConfig
                ) -> tuple[np.ndarray, np.ndarray]:
    """Inlier masks of ``pose`` over the enabled types of ``corr`` at the RANSAC thresholds
    (length 0 for a disabled type, as :func:`estimate`'s masks)."""
    ransac = check_ransac_conf(conf.ransac_conf(camera))
    intr, dist = parse_camera(dict(camera))
    n_p = corr.num_points if conf.use_points else 0
    n_l = corr.num_lines if conf.use_lines else 0
    data = ScoringData(normalize_pixels(corr.points2D[:n_p] + 0.5, intr, dist), corr.points3D[:n_p],
                       normalize_pixels(corr.lines2D[:n_l] + 0.5, intr, dist), corr.lines3D[:n_l], intr[:2])
    R, t = np.asarray(pose.R)[None], np.asarray(pose.t)[None]
    pe, le = point_errors(R, t, data)[0], line_errors(R, t, data)[0]
    return pe <= float(ransac["point_threshold"]) ** 2, le <= float(ransac["line_threshold"]) ** 2


def estimate_verified(corr: Correspondences, camera: Mapping, conf: LocalizeConfig,
                      views: Callable[[], Sequence[pose_verification.DenseView]],
                      query: Callable[[], np.ndarray]) -> tuple[Pose | None, dict, dict]:
    """:func:`estimate`, then pose verification among RANSAC's hypotheses
    (:mod:`.pose_verification`): ``views()`` the retrieved images' dense views, ``query()`` the
    normalised query, each called only when there is a choice. Returns (pose, info, record),
    ``record`` = ``{"inliers": [per hypothesis], "scores": [...], "chosen": k}`` for the log; with
    a single hypothesis the result is :func:`estimate`'s, bit for bit."""
    pv = conf.verification()
    n_p = corr.num_points if conf.use_points else 0
    n_l = corr.num_lines if conf.use_lines else 0

    runs: list[dict] = []

    def on(points: np.ndarray, lines: np.ndarray):
        sub = Correspondences.subset(corr, np.r_[points, np.zeros(corr.num_points - n_p, bool)],
                                     np.r_[lines, np.zeros(corr.num_lines - n_l, bool)])
        c = conf
        if runs:  # a later hypothesis gets no more iterations than the first run took
            cap = max(int(runs[0].get("iterations", 0)), int(check_ransac_conf(conf.ransac)["min_iterations"]))
            c = replace(conf, ransac={**conf.ransac, "max_iterations": cap})
        pose, info = estimate(sub, camera, c)
        runs.append(info)
        return pose, info

    cands = pose_verification.hypotheses(n_p, n_l, on, lambda pose: _inliers_at(pose, corr, camera, conf), pv)
    if not cands:
        pose, info = estimate(corr, camera, conf)  # the failure, as estimate reports it
        return pose, info, {"inliers": [], "scores": [], "chosen": 0}
    k, scores = pose_verification.choose(cands, views, query, camera, pv)
    best = cands[k]
    info = best.info
    if k > 0:  # its RANSAC ran on a subset: the masks and counts over all correspondences
        info = {**info, "inliers_points": best.inliers_points, "inliers_lines": best.inliers_lines,
                "num_inliers_points": int(best.inliers_points.sum()),
                "num_inliers_lines": int(best.inliers_lines.sum())}
    record = {"inliers": [c.num_inliers for c in cands], "scores": [float(x) for x in scores], "chosen": k}
    return best.pose, info, record


def localize(query_name: str, query_feats: Mapping[str, np.ndarray], camera: Mapping,
             db_items: Sequence[tuple[str, Mapping, Mapping]], conf: LocalizeConfig | Mapping | None = None,
             verify: tuple[Callable[[], Sequence], Callable[[], np.ndarray]] | None = None
             ) -> tuple[Pose | None, dict, Correspondences, dict]:
    """Localize one query (see the module doc).

    Returns:
        pose: world-to-camera :class:`Pose`, None when localization failed.
        log: JSON-ready dict: ``name``, ``success``, ``reason``, ``num_db_retrieved``,
            ``num_db_used``, ``db_counts``, correspondences and inliers by type
            (``num_points``, ``num_lines``, ``num_inliers_points``, ``num_inliers_lines``),
            ``solver_counts``, ``solver`` (the minimal solver whose sample won, see
            ``estimate_pose``), ``iterations``, ``time_gather_ms``, ``time_ransac_ms``, and when
            successful ``qvec``/``tvec`` (world-to-camera).
        corr: the correspondences used.
        info: the RANSAC info (inlier masks over ``corr``).

    ``verify``: ``(views, query)`` callables for pose verification (:func:`estimate_verified`,
    when ``pose_verification.enabled``); the log then has ``pose_verification``.
    """
    conf = LocalizeConfig.make(conf)
    t0 = time.perf_counter()
    corr = gather(query_feats, db_items, conf)
    t1 = time.perf_counter()
    record = None
    if verify is not None and conf.verification().enabled:
        pose, info, record = estimate_verified(corr, camera, conf, *verify)
    else:
        pose, info = estimate(corr, camera, conf)
    t2 = time.perf_counter()
    log = {
        "name": query_name,
        "success": pose is not None,
        "reason": str(info.get("reason", "")) if pose is None else "",
        "num_db_retrieved": len(db_items),
        "num_db_used": len(corr.db_names),
        "db_counts": corr.db_counts,
        "num_points": corr.num_points if conf.use_points else 0,
        "num_lines": corr.num_lines if conf.use_lines else 0,
        "num_inliers_points": int(info.get("num_inliers_points", 0)),
        "num_inliers_lines": int(info.get("num_inliers_lines", 0)),
        "solver_counts": {k: int(v) for k, v in dict(info.get("solver_counts", {})).items()},
        "solver": str(info.get("solver", "")),  # the minimal solver that found the pose
        "iterations": int(info.get("iterations", 0)),
        "time_gather_ms": 1e3 * (t1 - t0),
        "time_ransac_ms": 1e3 * (t2 - t1),
    }
    if record is not None:
        log["pose_verification"] = record
    if pose is not None:
        log["qvec"] = [float(v) for v in pose.q]
        log["tvec"] = [float(v) for v in pose.t]
    return pose, log, corr, info


def pose_from_log(log: Mapping) -> Pose | None:
    """The pose stored in a per-query log entry (None for a failure)."""
    if not log.get("success") or "qvec" not in log:
        return None
    return Pose.from_qt(log["qvec"], log["tvec"])


# ------------------------------------------------------------------------------- the stage


class _LRU(dict):
    """At most ``size`` values of ``load(key)``, the oldest dropped first."""

    def __init__(self, load: Callable[[str], Any], size: int = 256):
        super().__init__()
        self.load, self.size = load, size

    def __missing__(self, key):
        if len(self) >= self.size:
            self.pop(next(iter(self)))
        self[key] = value = self.load(key)
        return value


class CorruptInputError(ValueError):
    """An input file holds values that cannot be right (indices out of range); the message names
    the file and the entry."""


def check_match_indices(m: Mapping[str, np.ndarray], query_feats: Mapping[str, np.ndarray],
                        lifted: Mapping[str, np.ndarray], where: str) -> None:
    """Refuse matches of a query with a database image whose indices do not fit the features:
    one entry per query keypoint / line, each -1 or an index into the database image's
    keypoints / lines (its lifted entry's counts). CorruptInputError naming ``where``. A pair
    matched with a rotated image indexes its own node set (stored with it): not checked here."""
    if "keypoints0" in m or "keypoints1" in m:
        return
    checks = (("matches0", "keypoints", "points_valid", "keypoints"),
              ("line_matches0", "orig_lines", "lines_valid", "lines"))
    for key, qkey, dbkey, what in checks:
        if key not in m or qkey not in query_feats:
            continue
        idx = np.asarray(m[key])
        nq, ndb = len(query_feats[qkey]), len(lifted[dbkey])
        if key == "line_matches0" and len(idx) == 0:
            continue
        if idx.ndim != 1 or len(idx) != nq:
            raise CorruptInputError(f"{where}: {key} has {idx.shape} entries, the query has {nq} {what}")
        bad = np.flatnonzero((idx < -1) | (idx >= ndb))
        if len(bad):
            raise CorruptInputError(f"{where}: {key}[{bad[0]}] = {idx[bad[0]]} is not -1 or an index of the database "
                                    f"image's {ndb} {what} ({len(bad)} such entries): the matches file was not "
                                    "made from these features")


def localize_query(name: str, dbs: Sequence[str], camera_of: Callable[[str], Mapping], fh, mh, lh,
                   lifted_cache: Mapping, conf: LocalizeConfig, method: str = "hybrid",
                   dense_views: Mapping[str, pose_verification.DenseView] | None = None, image_root: str = ""):
    """Localize query ``name`` against its retrieved ``dbs`` (best first) from open features /
    matches / lifted files. ``method``: ``hybrid`` (:func:`localize`) or ``pycolmap`` (the
    points-only COLMAP baseline on the same correspondences). ``dense_views``: ``{db name:
    DenseView}`` (loaded on access) for the hybrid method's pose verification, with the query
    image read from ``image_root``; None: no verification.

    Returns (log entry, pose or None, correspondences or None, estimator info)."""
    from ..features import from_storage
    from ..match import read_matches
    from ..utils.h5 import read_group
    from . import baseline

    t0 = time.perf_counter()
    base = {"name": name, "success": False, "num_db_retrieved": len(dbs), "num_db_used": 0,
            "num_points": 0, "num_lines": 0, "num_inliers_points": 0, "num_inliers_lines": 0, "solver": ""}
    try:
        q_feats = from_storage(read_group(fh, name, fh.filename), f"{fh.filename}:{name}")
        camera = camera_of(name)
    except (KeyError, OSError, ValueError) as err:
        logger.warning("Query %s cannot be localized: %s", name, err)
        return {**base, "reason": str(err)}, None, None, {}
    items = []
    for db in dbs[: conf.num_db]:
        if db not in lh:
            continue  # database image without lifted geometry (reported by the lift step)
        try:
            m = read_matches(mh, name, db)
        except KeyError as err:
            logger.warning("Query %s: no matches with %s (%s); skipped.", name, db, err)
            continue
        check_match_indices(m, q_feats, lifted_cache[db], f"{mh.filename}: pair ({name}, {db})")
        items.append((db, m, lifted_cache[db]))
    if method == "hybrid":
        verify = None
        if dense_views is not None:
            pv = conf.verification()
            verify = (lambda: [dense_views[db] for db, _, _ in items[: pv.num_db]],
                      lambda: pose_verification.query_values(read_image(Path(image_root) / name), camera, pv))
        pose, entry, corr, info = localize(name, q_feats, camera, items, conf, verify)
    else:
        t1 = time.perf_counter()
        corr = gather(q_feats, items, conf)
        t2 = time.perf_counter()
        ransac = conf.ransac_conf(camera)
        pose, info = baseline.estimate(corr, camera, max_error=float(ransac.get("point_threshold", 5.0)),
                                       min_inliers=int(ransac.get("min_inliers", 6)), seed=int(ransac.get("seed", 0)))
        entry = {**base, "success": pose is not None, "reason": info.get("reason", "") if pose is None else "",
                 "num_db_used": len(corr.db_names), "db_counts": corr.db_counts, "num_points": corr.num_points,
                 "num_inliers_points": int(info.get("num_inliers_points", 0)),
                 "solver": "p3p" if pose is not None else "",  # COLMAP's RANSAC samples P3P only
                 "time_gather_ms": 1e3 * (t2 - t1), "time_ransac_ms": float(info.get("runtime_ms", 0.0))}
        if pose is not None:
            entry["qvec"], entry["tvec"] = [float(v) for v in pose.q], [float(v) for v in pose.t]
    if not items and not entry.get("reason"):
        entry["reason"] = "no retrieved database image with matches"
    entry["time_total_ms"] = 1e3 * (time.perf_counter() - t0)
    return entry, pose, corr, info


def provenance_of(conf: LocalizeConfig, method: str, features: Path, matches: Path, lifted: Path, pairs: Path,
                  scene_id: Mapping | None = None) -> provenance.Provenance:
    """What makes a localization: its options and method, the digests of the features, matches
    and lifted database, and what the cameras come from (``scene_id``). The pairs are a query's
    own input (:func:`query_digests`): a query whose retrieved images changed is redone alone."""
    inputs = {"features": provenance.input_digest(features), "matches": provenance.input_digest(matches),
              "lifted": provenance.input_digest(lifted)}
    return provenance.Provenance("localize", {"localization": asdict(conf), "method": method, "scene": scene_id},
                                 inputs, provenance.code_versions(("numpy", "scipy", "pycolmap", "poselib"), CODE))


def query_digests(queries: Sequence[str], retrieved: Mapping[str, Sequence[str]], features: Path, matches: Path,
                  lifted: Path, num_db: int) -> dict[str, str]:
    """``{query: digest of its inputs}``: its feature entry, and for each of its top ``num_db``
    retrieved database images the name, the pair's matches entry and the lifted entry (their
    input digests, :mod:`gluestick_loc.provenance`). Kept in the query's log entry (``inputs``)."""
    from ..utils.h5 import names_to_pair, names_to_pair_old, open_h5, read_digests

    def pair_digest(mh, q: str, db: str) -> str:
        for a, b in ((q, db), (db, q)):
            for fn in (names_to_pair, names_to_pair_old):
                got = read_digests(mh, [fn(a, b)])
                if got:
                    return str(next(iter(got.values())))
        return "no-pair"

    out = {}
    with open_h5(features) as fh, open_h5(matches) as mh, open_h5(lifted) as lh:
        fd = read_digests(fh, queries)
        ld = read_digests(lh, list(dict.fromkeys(d for q in queries for d in retrieved.get(q, [])[:num_db])))
        for q in queries:
            parts = ["query", q, str(fd.get(q))]
            for db in retrieved.get(q, [])[:num_db]:
                parts += [db, pair_digest(mh, q, db), str(ld.get(db))]
            out[q] = provenance.unit_digest(*parts)
    return out


@lru_cache(maxsize=4)
def _retrieved(pairs: str, stamp: tuple) -> dict[str, list[str]]:
    """The retrieval of a pairs file, parsed once per process (``stamp``: its mtime and size)."""
    from ..datasets.pairs import pairs_by_query, parse_pairs

    return pairs_by_query(parse_pairs(pairs))


def retrieved_of(pairs: str | Path) -> dict[str, list[str]]:
    st = os.stat(pairs)
    return _retrieved(str(pairs), (st.st_mtime_ns, st.st_size))


@dataclass
class LocalizeWork:
    """The unit work of :func:`main` on the executors: localize queries by name from files.

    Picklable (paths, options and the scene's camera function; no arrays): a worker opens the
    features, matches and lifted files itself, once per chunk of queries, keeps each query's
    hloc log entry in ``hloc_dir`` and draws the figures of ``figure_queries`` that it localizes.
    Yields ``(query, log entry)``.
    """

    conf: LocalizeConfig
    method: str
    pairs: str
    features: str
    matches: str
    lifted: str
    camera_of: Callable[[str], Mapping]
    hloc_dir: str
    figure_queries: frozenset = frozenset()
    image_root: str = ""  # where the query and database images are (figures, pose verification)
    fig_dir: str = ""
    db_geometry: Callable[[str], Mapping] | None = None  # the scene's: pose verification's dense views

    def __call__(self, queries: Sequence[str]):
        from ..utils.h5 import open_h5, read_group

        retrieved = retrieved_of(self.pairs)
        with open_h5(self.features) as fh, open_h5(self.matches) as mh, open_h5(self.lifted) as lh:
            lifted_cache = _LRU(lambda n: read_group(lh, n, self.lifted))
            views = None
            if self.method == "hybrid" and self.db_geometry is not None and self.conf.verification().enabled:
                views = _LRU(pose_verification.db_view_loader(self.image_root, self.db_geometry,
                                                              self.conf.verification()), size=64)
            for q in queries:
                entry, pose, corr, info = localize_query(q, retrieved.get(q, []), self.camera_of, fh, mh, lh,
                                                         lifted_cache, self.conf, self.method, views,
                                                         self.image_root)
                if corr is not None:  # hloc's log entry, kept before the query is journaled
                    save_loc_entry(self.hloc_dir, q, hloc_loc_entry_from_files(q, corr, info, pose, fh, mh))
                else:  # a query redone from other inputs leaves no entry of the old ones
                    (Path(self.hloc_dir) / f"{q}.pkl").unlink(missing_ok=True)
                if q in self.figure_queries:  # drawn before the query is journaled: a rerun redraws it
                    fig = figure_path(Path(self.fig_dir), q)
                    if pose is not None:
                        _figure(Path(self.image_root) / q, pose, self.camera_of(q), corr, info, fig)
                    else:  # redone with other inputs and failed: no figure of the old pose
                        fig.unlink(missing_ok=True)
                yield q, entry


def figure_path(fig_dir: Path, query: str) -> Path:
    """The reprojection figure of ``query`` in ``fig_dir``."""
    return fig_dir / (Path(query).with_suffix("").as_posix().replace("/", "_") + ".png")


def figure_queries(query_names: Sequence[str], figures: Mapping | None) -> frozenset:
    """The queries whose figures are drawn (when localized): the named ones and the first
    ``num_queries`` of the scene. Fixed by the scene and settings alone, so a resumed run draws
    the figures an uninterrupted run draws."""
    figures = dict(figures or {})
    wanted = set(figures.get("queries") or [])
    wanted.update(query_names[: max(0, int(figures.get("num_queries", 0) or 0))])
    return frozenset(wanted)


def main(conf: LocalizeConfig | Mapping | None, scene, pairs: str | Path, features: str | Path,
         matches: str | Path, lifted: str | Path, outdir: str | Path, method: str = "hybrid",
         figures: Mapping | None = None, overwrite: bool = False,
         executor: "executors.ExecutorConfig | Mapping | None" = None,
         stats: "executors.RunStats | None" = None) -> dict | None:
    """Localize every query of ``scene`` (a :class:`~gluestick_loc.localization.scene.Scene`)
    from files into ``outdir`` (see the module doc). Returns the metrics (None for a shard).

    ``conf``: :class:`LocalizeConfig` options; ``method``: ``hybrid`` or ``pycolmap``;
    ``figures``: ``{"num_queries": N, "queries": [names]}`` of the figures to draw (the named
    ones and the first N queries of the scene, when localized: :func:`figure_queries`).
    ``executor``: where the queries run (:mod:`gluestick_loc.executors`). With Dask the scene's
    ``query_camera`` travels to the workers (cloudpickle), so it must only close over paths and
    small settings, as the dataset adapters' do. A shard ``I/N`` localizes its slice of the
    queries into ``logs.jsonl.parts/shard-I-of-N.jsonl``; a final run without a shard takes
    those entries in, localizes what is left and writes results, logs and metrics.
    ``stats``: filled with the executor's :class:`~gluestick_loc.executors.RunStats`.
    """
    from ..utils.h5 import check_num_shards, parts_dir_of, take_output_lock

    if method not in METHODS:
        raise ValueError(f"Unknown localization method {method!r} ({' or '.join(METHODS)})")
    conf = LocalizeConfig.make(conf)
    if method == "pycolmap":
        conf = LocalizeConfig.make({**conf.__dict__, "use_lines": False, "use_points": True})
    ex = executors.ExecutorConfig.make(executor)
    executors.connect(ex)
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    log_path, fig_dir = outdir / "logs.jsonl", outdir / "figures"
    parts = parts_dir_of(log_path)
    prov = provenance_of(conf, method, Path(features), Path(matches), Path(lifted), Path(pairs), scene.geometry_id)
    digests = query_digests(scene.query_names, retrieved_of(pairs), Path(features), Path(matches), Path(lifted),
                            conf.num_db)
    with take_output_lock(log_path, ex.shard_spec):
        if not provenance.prepare(log_path, prov) or overwrite:
            if ex.shard_spec is not None and (log_path.exists() or list(parts.glob("shard-*.jsonl"))):
                raise ValueError(f"{log_path} (or its parts in {parts}) was made with other settings or inputs "
                                 f"and a shard cannot remove it: delete {outdir}, or run once without --shard.")
            log_path.unlink(missing_ok=True)
            for path in parts.glob("shard-*.jsonl"):
                path.unlink()
            shutil.rmtree(fig_dir, ignore_errors=True)
            shutil.rmtree(outdir / HLOC_LOC_DIR, ignore_errors=True)
        if ex.shard_spec is not None:
            check_num_shards(log_path, ex.shard_spec)
            i, n = ex.shard_spec
            _localize_into(parts / f"shard-{i}-of-{n}.jsonl", _done_elsewhere(log_path, parts, digests, ex.shard), conf,
                           method, scene, pairs, features, matches, lifted, outdir, prov, figures, ex, digests,
                           stats=stats)
            return None
        logs, added = _localize_into(log_path, {}, conf, method, scene, pairs, features, matches, lifted, outdir,
                                     prov, figures, ex, digests, merge_from=sorted(parts.glob("shard-*.jsonl")),
                                     stats=stats)
        ordered = [logs[q] for q in scene.query_names if q in logs]
        if added or read_journal(log_path) != ordered:  # the journal of a resumed or merged run, in query order
            write_jsonl(log_path, ordered)
        provenance.record(log_path, prov)
        shutil.rmtree(parts, ignore_errors=True)
    collect_hloc_logs(outdir / "results.txt", outdir / HLOC_LOC_DIR, scene.query_names, features, matches, pairs)
    return finish(scene, outdir, logs, retrieved_of(pairs))


def _done_elsewhere(log_path: Path, parts: Path, digests: Mapping[str, str], shard: str | None = None
                    ) -> dict[str, dict]:
    """Queries a shard need not localize: in the merged journal or in any shard's journal. A
    shard refuses to join journals whose queries were localized from other inputs."""
    done: dict[str, dict] = {}
    for path in [log_path, *sorted(parts.glob("shard-*.jsonl"))]:
        if path.exists():
            done.update({e["name"]: e for e in read_journal(path) if "name" in e})
    stale = [q for q, e in done.items() if q in digests and e.get("inputs") != digests[q]]
    if stale:
        raise ValueError(f"Shard {shard} refused: {len(stale)} queries of {log_path} (or its parts in {parts}) were "
                         f"localized from other inputs than this run's (e.g. {stale[:3]}). Run once without --shard, "
                         "or delete the output folder.")
    return done


def _localize_into(journal_path: Path, done: Mapping[str, dict], conf: LocalizeConfig, method: str, scene,
                   pairs, features, matches, lifted, outdir: Path, prov, figures: Mapping | None,
                   ex: executors.ExecutorConfig, digests: Mapping[str, str], merge_from: Sequence[Path] = (),
                   stats: "executors.RunStats | None" = None) -> tuple[dict[str, dict], bool]:
    """Journal into ``journal_path`` the queries of ``scene`` (within the executor's shard) that
    neither it, ``done`` nor the journals ``merge_from`` hold from the inputs ``digests`` (a
    query journaled from other inputs is localized again, and the log names it). Returns
    {query: entry} of all that the journal holds (the last entry of a query wins), and whether
    this call added any."""
    fig_dir = outdir / "figures"
    with Journal(journal_path) as journal:
        logs = {e["name"]: e for e in journal.entries if "name" in e}
        for path in merge_from:  # the shards' entries become part of this journal
            for entry in read_journal(path):
                if entry.get("name") and entry["name"] not in logs:
                    journal.append(entry)
                    logs[entry["name"]] = entry
        current = {q: digests[q] for q in scene.query_names if q in logs}
        stale = set(provenance.stale_units(current, {q: logs[q].get("inputs") for q in current}, journal_path,
                                           "queries"))
        todo = executors.select_shard([q for q in scene.query_names if (q not in logs or q in stale) and q not in done],
                                      ex.shard_spec)
        if todo:
            provenance.begin(outdir / "logs.jsonl", prov)
            for tmp in fig_dir.glob("*.tmp.png") if fig_dir.is_dir() else []:
                tmp.unlink()  # a figure a kill cut short (its query is redone)
            work = LocalizeWork(conf, method, str(pairs), str(features), str(matches), str(lifted), scene.query_camera,
                                str(outdir / HLOC_LOC_DIR), figure_queries(scene.query_names, figures),
                                str(scene.image_root), str(fig_dir), scene.db_geometry)
            for q, entry in executors.imap(work, todo, ex, desc=f"localize {outdir.name}", unit="query",
                                           stats=stats):
                entry = {**entry, "inputs": digests[q]}
                journal.append(entry)
                logs[q] = entry
    return logs, bool(todo or merge_from)


def _figure(image_path: Path, pose, camera: Mapping, corr, info, out: Path) -> None:
    from ..utils.io import read_image
    from ..viz.reprojection import save_reprojection

    tmp = out.with_name(out.stem + ".tmp.png")  # written whole, then renamed: never a torn figure
    try:
        save_reprojection(tmp, read_image(image_path, grayscale=False), pose, camera, corr, info)  # RGB
        os.replace(tmp, out)
    except (OSError, ValueError) as err:
        tmp.unlink(missing_ok=True)
        logger.warning("No figure for %s: %s", image_path, err)


def finish(scene, outdir: Path, logs: Mapping[str, dict], retrieved: Mapping[str, list[str]]) -> dict:
    """results.txt (with fallbacks) and metrics.json of a localization from its logs."""
    from ..evaluation.localization import evaluate, format_metrics, write_metrics
    from .results import fill_fallback, write_results

    estimates = {q: pose_from_log(logs[q]) if q in logs else None for q in scene.query_names}
    # Fallback of a failed query: the pose of its best-ranked database image with a usable pose.
    top1: dict[str, str] = {}
    db_poses: dict[str, Pose] = {}
    bad_db: set[str] = set()
    for q in scene.query_names:
        if estimates[q] is not None:
            continue
        for db in retrieved.get(q, []):
            if db not in db_poses and db not in bad_db:
                try:
                    db_poses[db] = Pose.from_any(scene.db_pose(db))
                except (OSError, ValueError, KeyError) as err:
                    bad_db.add(db)
                    logger.warning("Database image %s gives no fallback pose: %s", db, err)
            if db in db_poses:
                top1[q] = db
                break
    poses, fallbacks = fill_fallback(estimates, scene.query_names, top1, db_poses)
    named = {scene.result_name(q): p for q, p in poses.items()}
    write_results(outdir / "results.txt", named, [scene.result_name(q) for q in scene.query_names])
    failures = [scene.result_name(q) for q in fallbacks]
    logs_list = [logs[q] for q in scene.query_names if q in logs]
    timing = [e.get("time_ransac_ms", 0.0) for e in logs_list]
    metrics: dict[str, Any] = {"task": scene.name, "variant": outdir.name, "num_queries": len(scene.query_names),
                               "num_failed": len(failures), "failures": failures,
                               "fallback_from": {scene.result_name(q): top1.get(q) for q in fallbacks},
                               "mean_ransac_ms": float(np.mean(timing)) if timing else 0.0,
                               "mean_inliers_points": float(np.mean([e.get("num_inliers_points", 0) for e in logs_list] or [0])),
                               "mean_inliers_lines": float(np.mean([e.get("num_inliers_lines", 0) for e in logs_list] or [0]))}
    if scene.gt:
        m = evaluate(named, scene.gt, failures, scene.thresholds)
        metrics.update({k: v for k, v in m.items() if k not in ("num_failed", "num_queries")})
        metrics["num_evaluated"] = m["num_queries"]  # queries with usable ground truth
        metrics["gt_errors"] = scene.gt_errors
        logger.info("%s %s: %s", scene.name, outdir.name, format_metrics(m))
    write_metrics(outdir / "metrics.json", metrics)
    return metrics
