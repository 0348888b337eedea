"""The pair-by-pair comparison's summaries (gluestick_loc.evaluation.adaptive) on hand-made rows."""

from gluestick_loc.evaluation.adaptive import markdown, per_run, varied_keys


def row(run, ms, abstained=False, passes=False):
    return {"run": run, "ms": ms, "abstained": abstained, "passes": passes}


def test_per_run_speedup_and_cut_pairs():
    reference = [row("inloc", 40.0), row("inloc", 40.0), row("room", 40.0, passes=True)]
    setting = [row("inloc", 10.0, abstained=True), row("inloc", 30.0, abstained=True, passes=True),
               row("room", 44.0, passes=True)]
    runs = per_run(reference, setting)
    assert runs["inloc"] == {"pairs": 2, "ms_reference": 80.0, "ms": 40.0, "cut_early": 2, "cut_but_passes": 1,
                             "speedup": 2.0}
    assert runs["room"]["cut_early"] == 0 and abs(runs["room"]["speedup"] - 40 / 44) < 1e-12


def test_markdown_adds_the_per_run_table_naming_only_what_varies():
    summary = {"ms_median": 1.0, "blocks_mean": 3.0, "nodes_last_block_share": 1.0, "point_recall": 1.0,
               "point_extra": 0.0, "line_recall": 1.0, "line_extra": 0.0, "cut_early": 0, "cut_but_passes": 0,
               "pairs_passing": 1, "speedup": 1.0}
    settings = [{"adaptive": {"prune_threshold": None, "abstain_below": b}, **summary,
                 "per_run": {"a": {"pairs": 2, "speedup": 1.5, "cut_early": 1, "cut_but_passes": 0},
                             "b": {"pairs": 2, "speedup": 0.9, "cut_early": 0, "cut_but_passes": 0}}} for b in (10, 20)]
    result = {"runs": ["a", "b"], "threads": 2, "support": {"min_support": 10},
              "reference": {**summary, "pairs": 4, "blocks_mean": None}, "settings": settings}
    assert varied_keys(result) == {"abstain_below"}
    text = markdown(result)
    assert "| run | pairs | abstain_below=10 | abstain_below=20 |" in text
    assert "| a | 2 | 1.50x, 1 / 0 | 1.50x, 1 / 0 |" in text and "| b | 2 | 0.90x, 0 / 0 |" in text
