"""Localize one query from its point and line matches to lifted database images.

The stage that runs every query of a scene from files is :mod:`gluestick_loc.stages.localize`.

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

A resumed run gives the same bits as an uninterrupted one: each query's RANSAC is seeded by
``ransac.seed`` alone, and so is the C library's ``rand()``, which PoseLib's line solvers
(p2p1ll, p1p2ll, p3ll: the re3q3 rotation solver) use for a random preconditioning rotation.
Without that reseed (:func:`~gluestick_loc.localization.solvers.seed_c_rand`, done by
:func:`~gluestick_loc.localization.hybrid_ransac.estimate_pose`) a query's pose depended, by 1-2 ulp, on how many
solver calls the process had made before it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..config import merge_options
from ..utils.geometry import Pose
from . import pose_verification
from .hybrid_ransac import estimate_pose, normalize_pixels, parse_camera
from .hybrid_ransac import check_conf as check_ransac_conf
from .pose_verification import PoseVerificationConfig
from .scoring import ScoringData, line_errors, point_errors

logger = logging.getLogger(__name__)
METHODS = ("hybrid", "pycolmap")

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
    if not cands:  # the first run, on everything, failed: its report, without running it again
        return None, runs[0], {"inliers": [], "scores": [], "chosen": 0}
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


# The stage's names, moved to gluestick_loc.stages.localize, still importable from here.
_STAGE_NAMES = ("CODE", "HLOC_LOC_DIR", "CorruptInputError", "LocalizeWork", "check_match_indices", "figure_path",
                "figure_queries", "finish", "localize_query", "main", "provenance_of", "query_digests", "retrieved_of")


def __getattr__(name: str) -> Any:
    if name in _STAGE_NAMES:
        from ..utils.moved import moved_name

        return moved_name(__name__, "gluestick_loc.stages.localize", name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
