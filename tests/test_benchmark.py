"""Benchmark command lines: bad options and a missing database are one clear line, exit status 2."""

import pytest

from gluestick_loc import benchmark


@pytest.mark.parametrize("argv,message", [
    (["--threads", "0"], "--threads must be >= 1, got 0"),
    (["--repeats", "0"], "--repeats must be >= 1, got 0"),
    (["--localization", "--pair-threads", "0"], "--pair-threads must be >= 1, got 0"),
])
def test_bad_options_exit_2_with_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        benchmark.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_localization_without_a_built_database_says_what_to_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        benchmark.main(["--localization", "--outputs", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "build the demo database first" in err and "pipelines.demo" in err


def test_frontend_variants_give_the_same_features(capsys):
    """benchmark --frontend: the shipped front-ends, LSD run first and pytlsd's own sub-sampling
    all give the same features bit for bit (the table says so per row)."""
    result = benchmark.main(["--frontend", "--repeats", "1"])
    rows = result["frontend"]
    assert [(r["extractor"], r["size"]) for r in rows] == [
        ("SIFTWireframe", [640, 480]), ("SIFTWireframe", [1600, 1200]), ("SuperPointWireframe", [640, 480])]
    for r in rows:
        assert r["same_features"], r
        assert set(r["median_ms"]) == set(benchmark.FRONTEND_VARIANTS) and all(v > 0 for v in r["median_ms"].values())
    out = capsys.readouterr().out
    assert out.count("| yes |") == 3
