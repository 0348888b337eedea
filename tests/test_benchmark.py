"""Benchmark command lines: bad options and a missing database are one clear line, exit status 2."""

import pytest

from gluestick_loc import benchmark


@pytest.mark.parametrize("argv,message", [
    (["--threads", "0"], "--threads must be >= 1, got 0"),
    (["--repeats", "0"], "--repeats must be >= 1, got 0"),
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
