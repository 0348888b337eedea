"""pipelines.hloc_7scenes: reading hloc's 7-Scenes evaluation and tabulating it (hloc itself is not
installed in the test environment; the pipeline was run with hloc's own code, see the README)."""

import importlib.util

import pytest

from gluestick_loc.evaluation import hloc_7scenes as hloc_eval
from gluestick_loc.pipelines import hloc_7scenes

# The text hloc's Cambridge.utils.evaluate logs (its f-strings, filled in).
EVALUATION = """Results for file results_ours_sparse.txt:
Median errors: 0.341m, 0.350deg
Percentage of test images localized within:
\t1cm, 1deg : 30.00%
\t2cm, 2deg : 35.00%
\t3cm, 3deg : 35.00%
\t5cm, 5deg : 40.00%
\t25cm, 2deg : 45.00%
\t50cm, 5deg : 55.00%
\t500cm, 10deg : 75.00%"""


def test_parse_evaluation_reads_the_median_and_every_threshold():
    got = hloc_eval.parse_evaluation(EVALUATION)
    assert got["median_t_cm"] == pytest.approx(34.1) and got["median_r_deg"] == pytest.approx(0.35)
    assert got["recall"] == pytest.approx({"1cm_1deg": 0.30, "2cm_2deg": 0.35, "3cm_3deg": 0.35, "5cm_5deg": 0.40,
                                           "25cm_2deg": 0.45, "50cm_5deg": 0.55, "500cm_10deg": 0.75})


def test_parse_evaluation_of_a_run_that_localized_nothing():
    got = hloc_eval.parse_evaluation(EVALUATION.replace("0.341m, 0.350deg", "infm, 180.000deg"))
    assert got["median_t_cm"] == float("inf") and got["median_r_deg"] == 180.0


def test_parse_evaluation_refuses_text_without_an_evaluation():
    with pytest.raises(ValueError, match="Median errors"):
        hloc_eval.parse_evaluation("Reading the 3D model...")


def test_summary_table_has_one_row_per_run_and_says_which_failed():
    rows = {"ours sparse": hloc_eval.parse_evaluation(EVALUATION),
            "hloc_sift dense": {"error": "ValueError: need at least one array to stack"}}
    table = hloc_eval.format_summary(rows, "stairs").splitlines()
    assert table[0] == "| stairs | median error | 1 cm / 1° | 5 cm / 5° |"
    assert table[2] == "| ours sparse | 34.1 cm, 0.35° | 30 % | 40 % |"
    assert table[3] == "| hloc_sift dense | fails: ValueError: need at least one array to stack | | |"


def test_evaluate_takes_name_equals_file():
    a = hloc_7scenes.parse_args(["--dataset", "d", "--scene", "room", "--pairs", "p.txt", "--outputs", "o",
                                 "--evaluate", "points+lines=a/results.txt", "x=b=c.txt"])
    assert a.evaluate == {"points+lines": "a/results.txt", "x": "b=c.txt"}
    with pytest.raises(SystemExit):
        hloc_7scenes.parse_args(["--dataset", "d", "--scene", "room", "--pairs", "p", "--outputs", "o",
                                 "--evaluate", "no-file"])


@pytest.mark.skipif(importlib.util.find_spec("hloc") is not None, reason="hloc is installed here")
def test_without_hloc_the_command_says_how_to_get_it(tmp_path):
    with pytest.raises(SystemExit, match="hloc is not installed"):
        hloc_7scenes.main(["--dataset", str(tmp_path), "--scene", "room", "--pairs", str(tmp_path / "p.txt"),
                           "--outputs", str(tmp_path / "out")])


def test_an_error_is_one_line_of_the_table_and_keeps_the_table_whole():
    err = TypeError("img_from_cam(): incompatible function arguments. The following argument types are "
                    "supported:\n    1. (self: Camera, cam_point: |x|) -> None\n\nInvoked with: ...")
    cell = hloc_eval.one_line(err)
    assert cell == "TypeError: img_from_cam(): incompatible function arguments. The following argument types " \
                   "are supported: (...)"
    table = hloc_eval.format_summary({"ours dense": {"error": str(err)}, "ours sparse": hloc_eval.parse_evaluation(
        EVALUATION)}, "stairs").splitlines()
    assert len(table) == 4 and all(line.count("|") == 5 for line in table)
    assert len(hloc_eval.one_line("x" * 500)) == 200


def test_database_pairs_are_clamped_to_the_other_database_images(caplog):
    assert hloc_eval.clamp_db_pairs(20, 40, "room") == 20
    with caplog.at_level("WARNING"):
        assert hloc_eval.clamp_db_pairs(20, 16, "stairs") == 15
    assert "--num-db-pairs 20 is more than the 15 other database images; using 15" in caplog.text
    with pytest.raises(ValueError, match="stairs: 1 database image"):
        hloc_eval.clamp_db_pairs(20, 1, "stairs")
    a = hloc_7scenes.parse_args(["--dataset", "d", "--scene", "s", "--pairs", "p", "--outputs", "o",
                                 "--num-db-pairs", "5"])
    assert a.num_db_pairs == 5


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("hloc") is None, reason="hloc is not installed (not on PyPI)")
def test_hlocs_localization_runs_on_a_small_scene_with_its_dense_rows(tmp_path, caplog):
    """The generator's smallest scenes (fewer database images than --num-db-pairs) with hloc's own
    code and the pinned pycolmap: clamped database pairs, sparse and dense rows, one line each."""
    from gluestick_loc.datasets import synthetic

    data = tmp_path / "data"
    synthetic.generate("7scenes", "stairs", data, seed=0, num_db=8, num_query=2, scale=0.5)
    pairs = tmp_path / "pairs.txt"
    db = [f"seq-0{s}/frame-{i:06d}.color.png" for s in (1, 2) for i in range(4)]
    queries = [f"seq-0{s}/frame-000000.color.png" for s in (3, 4)]
    pairs.write_text("".join(f"{q} {d}\n" for q in queries for d in db[:5]))
    with caplog.at_level("WARNING"):
        rows = hloc_eval.run(data, "stairs", pairs, tmp_path / "out", hloc_sift=False)
    assert "using 7" in caplog.text
    assert set(rows) == {"ours sparse", "ours dense"}
    assert "error" not in rows["ours dense"], rows["ours dense"]
    table = (tmp_path / "out" / "summary.md").read_text().splitlines()
    assert len(table) == 4 and all(line.count("|") == 5 for line in table)
