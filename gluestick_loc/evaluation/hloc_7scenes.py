"""hloc's own 7-Scenes localization on a 7-Scenes layout (e.g. the synthetic scenes), beside ours.

Command line: ``python -m pipelines.hloc_7scenes`` (:func:`run` does the work).

Needs hloc (``pip install -e`` of its checkout; it is not on PyPI) in the same environment as
gluestick_loc. Reads what the generator writes next to the scene folders
(``7scenes_sfm_triangulated/{scene}/triangulated/`` with ``list_test.txt``, and
``depth/7scenes_{scene}/train/depth/``) and runs, with hloc's code throughout (reference model
without the queries, database pairs from the known poses, ``triangulation.main``,
``create_gt_sfm.correct_sfm_with_gt_depth``, ``localize_sfm.main`` and the 7-Scenes evaluation
``Cambridge.utils.evaluate``):

* ``hloc_sift``: hloc's SIFT (``extract_features.confs["sift"]``, colour frames) + ``NN-ratio``;
* ``ours``: the features.h5 / matches.h5 written by ``gluestick_loc.extract`` and
  ``gluestick_loc.match`` (``--config``, default ``sift_gluestick``), points only: hloc's
  triangulation and ``localize_sfm`` read the keypoints and ``matches0``;

each localized against the triangulated model (``sparse``) and the depth-corrected one
(``dense``; database images without any 3D point are left out before the correction, which
stops on them, and ``localize_sfm`` skips them anyway), with the query pairs of ``--pairs`` (e.g. the ``pairs.txt`` our pipeline wrote, so
both use the same retrieval). ``--evaluate NAME=FILE`` also scores other results files (ours)
with hloc's evaluation. Writes ``summary.json`` and ``summary.md`` in ``--outputs``; a step that
fails in hloc is recorded with its error and the others go on.
"""

from __future__ import annotations

import importlib
import logging
import re
import subprocess
import sys
import time
from pathlib import Path

from ..utils.fs import atomic_write_json, atomic_write_text

logger = logging.getLogger(__name__)

_MEDIAN = re.compile(r"Median errors: ([-+\d.eE]+|inf|nan)m, ([-+\d.eE]+|inf|nan)deg")
_RECALL = re.compile(r"(\d+)cm, (\d+)deg : ([\d.]+)%")


def parse_evaluation(text: str) -> dict:
    """The numbers of the text hloc's ``Cambridge.utils.evaluate`` logs.

    Returns ``{"median_t_cm", "median_r_deg", "recall": {"1cm_1deg": fraction, ...}}``; raises
    ValueError when the text holds no evaluation."""
    median = _MEDIAN.search(text)
    if median is None:
        raise ValueError(f"no 'Median errors' line in hloc's evaluation output: {text[:200]!r}")
    recall = {f"{cm}cm_{deg}deg": float(p) / 100.0 for cm, deg, p in _RECALL.findall(text)}
    return {"median_t_cm": float(median.group(1)) * 100.0, "median_r_deg": float(median.group(2)),
            "recall": recall}


def format_summary(rows: dict[str, dict], scene: str) -> str:
    """A Markdown table of :func:`run`'s rows: median error, 1 cm / 1° and 5 cm / 5° recall."""
    lines = [f"| {scene} | median error | 1 cm / 1° | 5 cm / 5° |", "|---|---|---|---|"]
    for name, row in rows.items():
        if "error" in row:
            lines.append(f"| {name} | fails: {row['error']} | | |")
            continue
        rec = row["recall"]
        lines.append(f"| {name} | {row['median_t_cm']:.1f} cm, {row['median_r_deg']:.2f}° "
                     f"| {100 * rec.get('1cm_1deg', float('nan')):.0f} % | {100 * rec.get('5cm_5deg', float('nan')):.0f} % |")
    return "\n".join(lines) + "\n"


class _Capture(logging.Handler):
    def __init__(self):
        super().__init__()
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


def _evaluate(gt: Path, results: Path, list_file: Path) -> dict:
    from hloc.pipelines.Cambridge.utils import evaluate

    capture = _Capture()
    hloc_logger = logging.getLogger("hloc")
    hloc_logger.addHandler(capture)
    try:
        evaluate(gt, results, list_file)
    finally:
        hloc_logger.removeHandler(capture)
    return parse_evaluation("\n".join(capture.messages))


def _without_empty_images(model: Path, out: Path) -> tuple[Path, list[str]]:
    """``model``, or a copy in ``out`` without the database images that hold no 3D point.

    hloc's ``correct_sfm_with_gt_depth`` stops on such an image (``need at least one array to
    stack``); ``localize_sfm`` skips them anyway, so the copy localizes the same."""
    from hloc.utils.read_write_model import read_model, write_model

    cameras, images, points3D = read_model(model)
    empty = sorted(im.name for im in images.values() if (im.point3D_ids == -1).all())
    if not empty:
        return model, []
    logger.warning("%s: %d database images without 3D points left out before the depth correction: %s",
                   model, len(empty), ", ".join(empty))
    out.mkdir(parents=True, exist_ok=True)
    write_model(cameras, {i: im for i, im in images.items() if im.name not in empty}, points3D, out)
    return out, empty


def _ours(cmd: list[str]) -> None:
    subprocess.run([sys.executable, "-m", *cmd], check=True)


def run(dataset: Path, scene: str, pairs: Path, outputs: Path, config: str = "sift_gluestick",
        evaluate_files: dict[str, Path] | None = None, hloc_sift: bool = True, ours: bool = True,
        num_db_pairs: int = 20) -> dict[str, dict]:
    """Run hloc's localization (see the module docstring); returns ``{row name: metrics}``."""
    from hloc import extract_features, localize_sfm, match_features, pairs_from_poses, triangulation
    from hloc.pipelines.Cambridge.utils import create_query_list_with_intrinsics

    sfm_utils = importlib.import_module("hloc.pipelines.7Scenes.utils")
    gt_sfm = importlib.import_module("hloc.pipelines.7Scenes.create_gt_sfm")

    images = dataset / scene
    gt = dataset / "7scenes_sfm_triangulated" / scene / "triangulated"
    test_list, depth = gt / "list_test.txt", dataset / f"depth/7scenes_{scene}/train/depth"
    outputs.mkdir(parents=True, exist_ok=True)
    sfm_empty, queries, db_pairs = outputs / "sfm_empty", outputs / "queries.txt", outputs / "pairs-db.txt"
    sfm_utils.create_reference_sfm(gt, sfm_empty, test_list)
    create_query_list_with_intrinsics(gt, queries, test_list)
    pairs_from_poses.main(sfm_empty, db_pairs, num_matched=num_db_pairs)

    inputs = {}  # method -> (features, database matches, query matches)
    if hloc_sift:
        t0 = time.time()
        conf = extract_features.confs["sift"]
        conf = {**conf, "preprocessing": {**conf["preprocessing"], "globs": ["*.color.png"]}}
        features = extract_features.main(conf, images, outputs, as_half=True)
        nn = match_features.confs["NN-ratio"]
        inputs["hloc_sift"] = (features, match_features.main(nn, db_pairs, conf["output"], outputs),
                               match_features.main(nn, pairs, conf["output"], outputs), time.time() - t0)
    if ours:
        t0 = time.time()
        d = outputs / "ours"
        d.mkdir(exist_ok=True)
        cfg = ["--config", config]
        _ours(["gluestick_loc.extract", "--images", str(images), "--glob", "**/*.color.png",
               "--export", str(d / "features.h5"), *cfg])
        _ours(["gluestick_loc.match", "--pairs", str(db_pairs), "--features", str(d / "features.h5"),
               "--export", str(d / "matches-db.h5"), *cfg])
        _ours(["gluestick_loc.match", "--pairs", str(pairs), "--features", str(d / "features.h5"),
               "--export", str(d / "matches-query.h5"), *cfg])
        inputs["ours"] = (d / "features.h5", d / "matches-db.h5", d / "matches-query.h5", time.time() - t0)

    rows: dict[str, dict] = {}
    for method, (features, sfm_matches, loc_matches, t_match) in inputs.items():
        sparse, dense = outputs / f"sfm_{method}", outputs / f"sfm_{method}+depth"
        t0 = time.time()
        rec = triangulation.main(sparse, sfm_empty, images, db_pairs, features, sfm_matches,
                                 estimate_two_view_geometries=True)
        models, errors = {"sparse": sparse}, {}
        num_points = {"sparse": rec.num_points3D()}
        with_points, dropped = _without_empty_images(sparse, outputs / f"sfm_{method}_with_points")
        try:
            gt_sfm.correct_sfm_with_gt_depth(with_points, depth, dense)
            models["dense"] = dense
        except Exception as err:  # hloc's own failure, recorded in the table
            errors["dense"] = f"{type(err).__name__}: {err}"
            logger.warning("%s: hloc's correct_sfm_with_gt_depth failed: %s", method, err)
        for kind in ("sparse", "dense"):
            if kind in errors:
                rows[f"{method} {kind}"] = {"error": errors[kind]}
                continue
            results = outputs / f"results_{method}_{kind}.txt"
            localize_sfm.main(models[kind], queries, pairs, features, loc_matches, results,
                              covisibility_clustering=False, prepend_camera_name=True)
            rows[f"{method} {kind}"] = {**_evaluate(gt, results, test_list), "results": str(results),
                                        "points3D": num_points.get(kind), "features_matches_s": t_match,
                                        "sfm_localize_s": time.time() - t0,
                                        "images_without_points": dropped}
    for name, results in (evaluate_files or {}).items():
        rows[name] = {**_evaluate(gt, Path(results), test_list), "results": str(results)}

    atomic_write_json(outputs / "summary.json", rows)
    atomic_write_text(outputs / "summary.md", format_summary(rows, scene))
    return rows
