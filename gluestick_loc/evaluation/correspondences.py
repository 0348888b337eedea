"""Why a query was not localized: its correspondences judged at the ground-truth pose.

    python -m gluestick_loc.evaluation.correspondences --run OUT/inloc_stairs_s0 --inloc DATA [--json FILE]
    python -m gluestick_loc.evaluation.correspondences --run OUT/stairs --sevenscenes DATA --scene stairs

A RUN is a scene folder of a localization run (``config.yaml``, ``features.h5``, ``matches.h5``,
``lifted.h5``, ``pairs.txt`` and one folder per variant). For every query, the 2D-3D
correspondences that localization gathered (the variant's settings) are scored at the query's
ground-truth pose with the RANSAC's own inlier test and thresholds (:func:`localize._inliers_at`):
those inliers are the *right* correspondences. Each query then falls in one class:

* ``localized``: the estimate is within the first recall threshold;
* ``too few right``: fewer right correspondences than ``ransac.min_inliers``: no estimator and no
  scoring can accept the true pose, so the matches (or retrieval) are what failed;
* ``wrong pose preferred``: the true pose would pass, but the estimate has more inliers than it
  (repeated structure: matches that fit a shifted pose better than the true one);
* ``missed``: the true pose would pass and explains more than the estimate, which RANSAC did not
  find (or found and then lost).

Conventions as in :mod:`gluestick_loc.localization.localize`: poses world-to-camera, pixels COLMAP.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..cli import cli_errors
from .localization import pose_error

CLASSES = ("localized", "too few right", "wrong pose preferred", "missed")


def classify(localized: bool, right: int, estimate_inliers: int | None, min_inliers: int) -> str:
    """The class of one query (see the module doc); ``estimate_inliers`` None: no estimate."""
    if localized:
        return "localized"
    if right < min_inliers:
        return "too few right"
    if estimate_inliers is not None and estimate_inliers > right:
        return "wrong pose preferred"
    return "missed"


def evaluate(run: Path, scene, variant: str = "points_lines") -> dict[str, Any]:
    """Per query of ``scene`` (a :class:`~gluestick_loc.datasets.scene.Scene` with ground truth):
    correspondences, right ones per type and per database image, the estimate's inliers and error,
    and the class; then the count per class."""
    from omegaconf import OmegaConf

    from ..features import from_storage
    from ..localization.localize import _inliers_at, gather, pose_from_log
    from ..pipeline import variant_localize_conf
    from ..stages.localize import retrieved_of
    from ..stages.match import read_matches
    from ..utils.h5 import open_h5, read_group
    from ..localization.hybrid_ransac import check_conf

    if scene.gt is None:
        raise ValueError(f"{scene.name}: no ground-truth poses, nothing to judge the correspondences against")
    conf_path, log_path = run / "config.yaml", run / variant / "logs.jsonl"
    for path in (conf_path, log_path, run / "pairs.txt"):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: --run takes a scene folder of a localization run "
                                    f"(with the variant {variant!r})")
    conf = OmegaConf.load(conf_path)
    if variant not in conf.variants:
        raise ValueError(f"{conf_path}: no variant {variant!r} (it has {sorted(conf.variants)})")
    loc = variant_localize_conf(conf, conf.variants[variant])
    logs = {e["name"]: e for e in map(json.loads, log_path.read_text().splitlines()) if e.get("name")}
    retrieved = retrieved_of(run / "pairs.txt")
    first = tuple(scene.thresholds[0])
    rows = []
    with open_h5(run / "features.h5") as fh, open_h5(run / "matches.h5") as mh, open_h5(run / "lifted.h5") as lh:
        for q in scene.query_names:
            gt = scene.gt.get(scene.result_name(q))
            if gt is None or q not in logs:
                continue
            camera = scene.query_camera(q)
            feats = from_storage(read_group(fh, q, fh.filename), q)
            items = [(db, read_matches(mh, q, db), read_group(lh, db, lh.filename))
                     for db in retrieved.get(q, [])[: loc.num_db] if db in lh]
            corr = gather(feats, items, loc)
            right_p, right_l = _inliers_at(gt, corr, camera, loc)
            min_inliers = int(check_conf(loc.ransac_conf(camera))["min_inliers"])
            per_db = {}
            for k, name in enumerate(corr.db_names):
                p = right_p[corr.point_db[: len(right_p)] == k] if len(right_p) else right_p
                ln = right_l[corr.line_db[: len(right_l)] == k] if len(right_l) else right_l
                per_db[name] = [int(p.sum()), int(len(p)), int(ln.sum()), int(len(ln))]
            est = pose_from_log(logs[q])
            err = pose_error(est, gt) if est is not None else None
            localized = err is not None and err[0] <= first[0] and err[1] <= first[1]
            inliers = (int(logs[q].get("num_inliers_points", 0)) + int(logs[q].get("num_inliers_lines", 0))
                       if est is not None else None)
            right = int(right_p.sum() + right_l.sum())
            rows.append({"query": q, "points": int(len(right_p)), "lines": int(len(right_l)),
                         "right_points": int(right_p.sum()), "right_lines": int(right_l.sum()),
                         "per_db": per_db, "estimate_inliers": inliers, "error": err,
                         "class": classify(localized, right, inliers, min_inliers)})
    counts = {c: sum(r["class"] == c for r in rows) for c in CLASSES}
    return {"scene": scene.name, "variant": variant, "threshold": list(first), "queries": len(rows),
            "classes": counts, "rows": rows}


def markdown(results: list[dict] | dict) -> str:
    """One row per run: queries per class (``docs_tables`` generator; a bundle ``{"runs": [...]}``)."""
    runs = results["runs"] if isinstance(results, Mapping) else results
    lines = ["| run | queries | " + " | ".join(CLASSES) + " | right correspondences of the others (median) |",
             "|---|---|" + "---|" * (len(CLASSES) + 1)]
    for r in runs:
        others = [x["right_points"] + x["right_lines"] for x in r["rows"] if x["class"] != "localized"]
        med = f"{np.median(others):.0f}" if others else "-"
        lines.append(f"| {r.get('label', r['scene'])} | {r['queries']} | "
                     + " | ".join(str(r["classes"][c]) for c in CLASSES) + f" | {med} |")
    return "\n".join(lines) + "\n"


@cli_errors
def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, nargs="+", required=True, help="scene folders of localization runs")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--inloc", type=Path, nargs="+", help="the InLoc root of each run")
    g.add_argument("--sevenscenes", type=Path, nargs="+", help="the 7-Scenes root of each run (with --scene)")
    p.add_argument("--scene", nargs="+", default=None, help="the 7-Scenes scene of each run")
    p.add_argument("--variant", default="points_lines")
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    from ..datasets.scene import inloc_scene, sevenscenes_scene

    roots = a.inloc or a.sevenscenes
    if len(roots) != len(a.run) or (a.sevenscenes and (a.scene is None or len(a.scene) != len(a.run))):
        raise ValueError("give one dataset root (and with --sevenscenes one --scene) per --run")
    results = []
    for i, (run, root) in enumerate(zip(a.run, roots)):
        scene = inloc_scene(root) if a.inloc else sevenscenes_scene(root, a.scene[i])
        results.append({**evaluate(run, scene, a.variant), "label": str(run)})
    print(markdown(results))
    if a.json:
        from ..utils.fs import atomic_write_json
        from ..utils.machine import run_record

        atomic_write_json(a.json, {"runs": results, **run_record("gluestick_loc.evaluation.correspondences", argv)})
    return results


if __name__ == "__main__":
    main()
