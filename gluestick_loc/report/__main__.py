"""``python -m gluestick_loc.report OUTDIR``: see :mod:`gluestick_loc.report`."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ..cli import cli_errors
from . import MAX_MB, __doc__ as DOC, main as write_all


@cli_errors
def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m gluestick_loc.report", description=DOC,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("outdir", type=Path, help="a scene's output folder, or a folder above several")
    p.add_argument("--max-mb", type=float, default=MAX_MB, help=f"size limit of a report (default {MAX_MB:g} MB)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for path in write_all(a.outdir, a.max_mb):
        print(path)


if __name__ == "__main__":
    main()
