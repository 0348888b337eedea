"""Shared steps of the localization pipelines (one way to do each thing).

A dataset module (``pipelines.sevenscenes``, ``pipelines.inloc``) turns its files into a
:class:`Task`; :func:`run_task` then runs, each step resumable (a rerun skips finished work):

1. ``extract``  database + query features -> ``features.h5`` (``gluestick_loc.extract``)
2. ``pairs``    the given retrieval pairs (checked: pairs naming images that do not exist are
                dropped with a message) or weight-free retrieval (``gluestick_loc.retrieval``)
                -> ``pairs.txt``
3. ``match``    -> ``matches.h5`` (``gluestick_loc.match``)
4. ``lift``     database features to 3D -> ``lifted.h5`` (``gluestick_loc.localization.lift_db``)
5. ``localize`` per method variant -> ``<variant>/logs.jsonl`` (one JSON line per query),
                ``<variant>/results.txt`` (hloc format, world-to-camera; failed queries get
                their top-1 database pose), ``<variant>/metrics.json``, ``<variant>/figures/``.

Variants (config ``variants``): ``method: hybrid`` (the point+line hybrid RANSAC with the
``localization`` options, ``use_points`` / ``use_lines`` select points+lines, points-only or
lines-only) or ``method: pycolmap`` (the points-only COLMAP baseline on the same matches).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from gluestick_loc import extract, match, retrieval
from gluestick_loc.cli import cli_errors  # noqa: F401  (the entry points' error handler)
from gluestick_loc.config import DEFAULT_CONFIG, load_config, to_dict
from gluestick_loc.datasets.pairs import pairs_by_query, parse_pairs, write_pairs
from gluestick_loc.evaluation.localization import evaluate, format_metrics, write_metrics
from gluestick_loc.features import from_storage
from gluestick_loc.localization import baseline, lift_db
from gluestick_loc.localization.localize import LocalizeConfig, gather, localize, pose_from_log
from gluestick_loc.utils.geometry import Pose
from gluestick_loc.localization.results import fill_fallback, write_results
from gluestick_loc.utils.h5 import open_h5, read_group
from gluestick_loc.utils.io import read_image

logger = logging.getLogger("pipelines")


@dataclass
class Task:
    """One localization problem.

    name: label, e.g. ``7scenes/room``. image_root: folder the image names are relative to.
    query_camera(name) -> COLMAP camera dict. db_pose(name) -> world-to-camera pose of a
    database image (fallback for failed queries; may raise). db_geometry(name) -> lifting
    geometry (see :mod:`gluestick_loc.localization.lift_db`). gt: ``{result name: pose}`` or None.
    result_name(name) -> the name written to results.txt. thresholds: recall thresholds
    ((metres, degrees), ...). gt_errors: messages about queries left out of the evaluation.
    """

    name: str
    image_root: Path
    db_names: list[str]
    query_names: list[str]
    query_camera: Callable[[str], dict]
    db_pose: Callable[[str], Any]
    db_geometry: Callable[[str], Mapping]
    gt: dict[str, Pose] | None
    thresholds: Sequence[Sequence[float]]
    result_name: Callable[[str], str] = lambda n: n
    gt_errors: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------- config


def load_pipeline_config(config: str | Path, overrides: Sequence[str] = ()) -> DictConfig:
    """A localization config (``configs/localization/*.yaml``) over its ``features`` config
    (extractor + matcher, default ``sift_gluestick``), with ``key=value`` overrides applied last."""
    loc = load_config(config, overrides)
    base = load_config(loc.get("features") or DEFAULT_CONFIG)
    return OmegaConf.merge(base, loc)


def split_overrides(args):
    """Move ``key=value`` items that a greedy list option (``--scenes a b``) swallowed to
    ``args.overrides`` (scene and variant names never contain '=')."""
    for opt in ("scenes", "variants"):
        items = getattr(args, opt, None)
        if items:
            setattr(args, opt, [x for x in items if "=" not in x] or None)
            args.overrides = [x for x in items if "=" in x] + list(args.overrides)
    return args


def setup_logging(level: int = logging.INFO) -> None:
    logging.basicConfig(level=level, format="[%(asctime)s %(name)s %(levelname)s] %(message)s", datefmt="%H:%M:%S")


# ---------------------------------------------------------------------------------- steps


def settings_changed(out: Path, step: str, settings: Mapping) -> bool:
    """Record the settings a step's output was made with in ``out/settings.json``; True when an
    earlier run made that output with different settings (it must then be recomputed, since
    the stages themselves only skip by name)."""
    path = out / "settings.json"
    record = json.loads(path.read_text()) if path.exists() else {}
    settings = json.loads(json.dumps(settings, default=str))
    changed = step in record and record[step] != settings
    if changed:
        logger.info("Settings of step '%s' changed since the last run in %s; recomputing it.", step, out)
    record[step] = settings
    path.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    return changed


def step_extract(task: Task, conf: DictConfig, out: Path) -> Path:
    names = list(dict.fromkeys(task.db_names + task.query_names))
    redo = settings_changed(out, "extract", to_dict(conf.extractor))
    return extract.main(conf, task.image_root, out / "features.h5", image_list=names, overwrite=redo)


def check_pairs(pairs: list[tuple[str, str]], task: Task, source: str) -> list[tuple[str, str]]:
    """Drop pairs whose query is not a task query or whose image file does not exist, saying so."""
    queries = set(task.query_names)
    exists: dict[str, bool] = {}

    def ok(n: str) -> bool:
        if n not in exists:
            exists[n] = (task.image_root / n).is_file()
        return exists[n]

    kept, bad = [], {}
    for q, r in pairs:
        if q not in queries:
            bad.setdefault(q, "not a query of this dataset" if ok(q) else "image file does not exist")
        elif not ok(r):
            bad.setdefault(r, "image file does not exist")
        else:
            kept.append((q, r))
    for n, why in list(bad.items())[:20]:
        logger.warning("Pairs file %s: image %s is skipped: %s (%s)", source, n, why, task.image_root / n)
    if bad:
        logger.warning("Pairs file %s: %d images skipped, %d of %d pairs kept.", source, len(bad), len(kept), len(pairs))
    return kept


def step_pairs(task: Task, conf: DictConfig, out: Path, pairs_path: Path | None) -> Path:
    """``out/pairs.txt``: the checked given pairs, or weight-free retrieval pairs."""
    path = out / "pairs.txt"
    k = int(conf.retrieval.num_pairs)
    if settings_changed(out, "pairs", {"given": str(pairs_path), **to_dict(conf.retrieval)}):
        path.unlink(missing_ok=True)
    if pairs_path is not None:
        pairs = check_pairs(parse_pairs(pairs_path), task, str(pairs_path))
        write_pairs(path, pairs)
        return path
    if path.exists():
        logger.info("Retrieval pairs %s exist; skipping.", path)
        return path
    rconf = {k_: v for k_, v in to_dict(conf.retrieval).items() if k_ != "num_pairs"}
    return retrieval.main(task.image_root, task.query_names, task.db_names, path, k=k, conf=rconf,
                          cache_path=out / "global-descriptors.h5")


def step_match(conf: DictConfig, pairs: Path, features: Path, out: Path, redo: bool = False) -> Path:
    # Matches index the features: new features invalidate them too.
    redo = settings_changed(out, "match", {"matcher": to_dict(conf.matcher), "extractor": to_dict(conf.extractor)}) or redo
    return match.main(conf, pairs, features, out / "matches.h5", overwrite=redo)


def step_lift(task: Task, conf: DictConfig, features: Path, out: Path, db_names: Sequence[str]) -> dict:
    fill = int((conf.get("lift_db") or {}).get("line_fill_px", 0) or 0)
    lifting = to_dict(conf.get("lifting")) or None
    redo = settings_changed(out, "lift", {"lifting": lifting, "line_fill_px": fill, "dataset": to_dict(conf.get("dataset"))})
    stats = lift_db.main(features, out / "lifted.h5", list(db_names), task.db_geometry,
                         lifting, overwrite=redo, line_fill_px=fill)
    (out / "lift_stats.json").write_text(json.dumps(stats, indent=2) + "\n")
    return stats


# ---------------------------------------------------------------------------------- localize


def read_logs(path: Path) -> dict[str, dict]:
    """Per-query logs of a previous (possibly interrupted) run; a torn last line is ignored."""
    logs: dict[str, dict] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                continue
            logs[entry["name"]] = entry
    return logs


class _LRU(dict):
    def __init__(self, load: Callable[[str], Any], size: int = 256):
        super().__init__()
        self.load, self.size = load, size

    def __missing__(self, key):
        if len(self) >= self.size:
            self.pop(next(iter(self)))
        self[key] = value = self.load(key)
        return value


def variant_localize_conf(conf: DictConfig, variant: Mapping) -> LocalizeConfig:
    base = to_dict(conf.localization)
    for key in ("use_points", "use_lines", "dedup", "num_db", "min_matches"):
        if key in variant:
            base[key] = variant[key]
    if "ransac" in variant:
        base["ransac"] = {**base.get("ransac", {}), **dict(variant["ransac"])}
    return LocalizeConfig.make(base)


def step_localize(task: Task, conf: DictConfig, vname: str, variant: Mapping, out: Path,
                  features: Path, matches: Path, lifted: Path, pairs: Path, overwrite: bool = False) -> dict:
    """Localize every query with one variant; write logs, results and metrics. Returns metrics."""
    vdir = out / vname
    vdir.mkdir(parents=True, exist_ok=True)
    log_path = vdir / "logs.jsonl"
    recorded = json.loads((out / "settings.json").read_text()) if (out / "settings.json").exists() else {}
    upstream = {k: recorded.get(k) for k in ("extract", "pairs", "match", "lift")}
    if settings_changed(out, f"localize/{vname}", {"variant": dict(variant), "upstream": upstream,
                                                   "localization": to_dict(conf.localization)}):
        overwrite = True
    if overwrite:
        log_path.unlink(missing_ok=True)
    logs = read_logs(log_path)
    method = str(variant.get("method", "hybrid"))
    if method not in ("hybrid", "pycolmap"):
        raise ValueError(f"Variant {vname}: unknown method {method!r} (hybrid or pycolmap)")
    lconf = variant_localize_conf(conf, variant)
    if method == "pycolmap":
        lconf = LocalizeConfig.make({**lconf.__dict__, "use_lines": False, "use_points": True})
    retrieved = pairs_by_query(parse_pairs(pairs))
    fig_conf = conf.get("figures") or {}
    fig_names = set(fig_conf.get("queries") or [])
    num_figs = int(fig_conf.get("num_queries", 0) or 0)
    figs_done = len(list((vdir / "figures").glob("*.png"))) if (vdir / "figures").is_dir() else 0

    todo = [q for q in task.query_names if q not in logs]
    if todo:
        with open_h5(features) as fh, open_h5(matches) as mh, open_h5(lifted) as lh, open(log_path, "a") as flog:
            lifted_cache = _LRU(lambda n: read_group(lh, n, lifted))
            for q in tqdm(todo, desc=f"localize {vname}", unit="query"):
                entry, pose, corr, info = _localize_one(task, q, retrieved.get(q, []), fh, mh, lh, features,
                                                        lifted_cache, lconf, method)
                logs[q] = entry
                flog.write(json.dumps(entry) + "\n")
                flog.flush()
                want_fig = q in fig_names or (figs_done < num_figs and pose is not None)
                if want_fig and pose is not None:
                    _figure(task, q, pose, corr, info, vdir / "figures")
                    figs_done += 1
    return finish_variant(task, vdir, logs, retrieved)


def _localize_one(task: Task, q: str, dbs: list[str], fh, mh, lh, features: Path, lifted_cache,
                  lconf: LocalizeConfig, method: str):
    """Localize query ``q`` against its retrieved ``dbs`` (open features / matches / lifted files).
    Returns (log entry, pose or None, correspondences or None, estimator info)."""
    t0 = time.perf_counter()
    base = {"name": q, "success": False, "num_db_retrieved": len(dbs), "num_db_used": 0,
            "num_points": 0, "num_lines": 0, "num_inliers_points": 0, "num_inliers_lines": 0}
    try:
        q_feats = from_storage(read_group(fh, q, features), f"{features}:{q}")
        camera = task.query_camera(q)
    except (KeyError, OSError, ValueError) as err:
        logger.warning("Query %s cannot be localized: %s", q, err)
        return {**base, "reason": str(err)}, None, None, {}
    items = []
    for db in dbs[: lconf.num_db]:
        if db not in lh:
            continue  # database image without lifted geometry (reported by the lift step)
        try:
            items.append((db, match.read_matches(mh, q, db), lifted_cache[db]))
        except KeyError as err:
            logger.warning("Query %s: no matches with %s (%s); skipped.", q, db, err)
    if method == "hybrid":
        pose, entry, corr, info = localize(q, q_feats, camera, items, lconf)
    else:
        t1 = time.perf_counter()
        corr = gather(q_feats, items, lconf)
        t2 = time.perf_counter()
        ransac = lconf.ransac
        pose, info = baseline.estimate(corr, camera, max_error=float(ransac.get("point_threshold", 5.0)),
                                       min_inliers=int(ransac.get("min_inliers", 6)), seed=int(ransac.get("seed", 0)))
        entry = {**base, "success": pose is not None, "reason": info.get("reason", "") if pose is None else "",
                 "num_db_used": len(corr.db_names), "db_counts": corr.db_counts, "num_points": corr.num_points,
                 "num_inliers_points": int(info.get("num_inliers_points", 0)),
                 "time_gather_ms": 1e3 * (t2 - t1), "time_ransac_ms": float(info.get("runtime_ms", 0.0))}
        if pose is not None:
            entry["qvec"], entry["tvec"] = [float(v) for v in pose.q], [float(v) for v in pose.t]
    if not items and not entry.get("reason"):
        entry["reason"] = "no retrieved database image with matches"
    entry["time_total_ms"] = 1e3 * (time.perf_counter() - t0)
    return entry, pose, corr, info


def _figure(task: Task, q: str, pose, corr, info, fig_dir: Path) -> None:
    from gluestick_loc.viz_localization import save_reprojection

    try:
        image = read_image(task.image_root / q, grayscale=False)[..., ::-1]
        save_reprojection(fig_dir / (Path(q).with_suffix("").as_posix().replace("/", "_") + ".png"), np.ascontiguousarray(image), pose,
                          task.query_camera(q), corr, info)
    except (OSError, ValueError) as err:
        logger.warning("No figure for %s: %s", q, err)


def finish_variant(task: Task, vdir: Path, logs: Mapping[str, dict], retrieved: Mapping[str, list[str]]) -> dict:
    """results.txt (with fallbacks) and metrics.json of a variant from its logs."""
    estimates = {q: pose_from_log(logs[q]) if q in logs else None for q in task.query_names}
    # Fallback of a failed query: the pose of its best-ranked database image with a usable pose.
    top1: dict[str, str] = {}
    db_poses: dict[str, Pose] = {}
    bad_db: set[str] = set()
    for q in task.query_names:
        if estimates[q] is not None:
            continue
        for db in retrieved.get(q, []):
            if db not in db_poses and db not in bad_db:
                try:
                    db_poses[db] = Pose.from_any(task.db_pose(db))
                except (OSError, ValueError, KeyError) as err:
                    bad_db.add(db)
                    logger.warning("Database image %s gives no fallback pose: %s", db, err)
            if db in db_poses:
                top1[q] = db
                break
    poses, fallbacks = fill_fallback(estimates, task.query_names, top1, db_poses)
    named = {task.result_name(q): p for q, p in poses.items()}
    write_results(vdir / "results.txt", named, [task.result_name(q) for q in task.query_names])
    failures = [task.result_name(q) for q in fallbacks]
    logs_list = [logs[q] for q in task.query_names if q in logs]
    timing = [e.get("time_ransac_ms", 0.0) for e in logs_list]
    metrics: dict[str, Any] = {"task": task.name, "variant": vdir.name, "num_queries": len(task.query_names),
                               "num_failed": len(failures), "failures": failures,
                               "fallback_from": {task.result_name(q): top1.get(q) for q in fallbacks},
                               "mean_ransac_ms": float(np.mean(timing)) if timing else 0.0,
                               "mean_inliers_points": float(np.mean([e.get("num_inliers_points", 0) for e in logs_list] or [0])),
                               "mean_inliers_lines": float(np.mean([e.get("num_inliers_lines", 0) for e in logs_list] or [0]))}
    if task.gt:
        m = evaluate(named, task.gt, failures, task.thresholds)
        metrics.update({k: v for k, v in m.items() if k not in ("num_failed", "num_queries")})
        metrics["num_evaluated"] = m["num_queries"]  # queries with usable ground truth
        metrics["gt_errors"] = task.gt_errors
        logger.info("%s %s: %s", task.name, vdir.name, format_metrics(m))
    write_metrics(vdir / "metrics.json", metrics)
    return metrics


# ---------------------------------------------------------------------------------- driver


def run_task(task: Task, conf: DictConfig, out: Path, pairs_path: Path | None = None,
             variants: Sequence[str] | None = None) -> dict[str, dict]:
    """All steps for one task; returns ``{variant: metrics}``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(conf, out / "config.yaml")
    t0 = time.time()
    timing: dict[str, float] = {}

    def timed(step: str, fn, *args):
        t = time.time()
        value = fn(*args)
        timing[step] = round(time.time() - t, 2)
        return value

    features = timed("extract", step_extract, task, conf, out)
    pairs = timed("pairs", step_pairs, task, conf, out, pairs_path)
    matches = timed("match", step_match, conf, pairs, features, out)
    timed("lift", step_lift, task, conf, features, out, task.db_names)
    all_variants = to_dict(conf.variants)
    names = list(variants) if variants else list(all_variants)
    unknown = [v for v in names if v not in all_variants]
    if unknown:
        raise KeyError(f"Unknown variants {unknown}; the config defines {list(all_variants)}")
    results = {}
    for v in names:
        results[v] = timed(f"localize/{v}", step_localize, task, conf, v, all_variants[v], out, features, matches,
                           out / "lifted.h5", pairs)
    timing["total"] = round(time.time() - t0, 2)
    # Seconds of this run per step (a resumed step only counts what it had left to do).
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    logger.info("%s done in %.1f s: %s", task.name, time.time() - t0, timing)
    return results


# ---------------------------------------------------------------------------------- summaries


def summary_rows(all_results: Mapping[str, Mapping[str, dict]], variants_conf: Mapping | None = None) -> list[dict]:
    rows = []
    for task_name, per_variant in all_results.items():
        for v, m in per_variant.items():
            label = (variants_conf or {}).get(v, {}).get("label", v) if variants_conf else v
            rows.append({"task": task_name, "variant": v, "label": label,
                         "num_queries": m.get("num_queries"), "num_failed": m.get("num_failed"),
                         "median_t_cm": m.get("median_t_cm"), "median_r_deg": m.get("median_r_deg"),
                         "recall": m.get("recall", {}), "mean_ransac_ms": m.get("mean_ransac_ms")})
    return rows


def _num(x, fmt: str) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "inf"
    return format(x, fmt)


def summary_markdown(rows: Sequence[Mapping]) -> str:
    keys = list(dict.fromkeys(k for r in rows for k in r["recall"]))
    head = ["task", "method", "queries", "failed", "median t (cm)", "median R (deg)", *[f"recall {k}" for k in keys],
            "RANSAC ms"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        rec = [(_num(100 * r["recall"][k], ".1f") + " %") if k in r["recall"] else "-" for k in keys]
        out.append("| " + " | ".join([r["task"], r["label"], str(r["num_queries"]), str(r["num_failed"]),
                                      _num(r["median_t_cm"], ".1f"), _num(r["median_r_deg"], ".2f"), *rec,
                                      _num(r["mean_ransac_ms"], ".1f")]) + " |")
    return "\n".join(out) + "\n"


def write_summary(out: Path, all_results: Mapping[str, Mapping[str, dict]], variants_conf: Mapping | None = None) -> str:
    """Print and write ``summary.md`` + ``summary.json`` of ``{task: {variant: metrics}}``."""
    from gluestick_loc.evaluation.localization import _jsonable

    rows = summary_rows(all_results, variants_conf)
    md = summary_markdown(rows)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.md").write_text(md)
    (out / "summary.json").write_text(json.dumps(_jsonable(rows), indent=2) + "\n")
    print(md)
    return md
