from pathlib import Path

import pytest

from gluestick_loc.datasets.pairs import (
    PairsFormatError,
    pairs_by_query,
    parse_pairs,
    unique_pairs,
    write_pairs,
)

DATA = Path(__file__).parent / "data"


def test_parse_keeps_order_and_skips_comments(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text("# retrieval top-3\nq1.jpg db3.jpg\n\nq1.jpg   db1.jpg\n  # indented comment\nq2.jpg\tdb1.jpg\n")
    assert parse_pairs(path) == [("q1.jpg", "db3.jpg"), ("q1.jpg", "db1.jpg"), ("q2.jpg", "db1.jpg")]


@pytest.mark.parametrize("line", ["q1.jpg", "q1.jpg db1.jpg extra"])
def test_malformed_line_names_file_and_line(tmp_path, line):
    path = tmp_path / "bad_pairs.txt"
    path.write_text(f"q0.jpg db0.jpg\n{line}\n")
    with pytest.raises(PairsFormatError, match=r"bad_pairs\.txt:2"):
        parse_pairs(path)


def test_missing_file_names_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        parse_pairs(tmp_path / "nope.txt")


def test_write_then_parse_roundtrip(tmp_path):
    pairs = [("a/q.png", "b/1.png"), ("a/q.png", "b/0.png"), ("c/q.png", "b/1.png")]
    path = write_pairs(tmp_path / "sub" / "pairs.txt", pairs)
    assert parse_pairs(path) == pairs
    assert path.read_text().splitlines()[0] == "a/q.png b/1.png"


def test_write_rejects_names_with_spaces(tmp_path):
    with pytest.raises(ValueError, match="whitespace"):
        write_pairs(tmp_path / "p.txt", [("my image.png", "b.png")])


def test_unique_pairs_dedupes_over_order_keeping_first():
    pairs = [("a", "b"), ("b", "a"), ("a", "c"), ("a", "b"), ("c", "b"), ("b", "c"), ("d", "d"), ("d", "d")]
    assert unique_pairs(pairs) == [("a", "b"), ("a", "c"), ("c", "b"), ("d", "d")]


def test_real_inloc_pairs_file_parses():
    pairs = parse_pairs(DATA / "pairs-query-netvlad40.txt")
    by_query = pairs_by_query(pairs)
    assert len(by_query) == 356
    assert all(len(dbs) == 40 for dbs in by_query.values())
    assert pairs[0] == ("query/iphone7/IMG_0801.JPG", "database/cutouts/DUC1/024/DUC_cutout_024_0_0.jpg")
    # The retrieval order of the first query is kept.
    assert by_query["query/iphone7/IMG_0801.JPG"][:3] == [
        "database/cutouts/DUC1/024/DUC_cutout_024_0_0.jpg",
        "database/cutouts/DUC1/022/DUC_cutout_022_120_0.jpg",
        "database/cutouts/DUC1/024/DUC_cutout_024_330_0.jpg",
    ]
    assert len(unique_pairs(pairs)) == len(set(pairs))
