"""What a report shows, read from the files a localization run wrote (nothing is recomputed).

A scene's output folder (``{outputs}/{scene}``) holds, from :func:`gluestick_loc.pipeline.run_scene`:

* ``scene.json`` (:func:`write_scene_info`, written before the stages run): the scene's queries in
  order with their results-file names and cameras, the recall thresholds, the ground-truth poses
  and the database cameras. A run of an older version has none: the queries then come from the
  variants' files, and the 3D view has no ground truth and no database cameras (the report says so).
* ``lifted.h5``: the lifted database points and lines (the 3D map).
* ``config.yaml``: the variants' labels and ``localization.min_matches``.
* one folder per variant: ``logs.jsonl`` (per query), ``results.txt``, ``metrics.json`` (recalls,
  per-query errors) and ``figures/``.

Poses are world-to-camera ``[qw, qx, qy, qz, tx, ty, tz]`` (Hamilton quaternion) throughout.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..utils.fs import atomic_write_json, read_journal
from ..utils.geometry import Pose

logger = logging.getLogger(__name__)

SCENE_INFO = "scene.json"
SCENE_INFO_VERSION = 1
VARIANT_FILES = ("logs.jsonl", "results.txt", "metrics.json")
MAX_DB_CAMERAS = 2000  # database cameras drawn in the 3D view (evenly subsampled beyond)


def _pose7(pose) -> list[float]:
    p = Pose.from_any(pose)
    return [float(v) for v in (*p.q, *p.t)]


def write_scene_info(scene, out: str | Path) -> Path:
    """``{out}/scene.json`` of a :class:`~gluestick_loc.datasets.scene.Scene` (atomic).

    Database cameras: the pose of ``scene.db_pose`` (7-Scenes: a pose file per image), or only
    the centre from ``scene.db_center`` when the scene has one (InLoc: the scan position, as a
    cutout's pose needs a PnP on its XYZcut). A database image whose pose cannot be read is left
    out with a warning. Query cameras are stored once per distinct camera."""
    cameras: list[dict] = []
    queries = []
    for q in scene.query_names:
        try:
            cam = dict(scene.query_camera(q))
        except (OSError, ValueError, KeyError) as err:
            logger.warning("Query %s has no camera for the report: %s", q, err)
            cam = None
        if cam is not None and cam not in cameras:
            cameras.append(cam)
        queries.append({"name": q, "result": scene.result_name(q),
                        "camera": cameras.index(cam) if cam is not None else None})
    db: dict[str, dict] = {}
    center_of = getattr(scene, "db_center", None)
    names = list(scene.db_names)
    if len(names) > MAX_DB_CAMERAS:
        names = [names[i] for i in np.linspace(0, len(names) - 1, MAX_DB_CAMERAS).round().astype(int)]
    for name in names:
        try:
            if center_of is not None:
                db[name] = {"center": [float(v) for v in np.asarray(center_of(name), np.float64).reshape(3)]}
            else:
                db[name] = {"pose": _pose7(scene.db_pose(name))}
        except (OSError, ValueError, KeyError) as err:
            logger.warning("Database image %s has no camera for the report: %s", name, err)
    info = {"version": SCENE_INFO_VERSION, "name": scene.name, "image_root": str(Path(scene.image_root).resolve()),
            "queries": queries, "cameras": cameras, "thresholds": [list(map(float, t)) for t in scene.thresholds],
            "gt": None if scene.gt is None else {n: _pose7(p) for n, p in scene.gt.items()},
            "num_db": len(scene.db_names), "db_cameras": db}
    return atomic_write_json(Path(out) / SCENE_INFO, info)


def is_scene_dir(path: Path) -> bool:
    """A scene output folder: a ``scene.json`` or a variant folder with a run's files."""
    if (path / SCENE_INFO).is_file():
        return True
    return path.is_dir() and any(c.is_dir() and any((c / f).is_file() for f in VARIANT_FILES)
                                 for c in path.iterdir())


def _read_json(path: Path, problems: list[str]) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        problems.append(f"{path.name} cannot be read ({err}); left out")
        return None


def _read_results(path: Path, problems: list[str]) -> dict[str, list[float]]:
    from ..localization.results import read_results

    try:
        return {n: _pose7(p) for n, p in read_results(path).items()}
    except (OSError, ValueError) as err:
        problems.append(f"{err}; left out")
        return {}


def _config(scene_dir: Path) -> dict:
    path = scene_dir / "config.yaml"
    if not path.is_file():
        return {}
    import yaml

    try:
        conf = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        logger.warning("%s cannot be read (%s): variants are named by their folders", path, err)
        return {}
    return conf if isinstance(conf, dict) else {}


def contributing(entry: Mapping, min_matches: int) -> list[list]:
    """``[[db name, points, lines, used], ...]`` of a log entry's retrieved images in rank order;
    ``used``: it gave correspondences (at least ``min_matches``, among the first ``num_db_used``)."""
    rows, used = [], 0
    for name, (p, l) in dict(entry.get("db_counts") or {}).items():
        ok = p + l >= min_matches and used < int(entry.get("num_db_used", 0))
        used += ok
        rows.append([name, int(p), int(l), bool(ok)])
    return rows


def _finite(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


def load_variant(vdir: Path, queries: list[dict], label: str, min_matches: int) -> dict:
    """One variant's rows (one per scene query, in order), recalls and notes."""
    problems: list[str] = []
    missing = [f for f in VARIANT_FILES if not (vdir / f).is_file()]
    logs: dict[str, dict] = {}
    if (vdir / "logs.jsonl").is_file():
        try:
            logs = {e["name"]: e for e in read_journal(vdir / "logs.jsonl") if "name" in e}
        except (OSError, ValueError) as err:
            problems.append(f"logs.jsonl cannot be read ({err})")
    metrics = _read_json(vdir / "metrics.json", problems) if "metrics.json" not in missing else None
    results = _read_results(vdir / "results.txt", problems) if "results.txt" not in missing else {}
    per_query = (metrics or {}).get("per_query") or {}
    fallback = (metrics or {}).get("fallback_from") or {}
    rows = []
    for q in queries:
        e = logs.get(q["name"])
        r = {"name": q["name"], "result": q["result"], "camera": q.get("camera"), "in_log": e is not None}
        if e is None:
            r.update(status="not localized by this run (missing from logs.jsonl)", success=False)
        else:
            r.update(success=bool(e.get("success")), status="localized" if e.get("success") else
                     (e.get("reason") or "failed"), inliers_points=e.get("num_inliers_points"),
                     inliers_lines=e.get("num_inliers_lines"), corr_points=e.get("num_points"),
                     corr_lines=e.get("num_lines"), solver=e.get("solver"), solver_counts=e.get("solver_counts"),
                     iterations=e.get("iterations"), ransac_ms=e.get("time_ransac_ms"),
                     db=contributing(e, min_matches))
            if e.get("success") and "qvec" in e:
                r["pose"] = [*map(float, e["qvec"]), *map(float, e["tvec"])]
        if q["result"] in per_query:
            t, rot = per_query[q["result"]]
            r["t_err"], r["r_err"] = _finite(t), _finite(rot)
            r["evaluated"] = True
        if q["result"] in fallback:
            r["fallback"] = fallback[q["result"]]
        if "pose" not in r and q["result"] in results and not r.get("in_log"):
            r["results_pose"] = results[q["result"]]
        rows.append(r)
    notes = []
    n_log = sum(r["in_log"] for r in rows)
    if n_log < len(rows):
        notes.append(f"interrupted or incomplete: {len(rows) - n_log} of {len(rows)} queries are missing from "
                     f"logs.jsonl (marked 'not localized by this run')")
    for f in missing:
        notes.append(f"{f} is missing" + (" (the run stopped before it finished this variant): no errors or "
                                          "recalls" if f == "metrics.json" else ""))
    unnamed = sum(r["in_log"] and r.get("solver") is None for r in rows)
    if unnamed:
        notes.append(f"logs.jsonl does not name the solver that won for {unnamed} queries (a run of an older "
                     f"version): their solver column shows —")
    extra = sorted(set(logs) - {q["name"] for q in queries})
    if extra:
        notes.append(f"{len(extra)} queries of logs.jsonl are not queries of the scene, e.g. {extra[0]}; left out")
    if metrics is not None and "recall" not in metrics:
        notes.append("metrics.json has no recalls (no ground truth)")
    summary = {k: (metrics or {}).get(k) for k in ("num_queries", "num_failed", "median_t_cm", "median_r_deg",
                                                      "mean_ransac_ms", "recall")}
    return {"label": label, "rows": rows, "summary": summary, "notes": problems + notes}


def load_scene(scene_dir: str | Path) -> dict:
    """Everything a scene's report shows except the map and the figures (JSON-ready)."""
    scene_dir = Path(scene_dir)
    notes: list[str] = []
    info = None
    if (scene_dir / SCENE_INFO).is_file():
        info = _read_json(scene_dir / SCENE_INFO, notes)
    else:
        notes.append(f"{SCENE_INFO} is missing (a run of an older version): no ground-truth or database cameras in "
                     f"the 3D view, queries taken from the variants' files")
    conf = _config(scene_dir)
    vconf = conf.get("variants") or {}
    min_matches = int((conf.get("localization") or {}).get("min_matches", 10))
    vdirs = [c for c in sorted(scene_dir.iterdir()) if c.is_dir() and any((c / f).is_file() for f in VARIANT_FILES)]
    order = [v for v in vconf if (scene_dir / v).is_dir()] + [c.name for c in vdirs if c.name not in vconf]
    vdirs = [scene_dir / v for v in order if any((scene_dir / v / f).is_file() for f in VARIANT_FILES)]
    if info:
        queries = [{"name": q["name"], "result": q.get("result", q["name"]), "camera": q.get("camera")}
                   for q in info.get("queries", [])]
    else:
        names: dict[str, None] = {}
        for v in vdirs:
            if (v / "logs.jsonl").is_file():
                try:
                    names.update({e["name"]: None for e in read_journal(v / "logs.jsonl") if "name" in e})
                except (OSError, ValueError):
                    pass
            if (v / "results.txt").is_file() and not names:
                names.update({n: None for n in _read_results(v / "results.txt", notes)})
        queries = [{"name": n, "result": n, "camera": None} for n in names]
    variants = {}
    for v in vdirs:
        label = str((vconf.get(v.name) or {}).get("label", v.name))
        vmin = int((vconf.get(v.name) or {}).get("min_matches", min_matches))
        variants[v.name] = load_variant(v, queries, label, vmin)
    if not vdirs:
        notes.append("no variant folder with results (logs.jsonl, results.txt or metrics.json): the run has not "
                     "localized yet")
    gt = (info or {}).get("gt")
    if info and gt is None:
        notes.append("the scene has no ground truth: estimates only, no errors or recalls")
    elif gt is not None:
        without = [q["result"] for q in queries if q["result"] not in gt]
        if without:
            notes.append(f"{len(without)} queries have no ground truth, e.g. {without[0]}")
    thresholds = (info or {}).get("thresholds") or []
    return {"name": (info or {}).get("name") or scene_dir.name, "dir": str(scene_dir), "notes": notes,
            "queries": queries, "cameras": (info or {}).get("cameras") or [], "gt": gt or {},
            "thresholds": thresholds, "db_cameras": (info or {}).get("db_cameras") or {},
            "num_db": (info or {}).get("num_db"), "image_root": (info or {}).get("image_root"),
            "variants": variants}


def load_map(lifted: str | Path, max_points: int, max_lines: int, seed: int = 0) -> dict:
    """The lifted 3D points (P, 3) and segments (S, 2, 3) of every database image (float32),
    each evenly subsampled (fixed seed) to at most ``max_points`` / ``max_lines``; with the totals
    and a note when the map was subsampled or cannot be read."""
    from ..utils.h5 import open_h5

    lifted = Path(lifted)
    out = {"points": np.zeros((0, 3), np.float32), "lines": np.zeros((0, 2, 3), np.float32),
           "num_points": 0, "num_lines": 0, "note": ""}
    if not lifted.is_file():
        out["note"] = f"{lifted.name} is missing: no 3D map"
        return out
    pts, lns = [], []
    try:
        with open_h5(lifted) as h:
            for name in _groups(h):
                g = h[name]
                if "points3D" in g and "points_valid" in g:
                    pts.append(np.asarray(g["points3D"][()], np.float32)[np.asarray(g["points_valid"][()], bool)])
                if "lines3D" in g and "lines_valid" in g:
                    lns.append(np.asarray(g["lines3D"][()], np.float32).reshape(-1, 2, 3)[
                        np.asarray(g["lines_valid"][()], bool)])
    except (OSError, ValueError, KeyError) as err:
        out["note"] = f"{lifted.name} cannot be read ({err}): no 3D map"
        return out
    P = np.concatenate(pts) if pts else out["points"]
    L = np.concatenate(lns) if lns else out["lines"]
    P, L = P[np.isfinite(P).all(1)], L[np.isfinite(L).all((1, 2))]
    rng = np.random.default_rng(seed)
    out["num_points"], out["num_lines"] = len(P), len(L)
    if len(P) > max_points:
        P = P[np.sort(rng.choice(len(P), max_points, replace=False))]
    if len(L) > max_lines:
        L = L[np.sort(rng.choice(len(L), max_lines, replace=False))]
    out["points"], out["lines"] = P, L
    if len(P) < out["num_points"] or len(L) < out["num_lines"]:
        out["note"] = (f"3D map subsampled to stay within the report's size: {len(P):,} of {out['num_points']:,} "
                       f"points and {len(L):,} of {out['num_lines']:,} line segments shown")
    return out


def _groups(h) -> list[str]:
    """Names of the image groups of a lifted file (nested like the image paths)."""
    import h5py

    names: list[str] = []
    h.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Group) and "points3D" in o else None)
    return names
