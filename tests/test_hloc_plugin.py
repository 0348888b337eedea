"""The plug-in in hloc's own match_features (skipped where hloc is not importable: it is not on PyPI).

The plug-in module is the three lines the README gives, registered as ``hloc.matchers.gluestick_loc``
(in memory: hloc's installed folder is left as it is)."""

import importlib.util
import shutil
import sys
import time
import types

import cv2
import h5py
import numpy as np
import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("hloc") is None,
                                reason="hloc is not installed (not on PyPI)")

from gluestick_loc import hloc_adapter  # noqa: E402
from gluestick_loc.stages import extract, match  # noqa: E402
from gluestick_loc.config import PACKAGE_DIR, load_config  # noqa: E402
from gluestick_loc.utils.h5 import names_to_pair  # noqa: E402

PLUGIN = """from ..utils.base_model import BaseModel
from gluestick_loc.hloc_adapter import HlocMatcherMixin
class GlueStickLoc(HlocMatcherMixin, BaseModel): pass
"""
PHOTOS = PACKAGE_DIR / "assets" / "train_images"
CONF = {"output": "matches-gl", "model": {"name": "gluestick_loc", "config": "sift_gluestick"}}


@pytest.fixture
def hloc_match(monkeypatch):
    import hloc.match_features
    import hloc.matchers

    module = types.ModuleType("hloc.matchers.gluestick_loc")
    module.__package__ = "hloc.matchers"
    exec(compile(PLUGIN, "hloc/matchers/gluestick_loc.py", "exec"), module.__dict__)
    monkeypatch.setitem(sys.modules, "hloc.matchers.gluestick_loc", module)
    return hloc.match_features


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The seven shipped photos and a rotated copy of one, with features (points and lines)."""
    root = tmp_path_factory.mktemp("hloc_plugin")
    images = root / "images"
    images.mkdir()
    for p in sorted(PHOTOS.glob("*.jpg")):
        shutil.copy(p, images / p.name)
    cv2.imwrite(str(images / "rot.png"), np.rot90(cv2.imread(str(PHOTOS / "gluestick_pair_img2.jpg"))).copy())
    feats = extract.main(load_config("sift_gluestick"), images, root / "features.h5")
    return root, images, feats


def _pairs(path, pairs):
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def test_hlocs_match_features_keeps_the_line_matches(scene, hloc_match, tmp_path):
    from hloc.utils.io import get_matches

    root, images, feats = scene
    pairs = _pairs(tmp_path / "pairs.txt", [("gluestick_pair_img1.jpg", "gluestick_pair_img2.jpg")])
    out = hloc_match.main(CONF, pairs, feats, matches=tmp_path / "hloc.h5")
    ref = hloc_adapter.match_features(CONF, pairs, feats, matches=tmp_path / "ours.h5")
    lines, _ = hloc_adapter.get_line_matches(out, "gluestick_pair_img1.jpg", "gluestick_pair_img2.jpg")
    want, _ = hloc_adapter.get_line_matches(ref, "gluestick_pair_img1.jpg", "gluestick_pair_img2.jpg")
    np.testing.assert_array_equal(lines, want)
    points, _ = get_matches(out, "gluestick_pair_img2.jpg", "gluestick_pair_img1.jpg")  # either order
    assert len(points) > 20 and len(lines) > 10


def test_rotations_without_image_dir_is_one_line_and_nothing_hangs(scene, hloc_match, tmp_path):
    root, images, feats = scene
    pairs = _pairs(tmp_path / "pairs.txt", [("gluestick_pair_img1.jpg", "rot.png")])
    conf = {"output": "m", "model": {**CONF["model"], "overrides": ["rotations=4"]}}
    with pytest.raises(ValueError, match='add "image_dir"'):
        hloc_match.main(conf, pairs, feats, matches=tmp_path / "m.h5")


def test_rotations_with_image_dir_match_as_our_match_stage(scene, hloc_match, tmp_path):
    root, images, feats = scene
    pairs = _pairs(tmp_path / "pairs.txt", [("gluestick_pair_img1.jpg", "rot.png")])
    conf = {"output": "m", "model": {**CONF["model"], "overrides": ["rotations=4"], "image_dir": str(images)}}
    out = hloc_match.main(conf, pairs, feats, matches=tmp_path / "hloc.h5")
    ref = match.main(load_config("sift_gluestick", ["rotations=4"]), pairs, feats, tmp_path / "ours.h5",
                     image_dir=images)
    key = names_to_pair("gluestick_pair_img1.jpg", "rot.png")
    with h5py.File(out, "r") as got, h5py.File(ref, "r") as want:
        assert int(got[key]["rotation1"][()]) == 3 and sorted(got[key]) == sorted(want[key])
        for k in want[key]:
            np.testing.assert_array_equal(got[key][k][()], want[key][k][()], err_msg=k)
        m = match.read_matches(got, "gluestick_pair_img1.jpg", "rot.png")
    assert (m["matches0"] >= 0).sum() > 50 and (m["line_matches0"] >= 0).sum() > 10


def test_pairs_hloc_wrote_points_only_need_overwrite_true(scene, hloc_match, tmp_path, caplog):
    root, images, feats = scene
    a, b, c = "gluestick_pair_img1.jpg", "gluestick_pair_img2.jpg", "sacre_coeur_02928139_3448003521.jpg"
    out = tmp_path / "m.h5"
    hloc_match.main(hloc_match.confs["NN-mutual"], _pairs(tmp_path / "p1.txt", [(a, b)]), feats, matches=out)
    pairs = _pairs(tmp_path / "p2.txt", [(a, b), (a, c)])
    with caplog.at_level("WARNING", logger="gluestick_loc.hloc_adapter"):
        hloc_match.main(CONF, pairs, feats, matches=out)  # hloc skips (a, b), matches (a, c)
    assert "1 pairs already hold point matches only" in caplog.text and "overwrite=True" in caplog.text
    hloc_adapter.get_line_matches(out, a, c)
    with pytest.raises(match.PointsOnlyMatchesError, match=r"overwrite=True"):
        hloc_adapter.get_line_matches(out, a, b)
    hloc_match.main(CONF, pairs, feats, matches=out, overwrite=True)
    lines, _ = hloc_adapter.get_line_matches(out, a, b)
    assert len(lines) > 10


@pytest.mark.slow
def test_the_plugin_matches_as_fast_as_the_adapter(scene, hloc_match, tmp_path):
    """The same 21 pairs through hloc's loop with the plug-in and through our stage, alternated, in
    one run (hloc's loop also starts its 5 loader processes)."""
    root, images, feats = scene
    names = sorted(p.name for p in images.iterdir() if p.suffix == ".jpg")
    pairs = _pairs(tmp_path / "pairs.txt", [(a, b) for i, a in enumerate(names) for b in names[i + 1:]])
    times = {"plugin": [], "adapter": []}
    for rep in range(2):
        for what in times:
            out = tmp_path / f"{what}{rep}.h5"
            t0 = time.perf_counter()
            if what == "plugin":
                hloc_match.main(CONF, pairs, feats, matches=out)
            else:
                hloc_adapter.match_features(CONF, pairs, feats, matches=out)
            times[what].append(time.perf_counter() - t0)
    plugin, adapter = min(times["plugin"]), min(times["adapter"])
    print(f"plug-in {plugin:.1f} s, adapter {adapter:.1f} s for {len(names) * (len(names) - 1) // 2} pairs")
    assert plugin <= 1.1 * adapter, times
