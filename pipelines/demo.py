"""``make demo``: the toolkit's main jobs on embedded data, with zero downloads.

1. Two-view matching of the bundled facade pair (weight-free configuration):
   ``outputs/demo/pair/matches.png``.
2. Localization on the synthetic 'stairs' scene in 7-Scenes layout (generated once into
   ``outputs/data/7scenes``), points only vs points + lines; the comparison table is printed
   and written to ``outputs/demo/stairs/summary.md``.

    python -m pipelines.demo [--outputs DIR] [--skip-pair]
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from gluestick_loc import match_pair
from gluestick_loc.config import PACKAGE_DIR
from gluestick_loc.datasets import synthetic

from . import sevenscenes
from gluestick_loc.cli import cli_errors

from .common import setup_logging

# The facade pair shipped with the package (640 px versions of tests/data/gluestick_pair).
PAIR = PACKAGE_DIR / "assets" / "train_images"
logger = logging.getLogger("pipelines.demo")


def run(outputs: Path, skip_pair: bool = False) -> str:
    outputs = Path(outputs)
    if not skip_pair:
        s = match_pair.main(PAIR / "gluestick_pair_img1.jpg", PAIR / "gluestick_pair_img2.jpg",
                           outputs / "demo" / "pair")
        logger.info("Facade pair: %d point and %d line matches -> %s", s["num_point_matches"],
                    s["num_line_matches"], outputs / "demo" / "pair" / "matches.png")
    data = outputs / "data" / "7scenes"
    if not (data / "stairs" / "TestSplit.txt").is_file():
        logger.info("Generating the synthetic stairs scene into %s ...", data)
        synthetic.generate("7scenes", "stairs", data, seed=0)
    # prints the points-only vs points+lines table and writes summary.md / summary.json
    sevenscenes.run(data, outputs / "demo" / "stairs", scenes=["stairs"])
    return (outputs / "demo" / "stairs" / "summary.md").read_text()


@cli_errors
def main(argv=None) -> None:
    setup_logging()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--outputs", type=Path, default=Path("outputs"), help="default: ./outputs")
    p.add_argument("--skip-pair", action="store_true")
    a = p.parse_args(argv)
    run(a.outputs, a.skip_pair)


if __name__ == "__main__":
    main()
