"""In-place merges behind a rollback journal: all or nothing under SIGKILL, cost of what is added."""

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from gluestick_loc.utils import journal
from gluestick_loc.utils.h5 import H5Store, list_entries, open_h5
from gluestick_loc.utils.journal import JournaledFile, journal_path

ROOT = Path(__file__).resolve().parent.parent

# Appends 12 entries to an existing store and SIGKILLs itself at the K-th file-system call of
# the protocol (writes, syncs, renames, truncations, unlinks); K = 0 counts the calls instead.
APPEND = r"""
import os, signal, sys
import numpy as np
from gluestick_loc.utils.h5 import H5Store
path, k = sys.argv[1], int(sys.argv[2])
calls = [0]
def counted(fn):
    def wrapper(*args, **kwargs):
        calls[0] += 1
        if calls[0] == k:
            os.kill(os.getpid(), signal.SIGKILL)
        return fn(*args, **kwargs)
    return wrapper
for name in ("pwrite", "fsync", "replace", "ftruncate", "unlink"):
    setattr(os, name, counted(getattr(os, name)))
store = H5Store(path, flush_every=6)
for i in range(12):
    store.write(f"new/{i:03d}.jpg", {"x": np.full((300, 2), i, np.float32), "n": np.int64(i)})
store.close()
print(calls[0])
"""


def entry(i):
    return {"x": np.full((300, 2), i, np.float32), "n": np.int64(i)}


def make_base(path: Path, n: int) -> set[str]:
    with H5Store(path) as store:
        for i in range(n):
            store.write(f"db/{i:04d}.jpg", entry(1000 + i))
    return {f"db/{i:04d}.jpg" for i in range(n)}


def read_all(path):
    with open_h5(path) as h5:
        return {n: {k: h5[n][k][()] for k in h5[n]} for n in list_entries(h5)}


def check_values(data):
    for name, d in data.items():
        i = int(name.split("/")[1].split(".")[0])
        i = i if name.startswith("new") else 1000 + i
        np.testing.assert_array_equal(d["x"], np.full((300, 2), i, np.float32))
        assert int(d["n"]) == i


def test_sigkill_at_every_step_of_a_merge_leaves_old_or_new_file(tmp_path):
    base = tmp_path / "base.h5"
    old = make_base(base, 40)
    new = {f"new/{i:03d}.jpg" for i in range(12)}
    dry = tmp_path / "dry.h5"
    shutil.copy(base, dry)
    total = int(subprocess.run([sys.executable, "-c", APPEND, str(dry), "0"], cwd=ROOT, check=True,
                               capture_output=True, text=True).stdout)
    assert set(read_all(dry)) == old | new
    # every call of the commit (the last dozen) and a spread of the earlier ones
    ks = sorted(set(np.linspace(1, total - 12, 5).astype(int)) | set(range(max(1, total - 11), total + 1)))
    outcomes = set()
    for k in ks:
        path = tmp_path / f"k{k}.h5"
        shutil.copy(base, path)
        proc = subprocess.run([sys.executable, "-c", APPEND, str(path), str(k)], cwd=ROOT, capture_output=True)
        assert proc.returncode == -signal.SIGKILL, (k, proc.stderr.decode()[-500:])
        names = set(read_all(path))  # open_h5 rolls a hot journal back
        assert names in (old, old | new), k
        assert not journal_path(path).exists()
        outcomes.add(names == old)
        check_values(read_all(path))
        # the rerun finishes the merge from the surviving parts
        subprocess.run([sys.executable, "-c", APPEND, str(path), "-1"], cwd=ROOT, check=True, capture_output=True)
        after = read_all(path)
        assert set(after) == old | new
        check_values(after)
    assert outcomes == {True, False}  # some kills came before the commit point, some after


def test_merge_touches_a_few_pages_whatever_the_file_size(tmp_path, monkeypatch):
    touched = []
    commit = JournaledFile.commit

    def spy(self):
        touched.append((self.orig_size, len(self._overlay), os.fstat(self._fd).st_size - self.orig_size))
        commit(self)

    monkeypatch.setattr(JournaledFile, "commit", spy)
    for n in (50, 800):
        path = tmp_path / f"f{n}.h5"
        make_base(path, n)
        with H5Store(path) as store:
            for i in range(5):
                store.write(f"new/{i:03d}.jpg", entry(i))
        assert set(read_all(path)) >= {f"new/{i:03d}.jpg" for i in range(5)}
    (small_size, small_pages, small_added), (big_size, big_pages, big_added) = touched
    assert big_size > 10 * small_size
    assert big_pages <= 16 and small_pages <= 16  # metadata pages rewritten in place
    assert big_added < 2 * small_added + 65536  # bytes added: those of the 5 new entries


def test_an_appended_file_is_an_ordinary_hdf5_file(tmp_path):
    path = tmp_path / "f.h5"
    make_base(path, 10)
    with H5Store(path) as store:
        store.write("new/000.jpg", entry(0))
    with h5py.File(path, "r") as h5:  # plain h5py, the way hloc reads features
        names = []
        h5.visititems(lambda n, o: names.append(n.rsplit("/", 1)[0]) if isinstance(o, h5py.Dataset) else None)
        assert set(names) == {f"db/{i:04d}.jpg" for i in range(10)} | {"new/000.jpg"}
        assert h5["new/000.jpg"]["x"].shape == (300, 2)


def test_abort_restores_the_file_byte_for_byte(tmp_path):
    path = tmp_path / "f.h5"
    make_base(path, 20)
    before = path.read_bytes()
    jf = JournaledFile(path)
    with h5py.File(jf, "r+") as h5:
        h5.create_group("z").create_dataset("x", data=np.zeros(10000))
        del h5["db/0003.jpg"]
    jf.abort()
    assert path.read_bytes() == before and not journal_path(path).exists()


def test_a_torn_journal_record_is_not_applied(tmp_path):
    path = tmp_path / "f.bin"
    path.write_bytes(b"a" * 10000)
    jf = JournaledFile(path)
    jf.seek(0)
    jf.write(b"b" * 5000)
    jf.seek(12000)
    jf.write(b"c" * 100)
    assert jf.seek(0, 2) == 12100
    jf.seek(4090)
    assert jf.read(20) == b"b" * 10 + b"b" * 10
    # a crash while the journal's records were being written: the file itself is untouched
    jf._journal.write(journal._RECORD.pack(0, 4096, 0) + b"x" * 100)
    jf._journal.flush()
    jf._journal.close()  # the process is gone: its handles with it
    os.close(jf._fd)
    jf._done = True
    assert journal.rollback(path)
    assert path.read_bytes() == b"a" * 10000


@pytest.mark.parametrize("mode", ["r"])
def test_readers_roll_back_a_hot_journal(tmp_path, mode):
    path = tmp_path / "f.h5"
    old = make_base(path, 5)
    jf = JournaledFile(path)
    with h5py.File(jf, "r+") as h5:
        h5.create_group("late").create_dataset("x", data=np.zeros(3))
    jf._journal.close()
    os.close(jf._fd)
    jf._done = True  # the process "died" before commit: journal and new tail remain
    assert journal_path(path).exists()
    with open_h5(path, mode) as h5:
        assert set(list_entries(h5)) == old
    assert not journal_path(path).exists()
