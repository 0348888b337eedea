"""The extract and match stages: hloc layout, resume, and survival of SIGKILL."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from gluestick_loc.stages import extract, match
from gluestick_loc.config import DEFAULT_CONFIG, load_config
from gluestick_loc.utils.h5 import list_entries, names_to_pair

ROOT = Path(__file__).resolve().parent.parent
CONF = ["extractor.resize_max=320"]


@pytest.fixture(scope="module")
def images(tmp_path_factory, data_dir):
    """The ten landmark photos, twice, in nested folders (names with '/')."""
    root = tmp_path_factory.mktemp("images")
    for sub in ("a", "b/c"):
        (root / sub).mkdir(parents=True)
        for p in sorted((data_dir / "sacre_coeur").glob("*.jpg")):
            shutil.copy(p, root / sub / p.name)
    return root


@pytest.fixture(scope="module")
def features(images, tmp_path_factory):
    path = tmp_path_factory.mktemp("feats") / "features.h5"
    extract.main(load_config("weightfree", CONF), images, path)
    return path


def all_pairs(names):
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


def read_all(path):
    with h5py.File(path, "r") as h5:
        return {n: {k: h5[n][k][()] for k in h5[n]} for n in list_entries(h5)}


def test_features_file_follows_hloc_layout(features, images):
    with h5py.File(features, "r") as h5:
        names = sorted(list_entries(h5))
        assert names == extract.list_images(images)
        g = h5[names[0]]
        n, L = len(g["keypoints"]), len(g["lines"])
        assert g["keypoints"].dtype == np.float32 and g["lines"].dtype == np.float32
        assert g["descriptors"].shape == (128, n)
        assert g["lines_junc_idx"].shape == (L, 2) and g["orig_lines"].shape == (L, 2, 2)
        w, h = g["image_size"][()]
        assert max(w, h) > 320  # original size although extraction ran at 320 px
        assert g["keypoints"][()].max(0)[0] > 320  # coordinates mapped back to the original


def test_match_stage_writes_pairs_and_dedupes_over_order(features, tmp_path):
    with h5py.File(features, "r") as h5:
        names = sorted(list_entries(h5))
    pairs = [(names[0], names[10]), (names[10], names[0]), (names[0], names[1])]
    pairs_file = tmp_path / "pairs.txt"
    pairs_file.write_text("\n".join(f"{a} {b}" for a, b in pairs) + "\n")
    out = match.main(load_config("weightfree"), pairs_file, features, tmp_path / "matches.h5")
    with h5py.File(out, "r") as h5:
        assert sorted(list_entries(h5)) == sorted([names_to_pair(names[0], names[10]), names_to_pair(names[0], names[1])])
        fwd = match.read_matches(h5, names[0], names[10])
        rev = match.read_matches(h5, names[10], names[0])
    # a photo and its copy: most nodes match themselves, in both directions
    m = fwd["matches0"]
    assert (m == np.arange(len(m))).mean() > 0.9
    assert (rev["line_matches0"] >= 0).sum() > 0.5 * len(rev["line_matches0"])


def test_match_stage_rejects_unknown_images(features, tmp_path):
    pairs_file = tmp_path / "pairs.txt"
    pairs_file.write_text("a/02928139_3448003521.jpg missing/image.jpg\n")
    with pytest.raises(KeyError, match="missing/image.jpg"):
        match.main(load_config("weightfree"), pairs_file, features, tmp_path / "m.h5")


def _kill_when_part_written(cmd, out: Path, timeout=120):
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    parts = out.with_name(out.name + ".parts")
    t0 = time.time()
    while time.time() - t0 < timeout and proc.poll() is None:
        if parts.is_dir() and any(parts.glob("part-*.h5")):
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    proc.wait()
    return proc.returncode


@pytest.mark.slow
def test_extract_and_match_survive_sigkill(images, features, tmp_path):
    out = tmp_path / "features.h5"
    cmd = [sys.executable, "-m", "gluestick_loc.stages.extract", "--images", str(images), "--export", str(out), *CONF]
    assert _kill_when_part_written(cmd, out) == -signal.SIGKILL
    assert not out.exists()  # nothing half-written at the final name
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
    assert not out.with_name(out.name + ".parts").exists()
    clean, resumed = read_all(features), read_all(out)
    assert sorted(resumed) == sorted(clean)
    for name in clean:
        for k in clean[name]:
            np.testing.assert_array_equal(resumed[name][k], clean[name][k], err_msg=f"{name}/{k}")

    names = sorted(clean)
    pairs_file = tmp_path / "pairs.txt"
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in all_pairs(names)[:60]))
    mout = tmp_path / "matches.h5"
    mcmd = [sys.executable, "-m", "gluestick_loc.stages.match", "--pairs", str(pairs_file), "--features", str(out),
            "--export", str(mout)]
    assert _kill_when_part_written(mcmd, mout) == -signal.SIGKILL
    subprocess.run(mcmd, cwd=ROOT, check=True, capture_output=True)
    reference = match.main(load_config(DEFAULT_CONFIG), pairs_file, out, tmp_path / "clean_matches.h5")
    a, b = read_all(mout), read_all(reference)
    assert sorted(a) == sorted(b) and len(a) == 60
    for name in b:
        for k in b[name]:
            if "score" in k:  # network scores: the subprocess may use another thread count (float rounding)
                np.testing.assert_allclose(a[name][k], b[name][k], atol=1e-5)
            else:
                np.testing.assert_array_equal(a[name][k], b[name][k], err_msg=f"{name}/{k}")


def test_match_stage_rotation_option_recovers_a_rotated_copy(tmp_path, data_dir):
    import cv2

    root = tmp_path / "imgs"
    root.mkdir()
    img = cv2.imread(str(data_dir / "sacre_coeur" / "03903474_1471484089.jpg"))
    img = cv2.resize(img, (480, 309), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(root / "upright.png"), img)
    cv2.imwrite(str(root / "turned.png"), np.ascontiguousarray(np.rot90(img, 1)))  # 90 deg CCW
    conf = load_config("weightfree", ["rotations=4"])
    feats = extract.main(conf, root, tmp_path / "f.h5")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("upright.png turned.png\n")
    out = match.main(conf, pairs, feats, tmp_path / "m.h5", image_dir=root)
    with h5py.File(out, "r") as h5:
        m = match.read_matches(h5, "upright.png", "turned.png")
        assert int(h5[names_to_pair("upright.png", "turned.png")]["rotation1"][()]) == 3  # turned back
    with h5py.File(feats, "r") as fh:
        kp0 = fh["upright.png"]["keypoints"][()]
    valid = m["matches0"] >= 0
    assert valid.sum() > 50
    # matched keypoints, in unrotated coordinates of 'turned.png', sit where the rotation puts them
    w = 480
    expected = np.stack([kp0[valid, 1], (w - 1) - kp0[valid, 0]], -1)
    err = np.linalg.norm(m["keypoints1"][m["matches0"][valid]] - expected, axis=1)
    assert np.median(err) < 1.0
    with pytest.raises(ValueError, match="image_dir"):
        match.main(conf, pairs, feats, tmp_path / "m2.h5")


@pytest.mark.parametrize("old,new", [("gluestick_loc.extract", "gluestick_loc.stages.extract"),
                                     ("gluestick_loc.match", "gluestick_loc.stages.match"),
                                     ("gluestick_loc.retrieval", "gluestick_loc.stages.pairs"),
                                     ("gluestick_loc.localization.lift_db", "gluestick_loc.stages.lift"),
                                     ("gluestick_loc.localization.scene", "gluestick_loc.datasets.scene")])
def test_the_old_module_paths_forward_to_the_stages(old, new):
    import importlib
    import warnings

    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = importlib.import_module(old)
    assert any(issubclass(w.category, DeprecationWarning) and new in str(w.message) for w in caught)
    name = {"gluestick_loc.stages.lift": "main", "gluestick_loc.datasets.scene": "Scene"}.get(new, "cli")
    assert getattr(module, name) is getattr(importlib.import_module(new), name)
    if old.endswith("scene"):  # split in two: the pairs of a scene are the pairs stage's
        assert module.scene_pairs is importlib.import_module("gluestick_loc.stages.pairs").scene_pairs
    with pytest.raises(AttributeError, match="moved to"):
        module.no_such_name


def test_the_old_stage_command_still_runs_the_stage(tmp_path):
    """``python -m gluestick_loc.extract`` (the old entry point) is the extract stage's command."""
    run = subprocess.run([sys.executable, "-m", "gluestick_loc.extract", "--images", str(tmp_path / "none"),
                          "--export", str(tmp_path / "f.h5")], capture_output=True, text=True, cwd=ROOT)
    assert run.returncode == 2 and "moved to gluestick_loc.stages.extract" in run.stderr
    assert str(tmp_path / "none") in run.stderr and "Traceback" not in run.stderr


def test_the_stage_names_left_in_localization_localize_forward_to_the_localize_stage():
    from gluestick_loc.localization import localize as one_query
    from gluestick_loc.stages import localize as stage

    for name in ("main", "finish", "retrieved_of", "CorruptInputError", "LocalizeWork"):
        with pytest.warns(DeprecationWarning, match=f"stages.localize.{name}"):
            assert getattr(one_query, name) is getattr(stage, name)
    assert stage.LocalizeConfig is one_query.LocalizeConfig  # one query stays in localization/
    with pytest.raises(AttributeError):
        one_query.no_such_name
