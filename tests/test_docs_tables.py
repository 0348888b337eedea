"""Tables in docs/ are generated from committed JSON: the generators, and the committed docs."""

from __future__ import annotations

import json
import re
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


def test_recall_tables_keep_the_groups_asked_for(tmp_path, capsys):
    _summary(tmp_path / "a", [("inloc_stairs_s0", "points_lines", 0.3), ("7scenes_s0/room", "points_lines", 1.0)])
    recall_tables.main(["--run", f"x={tmp_path / 'a'}", "--groups", "inloc_stairs", "--json", str(tmp_path / "t.json")])
    rows = json.loads((tmp_path / "t.json").read_text())["rows"]
    assert [r["group"] for r in rows] == ["inloc_stairs"]
    with pytest.raises(SystemExit):
        recall_tables.main(["--run", f"x={tmp_path / 'a'}", "--groups", "inloc_rooom"])
    assert "--groups ['inloc_rooom']: no such batch entry" in capsys.readouterr().err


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


def _docs() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]


def test_the_committed_docs_tables_are_what_their_json_gives():
    docs = _docs()
    blocks = [d for d in docs if "<!-- table:" in d.read_text()]
    assert blocks, "no generated tables in README.md or docs/"
    for d in blocks:
        text = d.read_text()
        assert docs_tables.render(text, REPO) == text, f"{d.name}: run python -m gluestick_loc.evaluation.docs_tables"


def test_ab_reference_printout_becomes_a_table_of_ratios():
    printout = ("torch 2.13.0+cpu, 2 threads\nbf16 left out: no native bf16\n"
                "| nodes/lines | reference ms | ours fp32 ms | ratio | ours bf16 ms | ratio | max |d log-assign| fp32 | matches equal fp32 / bf16 |\n"
                "|---|---|---|---|---|---|---|---|\n"
                "| 1000/250 | 900 | 300 | 3.00x | nan | nanx | 9.5e-07 | True / True |\n"
                "\nfront-end 640x480: reference 1529 nodes / 300 lines; ours 1529 nodes / 300 lines\n"
                "| front-end | reference 800 ms | ours 400 ms | 2.00x |\n")
    bundle = docs_tables.record_ab(printout, "ab_reference.py --rounds 5", load="0.5-1.0", machine="CPU X", date="2026-01-02")
    assert bundle["matcher"][0]["reference_ms"] == 900 and bundle["frontend"]["ours_nodes"] == 1529
    md = docs_tables.ab_reference_markdown(bundle)
    assert "CPU X, load 0.5-1.0, 2026-01-02: `ab_reference.py --rounds 5`" in md
    assert "| 1000 nodes / 250 lines per image | 3.00x | - (no native bf16) | matches equal" in md
    assert "| 640x480, 1529 nodes / 300 lines | 2.00x | - | same counts |" in md
    assert " ms" not in md.split("\n\n", 1)[1]  # only ratios are quoted
    with pytest.raises(ValueError, match="No row of ab_reference.py"):
        docs_tables.record_ab("torch 2.13.0+cpu, 2 threads\n", "cmd")


def _anchors(md: str) -> set[str]:
    """GitHub's anchors of a page's headings (lower case, punctuation dropped, spaces to '-')."""
    out, seen = set(), {}
    in_code = False
    for line in md.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        m = None if in_code else re.match(r"^#{1,6} (.*)", line)
        if m:
            slug = re.sub(r"[^\w\- ]", "", m[1].strip().lower()).replace(" ", "-")
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_anchors_follow_github():
    assert _anchors("# Results (synthetic scenes, seeds 0-2)\n## Speed\n## Speed\n") == {
        "results-synthetic-scenes-seeds-0-2", "speed", "speed-1"}


def test_every_link_of_the_docs_points_to_a_file_and_anchor_that_exist():
    missing = []
    for doc in _docs():
        text = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://|mailto:", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (doc.parent / path).resolve() if path else doc
            if not dest.exists():
                missing.append(f"{doc.relative_to(REPO)}: {target} (no file)")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest.read_text()):
                missing.append(f"{doc.relative_to(REPO)}: {target} (no heading)")
    assert not missing, "broken links:\n" + "\n".join(missing)


def test_captions_give_the_machine_date_and_command_a_generator_left_out():
    bundle = {"machine": "CPU X", "date": "2026-01-02", "command": "python -m m --x"}
    assert docs_tables.caption(bundle, "table\n") == "Run: CPU X, 2026-01-02, `python -m m --x`.\n\ntable\n"
    assert docs_tables.caption(bundle, "CPU X, 2026-01-02: `python -m m --x`.\n\ntable\n").startswith("CPU X")
    assert docs_tables.caption({"date": "2026-01-02"}, "2026-01-02 table\n").startswith("Run: machine not recorded.")


def test_every_generated_table_of_the_docs_names_its_date_and_command():
    for doc in _docs():
        for m in docs_tables.BLOCK.finditer(doc.read_text()):
            head = m["body"].split("\n|", 1)[0]  # the caption lines above the table
            assert re.search(r"\d{4}-\d\d-\d\d", head) and "`" in head, f"{doc.name}: {m['json']} has no date or command"


def test_readme_is_a_short_guide_and_the_model_card_short():
    readme = (REPO / "README.md").read_text().splitlines()
    card = (REPO / "docs" / "model_card.md").read_text().splitlines()
    assert len(readme) <= 300, f"README.md has {len(readme)} lines (at most 300: move details to docs/)"
    assert len(card) <= 150, f"docs/model_card.md has {len(card)} lines (at most 150: history goes to docs/experiments/)"
