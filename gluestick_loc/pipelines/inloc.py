"""InLoc localization with points and lines (the paper's Sec. 4.4, LIMAP-style on hloc).

    python -m pipelines.inloc --dataset DIR --outputs DIR [--pairs FILE] [--gt FILE]
        [--config FILE] [--variants points_lines ...] [--until STAGE]
        [--executor dask --workers N | --scheduler ADDRESS] [--shard I/N] [key=value ...]

``--dataset`` is the InLoc root (``database/cutouts/...jpg`` + ``.jpg.mat`` with ``XYZcut``,
``database/alignments/<floor>/transformations/*_trans_<scan>.txt`` with ``P_after_GICP``,
``query/iphone7/IMG_XXXX.JPG``). ``--pairs`` an hloc pairs file such as
``pairs-query-netvlad40.txt`` (only the database images it names are used); without it, all
cutouts are the database and the weight-free retrieval builds the pairs. ``--gt`` a file of
query poses ``name qw qx qy qz tx ty tz`` (world-to-camera, names = query basenames); default
``{dataset}/query_poses_gt.txt`` when it exists (the synthetic generator writes it); without
ground truth the results are written but not evaluated. ``{outputs}/report.html`` shows the run
(:mod:`gluestick_loc.report`).

3D points and lines come from ``XYZcut`` mapped to the world by ``P_after_GICP``. Query cameras:
SIMPLE_PINHOLE, f = 4032 * 28 / 36 px scaled to the image size, c = image centre. Thresholds
48 / 48 px at the iPhone's 4032 px width, as hloc's, scaled to each query's width
(``localization.threshold_width``): 12 px for the synthetic layout's 1008 px queries. ``results.txt`` names queries by their basename (``IMG_0801.JPG``), as hloc.
A failed query gets the pose of its top-1 cutout, recovered by PnP between the cutout's pixels
and its XYZcut (:func:`gluestick_loc.datasets.scene.cutout_pose`).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Sequence

from gluestick_loc import executors, report
from gluestick_loc.cli import add_common_flags, cli_errors
from gluestick_loc.config import to_dict
from gluestick_loc.datasets.scene import inloc_scene
from gluestick_loc.localization.summary import write_summary
from gluestick_loc.pipeline import STAGES, run_scene

from . import common

logger = logging.getLogger("pipelines.inloc")
DEFAULT_CONFIG = "localization/inloc"


def run(dataset: Path, outputs: Path, pairs: Path | None = None, gt: Path | None = None,
        config: str | Path = DEFAULT_CONFIG, overrides: Sequence[str] = (), variants: Sequence[str] | None = None,
        summary: bool = True, conf=None, until: str | None = None) -> dict[str, dict]:
    """Run the pipeline; returns ``{"inloc": {variant: metrics}}``.

    ``conf``: an already loaded pipeline config (``config`` and ``overrides`` are then unused)."""
    conf = conf if conf is not None else common.load_pipeline_config(config, overrides, DEFAULT_CONFIG)
    task = inloc_scene(dataset, pairs, gt, conf.evaluation.thresholds)
    logger.info("InLoc: %d database cutouts, %d queries.", len(task.db_names), len(task.query_names))
    results = {task.name: run_scene(task, conf, Path(outputs), pairs, variants, until)}
    if summary and until in (None, "localize") and executors.from_conf(conf).shard is None:
        write_summary(Path(outputs), results, to_dict(conf.variants))
        report.after_run([Path(outputs)])
    return results


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, required=True, help="InLoc root")
    p.add_argument("--outputs", type=Path, required=True)
    p.add_argument("--pairs", type=Path, help="hloc pairs file, e.g. pairs-query-netvlad40.txt")
    p.add_argument("--gt", type=Path, help="ground-truth query poses (name qw qx qy qz tx ty tz)")
    p.add_argument("--config", default=DEFAULT_CONFIG, help=common.CONFIG_HELP)
    p.add_argument("--variants", nargs="+", help="method variants of the config to run (default: all)")
    p.add_argument("--until", choices=STAGES, help="last stage to run (a job array runs one at a time)")
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    add_common_flags(p)
    executors.add_cli_options(p)
    return common.split_overrides(p.parse_args(argv))


@cli_errors
def main(argv=None) -> None:
    common.setup_logging()
    a = parse_args(argv)
    overrides = a.overrides + common.executor_overrides(a)
    run(a.dataset, a.outputs, a.pairs, a.gt, a.config, overrides, a.variants, until=a.until)


if __name__ == "__main__":
    main()
