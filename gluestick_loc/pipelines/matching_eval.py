"""Run the matching evaluations for a list of configurations and write tables and figures.

    python -m pipelines.matching_eval [--configs sift_gluestick weightfree gluestick] [--evals depth homography rotation]
        [--out DIR] [--quick] [--eval-config configs/matching_eval.yaml] [--set KEY=VALUE ...]
        [--override CONFIG:KEY=VALUE ...]

The evaluations, the baseline ``opencv_sift`` and the outputs are described in
:mod:`gluestick_loc.evaluation.suite`. Sizes come from ``configs/matching_eval.yaml``
(``--set depth.num_pairs=6`` changes one; ``--quick`` applies its ``quick`` block).
``--override gluestick:matcher.weights=PATH`` passes an override to one configuration
(``all:KEY=VALUE`` to every one). The whole config, overrides included, is checked before any
data is generated. The GlueStick code path runs without the authors' weights (numbers then
meaningless, no matches pass the threshold)::

    python -m pipelines.matching_eval --quick --configs gluestick \
        --override gluestick:extractor.weights=tests/data/superpoint_golden.pt \
                   gluestick:matcher.allow_random_weights=true

Outputs in ``--out`` (default ``outputs/matching_eval``): ``results.md`` (printed too),
``results.json``, PR-curve and abstention PNGs, ``gt_depth_example.png`` and the generated
synthetic data under ``<out>/data``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gluestick_loc.cli import cli_errors
from gluestick_loc.config import DEFAULT_CONFIG
from gluestick_loc.evaluation import suite
from gluestick_loc.evaluation.sift_baseline import NAME as SIFT_BASELINE

from .common import setup_logging


@cli_errors
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", nargs="+", default=[DEFAULT_CONFIG, "weightfree", "gluestick", SIFT_BASELINE],
                   help=f"configurations (names in configs/ or YAML paths; {SIFT_BASELINE}: the OpenCV baseline)")
    p.add_argument("--evals", nargs="+", default=list(suite.EVALS), choices=suite.EVALS)
    p.add_argument("--out", type=Path, default=Path("outputs") / "matching_eval")
    p.add_argument("--quick", action="store_true", help="smoke-test sizes (the quick block of the eval config)")
    p.add_argument("--eval-config", type=Path, default=None, help="default: the shipped matching_eval config")
    p.add_argument("--set", dest="sets", nargs="*", default=[], help="eval config overrides KEY=VALUE")
    p.add_argument("--override", dest="overrides", nargs="*", default=[],
                   help="configuration overrides CONFIG:KEY=VALUE (CONFIG may be 'all')")
    args = p.parse_args(argv)
    setup_logging()
    conf = suite.load_eval_config(args.eval_config, args.quick, args.sets)
    r = suite.main(conf, args.configs, args.evals, args.out, args.overrides, quick=args.quick)
    print(r["markdown"])
    print(f"\nWrote {args.out / 'results.md'} and results.json", file=sys.stderr)
    return 0 if r["results"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
