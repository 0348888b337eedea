"""Durable file writes: the one rule for every file a rerun reads.

A file either keeps its old content or has the whole new one: write to ``<path>.tmp``, fsync,
rename over ``path`` (atomic on POSIX), fsync the folder so the rename itself survives a power
cut. Readers never trust a ``*.tmp`` file. Settings, pairs, results, metrics, provenance
records, summaries and the HDF5 stores' parts all go through :func:`replace_durably`.

The one exception is an append-only journal (:class:`Journal`, a localization's per-query
``logs.jsonl`` while it runs): rewriting it per entry would cost O(n^2), so entries are appended
and fsynced, and a rerun trusts only complete lines; a torn tail is cut off (by an atomic
rewrite) before anything is appended after it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import IO, Any, Callable, Iterable


class CorruptFileError(ValueError):
    """A file a rerun needs that cannot be parsed (cut short, or not what it should be)."""


def ensure_free_space(path: str | os.PathLike, nbytes: int, margin: int = 8 << 20) -> None:
    """Raise ENOSPC (an OSError naming ``path``) unless the file system of ``path`` has
    ``nbytes`` plus ``margin`` free. Checked before HDF5 writes: libhdf5 handles a full disk
    badly (a write that fails mid-dataset can crash the process when the file is closed), so
    a write that cannot fit is refused before it starts."""
    import errno
    import shutil

    folder = Path(path).parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    if free < nbytes + margin:
        raise OSError(errno.ENOSPC, f"No space left on device: writing {path} needs about "
                      f"{(nbytes + margin) / 2**20:.1f} MB and {free / 2**20:.1f} MB are free", str(path))


def named(err: OSError, path: str | os.PathLike) -> OSError:
    """``err`` with ``path`` as its file name when it has none (``os.write`` / ``os.fsync`` on a
    descriptor name no file: a full disk must still be reported with the file)."""
    if err.filename is None:
        return type(err)(err.errno, err.strerror, os.fspath(path))
    return err


def fsync_path(path: str | os.PathLike) -> None:
    fd = os.open(str(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as err:
        raise named(err, path) from None
    finally:
        os.close(fd)


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a rename in ``path`` durable; a no-op where folders cannot be opened."""
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def replace_durably(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """fsync ``tmp``, rename it over ``path``, fsync the folder."""
    fsync_path(tmp)
    os.replace(tmp, path)
    fsync_dir(Path(path).parent)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Call ``write(binary file)`` on ``<path>.tmp``, then replace ``path`` with it.

    On an error (e.g. a full disk) the temporary file is removed and ``path`` keeps its old
    content."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        replace_durably(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda fh: fh.write(text.encode()))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """``obj`` as indented JSON with sorted keys (the same object gives the same bytes)."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_json(path: str | os.PathLike, what: str = "file") -> Any:
    """Parse a JSON file; :class:`CorruptFileError` naming the file when it cannot be parsed."""
    path = Path(path)
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CorruptFileError(f"Cannot parse {what} {path} ({err}); it was cut short or overwritten") from None


def _parse_journal(path: Path) -> tuple[list[dict], bytes, bytes]:
    """The complete JSON lines of a journal: (entries, their bytes, the file's bytes)."""
    if not path.exists():
        return [], b"", b""
    raw = path.read_bytes()
    entries, good = [], []
    for line in raw.split(b"\n")[:-1]:  # the part after the last newline is torn
        try:
            entry = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError):
            continue  # a line torn and glued to a later one by an older version
        if isinstance(entry, dict):
            entries.append(entry)
            good.append(line + b"\n")
    return entries, b"".join(good), raw


def read_journal(path: str | os.PathLike) -> list[dict]:
    """The complete entries of a :class:`Journal` file, read only: safe on a journal another
    process is appending to (opening a ``Journal`` would cut off that process's torn tail)."""
    return _parse_journal(Path(path))[0]


class Journal:
    """An append-only file of JSON lines that survives being killed mid-write.

    >>> with Journal(path) as j:
    ...     done = j.entries                # complete lines of earlier (killed) runs
    ...     j.append({"name": ..., ...})   # written, flushed and fsynced

    Opening cuts off a torn last line (atomically) so that new lines never glue onto it.
    """

    def __init__(self, path: str | os.PathLike, fsync: bool = True):
        self.path = Path(path)
        self.fsync = fsync
        # A rewrite killed before its rename (never trusted, see the module doc).
        self.path.with_name(self.path.name + ".tmp").unlink(missing_ok=True)
        self.entries, complete, raw = _parse_journal(self.path)
        if complete != raw:
            atomic_write(self.path, lambda fh: fh.write(complete))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "ab")

    def append(self, entry: dict) -> None:
        self._fh.write((json.dumps(entry) + "\n").encode())
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self.entries.append(entry)

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_jsonl(path: str | os.PathLike, entries: Iterable[dict]) -> Path:
    """Replace ``path`` atomically with one JSON line per entry."""
    return atomic_write_text(path, "".join(json.dumps(e) + "\n" for e in entries))


def check_contained(name: str, root: str | Path, source: str = "image list") -> str:
    """``name`` if it names a file below ``root``: relative, without ``..``, not leaving the root
    through a symbolic link; else ValueError naming it and ``source``."""
    if not name or Path(name).is_absolute() or name.startswith(("/", "\\")) or ".." in Path(name).parts \
            or ".." in name.split("\\"):
        raise ValueError(f"{source}: image name {name!r} is not a path below the image root {root} "
                         "(absolute paths and '..' are refused)")
    root = Path(root)
    try:
        (root / name).resolve().relative_to(root.resolve())
    except ValueError:
        raise ValueError(f"{source}: image name {name!r} leads outside the image root {root} "
                         "(through a symbolic link)") from None
    return name
