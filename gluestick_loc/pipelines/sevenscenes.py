"""7-Scenes localization with points and lines (the paper's Sec. 4.4, LIMAP-style on hloc).

    python -m pipelines.sevenscenes --dataset DIR --outputs DIR [--scenes chess stairs ...]
        [--pairs FILE] [--config FILE] [--variants points_lines ...] [--until STAGE]
        [--executor dask --workers N | --scheduler ADDRESS] [--shard I/N] [key=value ...]

``--dataset`` holds one folder per scene (``{scene}/seq-XX/frame-XXXXXX.color.png`` ...,
``TrainSplit.txt`` / ``TestSplit.txt``); by default every folder with a ``TrainSplit.txt`` is
a scene. ``--pairs`` is an hloc pairs file (``{scene}`` in the path is replaced by the scene
name, e.g. ``pairs/7scenes_{scene}/pairs-query-densevlad10.txt``); without it, pairs come from
the weight-free retrieval. ``{outputs}/{scene}/`` gets features.h5, pairs.txt, matches.h5,
lifted.h5 (each with its ``.provenance.json``) and one folder per method variant with
results.txt (names ``seq-XX/frame-XXXXXX.color.png``, world-to-camera), logs.jsonl,
metrics.json and figures/; ``{outputs}/summary.md`` and ``summary.json`` tabulate them, and
``{outputs}/{scene}/report.html`` shows each run (:mod:`gluestick_loc.report`; ``index.html``
links them).

Real 7-Scenes options (``configs/localization/sevenscenes.yaml``, ``dataset.*``): ``depth_dir``,
``sfm_model``, ``test_list`` and ``camera``; see
:func:`gluestick_loc.datasets.scene.sevenscenes_scene`.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Sequence

from gluestick_loc import executors, report
from gluestick_loc.cli import add_common_flags, cli_errors
from gluestick_loc.config import to_dict
from gluestick_loc.datasets.scene import list_sevenscenes, sevenscenes_scene
from gluestick_loc.localization.summary import write_summary
from gluestick_loc.pipeline import STAGES, run_scene

from . import common

logger = logging.getLogger("pipelines.sevenscenes")
DEFAULT_CONFIG = "localization/sevenscenes"


def run(dataset: Path, outputs: Path, scenes: Sequence[str] | None = None, pairs: str | None = None,
        config: str | Path = DEFAULT_CONFIG, overrides: Sequence[str] = (), variants: Sequence[str] | None = None,
        summary: bool = True, conf=None, until: str | None = None) -> dict[str, dict]:
    """Run the pipeline on the scenes; returns ``{task name: {variant: metrics}}``.

    ``conf``: an already loaded pipeline config (``config`` and ``overrides`` are then unused)."""
    conf = conf if conf is not None else common.load_pipeline_config(config, overrides, DEFAULT_CONFIG)
    scenes = list(scenes or conf.dataset.get("scenes") or list_sevenscenes(dataset))
    results = {}
    for scene in scenes:
        task = sevenscenes_scene(dataset, scene, to_dict(conf.dataset), conf.evaluation.thresholds)
        logger.info("%s: %d database images, %d queries.", task.name, len(task.db_names), len(task.query_names))
        given = Path(str(pairs).format(scene=scene)) if pairs else None
        results[task.name] = run_scene(task, conf, Path(outputs) / scene, given, variants, until)
    if summary and until in (None, "localize") and executors.from_conf(conf).shard is None:
        write_summary(Path(outputs), results, to_dict(conf.variants))
        report.after_run([Path(outputs) / scene for scene in scenes], Path(outputs))
    return results


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, required=True, help="folder of 7-Scenes scene folders")
    p.add_argument("--outputs", type=Path, required=True)
    p.add_argument("--scenes", nargs="+", help="scene folder names (default: all)")
    p.add_argument("--pairs", help="hloc pairs file; '{scene}' is replaced by the scene name")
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
    run(a.dataset, a.outputs, a.scenes, a.pairs, a.config, overrides, a.variants, until=a.until)


if __name__ == "__main__":
    main()
