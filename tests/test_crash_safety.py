"""Kills at chosen writes, a full disk and changed settings: the rerun ends where an undisturbed
run ends (byte-identical pairs, results, logs and figures).

Every case runs ``python -m pipelines.sevenscenes`` in a child process that dies at one chosen
file operation (:mod:`tests.faults`), then reruns it undisturbed and compares with a reference
run. Cases that hit a late stage start from a copy of the reference's earlier outputs, so the
whole module stays within a couple of minutes. ``python -m tests.soak`` runs many more kills.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gluestick_loc.datasets import synthetic

ROOT = Path(__file__).resolve().parent.parent
# Weight-free features, small caps: a few seconds per run.
# Figures of the first three queries (the second fails: two figures a variant).
ARGS = ["features=weightfree", "extractor.max_num_keypoints=512", "retrieval.num_pairs=3", "figures.num_queries=3"]
CHANGED = ["extractor.max_num_keypoints=300", "extractor.max_n_lines=50"]  # finding 1's overrides
VARIANTS = ("points_lines", "points_colmap")
# What each stage writes (and the stages after it): removed from a reference copy to restart there.
STAGE_OUTPUTS = {
    "extract": ["features.h5"],
    "pairs": ["pairs.txt", "global-descriptors.h5"],
    "match": ["matches.h5"],
    "lift": ["lifted.h5", "lift_stats.json"],
    "localize": list(VARIANTS),
}


def run_pipeline(data: Path, out: Path, *extra: str, fault: list[str] | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", *(["tests.faults", *fault, "--"] if fault else []), "pipelines.sevenscenes",
           "--dataset", str(data), "--outputs", str(out), *ARGS, *extra]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)


def check_ok(proc: subprocess.CompletedProcess) -> None:
    assert proc.returncode == 0, proc.stderr[-3000:]


def final_outputs(out: Path) -> dict[str, bytes]:
    """The files a user reads: pairs and each variant's results and figures, and the logs
    without timings."""
    scene = out / "room"
    files = {"pairs.txt": (scene / "pairs.txt").read_bytes()}
    for v in VARIANTS:
        files[f"{v}/results.txt"] = (scene / v / "results.txt").read_bytes()
        files[f"{v}/figures"] = repr(sorted((p.name, p.read_bytes()) for p in (scene / v / "figures").glob("*"))).encode()
        logs = [json.loads(line) for line in (scene / v / "logs.jsonl").read_text().splitlines()]
        files[f"{v}/logs"] = json.dumps([{k: x for k, x in e.items() if not k.startswith("time_")} for e in logs]).encode()
    return files


def assert_same(out: Path, ref: Path) -> None:
    got, want = final_outputs(out), final_outputs(ref)
    for name in want:
        assert got[name] == want[name], f"{name} differs from the undisturbed run"
    leftovers = [p for p in (out / "room").rglob("*") if p.name.endswith(".tmp") or p.name.endswith(".parts")]
    assert not leftovers, leftovers


def start_from(ref: Path, out: Path, stage: str) -> Path:
    """A copy of the reference output without what ``stage`` and later stages wrote."""
    shutil.copytree(ref, out)
    names = list(STAGE_OUTPUTS)
    for later in names[names.index(stage):]:
        for name in STAGE_OUTPUTS[later]:
            for p in (out / "room").glob(name + "*"):
                shutil.rmtree(p) if p.is_dir() else p.unlink()
    return out


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("crash_data")
    synthetic.generate("7scenes", "room", root, seed=0, num_db=8, num_query=3, scale=0.5)
    return root


@pytest.fixture(scope="module")
def ref(data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("crash_ref") / "out"
    check_ok(run_pipeline(data, out))
    return out


@pytest.fixture(scope="module")
def ref_changed(data, tmp_path_factory) -> Path:
    """An undisturbed run with finding 1's extractor overrides, in a fresh folder."""
    out = tmp_path_factory.mktemp("crash_ref_changed") / "out"
    check_ok(run_pipeline(data, out, *CHANGED))
    return out


def killed_then_rerun(data: Path, out: Path, fault: list[str], *extra: str) -> subprocess.CompletedProcess:
    first = run_pipeline(data, out, *extra, fault=fault)
    assert first.returncode == -9, f"the fault {fault} did not fire (exit {first.returncode}): {first.stderr[-2000:]}"
    rerun = run_pipeline(data, out, *extra)
    check_ok(rerun)
    return rerun


# ------------------------------------------------------------------ kills at chosen writes


def test_torn_pairs_file_is_rewritten(data, ref, tmp_path):
    """Finding 3: pairs.txt was written in place and trusted whenever it existed."""
    out = start_from(ref, tmp_path / "out", "pairs")
    killed_then_rerun(data, out, ["--kind", "*/room/pairs.txt", "--mode", "kill"])
    assert_same(out, ref)


def test_kill_while_writing_a_settings_record(data, ref, tmp_path):
    """Finding 2: a kill while the settings were rewritten in place left a torn file that made
    every later rerun fail with a bare JSONDecodeError."""
    out = start_from(ref, tmp_path / "out", "lift")
    killed_then_rerun(data, out, ["--kind", "*.provenance.json", "--kind", "*/settings.json", "--mode", "kill"])
    assert_same(out, ref)


def test_a_settings_record_cut_short_is_named_and_its_step_redone(data, ref, tmp_path):
    """Finding 2, a record damaged some other way: the rerun names the file and redoes the step."""
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    for name in ("settings.json", "lifted.h5.provenance.json"):
        if (out / "room" / name).exists():
            text = (out / "room" / name).read_bytes()
            (out / "room" / name).write_bytes(text[: len(text) // 2])
    rerun = run_pipeline(data, out)
    check_ok(rerun)
    assert "lifted.h5.provenance.json" in rerun.stderr and "JSONDecodeError" not in rerun.stderr
    assert "lift db" in rerun.stderr  # the lift step ran again
    assert_same(out, ref)


def test_kill_in_the_localization_journal_resumes_bit_identically(data, ref, tmp_path):
    """Finding 9b: a resumed localization gave poses 1-2 ulp away from an uninterrupted run."""
    out = start_from(ref, tmp_path / "out", "localize")
    killed_then_rerun(data, out, ["--kind", "*/points_lines/logs.jsonl", "--at", "2", "--mode", "kill"])
    assert_same(out, ref)


@pytest.mark.parametrize("kind,mode,stage", [
    ("*/points_lines/results.txt", "kill-before-rename", "localize"),
    ("*/points_colmap/logs.jsonl", "kill-before-rename", "localize"),  # the journal's final rewrite
    ("*/matches.h5.parts/part-*.h5", "kill-before-rename", "match"),
    ("*/room/lifted.h5", "kill-after-rename", "lift"),
])
def test_kill_at_a_rename_resumes_to_the_same_outputs(data, ref, tmp_path, kind, mode, stage):
    out = start_from(ref, tmp_path / "out", stage)
    killed_then_rerun(data, out, ["--kind", kind, "--mode", mode])
    assert_same(out, ref)


# ------------------------------------------------------------------ a full disk


def test_disk_full_on_a_small_file_then_rerun(data, ref, tmp_path):
    """ENOSPC on metrics.json (injected): the run fails with a message naming the file, the rerun
    with space completes identically."""
    out = start_from(ref, tmp_path / "out", "localize")
    first = run_pipeline(data, out, fault=["--kind", "*/metrics.json", "--mode", "enospc"])
    assert first.returncode != 0 and "No space left on device" in first.stderr and "metrics.json" in first.stderr
    check_ok(run_pipeline(data, out))
    assert_same(out, ref)


def test_disk_full_on_a_real_small_tmpfs(data, ref, tmp_path):
    """A real full file system (a 1 MiB tmpfs; needs root and mount, skipped otherwise)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    seed = start_from(ref, tmp_path / "seed", "match")
    size = sum(p.stat().st_size for p in seed.rglob("*") if p.is_file()) + 200_000  # no room for matches.h5
    if subprocess.run(["mount", "-o", f"remount,size={size}", str(mnt)], capture_output=True).returncode:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
        pytest.skip("cannot resize a tmpfs here")
    try:
        shutil.copytree(seed, mnt / "out", dirs_exist_ok=True)
        first = run_pipeline(data, mnt / "out")
        assert first.returncode != 0 and "No space left on device" in first.stderr
        subprocess.run(["mount", "-o", "remount,size=64m", str(mnt)], check=True)
        check_ok(run_pipeline(data, mnt / "out"))
        assert_same(mnt / "out", ref)
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


# ------------------------------------------------------------------ settings changed between runs


def test_changed_extractor_settings_cascade_to_every_later_stage(data, ref, ref_changed, tmp_path):
    """Finding 1: after extractor overrides the lifted database was kept (recall 100 % -> 0 %)."""
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    check_ok(run_pipeline(data, out, *CHANGED))
    assert_same(out, ref_changed)
    record = json.loads((out / "room/lifted.h5.provenance.json").read_text())
    assert record["complete"] and record["inputs"]["features"] == json.loads(
        (out / "room/features.h5.provenance.json").read_text())["digest"]


def test_kill_between_new_settings_and_removing_the_old_output(data, ref, ref_changed, tmp_path):
    """Finding 4: the new settings were recorded before the old features were deleted; a kill in
    between left the old features claimed as the new ones."""
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    killed_then_rerun(data, out, ["--kind", "*/room/features.h5", "--mode", "kill-before-unlink"], *CHANGED)
    assert_same(out, ref_changed)


# ------------------------------------------------------------------ the library, from files


def test_localize_main_runs_a_scene_from_files_like_the_pipeline(data, ref, tmp_path):
    """hloc's localize_sfm shape: the library function alone, on the pipeline's files, gives the
    pipeline's results bit for bit (in this process, after other queries ran: no hidden state)."""
    from gluestick_loc.config import load_config, to_dict
    from gluestick_loc.stages import localize
    from gluestick_loc.datasets.scene import sevenscenes_scene
    from gluestick_loc.pipeline import variant_localize_conf

    room = ref / "room"
    conf = load_config(room / "config.yaml", kind="localization")
    scene = sevenscenes_scene(data, "room", to_dict(conf.dataset), conf.evaluation.thresholds)
    for v in ("points_colmap", "points_lines"):
        variant = conf.variants[v]
        metrics = localize.main(variant_localize_conf(conf, variant), scene, room / "pairs.txt", room / "features.h5",
                                room / "matches.h5", room / "lifted.h5", tmp_path / v, variant.method)
        assert (tmp_path / v / "results.txt").read_bytes() == (room / v / "results.txt").read_bytes()
        assert metrics["num_queries"] == 3


# ------------------------------------------------------------------ inputs and outputs changed between runs


@pytest.fixture(scope="module")
def data2(tmp_path_factory) -> Path:
    """Another dataset of the same layout and names: other images, depth and poses (seed 2)."""
    root = tmp_path_factory.mktemp("crash_data2")
    synthetic.generate("7scenes", "room", root, seed=2, num_db=8, num_query=3, scale=0.5)
    return root


@pytest.fixture(scope="module")
def ref2(data2, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("crash_ref2") / "out"
    check_ok(run_pipeline(data2, out))
    return out


def test_a_replaced_dataset_is_noticed_and_every_stage_redone(data2, ref, ref2, tmp_path):
    """Issue 28 item 1: the old images' features, pairs, matches, lifting and poses were kept."""
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    rerun = run_pipeline(data2, out)
    check_ok(rerun)
    assert_same(out, ref2)
    for what in ("images of", "database images of", "queries of"):
        assert f"8 {what}" in rerun.stderr or f"11 {what}" in rerun.stderr or f"3 {what}" in rerun.stderr, what
    assert "seq-" in rerun.stderr.split("recomputing them:")[1][:200]  # the changed images are named


def _edit_h5(path: Path) -> None:
    """Overwrite the first numeric dataset of the first entry in place (integers far out of range,
    floats NaN, booleans flipped)."""
    import h5py

    with h5py.File(path, "r+") as h5:
        names = []
        h5.visititems(lambda n, obj: names.append(n) if isinstance(obj, h5py.Dataset) and obj.dtype.kind in "iufb"
                      and obj.size else None)
        ds = h5[names[0]]
        ds[...] = ~ds[()] if ds.dtype.kind == "b" else 10**6 if ds.dtype.kind in "iu" else np.nan


def _edit_log(path: Path) -> None:
    text = path.read_text()
    path.write_text(text.replace('"success": true', '"success": false', 1))


@pytest.mark.parametrize("name,edit", [
    ("pairs.txt", lambda p: p.write_bytes(b"")),  # issue 28 item 2: 'All 0 pairs already in matches.h5'
    ("matches.h5", _edit_h5),  # item 3: indices out of range gave recall 0
    ("lifted.h5", _edit_h5),
    ("features.h5", _edit_h5),
    ("points_lines/logs.jsonl", _edit_log),
], ids=["pairs-emptied", "matches", "lifted", "features", "logs"])
def test_a_derived_file_changed_after_it_was_written_is_named_and_redone(data, ref, tmp_path, name, edit):
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    edit(out / "room" / name)
    rerun = run_pipeline(data, out)
    check_ok(rerun)
    assert f"{name} was changed after it was written" in rerun.stderr
    assert_same(out, ref)


def test_localize_refuses_match_indices_out_of_range_naming_file_and_pair(data, ref, tmp_path):
    """Issue 28 item 3 from files: a matches file without a record whose indices exceed the
    database image's keypoints is refused, not read as 'no match'."""
    import h5py

    from gluestick_loc.config import load_config, to_dict
    from gluestick_loc.stages import localize
    from gluestick_loc.datasets.scene import sevenscenes_scene
    from gluestick_loc.pipeline import variant_localize_conf

    room = ref / "room"
    matches = tmp_path / "matches.h5"
    shutil.copyfile(room / "matches.h5", matches)
    with h5py.File(matches, "r+") as h5:
        for q in h5:
            for db in h5[q]:
                h5[q][db]["matches0"][...] = 10**6
    conf = load_config("localization/sevenscenes", ARGS, kind="localization")
    scene = sevenscenes_scene(data, "room", to_dict(conf.dataset), conf.evaluation.thresholds)
    with pytest.raises(localize.CorruptInputError, match=r"matches\.h5: pair \(seq-.*matches0\[0\] = 1000000"):
        localize.main(variant_localize_conf(conf, conf.variants.points_lines), scene, room / "pairs.txt",
                      room / "features.h5", matches, room / "lifted.h5", tmp_path / "loc")


def test_kill_before_the_first_log_append_keeps_every_figure(data, ref, tmp_path):
    """Issue 28 item 5: figures were counted on disk, but the first was drawn before its query
    was journaled: the rerun after that kill drew one figure of two."""
    assert len(list((ref / "room" / "points_lines" / "figures").glob("*.png"))) == 2
    out = start_from(ref, tmp_path / "out", "localize")
    killed_then_rerun(data, out, ["--kind", "*/points_lines/logs.jsonl", "--at", "1", "--mode", "kill"])
    assert_same(out, ref)
