"""hloc is not on PyPI: these stand-ins mirror the parts of hloc that touch a matcher
(``BaseModel`` merging conf and checking inputs, the pair dataset adding suffixes and a
batch dimension and casting every dataset to float; ``match_features.match_from_paths``
building the model, then starting non-daemon writer threads that a ``None`` per thread stops,
looking its module-level ``writer_fn`` up after the model is built and writing ``matches0``
int16 / ``matching_scores0`` float16 only) so the adapter is tested the way hloc calls it."""

import subprocess
import sys
import textwrap
import types
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from gluestick_loc import hloc_adapter
from gluestick_loc.stages import match
from gluestick_loc.features import to_storage
from gluestick_loc.hloc_adapter import HlocMatcherMixin
from gluestick_loc.models.nn_endpoints import NNEndpointsMatcher
from gluestick_loc.utils.h5 import H5Store, names_to_pair

ROOT = Path(__file__).resolve().parent.parent

# hloc.match_features as far as a matcher sees it (written for these tests, not hloc's code)
STAND_IN_MATCH_FEATURES = textwrap.dedent('''
    import threading
    from functools import partial
    from queue import Queue

    import h5py
    import numpy as np
    import torch


    def writer_fn(inp, match_path):  # hloc keeps points only, as int16 / float16
        pair, pred = inp
        with h5py.File(str(match_path), "a") as fd:
            grp = fd.create_group(pair)
            grp.create_dataset("matches0", data=pred["matches0"][0].numpy().astype(np.int16))
            grp.create_dataset("matching_scores0", data=pred["matching_scores0"][0].numpy().astype(np.float16))


    class Writers:
        def __init__(self, fn, n=3):
            self.queue = Queue(n)
            self.threads = [threading.Thread(target=self.run, args=(fn,)) for _ in range(n)]  # not daemons
            for t in self.threads:
                t.start()

        def run(self, fn):
            item = self.queue.get()
            while item is not None:
                fn(item)
                item = self.queue.get()

        def put(self, item):
            self.queue.put(item)

        def join(self):
            for _ in self.threads:
                self.queue.put(None)
            for t in self.threads:
                t.join()


    def match_from_paths(Model, model_conf, pairs, batches, match_path, feature_path_q, feature_path_ref,
                         pairs_path=None, overwrite=False):
        model = Model(model_conf)
        writer_queue = Writers(partial(writer_fn, match_path=match_path))
        for idx, data in enumerate(batches):
            pred = model(data)
            writer_queue.put(("/".join(n.replace("/", "-") for n in pairs[idx]), pred))
        writer_queue.join()
''')


def stand_in_hloc():
    """A module named hloc.match_features (so the adapter recognises its frames)."""
    module = types.ModuleType("hloc.match_features")
    exec(compile(STAND_IN_MATCH_FEATURES, "hloc/match_features.py", "exec"), module.__dict__)
    return module


class StandInBaseModel(torch.nn.Module):
    default_conf = {}
    required_inputs = []

    def __init__(self, conf):
        super().__init__()
        self.conf = {**self.default_conf, **conf}
        self._init(self.conf)

    def forward(self, data):
        for key in self.required_inputs:
            assert key in data, f"Missing key {key} in data"
        return self._forward(data)


class GlueStickLoc(HlocMatcherMixin, StandInBaseModel):
    pass


def toy_features(rng, n=30, lines=((0, 1), (2, 3), (4, 5))):
    desc = rng.normal(size=(32, n)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=0)
    kpts = rng.uniform(0, 100, size=(n, 2)).astype(np.float32)
    idx = np.array(lines, dtype=np.int64)
    return {
        "keypoints": kpts, "scores": np.ones(n, np.float32), "descriptors": desc,
        "image_size": np.array([100, 100]), "lines": kpts[idx], "orig_lines": kpts[idx],
        "line_scores": np.ones(len(idx), np.float32), "lines_junc_idx": idx, "num_junctions": 6,
    }


def as_hloc_batch(f0, f1):
    data = {}
    for i, f in enumerate((f0, f1)):
        for k, v in f.items():
            data[f"{k}{i}"] = torch.from_numpy(np.asarray(v)).float()[None]
    return data


def test_adapter_returns_the_same_matches_as_the_matcher():
    rng = np.random.default_rng(0)
    f0 = toy_features(rng)
    perm = rng.permutation(30)
    f1 = {k: (v[..., perm] if k == "descriptors" else v) for k, v in f0.items()}
    f1["keypoints"] = f0["keypoints"][perm]
    model = GlueStickLoc({"config": "weightfree"})
    pred = model(as_hloc_batch(f0, f1))
    direct = NNEndpointsMatcher()(f0, f1)
    assert pred["matches0"].shape == (1, 30) and pred["matches0"].dtype == torch.int64
    np.testing.assert_array_equal(pred["matches0"][0].numpy(), direct["matches0"])
    np.testing.assert_array_equal(pred["line_matches0"][0].numpy(), direct["line_matches0"])
    # the permuted copy must match node i of image 1 to its source perm[i] in image 0
    m1 = pred["matches1"][0].numpy()
    assert (m1 == perm).mean() > 0.9


def hloc_batch_from_file(path, name0, name1):
    """What hloc's FeaturePairsDataset gives for a pair: every dataset, float, batched, suffixed."""
    data = {}
    with h5py.File(path, "r") as fd:
        for i, name in enumerate((name0, name1)):
            for k, v in fd[name].items():
                data[f"{k}{i}"] = torch.from_numpy(np.asarray(v[()])).float()[None]
            data[f"image{i}"] = torch.empty((1,) + tuple(fd[name]["image_size"][()])[::-1])
    return data


def write_features(path, names, rng):
    with H5Store(path) as store:
        for name in names:
            store.write(name, to_storage(toy_features(rng)))


def test_plugin_installs_a_writer_that_keeps_the_line_matches(tmp_path, monkeypatch):
    module = stand_in_hloc()
    monkeypatch.setitem(sys.modules, "hloc.match_features", module)
    names = ["q/a.png", "db/b.png"]
    feats = tmp_path / "features.h5"
    write_features(feats, names, np.random.default_rng(0))
    out = tmp_path / "matches.h5"
    module.match_from_paths(GlueStickLoc, {"config": "weightfree"}, [tuple(names)],
                            [hloc_batch_from_file(feats, *names)], out, feats, feats)
    with h5py.File(out, "r") as h5:
        assert set(match.STORED_KEYS) <= set(h5[names_to_pair(*names)].keys())
        m = match.read_matches(h5, *names)
    lm, scores = hloc_adapter.get_line_matches(out, *names)
    np.testing.assert_array_equal(lm[:, 1], m["line_matches0"][lm[:, 0]])
    assert len(lm) == len(scores) == (m["line_matches0"] >= 0).sum()
    # installing twice wraps hloc's writer once; other matchers' predictions still go to it
    GlueStickLoc({"config": "weightfree"})
    assert module.writer_fn.keywords["hloc_writer_fn"].__module__ == "hloc.match_features"
    module.writer_fn(("x/y", {"matches0": torch.tensor([[1, -1]]), "matching_scores0": torch.tensor([[0.5, 0]])}),
                     tmp_path / "other.h5")
    with h5py.File(tmp_path / "other.h5", "r") as h5:
        assert h5["x/y"]["matches0"].dtype == np.int16 and "line_matches0" not in h5["x/y"]
    with pytest.raises(match.PointsOnlyMatchesError, match="other.h5: pair x/y holds point matches only"):
        hloc_adapter.get_line_matches(tmp_path / "other.h5", "x", "y")


HANGING_RUN = textwrap.dedent('''
    import sys, types
    sys.path.insert(0, {tests!r})
    import h5py, numpy as np, torch
    from test_hloc_adapter import GlueStickLoc, stand_in_hloc, hloc_batch_from_file
    module = stand_in_hloc()
    sys.modules["hloc.match_features"] = module
    names = ["q/a.png", "db/b.png"]
    feats = {feats!r}
    module.match_from_paths(GlueStickLoc, {{"config": "weightfree"}}, [tuple(names)],
                            [hloc_batch_from_file(feats, *names)], {out!r}, feats, feats)
''')


def test_plugin_names_features_without_lines_and_the_process_exits(tmp_path):
    """hloc's SIFT features (float16, no lines): one error naming the file, and no hang."""
    feats = tmp_path / "feats-sift.h5"
    rng = np.random.default_rng(0)
    with h5py.File(feats, "w") as fd:
        for name in ("q/a.png", "db/b.png"):
            grp = fd.create_group(name)
            grp.create_dataset("keypoints", data=rng.uniform(0, 99, (30, 2)).astype(np.float16))
            grp.create_dataset("descriptors", data=rng.uniform(0, 1, (32, 30)).astype(np.float16))
            grp.create_dataset("scores", data=np.ones(30, np.float16))
            grp.create_dataset("image_size", data=np.array([100, 100]))
    code = HANGING_RUN.format(tests=str(ROOT / "tests"), feats=str(feats), out=str(tmp_path / "m.h5"))
    try:
        proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("hloc's writer threads were left waiting: the process did not exit")
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("gluestick_loc.stages.match.ForeignFeaturesError: Features file ")
    assert "feats-sift.h5: image 'q/a.png' has no lines" in last and "float16 keypoints" in last


def test_match_features_takes_hlocs_arguments_and_keeps_lines(tmp_path):
    names = ["q/a.png", "db/b.png", "db/c.png"]
    write_features(tmp_path / "feats-gl.h5", names, np.random.default_rng(1))
    pairs = tmp_path / "pairs-loc.txt"
    pairs.write_text("q/a.png db/b.png\nq/a.png db/c.png\n")
    conf = {"output": "matches-gl", "model": {"name": "gluestick_loc", "config": "weightfree"}}
    out = hloc_adapter.match_features(conf, pairs, "feats-gl", export_dir=tmp_path)
    assert out == tmp_path / "feats-gl_matches-gl_pairs-loc.h5"  # hloc's name for it
    with h5py.File(out, "r") as h5:
        assert "line_matches0" in h5[names_to_pair("q/a.png", "db/c.png")]
    with pytest.raises(ValueError, match="both features and matches as Path"):
        hloc_adapter.match_features(conf, pairs, tmp_path / "feats-gl.h5")
    with pytest.raises(ValueError, match="one features file"):
        hloc_adapter.match_features(conf, pairs, "feats-gl", export_dir=tmp_path, features_ref=tmp_path / "other.h5")


def test_plugin_refuses_rotations_without_the_image_folder(tmp_path):
    with pytest.raises(ValueError, match=r'rotations=4 re-extracts the second image .* add "image_dir"'):
        GlueStickLoc({"config": "weightfree", "overrides": ["rotations=4"]})
    with pytest.raises(FileNotFoundError, match="image_dir .* is not a folder"):
        GlueStickLoc({"config": "weightfree", "overrides": ["rotations=4"], "image_dir": str(tmp_path / "none")})


def test_plugin_matches_a_rotated_pair_as_the_match_stage_does(tmp_path, monkeypatch):
    import cv2

    from gluestick_loc.stages import extract
    from gluestick_loc.config import PACKAGE_DIR, load_config

    images = tmp_path / "images"
    images.mkdir()
    photos = PACKAGE_DIR / "assets" / "train_images"
    cv2.imwrite(str(images / "a.png"), cv2.imread(str(photos / "gluestick_pair_img1.jpg")))
    cv2.imwrite(str(images / "b.png"), np.rot90(cv2.imread(str(photos / "gluestick_pair_img2.jpg"))).copy())
    conf = load_config("sift_gluestick", ["rotations=4"])
    feats = extract.main(conf, images, tmp_path / "features.h5")
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    ours = match.main(conf, tmp_path / "pairs.txt", feats, tmp_path / "stage.h5", image_dir=images)
    module = stand_in_hloc()
    monkeypatch.setitem(sys.modules, "hloc.match_features", module)
    out = tmp_path / "plugin.h5"
    model_conf = {"config": "sift_gluestick", "overrides": ["rotations=4"], "image_dir": str(images)}
    module.match_from_paths(GlueStickLoc, model_conf, [("a.png", "b.png")],
                            [hloc_batch_from_file(feats, "a.png", "b.png")], out, feats, feats)
    with h5py.File(out, "r") as got, h5py.File(ours, "r") as ref:
        g, r = got[names_to_pair("a.png", "b.png")], ref[names_to_pair("a.png", "b.png")]
        assert int(g["rotation1"][()]) == int(r["rotation1"][()]) == 3  # a quarter turn back
        assert "matches0" not in g  # hloc's get_matches refuses it rather than misreading it
        assert sorted(g.keys()) == sorted(r.keys())
        for key in r.keys():
            np.testing.assert_array_equal(g[key][()], r[key][()], err_msg=key)
        m = match.read_matches(got, "a.png", "b.png")
    assert (m["line_matches0"] >= 0).sum() > 10 and (m["matches0"] >= 0).sum() > 20


def test_plugin_says_overwrite_true_for_pairs_hloc_wrote_points_only(tmp_path, monkeypatch, caplog):
    module = stand_in_hloc()
    monkeypatch.setitem(sys.modules, "hloc.match_features", module)
    names = ["q/a.png", "db/b.png", "db/c.png"]
    feats = tmp_path / "features.h5"
    write_features(feats, names, np.random.default_rng(0))
    out = tmp_path / "matches.h5"
    module.writer_fn((names_to_pair("q/a.png", "db/b.png"), {"matches0": torch.tensor([[1, -1]]),
                                                            "matching_scores0": torch.tensor([[0.5, 0]])}), out)
    pairs_path = tmp_path / "pairs.txt"
    pairs_path.write_text("q/a.png db/b.png\nq/a.png db/c.png\n")
    with caplog.at_level("WARNING", logger="gluestick_loc.hloc_adapter"):
        # hloc filters the stored pair out and matches the new one
        module.match_from_paths(GlueStickLoc, {"config": "weightfree"}, [("q/a.png", "db/c.png")],
                                [hloc_batch_from_file(feats, "q/a.png", "db/c.png")], out, feats, feats,
                                pairs_path=pairs_path)
    assert "1 pairs already hold point matches only" in caplog.text and "overwrite=True" in caplog.text
    hloc_adapter.get_line_matches(out, "q/a.png", "db/c.png")
    with pytest.raises(match.PointsOnlyMatchesError, match=r"match_features.main\(\.\.\., overwrite=True\)"):
        hloc_adapter.get_line_matches(out, "q/a.png", "db/b.png")
    caplog.clear()
    with caplog.at_level("WARNING", logger="gluestick_loc.hloc_adapter"):  # overwrite=True: nothing to say
        module.match_from_paths(GlueStickLoc, {"config": "weightfree"}, [("q/a.png", "db/b.png")],
                                [hloc_batch_from_file(feats, "q/a.png", "db/b.png")], tmp_path / "m2.h5", feats,
                                feats, pairs_path=pairs_path, overwrite=True)
    assert "overwrite=True" not in caplog.text


def test_plugin_matches_pair_threads_pairs_at_once_with_the_same_results(tmp_path, monkeypatch):
    """hloc asks for one pair at a time; the plug-in matches the next one with it (as our match
    stage does, torch's threads split between them) and gives the same matches as one by one."""
    import threading

    module = stand_in_hloc()
    monkeypatch.setitem(sys.modules, "hloc.match_features", module)
    names = ["q/a.png", "db/b.png", "db/c.png", "db/d.png"]
    feats = tmp_path / "features.h5"
    write_features(feats, names, np.random.default_rng(3))
    pairs = [("q/a.png", n) for n in names[1:]]
    calls = []

    class Recording(GlueStickLoc):
        def _init(self, conf):
            super()._init(conf)
            net = self.net

            def recording(f0, f1):
                calls.append((threading.get_ident(), torch.get_num_threads()))
                return net(f0, f1)

            self.net = recording

    got = {}
    for k in (1, 2):
        out = tmp_path / f"m{k}.h5"
        calls.clear()
        module.match_from_paths(Recording, {"config": "weightfree", "pair_threads": k}, pairs,
                                [hloc_batch_from_file(feats, *pr) for pr in pairs], out, feats, feats)
        got[k] = (out, list(calls))
    assert len(got[1][1]) == len(got[2][1]) == 3  # each pair matched once
    main = threading.get_ident()
    assert {ident for ident, _ in got[1][1]} == {main}  # one by one, in hloc's loop
    assert main not in {ident for ident, _ in got[2][1]}  # in match_concurrently's threads ...
    if torch.get_num_threads() >= 2:  # ... with half of torch's threads each
        assert {n for _, n in got[2][1]} == {torch.get_num_threads() // 2}
    with h5py.File(got[1][0], "r") as one, h5py.File(got[2][0], "r") as two:
        for pr in pairs:
            key = names_to_pair(*pr)
            for name in match.STORED_KEYS:
                np.testing.assert_array_equal(one[key][name][()], two[key][name][()], err_msg=f"{key} {name}")
