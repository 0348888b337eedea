"""Fault injection in pure Python: run an entry point that dies at a chosen file operation.

    python -m tests.faults --kind 'pairs.txt' --at 1 --mode kill -- pipelines.sevenscenes --dataset ...

``--kind`` is a glob matched against the full path of the file (a trailing ``.tmp`` of an
atomic write is ignored, so ``*/pairs.txt`` also matches ``pairs.txt.tmp``); several kinds may
be given. ``--at N`` picks the N-th matching operation of the run. Modes:

* ``kill``: the N-th ``write()`` to a matching file writes half its bytes, flushes, and the
  process SIGKILLs itself (a torn file, as a kill in the middle of a write leaves it);
* ``kill-before-rename`` / ``kill-after-rename``: SIGKILL just before / after the N-th rename
  onto a matching path (HDF5 parts and merged stores are written by the HDF5 library, out of
  Python's sight; their renames are not);
* ``kill-before-unlink``: SIGKILL just before the N-th removal of a matching file;
* ``enospc``: the N-th write and every later one to a matching file fail with ENOSPC
  (a full disk), as the kernel reports it.

Python-level hooks only: no strace, nothing to install. The entry point then runs as
``python -m <module> <args>`` would run it.
"""

from __future__ import annotations

import argparse
import builtins
import errno
import fnmatch
import io
import os
import runpy
import signal
import sys

WRITE_MODES = ("kill", "enospc")
RENAME_MODES = ("kill-before-rename", "kill-after-rename")
MODES = WRITE_MODES + RENAME_MODES + ("kill-before-unlink",)


class _Armed:
    def __init__(self, kinds: list[str], at: int, mode: str):
        self.kinds, self.at, self.mode, self.count = kinds, at, mode, 0

    def matches(self, path) -> bool:
        try:
            p = os.fsdecode(path)
        except TypeError:
            return False
        if p.endswith(".tmp"):
            p = p[:-4]
        return any(fnmatch.fnmatch(p, k) or fnmatch.fnmatch(os.path.basename(p), k) for k in self.kinds)

    def hit(self) -> bool:
        """Count one matching operation; True when it is the chosen one (or later, for ENOSPC)."""
        self.count += 1
        return self.count >= self.at if self.mode == "enospc" else self.count == self.at


def die() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)


class _FaultyFile:
    """Wraps a file object opened for writing; its chosen write tears or fails."""

    def __init__(self, fh, path, armed: _Armed):
        self._fh, self._path, self._armed = fh, path, armed

    def write(self, data):
        if self._armed.hit():
            if self._armed.mode == "enospc":
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fsdecode(self._path))
            self._fh.write(data[: len(data) // 2])
            self._fh.flush()
            die()
        return self._fh.write(data)

    def writelines(self, lines):
        for line in lines:
            self.write(line)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._fh.__exit__(*exc)

    def __iter__(self):
        return iter(self._fh)

    def __getattr__(self, name):
        return getattr(self._fh, name)


def arm(kinds: list[str], at: int, mode: str) -> None:
    """Install the hooks in this process."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}")
    armed = _Armed(kinds, at, mode)
    if mode in WRITE_MODES:
        real_open = io.open

        def faulty_open(file, *args, **kwargs):
            fh = real_open(file, *args, **kwargs)
            mode_ = str(args[0] if args else kwargs.get("mode", "r"))
            if any(c in mode_ for c in "wax+") and not isinstance(file, int) and armed.matches(file):
                return _FaultyFile(fh, file, armed)
            return fh

        builtins.open = io.open = faulty_open
    elif mode in RENAME_MODES:
        real_replace, real_rename = os.replace, os.rename

        def wrap(real):
            def faulty(src, dst, *args, **kwargs):
                chosen = armed.matches(dst) and armed.hit()
                if chosen and mode == "kill-before-rename":
                    die()
                out = real(src, dst, *args, **kwargs)
                if chosen:
                    die()
                return out
            return faulty

        os.replace, os.rename = wrap(real_replace), wrap(real_rename)
    else:
        real_unlink = os.unlink

        def faulty_unlink(path, *args, **kwargs):
            if armed.matches(path) and armed.hit():
                die()
            return real_unlink(path, *args, **kwargs)

        os.unlink = os.remove = faulty_unlink


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        raise SystemExit("usage: python -m tests.faults --kind GLOB --at N --mode MODE -- module [args ...]")
    split = argv.index("--")
    p = argparse.ArgumentParser()
    p.add_argument("--kind", action="append", required=True)
    p.add_argument("--at", type=int, default=1)
    p.add_argument("--mode", choices=MODES, default="kill")
    a = p.parse_args(argv[:split])
    module, *args = argv[split + 1:]
    arm(a.kind, a.at, a.mode)
    sys.argv = [module, *args]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
