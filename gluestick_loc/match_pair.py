"""Match points and lines of two images and draw them.

    python -m gluestick_loc.match_pair IMG0 IMG1 --out DIR [--config sift_gluestick|weightfree|gluestick] \
        [--rotations 4] [key=value ...]

Writes ``DIR/matches.png`` (point and line matches side by side), ``DIR/matches.npz``
(features and matches of both images) and ``DIR/summary.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from .api import Matcher
from .config import DEFAULT_CONFIG
from .utils.fs import atomic_write_text
from .utils.io import read_image
from .viz.matches import draw_matches
from .cli import add_common_flags, cli_errors

logger = logging.getLogger(__name__)


def main(image0: str | Path, image1: str | Path, out_dir: str | Path, config=DEFAULT_CONFIG,
         overrides=(), rotations: int | None = None) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rgb0, rgb1 = read_image(image0, grayscale=False), read_image(image1, grayscale=False)
    matcher = Matcher(config, overrides, rotations=rotations)
    tic = time.perf_counter()
    res = matcher(image0, image1)
    elapsed = time.perf_counter() - tic
    (p0, p1), (l0, l1) = res.matched_points, res.matched_lines
    summary = {
        "image0": str(image0), "image1": str(image1),
        "config": config if isinstance(config, str) else "dict",
        "num_keypoints": [len(res.features0["keypoints"]), len(res.features1["keypoints"])],
        "num_lines": [len(res.features0["lines"]), len(res.features1["lines"])],
        "num_point_matches": len(p0), "num_line_matches": len(l0),
        "rotation_deg": 90 * res.rotation, "matches_per_rotation": res.info["matches_per_rotation"],
        "seconds": round(elapsed, 3),
    }
    title = f"{len(p0)} point / {len(l0)} line matches"
    draw_matches(rgb0, rgb1, p0, p1, l0, l1, out_dir / "matches.png", title=title)
    res.save(out_dir / "matches.npz")
    atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=2))
    logger.info("%s -> %s", title, out_dir)
    return summary


@cli_errors
def cli(argv=None) -> None:
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s] %(message)s")
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("image0", type=Path)
    p.add_argument("image1", type=Path)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--config", default=DEFAULT_CONFIG)
    p.add_argument("--rotations", type=int, choices=(1, 4), default=None,
                   help="4: also try image 1 rotated by 90/180/270 degrees")
    add_common_flags(p)
    p.add_argument("overrides", nargs="*")
    args = p.parse_intermixed_args(argv)
    summary = main(args.image0, args.image1, args.out, args.config, args.overrides, args.rotations)
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    cli()
