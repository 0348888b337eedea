"""InLoc localization with points and lines (the paper's Sec. 4.4, LIMAP-style on hloc).

    python -m pipelines.inloc --dataset DIR --outputs DIR [--pairs FILE] [--gt FILE]
        [--config FILE] [--variants points_lines ...] [key=value ...]

``--dataset`` is the InLoc root (``database/cutouts/...jpg`` + ``.jpg.mat`` with ``XYZcut``,
``database/alignments/<floor>/transformations/*_trans_<scan>.txt`` with ``P_after_GICP``,
``query/iphone7/IMG_XXXX.JPG``). ``--pairs`` an hloc pairs file such as
``pairs-query-netvlad40.txt`` (only the database images it names are used); without it, all
cutouts are the database and the weight-free retrieval builds the pairs. ``--gt`` a file of
query poses ``name qw qx qy qz tx ty tz`` (world-to-camera, names = query basenames); default
``{dataset}/query_poses_gt.txt`` when it exists (the synthetic generator writes it); without
ground truth the results are written but not evaluated.

3D points and lines come from ``XYZcut`` mapped to the world by ``P_after_GICP``. Query cameras:
SIMPLE_PINHOLE, f = 4032 * 28 / 36 px scaled to the image size, c = image centre. Thresholds
12 / 12 px (config). ``results.txt`` names queries by their basename (``IMG_0801.JPG``), as hloc.
A failed query gets the pose of its top-1 cutout, recovered by PnP between the cutout's pixels
and its XYZcut with the cutout camera (60 degree field of view).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from gluestick_loc.datasets import inloc
from gluestick_loc.datasets.pairs import parse_pairs
from gluestick_loc.evaluation.localization import INLOC_THRESHOLDS
from gluestick_loc.localization.baseline import estimate_points_only
from gluestick_loc.utils.geometry import Pose
from gluestick_loc.localization.results import read_results

from . import common

logger = logging.getLogger("pipelines.inloc")
DEFAULT_CONFIG = "localization/inloc"


def cutout_pose(root: Path, name: str, grid: int = 24) -> Pose:
    """World-to-camera pose of a cutout from its own XYZcut: PnP of a pixel grid with the cutout
    camera (:func:`gluestick_loc.datasets.inloc.cutout_camera`)."""
    xyz = inloc.cutout_world_points(root, name)
    H, W = xyz.shape[:2]
    v, u = np.meshgrid(np.linspace(0, H - 1, grid).round().astype(int), np.linspace(0, W - 1, grid).round().astype(int),
                       indexing="ij")
    X = xyz[v.ravel(), u.ravel()]
    ok = np.isfinite(X).all(axis=1)
    x = np.stack([u.ravel(), v.ravel()], axis=1)[ok] + 0.5
    pose, info = estimate_points_only(x, X[ok], inloc.cutout_camera(W, H), max_error=4.0)
    if pose is None:
        raise ValueError(f"Cannot recover the pose of cutout {name} from its XYZcut: {info['reason']}")
    return pose


def build_task(dataset: Path, conf, pairs: Path | None = None, gt_path: Path | None = None) -> common.Task:
    root = Path(dataset)
    if not root.is_dir():
        raise FileNotFoundError(f"InLoc dataset folder not found: {root}")
    if pairs is not None:
        given = parse_pairs(pairs)
        queries = list(dict.fromkeys(q for q, _ in given))
        db_names = sorted({r for _, r in given if (root / r).is_file()})
        if not db_names:
            raise FileNotFoundError(f"None of the database images of {pairs} exists below {root}")
    else:
        queries, db_names = inloc.list_queries(root), inloc.list_cutouts(root)
    queries = [q for q in queries if (root / q).is_file()] or queries
    if gt_path is None and (root / inloc.GT_POSES_FILE).is_file():
        gt_path = root / inloc.GT_POSES_FILE
    gt = None
    if gt_path is not None:
        gt = read_results(gt_path)
        basenames = {Path(q).name for q in queries}
        gt = {n: p for n, p in gt.items() if n in basenames}
        missing = basenames - set(gt)
        if missing:
            logger.warning("%d queries have no ground truth in %s and are not evaluated, e.g. %s",
                           len(missing), gt_path, sorted(missing)[:3])
    cameras: dict[str, dict] = {}

    def query_camera(name: str) -> dict:
        if name not in cameras:
            cameras[name] = inloc.query_camera_from_image(root / name)
        return cameras[name]

    def db_geometry(name: str) -> dict:
        mat = inloc.xyz_path(root, name)
        return {"xyz": inloc.read_xyz(mat), "T": inloc.read_alignment(inloc.alignment_path(root, name)),
                "source": str(mat)}

    return common.Task(
        name="inloc", image_root=root, db_names=db_names, query_names=queries, query_camera=query_camera,
        db_pose=lambda n: cutout_pose(root, n), db_geometry=db_geometry, gt=gt,
        thresholds=[tuple(t) for t in conf.evaluation.thresholds] or INLOC_THRESHOLDS,
        result_name=lambda n: Path(n).name, geometry_id={"dataset": "inloc"})


def run(dataset: Path, outputs: Path, pairs: Path | None = None, gt: Path | None = None,
        config: str | Path = DEFAULT_CONFIG, overrides: Sequence[str] = (), variants: Sequence[str] | None = None,
        summary: bool = True, conf=None) -> dict[str, dict]:
    """Run the pipeline; returns ``{"inloc": {variant: metrics}}``.

    ``conf``: an already loaded pipeline config (``config`` and ``overrides`` are then unused)."""
    conf = conf if conf is not None else common.load_pipeline_config(config, overrides)
    task = build_task(dataset, conf, pairs, gt)
    logger.info("InLoc: %d database cutouts, %d queries.", len(task.db_names), len(task.query_names))
    results = {task.name: common.run_task(task, conf, Path(outputs), pairs, variants)}
    if summary:
        common.write_summary(Path(outputs), results, common.to_dict(conf.variants))
    return results


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, required=True, help="InLoc root")
    p.add_argument("--outputs", type=Path, required=True)
    p.add_argument("--pairs", type=Path, help="hloc pairs file, e.g. pairs-query-netvlad40.txt")
    p.add_argument("--gt", type=Path, help="ground-truth query poses (name qw qx qy qz tx ty tz)")
    p.add_argument("--config", default=DEFAULT_CONFIG, help="localization config name or YAML path")
    p.add_argument("--variants", nargs="+", help="method variants of the config to run (default: all)")
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    return common.split_overrides(p.parse_args(argv))


@common.cli_errors
def main(argv=None) -> None:
    common.setup_logging()
    a = parse_args(argv)
    run(a.dataset, a.outputs, a.pairs, a.gt, a.config, a.overrides, a.variants)


if __name__ == "__main__":
    main()
