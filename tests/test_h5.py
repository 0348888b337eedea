import h5py
import numpy as np
import pytest

from gluestick_loc.utils.h5 import CorruptH5Error, H5Store, find_pair, list_entries, names_to_pair, open_h5


def entry(i):
    return {"keypoints": np.full((3, 2), i, np.float32), "scores": np.arange(3, dtype=np.float32)}


def test_store_writes_nested_names_and_merges(tmp_path):
    path = tmp_path / "f.h5"
    with H5Store(path, flush_every=2) as store:
        for i, name in enumerate(["a.jpg", "seq-01/frame-000000.color.png", "b/c/d.png"]):
            store.write(name, entry(i))
    assert not (tmp_path / "f.h5.parts").exists()
    with open_h5(path) as h5:
        assert sorted(list_entries(h5)) == ["a.jpg", "b/c/d.png", "seq-01/frame-000000.color.png"]
        np.testing.assert_array_equal(h5["b/c/d.png/keypoints"][()], np.full((3, 2), 2))


def test_store_resumes_from_parts_after_a_crash(tmp_path):
    path = tmp_path / "f.h5"
    store = H5Store(path, flush_every=1)
    store.write("a", entry(0))
    store.write("b", entry(1))
    # simulate a kill: no close() (dropping the store frees its lock, as the kernel does for a killed
    # process); plus a half-written part that must be ignored
    del store
    (tmp_path / "f.h5.parts" / "part-000009.h5.tmp").write_bytes(b"garbage")
    assert not path.exists()
    again = H5Store(path)
    assert "a" in again and "b" in again and "c" not in again
    again.write("c", entry(2))
    again.close()
    with open_h5(path) as h5:
        assert sorted(list_entries(h5)) == ["a", "b", "c"]


def test_store_appends_to_existing_file_without_touching_it_until_close(tmp_path):
    path = tmp_path / "f.h5"
    with H5Store(path) as s:
        s.write("a", entry(0))
    before = path.read_bytes()
    s = H5Store(path, flush_every=1)
    s.write("b", entry(1))
    assert path.read_bytes() == before  # new entries live in a part until close
    s.close()
    with open_h5(path) as h5:
        assert sorted(list_entries(h5)) == ["a", "b"]


def _truncated_store(tmp_path):
    path = tmp_path / "f.h5"
    with H5Store(path) as s:
        s.write("a", entry(0))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    return path


def test_truncated_file_gives_a_reader_a_clear_error(tmp_path):
    path = _truncated_store(tmp_path)
    with pytest.raises(CorruptH5Error, match="f.h5"):
        open_h5(path)


def test_a_writer_redoes_an_output_it_cannot_read(tmp_path, caplog):
    path = _truncated_store(tmp_path)
    with H5Store(path) as store:
        assert "a" not in store  # not trusted: recomputed
        store.write("a", entry(0))
    assert "f.h5 cannot be read" in caplog.text
    with open_h5(path) as h5:
        np.testing.assert_array_equal(h5["a/keypoints"][()], entry(0)["keypoints"])


def test_a_shard_refuses_to_remove_an_unreadable_output(tmp_path):
    path = _truncated_store(tmp_path)
    with pytest.raises(CorruptH5Error, match="without --shard"):
        H5Store(path, shard=(0, 2))
    assert path.exists()


def test_an_unreadable_part_is_removed_and_its_entries_recomputed(tmp_path):
    path = tmp_path / "f.h5"
    store = H5Store(path, flush_every=1)
    store.write("a", entry(0))
    store.write("b", entry(1))
    del store  # killed before the merge
    parts = sorted((tmp_path / "f.h5.parts").glob("part-*.h5"))
    parts[0].write_bytes(parts[0].read_bytes()[:100])  # damaged after its rename
    again = H5Store(path)
    assert len([n for n in ("a", "b") if n in again]) == 1 and not parts[0].exists()
    again.close()


def test_pair_names_in_both_schemes_and_orders(tmp_path):
    assert names_to_pair("q/a.jpg", "db/b.jpg") == "q-a.jpg/db-b.jpg"
    with h5py.File(tmp_path / "m.h5", "w") as h5:
        h5.create_group("x.jpg_y.jpg").create_dataset("matches0", data=np.zeros(1))
        assert find_pair(h5, "x.jpg", "y.jpg") == ("x.jpg_y.jpg", False)
        assert find_pair(h5, "y.jpg", "x.jpg") == ("x.jpg_y.jpg", True)
        with pytest.raises(KeyError, match="z.jpg"):
            find_pair(h5, "x.jpg", "z.jpg")


def test_a_write_that_cannot_fit_is_refused_before_hdf5_starts(tmp_path, monkeypatch):
    import errno
    import shutil
    from collections import namedtuple

    path = tmp_path / "f.h5"
    with H5Store(path) as s:
        s.write("a", entry(0))
    before = path.read_bytes()
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda _p: usage(1 << 30, 1 << 30, 1 << 20))  # 1 MB free
    store = H5Store(path, flush_every=1)
    with pytest.raises(OSError, match="f.h5.parts") as err:
        store.write("big", {"descriptors": np.zeros((1000, 256), np.float32)})  # 1 MB of arrays
    assert err.value.errno == errno.ENOSPC and "MB are free" in str(err.value)
    assert not list((tmp_path / "f.h5.parts").glob("part-*")) and path.read_bytes() == before


def test_entries_keep_their_input_digest_through_parts_and_merges(tmp_path):
    from gluestick_loc.utils.h5 import read_digests

    out = tmp_path / "features.h5"
    with H5Store(out, flush_every=1) as store:
        store.write("seq-01/a.png", {"x": np.zeros(2)}, "size:1:mtime:2")
        store.write("b.png", {"x": np.zeros(2)})  # no digest (an older writer, hloc)
        assert store.stored_digests() == {"seq-01/a.png": "size:1:mtime:2", "b.png": None}  # from the parts
    with H5Store(out) as store:  # appended in place, behind the journal
        store.write("b.png", {"x": np.ones(2)}, "size:3:mtime:4")
    with open_h5(out) as h5:
        assert read_digests(h5) == {"seq-01/a.png": "size:1:mtime:2", "b.png": "size:3:mtime:4"}
        assert read_digests(h5, ["b.png", "missing.png"]) == {"b.png": "size:3:mtime:4"}
        assert sorted(h5["b.png"].keys()) == ["x"]  # hloc's readers see datasets only
