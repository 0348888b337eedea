"""Stage 5: localize every query of a scene from files, like hloc's ``localize_sfm.main``.

:func:`main` localizes every query of a scene from files (features.h5, pairs, matches.h5, lifted.h5) into an output folder::

    logs.jsonl     one JSON line per query (see :func:`~gluestick_loc.localization.localize.localize`), query order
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

One query (gathering its 2D-3D correspondences, deduplication, hybrid RANSAC) is
:mod:`gluestick_loc.localization.localize`.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .. import executors, provenance
from ..localization import pose_verification
from ..localization.localize import METHODS, LocalizeConfig, gather, localize, pose_from_log
from ..localization.results import collect_hloc_logs, hloc_loc_entry_from_files, save_loc_entry
from ..utils.fs import Journal, read_journal, write_jsonl
from ..utils.geometry import Pose
from ..utils.io import read_image

logger = logging.getLogger(__name__)
# The code whose edits change this stage's outputs (provenance.code_digest).
CODE = ("localization", "stages.localize", "utils.geometry", "features", "stages.match", "datasets.pairs")
HLOC_LOC_DIR = "hloc_loc"  # per-query hloc log entries, collected into results.txt_logs.pkl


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
    from ..stages.match import read_matches
    from ..utils.h5 import read_group
    from ..localization import baseline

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
    """Localize every query of ``scene`` (a :class:`~gluestick_loc.datasets.scene.Scene`)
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
    from ..localization.results import fill_fallback, write_results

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
