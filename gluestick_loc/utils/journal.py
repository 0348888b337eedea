"""In-place updates of a file with a rollback journal (SQLite's protocol, page by page).

:class:`JournaledFile` is a binary file object over an existing file ``path``. Every byte that
lies past the file's original end is written straight to disk; every write into the original
bytes is held in memory, per 4 KiB page, until :meth:`JournaledFile.commit`:

1. at open, ``<path>.journal`` is created holding the original size, and synced;
2. commit writes the original content of every page it is about to overwrite to the journal
   (one record per page, with a CRC) and syncs it, syncs the file's new tail, overwrites the
   pages, syncs the file, and deletes the journal (the commit point) and syncs the folder.

A journal that exists is *hot*: the update it belongs to did not finish. :func:`rollback` writes
its intact records back (a torn last record means the crash came before any page was
overwritten) and truncates the file to the original size: the file is exactly what it was before
the update. Rollback is idempotent, so a crash during rollback is undone by rolling back again.
A kill at any moment therefore leaves either the old file (plus a hot journal the next opener
rolls back) or the whole new one.

The file object is what h5py's ``fileobj`` driver needs (``readinto``, ``write``, ``seek``,
``tell``, ``truncate``, ``flush``), so an HDF5 file can be appended to in place with a cost
proportional to what is appended (new data at the end, plus the few metadata pages HDF5 updates).
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from pathlib import Path

from .fs import fsync_dir

PAGE = 4096
MAGIC = b"GSLJRNL1"
_HEADER = struct.Struct("<8sQ")  # magic, original size
_RECORD = struct.Struct("<QII")  # page index, byte count, crc32 of the bytes


def journal_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".journal")


def has_hot_journal(path: str | os.PathLike) -> bool:
    return journal_path(path).exists()


def rollback(path: str | os.PathLike) -> bool:
    """Undo an unfinished update of ``path`` from its hot journal. Returns True if there was one."""
    path, jpath = Path(path), journal_path(path)
    if not jpath.exists():
        return False
    data = jpath.read_bytes()
    if len(data) < _HEADER.size:  # killed while creating the journal: the file was not touched yet
        jpath.unlink()
        fsync_dir(jpath.parent)
        return True
    magic, orig_size = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise OSError(f"{jpath} is not a journal of this program; move it away to open {path}")
    fd = os.open(path, os.O_RDWR)
    try:
        off = _HEADER.size
        while off + _RECORD.size <= len(data):
            page, count, crc = _RECORD.unpack_from(data, off)
            chunk = data[off + _RECORD.size: off + _RECORD.size + count]
            if len(chunk) != count or zlib.crc32(chunk) != crc:
                break  # torn tail: written before any page was overwritten
            os.pwrite(fd, chunk, page * PAGE)
            off += _RECORD.size + count
        os.ftruncate(fd, orig_size)
        os.fsync(fd)
    finally:
        os.close(fd)
    jpath.unlink()
    fsync_dir(jpath.parent)
    return True


class JournaledFile(io.RawIOBase):
    """Binary read/write view of an existing file whose changes become durable only on commit."""

    def __init__(self, path: str | os.PathLike):
        super().__init__()
        self.path = Path(path)
        rollback(self.path)
        self._fd = os.open(self.path, os.O_RDWR)
        self.orig_size = os.fstat(self._fd).st_size
        self._size = self.orig_size
        self._pos = 0
        self._overlay: dict[int, bytearray] = {}  # page -> new content, for pages of the original bytes
        self._orig_pages = -(-self.orig_size // PAGE)
        self._jpath = journal_path(self.path)
        self._journal = open(self._jpath, "wb")
        self._journal.write(_HEADER.pack(MAGIC, self.orig_size))
        self._journal.flush()
        os.fsync(self._journal.fileno())
        fsync_dir(self.path.parent)
        self._done = False

    # -- the file-object protocol h5py's fileobj driver uses
    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        base = {0: 0, 1: self._pos, 2: self._size}[whence]
        self._pos = base + offset
        return self._pos

    def tell(self) -> int:
        return self._pos

    def readinto(self, buf) -> int:
        n = max(0, min(len(buf), self._size - self._pos))
        view = memoryview(buf).cast("B")
        view[:n] = self._read(self._pos, n)
        self._pos += n
        return n

    def write(self, data) -> int:
        data = memoryview(data).cast("B")
        n = len(data)
        off = self._pos
        split = min(off + n, self._orig_pages * PAGE)
        if split > off:  # into pages of the original bytes: keep in memory until commit
            i = 0
            while off + i < split:
                page, start = divmod(off + i, PAGE)
                take = min(PAGE - start, split - off - i)
                self._page(page)[start:start + take] = data[i:i + take]
                i += take
        else:
            split = off
        if off + n > split:
            os.pwrite(self._fd, data[split - off:], split)
        self._pos = off + n
        self._size = max(self._size, self._pos)
        return n

    def truncate(self, size: int | None = None) -> int:
        size = self._pos if size is None else size
        self._size = size
        if size >= self.orig_size:  # only the new tail changes; the original bytes stay until commit
            os.ftruncate(self._fd, size)
        return size

    def flush(self) -> None:  # nothing reaches the original bytes before commit
        pass

    # -- internals
    def _page(self, page: int) -> bytearray:
        buf = self._overlay.get(page)
        if buf is None:
            buf = bytearray(os.pread(self._fd, PAGE, page * PAGE))
            buf.extend(b"\0" * (PAGE - len(buf)))
            self._overlay[page] = buf
        return buf

    def _read(self, off: int, n: int) -> bytes:
        out = bytearray(os.pread(self._fd, n, off))
        out.extend(b"\0" * (n - len(out)))
        if self._overlay:
            for page in range(off // PAGE, min(-(-(off + n) // PAGE), self._orig_pages)):
                buf = self._overlay.get(page)
                if buf is None:
                    continue
                lo, hi = max(off, page * PAGE), min(off + n, (page + 1) * PAGE)
                out[lo - off:hi - off] = buf[lo - page * PAGE:hi - page * PAGE]
        return bytes(out)

    # -- commit / abort
    def commit(self) -> None:
        """Make every write durable (see the module doc); the object is closed afterwards."""
        if self._done:
            return
        pages = sorted(self._overlay)
        for page in pages:
            orig = os.pread(self._fd, PAGE, page * PAGE)
            self._journal.write(_RECORD.pack(page, len(orig), zlib.crc32(orig)) + orig)
        self._journal.flush()
        os.fsync(self._journal.fileno())
        os.fsync(self._fd)  # the new tail is on disk before anything points to it
        for page in pages:
            os.pwrite(self._fd, self._overlay[page], page * PAGE)
        if self._size < os.fstat(self._fd).st_size and self._size >= self.orig_size:
            os.ftruncate(self._fd, self._size)
        os.fsync(self._fd)
        self._journal.close()
        os.unlink(self._jpath)  # commit point
        fsync_dir(self.path.parent)
        self._finish()

    def abort(self) -> None:
        """Discard every write: the file is as it was when opened."""
        if self._done:
            return
        self._journal.close()
        os.close(self._fd)
        self._done = True
        self._overlay.clear()
        rollback(self.path)
        super().close()

    def _finish(self) -> None:
        os.close(self._fd)
        self._done = True
        self._overlay.clear()
        super().close()

    def close(self) -> None:  # closing without commit discards the update
        if not self._done:
            self.abort()
