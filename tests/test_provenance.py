"""Provenance records: digests that cascade, outputs that cannot be vouched for are redone."""

import json
import os
import logging
import shutil

import h5py
import numpy as np
import pytest

from gluestick_loc.stages import extract, match
from gluestick_loc.config import load_config
from gluestick_loc.utils.h5 import list_entries, names_to_pair

try:  # the stage tests below also run (and fail) on a checkout without provenance
    from gluestick_loc import provenance
    from gluestick_loc.utils.fs import CorruptFileError, Journal, atomic_write, atomic_write_text, read_json
except ImportError:
    provenance = None

CONF = ["extractor.resize_max=320"]


def test_digest_changes_with_settings_inputs_and_versions():
    p = provenance.Provenance("match", {"matcher": {"a": 1}}, {"features": "d1"}, {"numpy": "2"})
    assert p.digest == provenance.Provenance("match", {"matcher": {"a": 1}}, {"features": "d1"}, {"numpy": "2"}).digest
    others = [provenance.Provenance("match", {"matcher": {"a": 2}}, {"features": "d1"}, {"numpy": "2"}),
              provenance.Provenance("match", {"matcher": {"a": 1}}, {"features": "d2"}, {"numpy": "2"}),
              provenance.Provenance("match", {"matcher": {"a": 1}}, {"features": "d1"}, {"numpy": "3"}),
              provenance.Provenance("lift", {"matcher": {"a": 1}}, {"features": "d1"}, {"numpy": "2"})]
    assert len({p.digest, *(o.digest for o in others)}) == 5


def test_prepare_begin_record_and_the_reasons_it_gives(tmp_path, caplog):
    out = tmp_path / "out.h5"
    p = provenance.Provenance("stage", {"k": 1}, versions={})
    assert not provenance.prepare(out, p)  # nothing there: nothing to keep
    out.write_bytes(b"x")
    with caplog.at_level(logging.INFO):
        assert not provenance.prepare(out, p)
    assert "no provenance record" in caplog.text  # made by hand or by an older version
    provenance.begin(out, p)
    rec = json.loads(provenance.record_path(out).read_text())
    assert rec["digest"] == p.digest and rec["complete"] is False
    assert provenance.prepare(out, p)  # an interrupted run of the same settings resumes
    provenance.record(out, p)
    assert provenance.is_complete(out, p)
    caplog.clear()
    q = provenance.Provenance("stage", {"k": 2}, versions={})
    with caplog.at_level(logging.INFO):
        assert not provenance.prepare(out, q)
    assert "settings.k" in caplog.text
    assert not provenance.record_path(out).exists()  # gone before the old output is removed
    provenance.record(out, p)
    provenance.record_path(out).write_text('{"digest": "ab')  # cut short
    caplog.clear()
    with caplog.at_level(logging.INFO):
        assert not provenance.prepare(out, p)
    assert str(provenance.record_path(out)) in caplog.text


def test_input_digest_is_the_record_or_the_content(tmp_path):
    f = tmp_path / "pairs.txt"
    f.write_text("a b\n")
    by_content = provenance.input_digest(f)
    assert by_content.startswith("sha256:")
    p = provenance.Provenance("retrieval", {"k": 1}, versions={})
    provenance.record(f, p)
    assert provenance.input_digest(f) == p.digest
    assert provenance.input_digest(f, content=True) == by_content
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        provenance.input_digest(tmp_path / "missing.h5")


def test_json_that_cannot_be_parsed_is_named(tmp_path):
    f = tmp_path / "settings.json"
    f.write_text('{"extract": {')
    with pytest.raises(CorruptFileError, match="settings.json"):
        read_json(f, "settings")


def test_atomic_write_keeps_the_old_content_on_error(tmp_path):
    f = atomic_write_text(tmp_path / "a.txt", "old\n")

    def fail(fh):
        fh.write(b"new, half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        atomic_write(f, fail)
    assert f.read_text() == "old\n" and not (tmp_path / "a.txt.tmp").exists()


def test_journal_cuts_a_torn_tail_before_appending(tmp_path):
    f = tmp_path / "logs.jsonl"
    f.write_text('{"name": "a"}\n{"name": "b"}\n{"name": "c", "succ')
    (tmp_path / "logs.jsonl.tmp").write_text('{"name": "a"}\n')  # a rewrite killed before its rename
    with Journal(f) as j:
        assert [e["name"] for e in j.entries] == ["a", "b"]
        j.append({"name": "c"})
    assert [json.loads(x)["name"] for x in f.read_text().splitlines()] == ["a", "b", "c"]
    assert not (tmp_path / "logs.jsonl.tmp").exists()


def test_reading_a_journal_another_run_appends_to_leaves_it_alone(tmp_path):
    """A shard reads the other shards' journals while they write: a line half written right now
    must stay as it is, for its writer to finish."""
    from gluestick_loc.utils.fs import read_journal

    f = tmp_path / "shard-1-of-2.jsonl"
    with Journal(f) as writer:
        writer.append({"name": "a"})
        writer._fh.write(b'{"name": "b", "succ')  # the writer is in the middle of its next line
        writer._fh.flush()
        assert [e["name"] for e in read_journal(f)] == ["a"]
        writer._fh.write(b'ess": true}\n')
        writer._fh.flush()
    assert [e["name"] for e in read_journal(f)] == ["a", "b"]


# ---------------------------------------------------------------------- the stages


@pytest.fixture(scope="module")
def images(tmp_path_factory, data_dir):
    root = tmp_path_factory.mktemp("images")
    for p in sorted((data_dir / "sacre_coeur").glob("*.jpg"))[:3]:
        shutil.copy(p, root / p.name)
    return root


def read_matches0(path):
    with h5py.File(path, "r") as h5:
        return {k: h5[k]["matches0"][()] for k in list_entries(h5)}


def test_standalone_match_with_another_features_file_recomputes(images, tmp_path):
    """Finding 5: existing pairs were kept by name when --features pointed to another file."""
    names = sorted(p.name for p in images.iterdir())
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{names[0]} {names[1]}\n{names[0]} {names[2]}\n")
    fa, fb = tmp_path / "a.h5", tmp_path / "b.h5"
    extract.main(load_config("weightfree", CONF + ["extractor.max_num_keypoints=400"]), images, fa)
    extract.main(load_config("weightfree", CONF + ["extractor.max_num_keypoints=150"]), images, fb)
    conf = load_config("weightfree", CONF)
    match.main(conf, pairs, fa, tmp_path / "matches.h5")
    old = read_matches0(tmp_path / "matches.h5")
    match.main(conf, pairs, fb, tmp_path / "matches.h5")  # same export, other features
    match.main(conf, pairs, fb, tmp_path / "fresh.h5")
    got, want = read_matches0(tmp_path / "matches.h5"), read_matches0(tmp_path / "fresh.h5")
    key = names_to_pair(names[0], names[1])
    assert got.keys() == want.keys() and len(got[key]) != len(old[key])
    assert all(np.array_equal(got[k], want[k]) for k in want)


def test_features_reextracted_in_place_invalidate_matches(images, tmp_path):
    names = sorted(p.name for p in images.iterdir())
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{names[0]} {names[1]}\n")
    feats = tmp_path / "features.h5"
    extract.main(load_config("weightfree", CONF + ["extractor.max_num_keypoints=400"]), images, feats)
    match.main(load_config("weightfree", CONF), pairs, feats, tmp_path / "matches.h5")
    extract.main(load_config("weightfree", CONF + ["extractor.max_num_keypoints=150"]), images, feats)
    with h5py.File(feats, "r") as h5:
        n0 = len(h5[names[0]]["keypoints"])
    match.main(load_config("weightfree", CONF), pairs, feats, tmp_path / "matches.h5")
    m0 = read_matches0(tmp_path / "matches.h5")[names_to_pair(names[0], names[1])]
    assert len(m0) == n0
    rec = json.loads(provenance.record_path(tmp_path / "matches.h5").read_text())
    assert rec["inputs"]["features"] == json.loads(provenance.record_path(feats).read_text())["digest"]


def test_code_digest_follows_code_not_comments_or_docstrings(tmp_path):
    from gluestick_loc.provenance import code_digest

    pkg = tmp_path / "pkg"
    (pkg / "models").mkdir(parents=True)
    (pkg / "models" / "net.py").write_text('"""A model."""\n\ndef f(x):\n    """Doubles."""\n    return 2 * x\n')
    (pkg / "stage.py").write_text("import os\n")
    digest = code_digest(("models", "stage"), pkg)
    (pkg / "models" / "net.py").write_text('"""A model, better told."""\n\ndef f(x):  # why: a comment\n'
                                           '    """Doubles x."""\n    return 2 * x\n')
    assert code_digest.__wrapped__(("models", "stage"), pkg) == digest
    (pkg / "models" / "net.py").write_text('"""A model."""\n\ndef f(x):\n    return 3 * x\n')
    assert code_digest.__wrapped__(("models", "stage"), pkg) != digest
    with pytest.raises(ValueError, match="nothing_here"):
        code_digest(("nothing_here",), pkg)


def test_each_stage_records_the_digest_of_its_own_code():
    from gluestick_loc import provenance
    from gluestick_loc.stages import extract, match, pairs as retrieval
    from gluestick_loc.config import load_config
    from gluestick_loc.stages import localize
    from gluestick_loc.stages import lift as lift_db

    rec = extract.provenance_of(load_config("weightfree")).versions
    assert rec["gluestick_loc_code"] == provenance.code_digest(extract.CODE)
    digests = {provenance.code_digest(m.CODE) for m in (extract, match, retrieval, lift_db, localize)}
    assert len(digests) == 5  # a change in localization does not redo extraction


# ---------------------------------------------------------------------- inputs and outputs checked


def test_an_output_changed_after_it_was_written_is_redone_and_not_vouched_for(tmp_path, caplog):
    out = tmp_path / "pairs.txt"
    out.write_text("a b\nc d\n")
    p = provenance.Provenance("retrieval", {"k": 1}, versions={})
    provenance.record(out, p)
    assert provenance.prepare(out, p) and provenance.input_digest(out) == p.digest
    out.write_text("")  # emptied after the run
    with caplog.at_level(logging.WARNING):
        assert provenance.input_digest(out) == provenance.file_digest(out)  # no longer the record's digest
        assert not provenance.prepare(out, p)
    assert f"{out} was changed after it was written" in caplog.text and "size is 0 bytes" in caplog.text
    assert not provenance.record_path(out).exists()
    # same size, other content, other mtime: told apart by the content
    out.write_text("a b\nc d\n")
    provenance.record(out, p)
    out.write_text("a b\nc e\n")
    assert not provenance.prepare(out, p)


def test_a_copy_with_new_times_is_still_vouched_for(tmp_path):
    """cp without -p gives new mtimes: the content (SHA-256 in the record) decides."""
    out = tmp_path / "a" / "features.h5"
    out.parent.mkdir()
    out.write_bytes(b"\x89HDF" + bytes(100))
    p = provenance.Provenance("extract", {"k": 1}, versions={})
    provenance.record(out, p)
    copy = tmp_path / "b"
    shutil.copytree(out.parent, copy, copy_function=shutil.copyfile)  # times not kept
    os.utime(copy / "features.h5", ns=(1, 1))
    assert provenance.prepare(copy / "features.h5", p)


def test_file_stamps_follow_size_and_mtime_or_the_content_when_asked(tmp_path):
    f = tmp_path / "img.png"
    f.write_bytes(b"abcd")
    os.utime(f, ns=(10**18, 10**18))
    cheap, full = provenance.file_stamp(f, content=False), provenance.file_stamp(f, content=True)
    assert cheap == f"size:4:mtime:{10**18}" and full == provenance.file_digest(f)
    f.write_bytes(b"abce")  # same size, restored mtime: only the content hash sees it
    os.utime(f, ns=(10**18, 10**18))
    assert provenance.file_stamp(f, content=False) == cheap and provenance.file_stamp(f, content=True) != full
    assert provenance.file_stamp(tmp_path / "missing.png") == "absent"
    try:
        provenance.hash_inputs(True)  # --hash-inputs
        assert provenance.file_stamp(f) == provenance.file_digest(f)
    finally:
        provenance.hash_inputs(False)
    assert provenance.file_stamp(f) == cheap


def replace_image(dst, src) -> None:
    """Another image under the same name (new bytes, new mtime)."""
    shutil.copyfile(src, dst)
    st = os.stat(dst)
    os.utime(dst, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))


def test_changed_images_are_extracted_and_matched_again_exactly_and_named(images, tmp_path, caplog, data_dir):
    """Issue 28 item 1: a replaced image kept its old features, matches and everything after."""
    root = tmp_path / "images"
    shutil.copytree(images, root)
    names = sorted(p.name for p in root.iterdir())
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{names[0]} {names[1]}\n{names[1]} {names[2]}\n")
    conf = load_config("weightfree", CONF)
    feats, matches = tmp_path / "features.h5", tmp_path / "matches.h5"
    extract.main(conf, root, feats)
    match.main(conf, pairs, feats, matches)
    before = read_matches0(matches)
    other = sorted((data_dir / "sacre_coeur").glob("*.jpg"))[5]
    replace_image(root / names[2], other)
    caplog.clear()
    with caplog.at_level(logging.INFO):
        extract.main(conf, root, feats)
        match.main(conf, pairs, feats, matches)
    assert f"1 images of {feats}" in caplog.text and names[2] in caplog.text
    assert "Wrote features of 1 images" in caplog.text
    assert f"1 pairs of {matches}" in caplog.text and "Wrote matches of 1 pairs" in caplog.text
    # the result is that of a fresh run on the new images
    extract.main(conf, root, tmp_path / "fresh_f.h5")
    match.main(conf, pairs, tmp_path / "fresh_f.h5", tmp_path / "fresh_m.h5")
    got, want = read_matches0(matches), read_matches0(tmp_path / "fresh_m.h5")
    assert all(np.array_equal(got[k], want[k]) for k in want)
    key = names_to_pair(names[0], names[1])
    assert np.array_equal(got[key], before[key])  # the unchanged pair


def test_a_shard_refuses_to_join_an_output_of_other_inputs(images, tmp_path):
    root = tmp_path / "images"
    shutil.copytree(images, root)
    names = sorted(p.name for p in root.iterdir())
    conf = load_config("weightfree", CONF)
    feats = tmp_path / "features.h5"
    extract.main(conf, root, feats)
    replace_image(root / names[0], root / names[1])
    shards = [s for s in ("0/2", "1/2")
              if extract.executors.select_shard([names[0]], s) == [names[0]]]
    with pytest.raises(ValueError, match=f"Shard {shards[0]} refused.*{names[0]}"):
        extract.main(conf, root, feats, executor={"shard": shards[0]})
