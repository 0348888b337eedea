"""Advisory file locks: one writer per output.

A run that writes ``features.h5`` holds ``features.h5.lock`` (``fcntl.flock``, exclusive, taken
without waiting). A second run that wants the same output is refused at once with a message
naming the lock file and the process that holds it; it never waits and never writes. The lock
dies with its process (the kernel releases it, also after SIGKILL), so a crashed run never
leaves a stale lock behind, although it may leave the (unlocked, harmless) file.

On release the holder removes the file. Because another process may have opened the file just
before, a locker checks after locking that the path still names the file it locked, and starts
over otherwise.
"""

from __future__ import annotations

import fcntl
import os
import socket
from pathlib import Path

from .fs import named


class LockedError(BlockingIOError):
    """Another run holds the lock of an output (an OSError: the CLIs report it in one line)."""


class FileLock:
    """``with FileLock(path, what="features.h5"):`` ... ; raises :class:`LockedError` when held."""

    def __init__(self, path: str | os.PathLike, what: str = ""):
        self.path = Path(path)
        self.what = what or self.path.name.removesuffix(".lock")
        self._fd: int | None = None

    @property
    def locked(self) -> bool:
        return self._fd is not None

    def acquire(self) -> "FileLock":
        if self._fd is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(100):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise LockedError(f"{self.what} is being written by another run ({holder}); lock file "
                                  f"{self.path}. Wait for it to finish, or stop it.") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                try:
                    os.ftruncate(fd, 0)
                    os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode())
                except OSError as err:  # e.g. a full disk: name the lock file
                    os.close(fd)
                    raise named(err, self.path) from None
                self._fd = fd
                return self
            os.close(fd)  # the holder removed the file between our open and our lock: retry
        raise LockedError(f"Cannot take lock file {self.path}: it keeps being replaced")

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)
            self._fd = None

    def is_held_elsewhere(self) -> bool:
        """True when some process holds this lock now (it is not taken)."""
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        finally:
            os.close(fd)
        return False

    def __enter__(self) -> "FileLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return text or "holder unknown"
