"""A catalogue of bad inputs: each ends a command line with one line naming the culprit and exit status 2.

One case per bad input: the entry point, its arguments (built in a scratch folder) and the file or
key its last line must name. No case may print a traceback. The entry points run in-process (as
``python -m`` runs them, through ``gluestick_loc.cli.cli_errors``); two cases also run as real
subprocesses.
"""

from __future__ import annotations

import errno
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from gluestick_loc import match_pair, weights
from gluestick_loc.stages import extract, match
from gluestick_loc.config import PACKAGE_DIR
from gluestick_loc.pipelines import inloc as inloc_pipeline
from gluestick_loc.pipelines import run as batch
from gluestick_loc.pipelines import sevenscenes

ROOT = Path(__file__).resolve().parents[1]
PHOTOS = PACKAGE_DIR / "assets" / "train_images"
SMALL = ["extractor.max_num_keypoints=128", "extractor.max_n_lines=40"]


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """Good images, a good features file, and one bad file of each kind."""
    d = tmp_path_factory.mktemp("bad_inputs")
    images = d / "images"
    images.mkdir()
    for name in ("gluestick_pair_img1.jpg", "gluestick_pair_img2.jpg"):
        shutil.copy(PHOTOS / name, images / name)
    good = (images / "gluestick_pair_img1.jpg").read_bytes()
    bad = d / "bad"
    bad.mkdir()
    (bad / "empty.jpg").write_bytes(b"")
    (bad / "text.jpg").write_text("this is a text file, not a photo\n")
    (bad / "truncated.jpg").write_bytes(good[: len(good) // 2])
    ok, png = cv2.imencode(".png", np.zeros((8, 8), np.uint8))
    png = bytearray(png.tobytes())
    png[16:24] = struct.pack(">II", 20000, 20000)  # header of a 20000 x 20000 image
    (bad / "huge.png").write_bytes(bytes(png))
    for kind in ("empty", "text", "truncated", "huge"):  # an image folder holding just this file
        folder = d / f"only_{kind}"
        folder.mkdir()
        src = next(bad.glob(f"{kind}.*"))
        shutil.copy(src, folder / src.name)
    feats = d / "features.h5"
    extract.cli(["--images", str(images), "--export", str(feats), "--config", "weightfree", *SMALL])
    (d / "features_truncated.h5").write_bytes(feats.read_bytes()[: feats.stat().st_size // 2])
    a, b = "gluestick_pair_img1.jpg", "gluestick_pair_img2.jpg"
    (d / "pairs_good.txt").write_text(f"{a} {b}\n")
    (d / "pairs_one_column.txt").write_text(f"{a}\n")
    (d / "pairs_three_columns.txt").write_text(f"{a} {b} {b}\n")
    (d / "pairs_latin1.txt").write_bytes(f"{a} caf\xe9.jpg\n".encode("latin-1"))
    (d / "pairs_unknown_image.txt").write_text(f"{a} not_extracted.jpg\n")
    ckpt = (PACKAGE_DIR / "assets" / "gluestick_sift_small.pt").read_bytes()
    (d / "ckpt_truncated.pt").write_bytes(ckpt[: len(ckpt) // 3])
    (d / "ckpt_empty.pt").write_bytes(b"")
    (d / "pickle_allowed.yaml").write_text(
        "extractor: {name: sift_wireframe}\nmatcher: {name: gluestick, allow_pickle: true}\n")
    (d / "not_yaml.yaml").write_text("extractor: [unclosed\n")
    (d / "batch_typo.yaml").write_text(  # the second entry's mistake stops the batch before the first runs
        f"outputs: {d / 'out' / 'batch'}\ndatasets:\n"
        f"  - {{name: a, type: sevenscenes, path: {d / 'no_dataset'}}}\n"
        f"  - {{name: b, type: sevenscenes, path: {d / 'no_dataset'}, overrides: [lifting.sample_spacingg=2]}}\n")
    # issue 28: nothing to do, names leaving their root, NaN values, a device as weights
    (d / "pairs_empty.txt").write_bytes(b"")
    (d / "pairs_escape.txt").write_text("seq-02/frame-000000.color.png ../../etc/passwd\n")
    (d / "list_dotdot.txt").write_text(f"../images/{a}\n")
    (d / "list_absolute.txt").write_text(f"{images / a}\n")
    (d / "batch_empty.yaml").write_text(f"outputs: {d / 'out' / 'batch_empty'}\ndatasets: []\n")
    import h5py
    import torch

    shutil.copy(feats, d / "features_nan.h5")
    with h5py.File(d / "features_nan.h5", "r+") as h5:
        h5[b]["keypoints"][3, 1] = np.nan
    ckpt = torch.load(PACKAGE_DIR / "assets" / "gluestick_sift_small.pt", map_location="cpu", weights_only=True)
    state = ckpt.get("model", ckpt)
    key = [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point()][2]
    state[key] = torch.full_like(state[key], float("nan"))
    torch.save(ckpt, d / "ckpt_nan.pt")
    (d / "ckpt_nan.key").write_text(key.replace("matcher.", "").replace("module.", ""))
    from gluestick_loc.datasets import synthetic

    synthetic.generate("7scenes", "stairs", d / "seven", seed=0, num_db=3, num_query=1, scale=0.25)
    return d


def _seven(d, *extra):
    return sevenscenes.main, ["--dataset", str(d / "seven"), "--outputs", str(d / "out" / "seven"),
                              "features=weightfree", *extra]


def _extract(d, images, *extra):
    return extract.cli, ["--images", str(images), "--export", str(d / "out" / "f.h5"), "--config", "weightfree",
                         *SMALL, *extra]


def _match(d, pairs="pairs_good.txt", features="features.h5", *extra):
    return match.cli, ["--pairs", str(d / pairs), "--features", str(d / features), "--export",
                       str(d / "out" / "m.h5"), "--config", "weightfree", *extra]


def _pair(d, img0, img1=None, *extra):
    img1 = img1 or d / "images" / "gluestick_pair_img2.jpg"
    return match_pair.cli, [str(img0), str(img1), "--out", str(d / "out" / "pair"), *extra]


# (id, builder(scratch) -> (entry point, argv), text the last line must contain)
CASES = [
    # images
    ("extract-0-byte-image", lambda d: _extract(d, d / "only_empty"), "empty.jpg"),
    ("extract-text-file-named-jpg", lambda d: _extract(d, d / "only_text"), "text.jpg"),
    ("extract-truncated-jpeg", lambda d: _extract(d, d / "only_truncated"), "truncated.jpg"),
    ("extract-20000x20000-png", lambda d: _extract(d, d / "only_huge"), "huge.png"),
    ("extract-missing-image-folder", lambda d: _extract(d, d / "no_such_folder"), "no_such_folder"),
    ("extract-latin1-image-list", lambda d: _extract(d, d / "images", "--list", str(d / "pairs_latin1.txt")),
     "pairs_latin1.txt"),
    ("match_pair-0-byte-image", lambda d: _pair(d, d / "bad" / "empty.jpg"), "empty.jpg"),
    ("match_pair-text-file-named-jpg", lambda d: _pair(d, d / "bad" / "text.jpg"), "text.jpg"),
    ("match_pair-truncated-jpeg", lambda d: _pair(d, d / "bad" / "truncated.jpg"), "truncated.jpg"),
    # features, matches and pairs files
    ("match-truncated-hdf5", lambda d: _match(d, features="features_truncated.h5"), "features_truncated.h5"),
    ("match-missing-features", lambda d: _match(d, features="nothing_here.h5"), "nothing_here.h5"),
    ("match-pairs-one-column", lambda d: _match(d, "pairs_one_column.txt"), "pairs_one_column.txt"),
    ("match-pairs-three-columns", lambda d: _match(d, "pairs_three_columns.txt"), "pairs_three_columns.txt"),
    ("match-pairs-latin1", lambda d: _match(d, "pairs_latin1.txt"), "pairs_latin1.txt"),
    ("match-pairs-unknown-image", lambda d: _match(d, "pairs_unknown_image.txt"), "not_extracted.jpg"),
    # configs
    ("extract-typo-in-key", lambda d: _extract(d, d / "images", "extractor.max_num_keypoint=5"),
     "extractor.max_num_keypoint"),
    ("match-typo-in-key", lambda d: _match(d, "pairs_good.txt", "features.h5", "matcher.ratio_treshold=0.9"),
     "matcher.ratio_treshold"),
    ("match_pair-wrong-type", lambda d: _pair(d, d / "images" / "gluestick_pair_img1.jpg", None,
                                              "matcher.filter_threshold=high"), "matcher.filter_threshold"),
    ("match_pair-unknown-variant", lambda d: _pair(d, d / "images" / "gluestick_pair_img1.jpg", None,
                                                   "matcher.name=superglue"), "superglue"),
    ("extract-unknown-config", lambda d: _extract(d, d / "images", "--config", "no_such_config"), "no_such_config"),
    ("match_pair-config-not-yaml", lambda d: _pair(d, d / "images" / "gluestick_pair_img1.jpg", None,
                                                   "--config", str(d / "not_yaml.yaml")), "not_yaml.yaml"),
    ("match_pair-allow-pickle-in-yaml", lambda d: _pair(d, d / "images" / "gluestick_pair_img1.jpg", None,
                                                        "--config", str(d / "pickle_allowed.yaml")), "allow_pickle"),
    # checkpoints
    ("match_pair-truncated-checkpoint", lambda d: _pair(d, d / "images" / "gluestick_pair_img1.jpg", None,
                                                        f"matcher.weights={d / 'ckpt_truncated.pt'}"),
     "ckpt_truncated.pt"),
    ("match_pair-empty-checkpoint", lambda d: _pair(d, d / "images" / "gluestick_pair_img1.jpg", None,
                                                    f"matcher.weights={d / 'ckpt_empty.pt'}"), "ckpt_empty.pt"),
    # pipelines
    ("sevenscenes-missing-dataset", lambda d: (sevenscenes.main, ["--dataset", str(d / "no_dataset"),
                                                                  "--outputs", str(d / "out" / "7s")]),
     "no_dataset"),
    ("sevenscenes-typo-in-key", lambda d: (sevenscenes.main, ["--dataset", str(d / "no_dataset"), "--outputs",
                                                              str(d / "out" / "7s"), "localization.num_dbb=3"]),
     "localization.num_dbb"),
    ("inloc-wrong-type", lambda d: (inloc_pipeline.main, ["--dataset", str(d / "no_dataset"), "--outputs",
                                                          str(d / "out" / "inloc"), "retrieval.num_pairs=many"]),
     "retrieval.num_pairs"),
    ("batch-typo-in-second-entry", lambda d: (batch.main, ["--config", str(d / "batch_typo.yaml")]),
     "lifting.sample_spacingg"),
    ("weights-unknown-key", lambda d: (weights.main, ["download", "superpoint_v2"]), "superpoint_v2"),
    # issue 28: nothing to do is an error, not a success
    ("match-empty-pairs-file", lambda d: _match(d, "pairs_empty.txt"), "pairs_empty.txt"),
    ("sevenscenes-empty-given-pairs", lambda d: _seven(d, "--pairs", str(d / "pairs_empty.txt")), "pairs_empty.txt"),
    ("sevenscenes-num-pairs-0", lambda d: _seven(d, "retrieval.num_pairs=0"), "retrieval.num_pairs"),
    ("batch-without-datasets", lambda d: (batch.main, ["--config", str(d / "batch_empty.yaml")]), "no datasets"),
    # issue 28: names stay inside their root
    ("extract-list-name-with-dotdot", lambda d: _extract(d, d / "images", "--list", str(d / "list_dotdot.txt")),
     "'../images/gluestick_pair_img1.jpg'"),
    ("extract-list-absolute-name", lambda d: _extract(d, d / "images", "--list", str(d / "list_absolute.txt")),
     "list_absolute.txt"),
    ("sevenscenes-pairs-name-leaving-the-dataset", lambda d: _seven(d, "--pairs", str(d / "pairs_escape.txt")),
     "'../../etc/passwd'"),
    # issue 28: read values validated, messages naming the cause
    ("match-nan-keypoints", lambda d: _match(d, features="features_nan.h5"), "features_nan.h5:gluestick_pair_img2"),
    ("match-nan-checkpoint", lambda d: _match(d, "pairs_good.txt", "features.h5", "--config", "sift_gluestick",
                                              f"matcher.weights={d / 'ckpt_nan.pt'}"), "ckpt_nan.pt"),
    ("match_pair-nan-checkpoint", lambda d: _pair(d, d / "images" / "gluestick_pair_img1.jpg", None,
                                                  f"matcher.weights={d / 'ckpt_nan.pt'}"), "ckpt_nan.pt"),
    ("match-weights-dev-zero", lambda d: _match(d, "pairs_good.txt", "features.h5", "--config", "sift_gluestick",
                                                "matcher.weights=/dev/zero"), "/dev/zero is not a regular file"),
    ("match-100-kb-override", lambda d: _match(d, "pairs_good.txt", "features.h5",
                                               "matcher.min_point_matches=" + "9" * 100_000 + "x"),
     "matcher.min_point_matches"),
]


@pytest.mark.parametrize("builder, named", [pytest.param(b, n, id=i) for i, b, n in CASES])
def test_bad_input_ends_in_one_line_naming_it_and_exit_2(scratch, builder, named, capsys):
    fn, argv = builder(scratch)
    with pytest.raises(SystemExit) as exc:
        fn(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert named in last, last
    assert len(last) < 1500, f"{len(last)} characters: {last[:300]}"


def test_a_nan_checkpoint_names_its_first_bad_tensor(scratch, capsys):
    fn, argv = _match(scratch, "pairs_good.txt", "features.h5", "--config", "sift_gluestick",
                      f"matcher.weights={scratch / 'ckpt_nan.pt'}")
    with pytest.raises(SystemExit):
        fn(argv)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"'{(scratch / 'ckpt_nan.key').read_text()}'" in last and "NaN" in last, last


def test_extract_reads_a_config_that_names_only_its_extractor(scratch, tmp_path):
    """Issue 28 item 8: such a YAML made extract say 'matcher.name is missing'."""
    conf = tmp_path / "only_extractor.yaml"
    conf.write_text("extractor: {name: sift_wireframe, max_num_keypoints: 64, max_n_lines: 20}\n")
    extract.cli(["--images", str(scratch / "images"), "--export", str(tmp_path / "f.h5"), "--config", str(conf)])
    assert (tmp_path / "f.h5").is_file()


def test_extract_glob_names_the_files_it_skips(scratch, tmp_path, caplog):
    """Issue 28 item 8: ``--glob '*'`` skipped a GIF silently."""
    import logging

    images = tmp_path / "images"
    shutil.copytree(scratch / "images", images)
    (images / "animation.gif").write_bytes(b"GIF89a" + bytes(20))
    with caplog.at_level(logging.WARNING):
        extract.cli(["--images", str(images), "--export", str(tmp_path / "f.h5"), "--config", "weightfree", *SMALL,
                     "--glob", "*"])
    assert "animation.gif" in caplog.text and "skipped" in caplog.text


def test_disk_full_before_anything_is_written_names_the_lock_file(scratch, tmp_path, capsys):
    """Issue 28 item 8: a disk full at the start said '(the file is not known)' (the lock file is
    written through a descriptor)."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("mounting a small tmpfs needs root")
    try:
        (mnt / "out").mkdir()
        fd = os.open(mnt / "fill", os.O_WRONLY | os.O_CREAT)  # fill it
        try:
            while os.write(fd, bytes(1024)):
                pass
        except OSError:
            pass
        finally:
            os.close(fd)
        fn, argv = _extract(scratch, scratch / "images")
        argv[argv.index("--export") + 1] = str(mnt / "out" / "f.h5")
        with pytest.raises(SystemExit) as exc:
            fn(argv)
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert exc.value.code == 2 and f"No space left on device while writing {mnt / 'out'}" in last, last
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_config_mistake_stops_a_pipeline_before_any_work(scratch, tmp_path, capsys):
    """A typo'd key used to surface only after extraction and matching had run."""
    from gluestick_loc.datasets import synthetic

    synthetic.generate("7scenes", "stairs", tmp_path / "data", seed=0, num_db=3, num_query=1, scale=0.25)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        sevenscenes.main(["--dataset", str(tmp_path / "data"), "--outputs", str(out),
                          "variants.points_lines.use_line=false"])
    assert exc.value.code == 2 and "variants.points_lines.use_line" in capsys.readouterr().err
    assert not list(out.rglob("*.h5")), "work started before the config was checked"


def test_internal_error_is_exit_1_with_debug_hint_and_debug_shows_the_traceback(scratch, monkeypatch, capsys):
    def bug(*args, **kwargs):
        raise IndexError("index 3 is out of bounds")

    monkeypatch.setattr(match, "main", bug)
    fn, argv = _match(scratch)
    with pytest.raises(SystemExit) as exc:
        fn(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 1 and "Traceback" not in err and "internal error" in err and "--debug" in err
    with pytest.raises(SystemExit):
        fn([*argv, "--debug"])
    assert "Traceback" in capsys.readouterr().err


@pytest.mark.parametrize("size_kb", [256, 1024])
def test_disk_full_names_the_file_being_written(scratch, tmp_path, size_kb):
    """ENOSPC while a pipeline writes (a small tmpfs; at 1 MB h5py reports it as a RuntimeError while
    merging parts): one line naming the file, exit 2. A subprocess: HDF5 itself may crash on ENOSPC."""
    mnt = tmp_path / "small_disk"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("mounting a small tmpfs needs root")
    try:
        from gluestick_loc.datasets import synthetic

        synthetic.generate("7scenes", "stairs", tmp_path / "data", seed=0, num_db=6, num_query=2, scale=0.5)
        proc = subprocess.run([sys.executable, "-m", "pipelines.sevenscenes", "--dataset", str(tmp_path / "data"),
                               "--outputs", str(mnt / "out"), "features=weightfree", "retrieval.num_pairs=3",
                               "figures.num_queries=0"], capture_output=True, text=True, cwd=ROOT, timeout=600)
        last = proc.stderr.strip().splitlines()[-1]
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
        assert "No space left on device while writing" in last and str(mnt / "out") in last, last
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_enospc_on_a_plain_write_names_the_open_file(tmp_path, capsys):
    from gluestick_loc.cli import cli_errors

    target = tmp_path / "summary.json"

    @cli_errors
    def main(argv=None):
        with open(target, "w") as fh:
            fh.write("{}")
            raise OSError(errno.ENOSPC, "No space left on device")  # what a failed flush raises

    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2 and f"No space left on device while writing {target}" in capsys.readouterr().err


@pytest.mark.parametrize("args, named", [
    (["-m", "gluestick_loc.stages.extract", "--images", "{d}/only_text", "--export", "{d}/out/x.h5", "--config", "weightfree"],
     "text.jpg"),
    (["-m", "gluestick_loc.stages.match", "--pairs", "{d}/pairs_latin1.txt", "--features", "{d}/features.h5",
      "--export", "{d}/out/x.h5"], "pairs_latin1.txt"),
], ids=["extract", "match"])
def test_real_command_line_prints_no_traceback(scratch, args, named):
    proc = subprocess.run([sys.executable, *[a.format(d=scratch) for a in args]], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and named in proc.stderr.strip().splitlines()[-1]
