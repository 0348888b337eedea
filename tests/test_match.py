"""How the match stage stores and reads matches next to hloc: files hloc's writer left (points
only, int16 / float16), features from hloc's extractors (no lines), rotation-searched pairs.

hloc is not a dependency: its file conventions are written here with h5py the way hloc's
``match_features.writer_fn`` and ``extract_features`` write them (group ``names_to_pair``,
``matches0`` int16, ``matching_scores0`` float16; features ``keypoints`` / ``descriptors`` /
``scores`` / ``image_size`` in float16), and hloc's ``get_matches`` reads ``matches0`` and
``matching_scores0`` of that group.
"""

import logging

import h5py
import numpy as np
import pytest
import torch

from gluestick_loc.stages import match
from gluestick_loc.config import load_config
from gluestick_loc.features import to_storage
from gluestick_loc.models import build_matcher
from gluestick_loc.utils.h5 import H5Store, names_to_pair

NAMES = ["seq-01/frame-000000.color.png", "seq-01/frame-000001.color.png", "seq-02/frame-000000.color.png"]


def toy_features(rng, n=40, num_lines=6):
    kpts = rng.uniform(0, 100, size=(n, 2)).astype(np.float32)
    desc = rng.normal(size=(128, n)).astype(np.float32)
    idx = np.arange(2 * num_lines).reshape(num_lines, 2)
    return to_storage({"keypoints": kpts, "scores": np.ones(n), "descriptors": desc / np.linalg.norm(desc, axis=0),
                       "image_size": [100, 100], "lines": kpts[idx], "orig_lines": kpts[idx],
                       "line_scores": np.ones(num_lines), "lines_junc_idx": idx, "num_junctions": 2 * num_lines})


@pytest.fixture()
def features(tmp_path):
    """Three images: the second is a permuted copy of the first, the third unrelated."""
    rng = np.random.default_rng(0)
    f0 = toy_features(rng)
    perm = rng.permutation(len(f0["keypoints"]))
    f1 = {**f0, "keypoints": f0["keypoints"][perm], "scores": f0["scores"][perm],
          "descriptors": f0["descriptors"][:, perm]}
    inv = np.argsort(perm)
    f1["lines_junc_idx"] = inv[f0["lines_junc_idx"]]
    f1["num_junctions"] = np.int64(len(perm))
    path = tmp_path / "features.h5"
    with H5Store(path) as store:
        for name, f in zip(NAMES, (f0, f1, toy_features(rng))):
            store.write(name, f)
    return path


def write_like_hloc(path, name0, name1, matches0, scores0):
    """A pair group as hloc's match_features writer leaves it: points only, int16 and float16."""
    with h5py.File(path, "a") as fd:
        grp = fd.create_group(names_to_pair(name0, name1))
        grp.create_dataset("matches0", data=np.asarray(matches0).astype(np.int16))
        grp.create_dataset("matching_scores0", data=np.asarray(scores0).astype(np.float16))


def pairs_file(tmp_path, pairs):
    path = tmp_path / "pairs.txt"
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def test_a_pair_written_by_hloc_is_reported_as_points_only(tmp_path):
    path = tmp_path / "matches.h5"
    write_like_hloc(path, NAMES[0], NAMES[1], [2, -1, 0], [0.9, 0.0, 0.5])
    with h5py.File(path, "r") as h5:
        with pytest.raises(match.PointsOnlyMatchesError, match=r"matches.h5: pair seq-01-frame-000000.color.png/"
                                                                 r"seq-01-frame-000001.color.png holds point matches only"):
            match.read_matches(h5, NAMES[0], NAMES[1])
        points = match.read_matches(h5, NAMES[0], NAMES[1], lines=False)
    assert sorted(points) == ["matches0", "matching_scores0"]
    assert points["matches0"].dtype == np.int64 and points["matches0"].tolist() == [2, -1, 0]
    assert points["matching_scores0"].dtype == np.float32


def test_match_stage_matches_points_only_pairs_again_with_lines(features, tmp_path, caplog):
    conf = load_config("weightfree")
    out = tmp_path / "matches.h5"
    match.main(conf, pairs_file(tmp_path, [(NAMES[0], NAMES[2])]), features, out)
    # then hloc's match_features added (1, 0) to the same file, in that order and points only:
    # the file no longer is the one its record describes, so it is redone whole, with a warning
    write_like_hloc(out, NAMES[1], NAMES[0], np.full(40, -1), np.zeros(40))
    with caplog.at_level(logging.WARNING):
        match.main(conf, pairs_file(tmp_path, [(NAMES[0], NAMES[1]), (NAMES[0], NAMES[2])]), features, out)
    assert f"{out} was changed after it was written" in caplog.text
    with h5py.File(out, "r") as h5:
        assert names_to_pair(NAMES[1], NAMES[0]) not in h5  # no stale points-only copy is left to be found
        m = match.read_matches(h5, NAMES[0], NAMES[1])
    assert (m["matches0"] >= 0).mean() > 0.9 and (m["line_matches0"] >= 0).all()
    # a second run has nothing left to do
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="gluestick_loc.stages.match"):
        match.main(conf, pairs_file(tmp_path, [(NAMES[0], NAMES[1]), (NAMES[0], NAMES[2])]), features, out)
    assert "already in" in caplog.text and "point matches only" not in caplog.text


def test_points_only_pairs_of_a_part_file_are_matched_again_with_lines(features, tmp_path, caplog):
    """A points-only group inside an output the record still vouches for (hloc's writer into a
    run's parts) is matched again, in its stored order."""
    from gluestick_loc import provenance

    conf = load_config("weightfree")
    out = tmp_path / "matches.h5"
    match.main(conf, pairs_file(tmp_path, [(NAMES[0], NAMES[2])]), features, out)
    write_like_hloc(out, NAMES[1], NAMES[0], np.full(40, -1), np.zeros(40))
    provenance.record(out, match.provenance_of(conf, features))  # as if this run had written it
    with caplog.at_level(logging.WARNING, logger="gluestick_loc.stages.match"):
        match.main(conf, pairs_file(tmp_path, [(NAMES[0], NAMES[1]), (NAMES[0], NAMES[2])]), features, out)
    assert "1 of the 2 pairs" in caplog.text and "point matches only" in caplog.text
    with h5py.File(out, "r") as h5:
        # rewritten under the name hloc gave it, so no stale points-only copy is left to be found
        assert names_to_pair(NAMES[0], NAMES[1]) not in h5
        assert "line_matches0" in h5[names_to_pair(NAMES[1], NAMES[0])]


def test_match_stage_refuses_hloc_features_without_lines_before_any_work(tmp_path):
    """hloc's SIFT features: float16 keypoints and D x N descriptors, no lines."""
    path = tmp_path / "feats-sift.h5"
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as fd:
        for name in NAMES[:2]:
            grp = fd.create_group(name)
            grp.create_dataset("keypoints", data=rng.uniform(0, 640, (50, 2)).astype(np.float16))
            grp.create_dataset("descriptors", data=rng.uniform(0, 1, (128, 50)).astype(np.float16))
            grp.create_dataset("scores", data=np.ones(50, np.float16))
            grp.create_dataset("image_size", data=np.array([640, 480]))
    out = tmp_path / "matches.h5"
    with pytest.raises(match.ForeignFeaturesError, match=r"feats-sift.h5: image 'seq-01/frame-000000.color.png' "
                                                         r"has no lines .*float16 keypoints.*gluestick_loc.stages.extract"):
        match.main(load_config("weightfree"), pairs_file(tmp_path, [tuple(NAMES[:2])]), path, out)
    assert not out.exists() and not out.with_name(out.name + ".parts").exists()


def test_rotation_searched_pairs_are_stored_where_hloc_readers_refuse_them(features, tmp_path):
    with h5py.File(features, "r") as fh:
        f0, f1 = ({k: fh[n][k][()] for k in fh[n]} for n in NAMES[:2])
    pred = build_matcher(load_config("weightfree").matcher)(f0, f1)
    out = tmp_path / "matches.h5"
    with H5Store(out) as store:
        store.write(names_to_pair(*NAMES[:2]), match.to_stored(pred, 3, f1))
    with h5py.File(out, "r") as h5:
        grp = h5[names_to_pair(*NAMES[:2])]
        # hloc's get_matches reads grp["matches0"]: there is none, so it fails instead of pairing the
        # indices with the keypoints of features.h5
        assert "matches0" not in grp and "matching_scores0" not in grp
        assert int(grp["rotation1"][()]) == 3 and grp["keypoints1"].shape == (40, 2)
        fwd = match.read_matches(h5, *NAMES[:2])
        rev = match.read_matches(h5, NAMES[1], NAMES[0])
    np.testing.assert_array_equal(fwd["matches0"], pred["matches0"])
    np.testing.assert_array_equal(fwd["line_matches0"], pred["line_matches0"])
    np.testing.assert_array_equal(fwd["keypoints1"], f1["keypoints"])
    np.testing.assert_array_equal(rev["matches0"], pred["matches1"])
    np.testing.assert_array_equal(rev["keypoints0"], f1["keypoints"])
    assert match.group_state(["matches0", "line_matches0", "keypoints1", "rotation1"]) == "legacy_rotated"


def test_old_rotation_layout_is_matched_again(features, tmp_path, caplog):
    out = tmp_path / "matches.h5"
    with h5py.File(features, "r") as fh:
        f0, f1 = ({k: fh[n][k][()] for k in fh[n]} for n in NAMES[:2])
    legacy = {**match.to_stored(build_matcher(load_config("weightfree").matcher)(f0, f1)),
              "rotation1": np.int64(1), "keypoints1": f1["keypoints"], "lines1": f1["lines"]}
    with H5Store(out) as store:
        store.write(names_to_pair(*NAMES[:2]), legacy)
    with H5Store(out) as store, caplog.at_level(logging.WARNING, logger="gluestick_loc.stages.match"):
        pairs, done = match.stored_pairs([(NAMES[1], NAMES[0]), (NAMES[0], NAMES[2])], store, out)
    assert pairs == [tuple(NAMES[:2]), (NAMES[0], NAMES[2])] and not done  # in the stored order
    assert "old rotation layout" in caplog.text


@pytest.fixture()
def two_torch_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def stored(path):
    with h5py.File(path, "r") as h5:
        out = {}
        h5.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out


def test_pairs_matched_two_at_a_time_give_the_same_file(data_dir, tmp_path, two_torch_threads):
    from gluestick_loc.models import build_extractor
    from gluestick_loc.utils.io import read_image

    conf = load_config("sift_gluestick")  # the shipped learned model: GEMMs and attention in threads
    assert conf.pair_threads == 2  # the default
    extractor = build_extractor({**conf.extractor, "resize_max": 640, "max_num_keypoints": 512})
    photos = [data_dir / "gluestick_pair" / "img1.jpg", data_dir / "gluestick_pair" / "img2.jpg",
              sorted((data_dir / "sacre_coeur").glob("*.jpg"))[0]]
    features = tmp_path / "features.h5"
    with H5Store(features) as store:
        for name, photo in zip(NAMES, photos):
            store.write(name, to_storage(extractor(read_image(photo, grayscale=True))))
    pairs = pairs_file(tmp_path, [(a, b) for a in NAMES for b in NAMES if a < b])
    one = match.main(load_config("sift_gluestick", ["pair_threads=1"]), pairs, features, tmp_path / "one.h5")
    two = match.main(conf, pairs, features, tmp_path / "two.h5")
    a, b = stored(one), stored(two)
    assert sorted(a) == sorted(b) and len(a) == 3 * len(match.STORED_KEYS)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert (a[names_to_pair(NAMES[0], NAMES[1]) + "/matches0"] >= 0).sum() > 20  # the facade pair matches
    assert torch.get_num_threads() == 2


def test_match_concurrently_keeps_the_order_and_shares_the_torch_threads(two_torch_threads):
    seen = []

    def matcher(f0, f1):  # any callable of two feature dicts
        seen.append(torch.get_num_threads())
        return {"sum": f0["x"] + f1["x"]}

    items = [({"x": i}, {"x": 10 * i}) for i in range(9)]
    assert [p["sum"] for p in match.match_concurrently(matcher, items, 2)] == [11 * i for i in range(9)]
    assert seen == [1] * 9 and torch.get_num_threads() == 2
    seen.clear()
    assert [p["sum"] for p in match.match_concurrently(matcher, items, 1)] == [11 * i for i in range(9)]
    assert seen == [2] * 9
    # more callers than threads: as many as there are threads
    assert len(list(match.match_concurrently(matcher, items, 8))) == 9 and torch.get_num_threads() == 2


def test_a_failing_pair_stops_concurrent_matching_with_its_error(two_torch_threads):
    def matcher(f0, f1):
        if f0["x"] == 3:
            raise ValueError("pair 3 has no keypoints")
        return f0["x"]

    got = []
    with pytest.raises(ValueError, match="pair 3"):
        for r in match.match_concurrently(matcher, [({"x": i}, {}) for i in range(50)], 2):
            got.append(r)
    assert got == [0, 1, 2] and torch.get_num_threads() == 2


def test_pair_threads_below_one_is_refused():
    from gluestick_loc.config import ConfigError

    with pytest.raises(ConfigError, match="pair_threads must be >= 1"):
        load_config("sift_gluestick", ["pair_threads=0"])
    with pytest.raises(ValueError, match="pair_threads must be >= 1"):
        list(match.match_concurrently(lambda a, b: None, [({}, {})], 0))


def test_the_torch_threads_come_back_when_the_results_are_zipped_with_their_pairs(two_torch_threads):
    pairs = [("a", "b"), ("a", "c"), ("b", "c")]
    preds = match.match_concurrently(lambda f0, f1: f0 + f1, ((a, b) for a, b in pairs), 2)
    assert [(p, a + b) for p, (a, b) in zip(preds, pairs)] == [("ab", "ab"), ("ac", "ac"), ("bc", "bc")]
    assert torch.get_num_threads() == 2  # the generator ran to its end: no need to wait for its collection
