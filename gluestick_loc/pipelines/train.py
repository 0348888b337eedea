"""Train GlueStick on cached SIFT + wireframe features.

    python -m pipelines.train --config configs/train/sift_small.yaml [key=value ...]    # the shipped model
    python -m pipelines.train --config configs/train/homography.yaml                     # paper recipe, stage 1
    python -m pipelines.train --config configs/train/finetune_depth.yaml                 # paper recipe, stage 2
    python -m pipelines.train --config configs/train/sift_small.yaml --sweep 0.1,0.2,0.4 0.02,0.05,0.2 --min-points 0,10

Rerunning the same command after an interruption (even SIGKILL) resumes from
``<output_dir>/last.pt``. ``--prepare-only`` builds the feature caches and stops (e.g. on a
machine with many cores before training elsewhere). ``--sweep`` scores ``<output_dir>/model.pt``
on the validation pools for several matching thresholds (one JSON record per line). The
configuration (kind ``train``: :class:`gluestick_loc.training.trainer.TrainingConf`) is checked
whole, overrides included, before any data is generated or any model built. See
:mod:`gluestick_loc.training.trainer` for the output layout.
"""

from __future__ import annotations

import argparse
import json
import sys

from gluestick_loc.config import load_config
from gluestick_loc.cli import cli_errors


@cli_errors
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="training YAML (e.g. configs/train/homography.yaml)")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    parser.add_argument("--prepare-only", action="store_true",
                        help="build the feature caches of every pool, then stop (no training)")
    parser.add_argument("--sweep", nargs=2, metavar=("POINTS", "LINES"),
                        help="comma-separated point and line matching thresholds: validation metrics of "
                             "<output_dir>/model.pt (or --weights) over their grid, and of the heuristic matcher for "
                             "each line threshold (no training), e.g. --sweep 0.1,0.2,0.4 0.02,0.05,0.2")
    parser.add_argument("--min-points", default="0", help="with --sweep: comma-separated minimum-support values "
                        "(a pair with fewer point matches gets none), e.g. 0,10")
    parser.add_argument("--weights", default=None, help="with --sweep: the model to score (default "
                        "<output_dir>/model.pt), e.g. the shipped one")
    parser.add_argument("overrides", nargs="*", help="key=value overrides (OmegaConf dotlist)")
    args = parser.parse_args(argv)
    from gluestick_loc.training.trainer import Trainer

    trainer = Trainer(load_config(args.config, args.overrides, kind="train"), progress=not args.no_progress)
    if args.prepare_only:
        print(json.dumps(trainer.prepare()))
        return 0
    if args.sweep:
        points, lines = ([float(x) for x in a.split(",")] for a in args.sweep)
        min_points = [int(x) for x in args.min_points.split(",")]
        for rec in trainer.sweep(points, lines, min_points, args.weights):
            print(json.dumps(rec))
        return 0
    result = trainer.run()
    print(json.dumps({"step": result["step"], "best_score": result["best_score"], "val": result["val"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
