"""Tables in docs/ are generated from committed JSON: the generators, and the committed docs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gluestick_loc.evaluation import docs_tables, recall_tables

REPO = Path(__file__).resolve().parents[1]


def _summary(folder: Path, rows: list[tuple[str, str, float]]) -> None:
    folder.mkdir(parents=True)
    (folder / "summary.json").write_text(json.dumps([
        {"task": task, "variant": v, "label": {"points_lines": "points+lines", "points": "points only"}[v],
         "num_queries": 20, "num_failed": 0, "recall": {"5cm_5deg": r}} for task, v, r in rows]))


def test_recall_tables_group_seeds_and_settings(tmp_path):
    _summary(tmp_path / "a", [("7scenes_hard_s0/stairs", "points_lines", 0.5), ("7scenes_hard_s1/stairs", "points_lines", 0.6),
                              ("7scenes_hard_s0/stairs", "points", 0.2), ("7scenes_hard_s1/stairs", "points", 0.3)])
    _summary(tmp_path / "b", [("7scenes_hard_s0/stairs", "points_lines", 0.4)])
    bundle = recall_tables.bundle_of(recall_tables.collect([("new", tmp_path / "a"), ("old", tmp_path / "b")]), "cmd")
    md = recall_tables.markdown(bundle)
    assert "| 7scenes_hard | stairs | new | 50 / 60 (55.0) | 20 / 30 (25.0) |" in md
    assert "| 7scenes_hard | stairs | old | 40 | - |" in md and "`cmd`" in md
    with pytest.raises(FileNotFoundError, match="summary.json"):
        recall_tables.collect([("x", tmp_path / "missing")])


def test_docs_blocks_are_regenerated_from_their_json(tmp_path):
    _summary(tmp_path / "a", [("7scenes_s0/room", "points_lines", 1.0)])
    data = tmp_path / "t.json"
    data.write_text(json.dumps(recall_tables.bundle_of(recall_tables.collect([("x", tmp_path / "a")]), "cmd")))
    doc = f"# Doc\n\n<!-- table: recall_tables {data} -->\nstale, typed by hand\n<!-- /table -->\ntail\n"
    new = docs_tables.render(doc)
    assert "stale" not in new and "| 7scenes | room | x | 100 |" in new and new.endswith("<!-- /table -->\ntail\n")
    assert docs_tables.render(new) == new
    with pytest.raises(ValueError, match="Unknown table generator"):
        docs_tables.render("<!-- table: typed x.json -->\n<!-- /table -->")


def test_the_committed_docs_tables_are_what_their_json_gives():
    docs = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    blocks = [d for d in docs if "<!-- table:" in d.read_text()]
    assert blocks, "no generated tables in README.md or docs/"
    for d in blocks:
        text = d.read_text()
        assert docs_tables.render(text, REPO) == text, f"{d.name}: run python -m gluestick_loc.evaluation.docs_tables"
