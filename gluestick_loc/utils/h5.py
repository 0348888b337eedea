"""Crash-safe, resumable HDF5 stores in hloc's layout.

An HDF5 file that is being written when a process is killed can be left unreadable.
So a stage never writes into its output file in place:

* finished entries are buffered and flushed every few entries into a small *part* file
  ``<out>.parts/part-XXXXXX.h5``, written under a temporary name and renamed when
  complete (a rename is atomic), so a part file that exists is whole;
* ``close()`` merges the existing output and all parts into ``<out>.tmp`` and renames it
  over ``<out>``, then removes the parts.

A rerun after a crash sees the untouched output plus the complete parts, skips what they
hold and recomputes only the rest. Leftover ``*.tmp`` files are never trusted.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Iterable, Mapping

import h5py
import numpy as np

from .fs import replace_durably


class CorruptH5Error(OSError):
    """An HDF5 file cannot be read (truncated or not HDF5)."""


def open_h5(path: str | os.PathLike, mode: str = "r") -> h5py.File:
    """Open an HDF5 file, turning h5py's low-level errors into one that names the file."""
    path = Path(path)
    if mode == "r" and not path.exists():
        raise FileNotFoundError(f"HDF5 file not found: {path}")
    try:
        return h5py.File(str(path), mode)
    except OSError as err:
        raise CorruptH5Error(
            f"Cannot read HDF5 file {path}: it is truncated or not an HDF5 file ({err}). "
            "Delete it and rerun the stage to recompute it."
        ) from err


def list_entries(h5: h5py.Group) -> list[str]:
    """Names of all groups that hold datasets directly, e.g. 'seq-01/frame-000000.color.png'."""
    names: list[str] = []

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Dataset):
            parent = name.rsplit("/", 1)[0] if "/" in name else ""
            if parent and (not names or names[-1] != parent):
                names.append(parent)

    h5.visititems(visit)
    return list(dict.fromkeys(names))


def _write_entry(h5: h5py.File, name: str, data: Mapping[str, np.ndarray | int | float]) -> None:
    if name in h5:
        del h5[name]
    grp = h5.create_group(name)
    for key, value in data.items():
        grp.create_dataset(key, data=np.asarray(value))


def _copy_entries(src: h5py.File, dst: h5py.File) -> None:
    for name in list_entries(src):
        if name in dst:
            del dst[name]
        parent = name.rsplit("/", 1)[0] if "/" in name else None
        if parent:
            dst.require_group(parent)
        src.copy(src[name], dst, name=name)


class H5Store:
    """Append entries (groups of datasets) to an HDF5 file, crash-safely.

    >>> with H5Store("features.h5") as store:
    ...     for name in names:
    ...         if name in store: continue          # resume
    ...         store.write(name, {"keypoints": kpts, ...})
    """

    def __init__(self, path: str | os.PathLike, overwrite: bool = False, flush_every: int = 8):
        self.path = Path(path)
        self.parts_dir = self.path.with_name(self.path.name + ".parts")
        self.flush_every = flush_every
        self._buffer: dict[str, dict] = {}
        if overwrite:
            self.path.unlink(missing_ok=True)
            shutil.rmtree(self.parts_dir, ignore_errors=True)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._done: set[str] = set()
        if self.path.exists():
            with open_h5(self.path) as h5:
                self._done.update(list_entries(h5))
        for part in self._parts():
            with open_h5(part) as h5:
                self._done.update(list_entries(h5))

    def _parts(self) -> list[Path]:
        if not self.parts_dir.is_dir():
            return []
        for stale in self.parts_dir.glob("*.tmp"):  # a part killed while being written
            stale.unlink(missing_ok=True)
        return sorted(self.parts_dir.glob("part-*.h5"))

    def __contains__(self, name: str) -> bool:
        return name in self._done or name in self._buffer

    @property
    def names(self) -> set[str]:
        return self._done | set(self._buffer)

    def write(self, name: str, data: Mapping[str, np.ndarray | int | float]) -> None:
        self._buffer[name] = dict(data)
        if len(self._buffer) >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        """Write buffered entries to a new part file (atomic)."""
        if not self._buffer:
            return
        self.parts_dir.mkdir(parents=True, exist_ok=True)
        index = len(self._parts())
        final = self.parts_dir / f"part-{index:06d}.h5"
        while final.exists():
            index += 1
            final = self.parts_dir / f"part-{index:06d}.h5"
        tmp = final.with_name(final.name + ".tmp")
        with h5py.File(str(tmp), "w") as h5:
            for name, data in self._buffer.items():
                _write_entry(h5, name, data)
        replace_durably(tmp, final)
        self._done.update(self._buffer)
        self._buffer.clear()

    def close(self) -> None:
        """Flush and merge all parts into the output file (atomic)."""
        self.flush()
        parts = self._parts()
        if not parts:
            return
        tmp = self.path.with_name(self.path.name + ".tmp")
        if self.path.exists():
            shutil.copyfile(self.path, tmp)
        else:
            tmp.unlink(missing_ok=True)
        with h5py.File(str(tmp), "a") as dst:
            for part in parts:
                with open_h5(part) as src:
                    _copy_entries(src, dst)
        replace_durably(tmp, self.path)
        shutil.rmtree(self.parts_dir, ignore_errors=True)

    def __enter__(self) -> "H5Store":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # On an exception keep what was finished: flush to a part, merge on the next run.
        if exc_type is None:
            self.close()
        else:
            self.flush()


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


def iter_unique(items: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(items))
