"""hloc's own 7-Scenes localization on a 7-Scenes layout (e.g. the synthetic scenes), beside ours.

Command line: ``python -m gluestick_loc.pipelines.hloc_7scenes`` (:func:`run` does the work).

Needs hloc (``pip install -e`` of its checkout; it is not on PyPI) in the same environment as
gluestick_loc. Reads what the generator writes next to the scene folders
(``7scenes_sfm_triangulated/{scene}/triangulated/`` with ``list_test.txt``, and
``depth/7scenes_{scene}/train/depth/``) and runs, with hloc's code but for the depth correction
(reference model without the queries, database pairs from the known poses, ``triangulation.main``,
``localize_sfm.main`` and the 7-Scenes evaluation ``Cambridge.utils.evaluate``):

* ``hloc_sift``: hloc's SIFT (``extract_features.confs["sift"]``, colour frames) + ``NN-ratio``;
* ``ours``: the features.h5 / matches.h5 written by ``gluestick_loc.stages.extract`` and
  ``gluestick_loc.stages.match`` (``--config``, default ``sift_gluestick``), points only: hloc's
  triangulation and ``localize_sfm`` read the keypoints and ``matches0``;

each localized against the triangulated model (``sparse``) and the depth-corrected one
(``dense``: :mod:`gluestick_loc.evaluation.depth_correction`, hloc's rule with the current
pycolmap API, which hloc's own ``correct_sfm_with_gt_depth`` no longer runs with), with the query
pairs of ``--pairs`` (e.g. the ``pairs.txt`` our pipeline wrote, so both use the same retrieval).
The database pairs come from the known poses, ``num_db_pairs`` per image, at most the other
database images (a smaller scene gets fewer, with a warning). ``--evaluate NAME=FILE`` also scores
other results files (ours) with hloc's evaluation. Writes ``summary.json`` and ``summary.md`` in
``--outputs``; a step that fails is recorded in its row as one line (the full error is logged)
and the other rows go on.
"""

from __future__ import annotations

import importlib
import logging
import re
import subprocess
import sys
import time
from pathlib import Path

from ..datasets import sevenscenes
from ..utils.fs import atomic_write_json, atomic_write_text
from .depth_correction import correct_with_depth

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


def one_line(err: BaseException | str, limit: int = 200) -> str:
    """An error as one table cell: ``Type: first line`` (at most ``limit`` characters, no ``|``)."""
    text = err if isinstance(err, str) else f"{type(err).__name__}: {err}"
    lines = [s.strip() for s in str(text).splitlines() if s.strip()]
    first = lines[0] if lines else "error"
    if len(lines) > 1:
        first += " (...)"
    first = first.replace("|", "/")
    return first if len(first) <= limit else first[: limit - 3] + "..."


def clamp_db_pairs(requested: int, num_db: int, scene: str) -> int:
    """Database pairs per image: ``requested``, at most the ``num_db - 1`` other database images."""
    if num_db < 2:
        raise ValueError(f"{scene}: {num_db} database image(s); hloc's database pairs need at least 2")
    if requested > num_db - 1:
        logger.warning("%s: --num-db-pairs %d is more than the %d other database images; using %d.",
                       scene, requested, num_db - 1, num_db - 1)
        return num_db - 1
    if requested < 1:
        raise ValueError(f"--num-db-pairs must be at least 1, got {requested}")
    return requested


def format_summary(rows: dict[str, dict], scene: str) -> str:
    """A Markdown table of :func:`run`'s rows: median error, 1 cm / 1° and 5 cm / 5° recall."""
    lines = [f"| {scene} | median error | 1 cm / 1° | 5 cm / 5° |", "|---|---|---|---|"]
    for name, row in rows.items():
        if "error" in row:
            lines.append(f"| {name} | fails: {one_line(row['error'])} | | |")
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


def _failed(step: str, err: BaseException) -> str:
    """Log ``err`` in full; return it as one line for the table."""
    logger.error("%s failed", step, exc_info=err)
    return one_line(err)


def _ours(cmd: list[str]) -> None:
    subprocess.run([sys.executable, "-m", *cmd], check=True)


def run(dataset: Path, scene: str, pairs: Path, outputs: Path, config: str = "sift_gluestick",
        evaluate_files: dict[str, Path] | None = None, hloc_sift: bool = True, ours: bool = True,
        num_db_pairs: int = 20) -> dict[str, dict]:
    """Run hloc's localization (see the module docstring); returns ``{row name: metrics}``."""
    from hloc import localize_sfm, pairs_from_poses, triangulation
    from hloc.pipelines.Cambridge.utils import create_query_list_with_intrinsics
    from hloc.utils.read_write_model import read_images_binary

    sfm_utils = importlib.import_module("hloc.pipelines.7Scenes.utils")

    images = dataset / scene
    gt = dataset / "7scenes_sfm_triangulated" / scene / "triangulated"
    test_list, depth_root = gt / "list_test.txt", dataset / f"depth/7scenes_{scene}"
    outputs.mkdir(parents=True, exist_ok=True)
    sfm_empty, queries, db_pairs = outputs / "sfm_empty", outputs / "queries.txt", outputs / "pairs-db.txt"
    sfm_utils.create_reference_sfm(gt, sfm_empty, test_list)
    create_query_list_with_intrinsics(gt, queries, test_list)
    num_db = len(read_images_binary(sfm_empty / "images.bin"))  # the reference model, as hloc wrote it
    pairs_from_poses.main(sfm_empty, db_pairs, num_matched=clamp_db_pairs(num_db_pairs, num_db, scene))

    inputs = {}  # method -> (features, database matches, query matches)
    rows: dict[str, dict] = {}
    if hloc_sift:
        t0 = time.time()
        try:
            from hloc import extract_features, match_features

            conf = extract_features.confs["sift"]
            conf = {**conf, "preprocessing": {**conf["preprocessing"], "globs": ["*.color.png"]}}
            features = extract_features.main(conf, images, outputs, as_half=True)
            nn = match_features.confs["NN-ratio"]
            inputs["hloc_sift"] = (features, match_features.main(nn, db_pairs, conf["output"], outputs),
                                   match_features.main(nn, pairs, conf["output"], outputs), time.time() - t0)
        except Exception as err:
            error = _failed("hloc_sift: hloc's SIFT features and matches", err)
            rows.update({"hloc_sift sparse": {"error": error}, "hloc_sift dense": {"error": error}})
    if ours:
        t0 = time.time()
        d = outputs / "ours"
        d.mkdir(exist_ok=True)
        cfg = ["--config", config]
        _ours(["gluestick_loc.stages.extract", "--images", str(images), "--glob", "**/*.color.png",
               "--export", str(d / "features.h5"), *cfg])
        _ours(["gluestick_loc.stages.match", "--pairs", str(db_pairs), "--features", str(d / "features.h5"),
               "--export", str(d / "matches-db.h5"), *cfg])
        _ours(["gluestick_loc.stages.match", "--pairs", str(pairs), "--features", str(d / "features.h5"),
               "--export", str(d / "matches-query.h5"), *cfg])
        inputs["ours"] = (d / "features.h5", d / "matches-db.h5", d / "matches-query.h5", time.time() - t0)

    for method, (features, sfm_matches, loc_matches, t_match) in inputs.items():
        sparse, dense = outputs / f"sfm_{method}", outputs / f"sfm_{method}+depth"
        t0 = time.time()
        models, errors, num_points = {}, {}, {}
        try:
            rec = triangulation.main(sparse, sfm_empty, images, db_pairs, features, sfm_matches,
                                     estimate_two_view_geometries=True)
            models["sparse"], num_points["sparse"] = sparse, rec.num_points3D()
        except Exception as err:  # hloc's failure, one line in the table
            errors["sparse"] = errors["dense"] = _failed(f"{method}: hloc's triangulation", err)
        if "sparse" in models:
            try:
                stats = correct_with_depth(sparse, lambda n: sevenscenes.read_depth(n, depth_root=depth_root), dense)
                models["dense"], num_points["dense"] = dense, stats["points_after"]
            except Exception as err:
                errors["dense"] = _failed(f"{method}: the depth correction", err)
        for kind in ("sparse", "dense"):
            if kind in errors:
                rows[f"{method} {kind}"] = {"error": errors[kind]}
                continue
            results = outputs / f"results_{method}_{kind}.txt"
            try:
                localize_sfm.main(models[kind], queries, pairs, features, loc_matches, results,
                                  covisibility_clustering=False, prepend_camera_name=True)
                metrics = _evaluate(gt, results, test_list)
            except Exception as err:
                rows[f"{method} {kind}"] = {"error": _failed(f"{method} {kind}: hloc's localize_sfm", err)}
                continue
            rows[f"{method} {kind}"] = {**metrics, "results": str(results), "points3D": num_points.get(kind),
                                        "features_matches_s": t_match, "sfm_localize_s": time.time() - t0}
    for name, results in (evaluate_files or {}).items():
        try:
            rows[name] = {**_evaluate(gt, Path(results), test_list), "results": str(results)}
        except Exception as err:
            rows[name] = {"error": _failed(f"{name}: hloc's evaluation of {results}", err)}

    atomic_write_json(outputs / "summary.json", rows)
    atomic_write_text(outputs / "summary.md", format_summary(rows, scene))
    return rows
