"""What every command line of the project does with an error: one line, an exit status, no traceback.

    @cli_errors
    def main(argv=None) -> None:
        ...

Exit status 2: bad input, i.e. a file, a config key or an option the user gave (missing, unreadable,
malformed, of the wrong type, a disk that filled up while writing a named file); the line names the
culprit. Exit status 1: an internal error (a bug); the line says so. ``--debug`` anywhere on the
command line (or ``GLUESTICK_LOC_DEBUG=1``) prints the full traceback instead. Ctrl-C exits with 130.

``--allow-pickle`` on any command line lets checkpoints be unpickled fully (``torch.load`` with
``weights_only=False``), which runs whatever code a file carries; it prints a warning. It is the only
way to allow that: configs refuse an ``allow_pickle`` key (see :mod:`gluestick_loc.config`).

Errors count as bad input by type: ``OSError`` (``FileNotFoundError``, ``PermissionError``, h5py's
errors, a full disk: ``ENOSPC``, also when h5py reports it as a ``RuntimeError``; the line names the
file being written), ``ValueError`` (``UnicodeDecodeError``, ``ImageReadError``, OmegaConf's
``ValidationError``), ``KeyError`` (OmegaConf's ``ConfigKeyError``), ``EOFError``, unpickling errors
and :class:`BadInput`. Library code raises one of these, with the file or key in the message.
"""

from __future__ import annotations

import errno
import functools
import os
import pickle
import re
import sys
import traceback
from typing import Callable, Sequence

EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
DEBUG_FLAG = "--debug"
DEBUG_ENV = "GLUESTICK_LOC_DEBUG"
PICKLE_FLAG = "--allow-pickle"
_pickle_allowed = False


class BadInput(ValueError):
    """Something the user gave cannot be used; the message names it and says what to do."""


def _bad_input_types() -> tuple[type[BaseException], ...]:
    types: list[type[BaseException]] = [OSError, ValueError, KeyError, EOFError, pickle.UnpicklingError]
    try:
        from omegaconf.errors import OmegaConfBaseException

        types.append(OmegaConfBaseException)
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    return tuple(types)


_FULL_DISK = (errno.ENOSPC, errno.EDQUOT)


def _file_being_written(err: BaseException) -> str | None:
    """The file a failed write was writing: from the error, h5py's message, or the innermost frame
    holding a file open for writing (a plain ``f.write`` error carries no file name)."""
    if getattr(err, "filename", None) is not None:
        return str(err.filename)
    m = re.search(r"filename = '([^']+)'", str(err))
    if m:
        return m.group(1)
    tb, frames = err.__traceback__, []
    while tb is not None:
        frames.append(tb.tb_frame)
        tb = tb.tb_next
    for frame in reversed(frames):
        for value in frame.f_locals.values():
            name, mode = getattr(value, "name", None), getattr(value, "mode", "")
            if isinstance(name, str) and isinstance(mode, str) and any(c in mode for c in "wa+"):
                return name
            if hasattr(value, "filename") and hasattr(value, "flush") and isinstance(value.filename, str):
                return value.filename  # an h5py.File
    return None


def disk_full(err: BaseException) -> bool:
    """ENOSPC / EDQUOT, also when h5py reports it as a RuntimeError (e.g. while copying or flushing)."""
    if isinstance(err, OSError) and err.errno in _FULL_DISK:
        return True
    return isinstance(err, (OSError, RuntimeError)) and re.search(r"errno = (28|122)\b", str(err)) is not None


def describe(err: BaseException) -> str:
    """One line for ``err``: its type where it helps, its message, the file an OSError names."""
    if disk_full(err):
        target = _file_being_written(err)
        return "No space left on device while writing " + (target or "(the file is not known)")
    if isinstance(err, KeyError) and len(err.args) == 1 and isinstance(err.args[0], str):
        msg = err.args[0]  # str(KeyError) wraps the message in quotes
    else:
        msg = str(err)
    if isinstance(err, OSError) and err.filename is not None and str(err.filename) not in msg:
        msg = f"{msg}: {err.filename}"
    if isinstance(err, UnicodeDecodeError):
        msg = f"not UTF-8 text ({err.reason} at byte {err.start})"
    msg = " ".join(msg.split()) or "(no message)"
    name = type(err).__name__
    if name == "ValueError" or type(err).__module__.startswith("gluestick_loc") or msg.startswith(name):
        return msg
    return f"{name}: {msg}"


def debug_requested(argv: Sequence[str] | None = None) -> bool:
    args = sys.argv[1:] if argv is None else argv
    return DEBUG_FLAG in args or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def allow_pickle() -> None:
    """Let this process unpickle checkpoints fully (the ``--allow-pickle`` flag); warns on stderr."""
    global _pickle_allowed
    _pickle_allowed = True
    print(f"warning: {PICKLE_FLAG}: checkpoints may be unpickled fully, which runs any code they contain; "
          "use it only for files you trust", file=sys.stderr)


def pickle_allowed() -> bool:
    """Whether ``--allow-pickle`` was given (read by the checkpoint loaders)."""
    return _pickle_allowed


def add_common_flags(parser) -> None:
    """List ``--debug`` and ``--allow-pickle`` in an argparse parser's help (``cli_errors`` takes them out
    of argv before the parser sees them)."""
    parser.add_argument(DEBUG_FLAG, action="store_true", help="show the full traceback of an error")
    parser.add_argument(PICKLE_FLAG, action="store_true",
                        help="allow checkpoints that need full unpickling (runs their code: trusted files only)")


def add_hash_flag(parser) -> None:
    """``--hash-inputs``: digest input files (images, depth) by content instead of size and mtime
    (see :mod:`gluestick_loc.provenance`)."""
    parser.add_argument("--hash-inputs", action="store_true",
                        help="notice changed input files by their content (reads every file; default: size and "
                             "mtime, which a copy without preserved times reads as changed)")


def report(err: BaseException, prog: str, debug: bool = False) -> int:
    """Print ``err`` as the run's last line on stderr; return the exit status it calls for."""
    if debug:
        traceback.print_exception(type(err), err, err.__traceback__, file=sys.stderr)
    if isinstance(err, KeyboardInterrupt):
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    if isinstance(err, _bad_input_types()) or disk_full(err):
        print(f"{prog}: error: {describe(err)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    hint = "" if debug else f" (run again with {DEBUG_FLAG} for the traceback)"
    print(f"{prog}: internal error: {describe(err)}{hint}", file=sys.stderr)
    return EXIT_INTERNAL


def _prog(fn: Callable) -> str:
    module = fn.__module__
    if module == "__main__":  # python -m package.module: the module's real name is in its spec
        spec = getattr(sys.modules.get("__main__"), "__spec__", None)
        module = spec.name if spec is not None else os.path.basename(sys.argv[0])
    return f"python -m {module}"


def cli_errors(fn: Callable) -> Callable:
    """Wrap an entry point ``fn(argv=None)``: ``--debug`` and ``--allow-pickle`` are taken out of argv and
    applied; an exception ends the run with one line and exit status 2 (bad input) or 1 (internal error)."""

    @functools.wraps(fn)
    def wrapper(argv: Sequence[str] | None = None, *args, **kwargs):
        argv = list(sys.argv[1:] if argv is None else argv)
        debug = debug_requested(argv)
        if PICKLE_FLAG in argv:
            allow_pickle()
        argv = [a for a in argv if a not in (DEBUG_FLAG, PICKLE_FLAG)]
        prog = _prog(fn)
        try:
            return fn(argv, *args, **kwargs)
        except SystemExit:
            raise
        except BaseException as err:  # noqa: BLE001 - every error ends as one line and a status
            code = report(err, prog, debug)
            sys.stdout.flush()
            raise SystemExit(code) from None

    return wrapper
