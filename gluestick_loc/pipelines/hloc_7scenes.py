"""hloc's own 7-Scenes localization on a 7-Scenes layout, beside ours
(:mod:`gluestick_loc.evaluation.hloc_7scenes`).

    python -m gluestick_loc.pipelines.hloc_7scenes --dataset DIR --scene stairs --pairs FILE --outputs DIR
        [--config sift_gluestick] [--num-db-pairs 20] [--evaluate NAME=results.txt ...]
        [--skip-hloc-sift] [--skip-ours]

Needs hloc (``pip install -e`` of its checkout; it is not on PyPI) in the same environment.
Writes ``summary.json`` and ``summary.md`` in ``--outputs`` and prints the table.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from pathlib import Path

from gluestick_loc.cli import cli_errors
from gluestick_loc.evaluation.hloc_7scenes import format_summary, run


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, required=True, help="7-Scenes layout with hloc's files")
    p.add_argument("--scene", required=True)
    p.add_argument("--pairs", type=Path, required=True, help="query pairs (hloc pairs file)")
    p.add_argument("--outputs", type=Path, required=True)
    p.add_argument("--config", default="sift_gluestick",
                   help="the matcher of the 'ours' rows: a features config (sift_gluestick, weightfree, gluestick) "
                        "or YAML path")
    p.add_argument("--num-db-pairs", type=int, default=20,
                   help="database pairs per image for hloc's triangulation (at most the other database images)")
    p.add_argument("--evaluate", nargs="*", default=[], metavar="NAME=FILE",
                   help="more results files to score with hloc's evaluation")
    p.add_argument("--skip-hloc-sift", action="store_true")
    p.add_argument("--skip-ours", action="store_true")
    a = p.parse_args(argv)
    try:
        a.evaluate = dict(item.split("=", 1) for item in a.evaluate)
    except ValueError:
        p.error("--evaluate takes NAME=FILE")
    return a


@cli_errors
def main(argv=None) -> None:
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s %(levelname)s] %(message)s",
                        datefmt="%H:%M:%S")
    a = parse_args(argv)
    try:
        importlib.import_module("hloc")
    except ImportError:
        sys.exit("hloc is not installed: clone https://github.com/cvg/Hierarchical-Localization "
                 "and pip install -e it into this environment")
    rows = run(a.dataset, a.scene, a.pairs, a.outputs, a.config, a.evaluate, not a.skip_hloc_sift,
               not a.skip_ours, num_db_pairs=a.num_db_pairs)
    print(format_summary(rows, a.scene), end="")


if __name__ == "__main__":
    main()
