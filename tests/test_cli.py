"""The entry points' error handler: one line, exit 2 for bad input, 1 for a bug, --debug for the traceback."""

import errno

import pytest

from gluestick_loc.cli import EXIT_BAD_INPUT, EXIT_INTERNAL, cli_errors


def _entry(err):
    @cli_errors
    def main(argv=None):
        assert "--debug" not in argv  # taken out before the entry point parses its options
        raise err

    return main


@pytest.mark.parametrize("err, named", [
    (FileNotFoundError(errno.ENOENT, "No such file or directory", "images/a.jpg"), "images/a.jpg"),
    (OSError(errno.ENOSPC, "No space left on device", "out/matches.h5"), "out/matches.h5"),
    (KeyError("Unknown key 'matcher.filter_treshold'"), "matcher.filter_treshold"),
    (ValueError("Cannot decode image: x.jpg"), "x.jpg"),
])
def test_bad_input_is_one_line_and_exit_2(err, named, capsys):
    with pytest.raises(SystemExit) as exc:
        _entry(err)([])
    assert exc.value.code == EXIT_BAD_INPUT
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and named in lines[0] and "Traceback" not in lines[0]


def test_internal_error_is_exit_1_and_debug_shows_the_traceback(capsys):
    with pytest.raises(SystemExit) as exc:
        _entry(RuntimeError("index bug"))([])
    assert exc.value.code == EXIT_INTERNAL
    err = capsys.readouterr().err
    assert "Traceback" not in err and "internal error" in err and "--debug" in err
    with pytest.raises(SystemExit):
        _entry(RuntimeError("index bug"))(["--debug"])
    assert "Traceback" in capsys.readouterr().err
