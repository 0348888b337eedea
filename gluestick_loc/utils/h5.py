"""Crash-safe, resumable HDF5 stores in hloc's layout, cheap to extend, one writer at a time.

An HDF5 file that is being written when a process is killed can be left unreadable. So a stage
writes its results in two steps:

* finished entries are buffered and flushed every few entries into a small *part* file
  ``<out>.parts/part-<time>-<pid>-<random>.h5``, written under a temporary name and renamed when
  complete (a rename is atomic), so a part file that exists is whole. Names never collide, so
  many processes (Dask workers, the shards of a job array) write parts of one output at once;
* ``close()`` merges the parts into the output in one crash-safe step and removes them.

The merge costs what it adds, not what the output already holds:

* the first merge builds ``<out>.tmp`` from the parts and renames it over ``<out>``;
* later merges append to ``<out>`` in place, through a rollback journal
  (:mod:`gluestick_loc.utils.journal`): new datasets go past the end of the file, and the few
  metadata pages HDF5 rewrites (superblock, group B-tree nodes and heaps) keep their original
  content in ``<out>.journal`` until the update is durable. A kill at any moment leaves the old
  file and a hot journal (rolled back by the next open, :func:`open_h5` or ``H5Store``) or the
  whole new file.

Why not a master file of external links to the parts? h5py follows external links when a
group is opened by name, but not when a file is walked (``visititems``), which is how hloc and
this project list the names in a features file, and the result would not be one file that can
be moved or copied on its own. The journal keeps the output one ordinary HDF5 file that any
reader opens unchanged, and adding 10 images to 1 000 touches about 10 images' worth of bytes.

An entry may carry the digest of the inputs it was made from (:data:`DIGEST_ATTR`, a group
attribute that hloc's readers ignore; see :mod:`gluestick_loc.provenance`): it is written with
the entry, in the same part file, so an entry and its digest are never apart.

A rerun after a crash sees the output plus the complete parts, skips what they hold and
recomputes only the rest. Leftover ``*.tmp`` files are never trusted.

Writers are exclusive: a store holds ``<out>.lock`` (:class:`~gluestick_loc.utils.lock.FileLock`)
from creation to close, and a second run writing the same output is refused with a message
naming the lock file. A shard of a job array (``shard=(i, n)``) instead holds
``<out>.parts/shard-i-of-n.lock``, writes parts only, and never merges; shards of one output must
agree on ``n`` (recorded in ``<out>.parts/shards.json``). The merging run refuses to start while
any shard still runs.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import shutil
import time
from pathlib import Path
from typing import Iterable, Mapping

import h5py
import numpy as np

from .fs import ensure_free_space, replace_durably
from .journal import JournaledFile, has_hot_journal, journal_path, rollback
from .lock import FileLock, LockedError

logger = logging.getLogger(__name__)


class CorruptH5Error(OSError):
    """An HDF5 file cannot be read (truncated or not HDF5)."""


class ShardError(ValueError):
    """A shard specification that is out of range or inconsistent with the other shards."""


def recover(path: str | os.PathLike) -> bool:
    """Roll back an interrupted in-place update of ``path`` (see the module doc), unless a run
    is writing it right now (then :class:`LockedError`). Returns True if there was one."""
    path = Path(path)
    if not has_hot_journal(path):
        return False
    with FileLock(lock_path(path), what=str(path)):
        return rollback(path)


def open_h5(path: str | os.PathLike, mode: str = "r") -> h5py.File:
    """Open an HDF5 file, turning h5py's low-level errors into one that names the file."""
    path = Path(path)
    if mode == "r" and not path.exists():
        raise FileNotFoundError(f"HDF5 file not found: {path}")
    if has_hot_journal(path):
        recover(path)
    try:
        return h5py.File(str(path), mode)
    except OSError as err:
        raise CorruptH5Error(
            f"Cannot read HDF5 file {path}: it is truncated or not an HDF5 file ({err}). "
            "Rerun the stage that wrote it: a stage recomputes an output it cannot read."
        ) from err


def list_entries(h5: h5py.Group) -> list[str]:
    """Names of all groups that hold datasets directly, e.g. 'seq-01/frame-000000.color.png'.

    Walks the file with the low-level visitor, which reports each object's type without opening
    it (h5py's ``visititems`` builds a Python object per dataset: 4x slower on a features file
    of 1 000 images, and this runs whenever a stage opens its output)."""
    names: list[str] = []

    def visit(name: bytes, info) -> None:
        if info.type == h5py.h5o.TYPE_DATASET:
            name = name.decode("utf-8")
            parent = name.rsplit("/", 1)[0] if "/" in name else ""
            if parent and (not names or names[-1] != parent):
                names.append(parent)

    h5py.h5o.visit(h5.id, visit, info=True)
    return list(dict.fromkeys(names))


DIGEST_ATTR = "input_digest"  # group attribute: the digest of the inputs an entry was made from


def _write_entry(h5: h5py.File, name: str, data: Mapping[str, np.ndarray | int | float],
                 digest: str | None = None) -> None:
    if name in h5:
        del h5[name]
    grp = h5.create_group(name)
    for key, value in data.items():
        grp.create_dataset(key, data=np.asarray(value))
    if digest is not None:
        grp.attrs[DIGEST_ATTR] = np.bytes_(digest.encode())


def read_digests(h5: h5py.Group, names: Iterable[str] | None = None) -> dict[str, str | None]:
    """``{entry: input digest or None}`` of the entries ``names`` (default: all) of an open file
    (names not in the file are left out). Low-level reads: ~0.2 ms an entry."""
    out: dict[str, str | None] = {}
    for name in list_entries(h5) if names is None else names:
        key = name.encode()
        try:
            attr = h5py.h5a.open(h5.id, DIGEST_ATTR.encode(), obj_name=key)
        except KeyError:  # no such entry, or an entry without a digest
            if name in h5:
                out[name] = None
            continue
        buf = np.empty((), attr.dtype)
        attr.read(buf)
        value = buf.item()
        out[name] = value.decode() if isinstance(value, bytes) else str(value)
    return out


def _copy_entries(src: h5py.File, dst: h5py.File) -> None:
    for name in list_entries(src):
        if name in dst:
            del dst[name]
        parent = name.rsplit("/", 1)[0] if "/" in name else None
        if parent:
            dst.require_group(parent)
        src.copy(src[name], dst, name=name)


def lock_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".lock")


def parts_dir_of(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".parts")


def write_part(parts_dir: str | os.PathLike, entries: Mapping[str, Mapping[str, np.ndarray]],
               digests: Mapping[str, str] | None = None) -> Path | None:
    """Write ``{name: {key: array}}`` as one new part file (atomic; a unique name), each entry
    with its input digest from ``digests`` when given. Returns it."""
    if not entries:
        return None
    parts_dir = Path(parts_dir)
    parts_dir.mkdir(parents=True, exist_ok=True)
    final = parts_dir / f"part-{time.time_ns():020d}-{os.getpid()}-{secrets.token_hex(4)}.h5"
    tmp = final.with_name(final.name + ".tmp")
    # HDF5 adds little to the arrays' bytes (headers, B-trees): ~4 KB per dataset covers it.
    ensure_free_space(tmp, sum(np.asarray(v).nbytes + 4096 for data in entries.values() for v in data.values()))
    with h5py.File(str(tmp), "w") as h5:
        for name, data in entries.items():
            _write_entry(h5, name, data, (digests or {}).get(name))
    replace_durably(tmp, final)
    return final


def list_parts(parts_dir: str | os.PathLike) -> list[Path]:
    """Complete part files, oldest first (a later part wins when two hold the same entry)."""
    parts_dir = Path(parts_dir)
    return sorted(parts_dir.glob("part-*.h5")) if parts_dir.is_dir() else []


def parse_shard(spec: str | tuple[int, int] | None) -> tuple[int, int] | None:
    """``"I/N"`` (0 <= I < N) -> (I, N); None stays None. Raises ShardError."""
    if spec is None or spec == "":
        return None
    if isinstance(spec, str):
        try:
            i, n = (int(v) for v in spec.split("/"))
        except ValueError:
            raise ShardError(f"--shard must look like I/N (e.g. 0/4), got {spec!r}") from None
    else:
        i, n = (int(v) for v in spec)
    if n < 1 or not 0 <= i < n:
        raise ShardError(f"--shard {i}/{n} is out of range: N must be >= 1 and 0 <= I < N")
    return i, n


def take_output_lock(path: str | os.PathLike, shard: tuple[int, int] | None = None) -> FileLock:
    """The lock a writer of ``path`` holds (see the module doc): ``<path>.lock`` for the run that
    writes or merges the output (refused while a shard still runs), or
    ``<path>.parts/shard-i-of-n.lock`` for shard (i, n) (refused while the output is being
    written or merged). Raises :class:`~gluestick_loc.utils.lock.LockedError`."""
    path = Path(path)
    parts_dir = parts_dir_of(path)
    main = FileLock(lock_path(path), what=str(path))
    if shard is None:
        main.acquire()
        for other in sorted(parts_dir.glob("shard-*.lock")) if parts_dir.is_dir() else []:
            if FileLock(other).is_held_elsewhere():
                main.release()
                raise LockedError(f"{path}: a shard is still writing parts (lock file {other}); "
                                  "merge after every shard has finished.")
        return main
    i, n = shard
    parts_dir.mkdir(parents=True, exist_ok=True)
    lock = FileLock(parts_dir / f"shard-{i}-of-{n}.lock", what=f"shard {i}/{n} of {path}")
    lock.acquire()
    if main.is_held_elsewhere():
        lock.release()
        raise LockedError(f"{path} is being written or merged by another run (lock file {main.path}); "
                          f"shard {i}/{n} refused.")
    return lock


def check_num_shards(path: str | os.PathLike, shard: tuple[int, int]) -> None:
    """Record N of the first shard of ``path`` in ``<path>.parts/shards.json``; refuse a shard
    with another N (ShardError)."""
    path = Path(path)
    parts_dir = parts_dir_of(path)
    i, n = shard
    record = parts_dir / "shards.json"
    parts_dir.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(record, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        try:
            known = int(json.loads(record.read_text())["num_shards"])
        except (ValueError, KeyError, TypeError) as err:
            raise ShardError(f"Cannot read {record} ({err}); delete it if no shard of {path} runs") from None
        if known != n:
            raise ShardError(f"Shard {i}/{n} refused: the shards of {path} were started with N={known} "
                             f"(recorded in {record}). Use --shard I/{known}, or delete {parts_dir} "
                             "to start over.") from None
        return
    with os.fdopen(fd, "w") as fh:
        fh.write(json.dumps({"num_shards": n}) + "\n")


class H5Store:
    """Append entries (groups of datasets) to an HDF5 file, crash-safely.

    >>> with H5Store("features.h5") as store:
    ...     for name in names:
    ...         if name in store: continue          # resume
    ...         store.write(name, {"keypoints": kpts, ...})

    ``shard=(i, n)``: this run is shard i of n (see the module doc); ``close()`` then leaves
    the parts for the final, unsharded run to merge.
    """

    def __init__(self, path: str | os.PathLike, overwrite: bool = False, flush_every: int = 8,
                 shard: tuple[int, int] | str | None = None):
        self.path = Path(path)
        self.parts_dir = parts_dir_of(self.path)
        self.flush_every = flush_every
        self.shard = parse_shard(shard)
        self._buffer: dict[str, dict] = {}
        self._digests: dict[str, str] = {}
        self._done: set[str] = set()
        self._seen_parts: set[Path] = set()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.shard is not None and overwrite:
            raise ShardError(f"overwrite cannot be combined with a shard: it would delete the parts of the other "
                             f"shards of {self.path}. Delete {self.path} and {self.parts_dir} first.")
        self._lock = take_output_lock(self.path, self.shard)
        try:
            if overwrite:
                self.path.unlink(missing_ok=True)
                journal_path(self.path).unlink(missing_ok=True)
                shutil.rmtree(self.parts_dir, ignore_errors=True)
            rollback(self.path)  # an interrupted in-place merge (we hold the lock)
            if self.shard is not None:
                check_num_shards(self.path, self.shard)
            if self.path.exists():
                self._done.update(self._existing_entries())
            self.refresh()
        except BaseException:
            self._lock.release()
            raise

    # -- entries
    def _existing_entries(self) -> list[str]:
        """The entries of the output; an output that cannot be read is not trusted: it is
        removed (this run then recomputes it, keeping the complete parts), except by a shard,
        which must not remove what other shards rely on."""
        try:
            with open_h5(self.path) as h5:
                return list_entries(h5)
        except CorruptH5Error as err:
            if self.shard is not None:
                raise CorruptH5Error(f"{err} A shard cannot redo it: run once without --shard.") from None
            logger.warning("%s cannot be read (%s); it is removed and its entries are recomputed.",
                           self.path, err.__cause__ or err)
            self.path.unlink()
            return []

    def refresh(self) -> None:
        """Take in the entries of part files written by other processes (executors, shards).
        A part that cannot be read (renamed whole, so only damaged later) is removed and its
        entries are recomputed."""
        for part in list_parts(self.parts_dir):
            if part not in self._seen_parts:
                try:
                    with open_h5(part) as h5:
                        self._done.update(list_entries(h5))
                except CorruptH5Error as err:
                    logger.warning("Part file %s cannot be read (%s); it is removed.", part, err.__cause__ or err)
                    part.unlink(missing_ok=True)
                    continue
                self._seen_parts.add(part)

    def add_done(self, names: Iterable[str]) -> None:
        """Names another process wrote to part files of this store."""
        self._done.update(names)

    def __contains__(self, name: str) -> bool:
        return name in self._done or name in self._buffer

    @property
    def names(self) -> set[str]:
        return self._done | set(self._buffer)

    def write(self, name: str, data: Mapping[str, np.ndarray | int | float], digest: str | None = None) -> None:
        """Buffer entry ``name`` (with the digest of its inputs, see the module doc)."""
        self._buffer[name] = dict(data)
        if digest is not None:
            self._digests[name] = digest
        if len(self._buffer) >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        """Write buffered entries to a new part file (atomic)."""
        if not self._buffer:
            return
        write_part(self.parts_dir, self._buffer, self._digests)
        self._done.update(self._buffer)
        self._buffer.clear()
        self._digests.clear()

    def stored_digests(self) -> dict[str, str | None]:
        """``{entry: input digest or None}`` of what the output and its complete parts hold (a
        later part wins)."""
        out: dict[str, str | None] = {}
        for path in ([self.path] if self.path.exists() else []) + list_parts(self.parts_dir):
            try:
                with open_h5(path) as h5:
                    out.update(read_digests(h5))
            except CorruptH5Error:
                continue  # removed and recomputed by the store (see _existing_entries, refresh)
        return out

    def close(self) -> None:
        """Flush; merge all parts into the output file (crash-safe), unless this is a shard."""
        try:
            self.flush()
            if self.shard is None:
                self._merge()
        finally:
            self._lock.release()

    def _merge(self) -> None:
        parts = list_parts(self.parts_dir)
        if parts:
            # The merge writes about the parts' bytes again (plus, in place, the journal's few pages).
            ensure_free_space(self.path, sum(p.stat().st_size for p in parts))
            if self.path.exists():
                jf = JournaledFile(self.path)
                try:
                    with h5py.File(jf, "r+") as dst:
                        for part in parts:
                            with open_h5(part) as src:
                                _copy_entries(src, dst)
                except BaseException:
                    jf.abort()
                    raise
                jf.commit()
            else:
                tmp = self.path.with_name(self.path.name + ".tmp")
                tmp.unlink(missing_ok=True)
                with h5py.File(str(tmp), "w") as dst:
                    for part in parts:
                        with open_h5(part) as src:
                            _copy_entries(src, dst)
                replace_durably(tmp, self.path)
        if self.parts_dir.is_dir():
            shutil.rmtree(self.parts_dir, ignore_errors=True)

    def __enter__(self) -> "H5Store":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # On an exception keep what was finished: flush to a part, merge on the next run.
        if exc_type is None:
            self.close()
        else:
            try:
                self.flush()
            finally:
                self._lock.release()


def read_group(h5: h5py.File, name: str, path: Path | str = "?") -> dict[str, np.ndarray]:
    if name not in h5:
        raise KeyError(f"'{name}' is not in {path}")
    grp = h5[name]
    return {k: grp[k][()] for k in grp.keys()}


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's group name of a pair: slashes inside names become dashes."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    return names_to_pair(name0, name1, separator="_")


def find_pair(h5: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """Locate a pair group under any of hloc's names. Returns (group name, reversed)."""
    for rev, (a, b) in ((False, (name0, name1)), (True, (name1, name0))):
        for fn in (names_to_pair, names_to_pair_old):
            key = fn(a, b)
            if key in h5:
                return key, rev
    raise KeyError(f"Pair ({name0}, {name1}) is not in {h5.filename}")
