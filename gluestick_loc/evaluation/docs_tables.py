"""The tables of ``docs/*.md``, generated from committed JSON, never typed.

A generated table sits between two markers naming its generator and its JSON::

    <!-- table: recall_tables docs/data/localization_recall.json -->
    | ... |
    <!-- /table -->

    python -m gluestick_loc.evaluation.docs_tables docs/*.md            # rewrite the tables
    python -m gluestick_loc.evaluation.docs_tables --check docs/*.md    # exit 1 where one differs

Paths are relative to the working directory (the repository root). The generators are the
``markdown`` functions of the modules that wrote the JSON (:data:`GENERATORS`).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Callable

from ..cli import cli_errors
from ..utils.fs import atomic_write_text


def _generators() -> dict[str, Callable[[dict], str]]:
    from . import localization_settings, recall_tables, support_sweep, tables

    return {"recall_tables": recall_tables.markdown, "localization_settings": localization_settings.markdown_from_json,
            "support_sweep": support_sweep.markdown_from_json, "two_view": tables.two_view_markdown}


BLOCK = re.compile(r"(<!-- table: (?P<gen>\w+) (?P<json>\S+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)


def render(text: str, root: Path = Path(".")) -> str:
    """``text`` with every generated table made again from its JSON (``root``: where paths start)."""
    gens = _generators()

    def one(m: re.Match) -> str:
        gen, path = m["gen"], root / m["json"]
        if gen not in gens:
            raise ValueError(f"Unknown table generator {gen!r} in a docs marker; one of {sorted(gens)}")
        if not path.is_file():
            raise FileNotFoundError(f"Table data {path} (named in a docs marker) not found")
        return m.group(1) + gens[gen](json.loads(path.read_text())) + m.group(5)

    return BLOCK.sub(one, text)


@cli_errors
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", type=Path)
    p.add_argument("--check", action="store_true", help="only compare; exit 1 where a table differs")
    a = p.parse_args(argv)
    stale = []
    for f in a.files:
        text = f.read_text()
        new = render(text)
        if new != text:
            stale.append(f)
            if not a.check:
                atomic_write_text(f, new)
    if a.check and stale:
        print("Tables out of date (run python -m gluestick_loc.evaluation.docs_tables on them): "
              + ", ".join(map(str, stale)), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
