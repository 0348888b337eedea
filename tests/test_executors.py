"""Executors: the local loop, Dask (a real LocalCluster of 2 worker processes) and shards.

Runs extract and match on tiny drawn images with the weight-free configuration, so a whole
stage takes a second or two.
"""

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from gluestick_loc import executors
from gluestick_loc.stages import extract, match
from gluestick_loc.config import load_config
from gluestick_loc.stages import lift as lift_db
from gluestick_loc.executors import ExecutorConfig, SchedulerError, select_shard
from gluestick_loc.utils.h5 import H5Store, ShardError, list_entries
from gluestick_loc.utils.lock import LockedError

ROOT = Path(__file__).resolve().parent.parent
CONF = load_config("weightfree")


def draw_image(seed: int, w: int = 192, h: int = 144) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.uint8), (0, 0), 1.5)
    for _ in range(6):
        x0, y0 = int(rng.integers(0, w - 40)), int(rng.integers(0, h - 30))
        cv2.rectangle(img, (x0, y0), (x0 + int(rng.integers(20, 40)), y0 + int(rng.integers(15, 30))),
                      int(rng.integers(0, 255)), -1)
    return img


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    root = tmp_path_factory.mktemp("drawn")
    for i in range(12):
        sub = root / ("db" if i < 8 else "query")
        sub.mkdir(exist_ok=True)
        cv2.imwrite(str(sub / f"im{i:02d}.png"), draw_image(i))
    return root


@pytest.fixture(scope="module")
def pairs_file(images, tmp_path_factory):
    names = extract.list_images(images)
    path = tmp_path_factory.mktemp("pairs") / "pairs.txt"
    path.write_text("".join(f"{q} {d}\n" for q in names[8:] for d in names[:8]))
    return path


@pytest.fixture(scope="module")
def reference(images, pairs_file, tmp_path_factory):
    """Features and matches of an undisturbed local run."""
    out = tmp_path_factory.mktemp("ref")
    feats = extract.main(CONF, images, out / "features.h5")
    return feats, match.main(CONF, pairs_file, feats, out / "matches.h5")


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  scheduler_kwargs=executors.FREE_HTTP_PORT, silence_logs=40) as c:
        # the very client the stages use (one client per process: two would share futures' events)
        client = executors.get_client(ExecutorConfig.make({"scheduler": c.scheduler_address}))
        client.wait_for_workers(2, timeout=120)
        yield c, client
        executors.shutdown()


@pytest.fixture()
def cluster_to_kill():
    """A cluster of its own for a test that kills one of its workers: the tests after it need
    not wait for the nanny to restart that worker."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  scheduler_kwargs=executors.FREE_HTTP_PORT, silence_logs=40) as c:
        conf = ExecutorConfig.make({"scheduler": c.scheduler_address})
        client = executors.get_client(conf)
        client.wait_for_workers(2, timeout=120)
        yield c, client
        executors.disconnect(conf)


def read_all(path):
    with h5py.File(path, "r") as h5:
        return {n: {k: h5[n][k][()] for k in h5[n]} for n in list_entries(h5)}


def assert_same(a_path, b_path, rtol=0.0):
    a, b = read_all(a_path), read_all(b_path)
    assert sorted(a) == sorted(b)
    for name in a:
        assert sorted(a[name]) == sorted(b[name]), name
        for k in a[name]:
            if rtol and a[name][k].dtype.kind == "f":
                np.testing.assert_allclose(a[name][k], b[name][k], rtol=rtol, atol=1e-5, err_msg=f"{name}/{k}")
            else:
                np.testing.assert_array_equal(a[name][k], b[name][k], err_msg=f"{name}/{k}")


# ----------------------------------------------------------------------------- shards


def test_shards_are_disjoint_deterministic_and_cover_everything():
    units = [f"db/{i:04d}.jpg" for i in range(200)]
    slices = [select_shard(units, f"{i}/3") for i in range(3)]
    assert sorted(sum(slices, [])) == sorted(units)
    assert all(30 < len(s) < 100 for s in slices)  # roughly even
    assert select_shard(list(reversed(units)), "1/3") == list(reversed(slices[1]))  # order-independent
    for bad in ("3/3", "-1/2", "0/0", "1", "a/b"):
        with pytest.raises(ShardError):
            ExecutorConfig.make({"shard": bad})


def test_shards_leave_parts_and_a_final_run_merges(images, pairs_file, reference, tmp_path):
    feats = tmp_path / "features.h5"
    for i in range(3):
        extract.main(CONF, images, feats, executor={"shard": f"{i}/3"})
        assert not feats.exists()  # a shard never merges
    parts = feats.with_name("features.h5.parts")
    assert len(list(parts.glob("part-*.h5"))) >= 3
    with pytest.raises(ShardError, match="N=3"):
        extract.main(CONF, images, feats, executor={"shard": "0/2"})
    extract.main(CONF, images, feats)  # nothing left to compute: merges
    assert not parts.exists()
    assert_same(feats, reference[0])

    m = tmp_path / "matches.h5"
    match.main(CONF, pairs_file, feats, m, executor={"shard": "1/2"})
    with H5Store(m) as store:  # the unsharded run sees what shard 1 did and does the rest
        done = set(store.names)
    assert 0 < len(done) < 32
    match.main(CONF, pairs_file, feats, m)
    assert_same(m, reference[1])


# ----------------------------------------------------------------------------- locks


def test_second_writer_is_refused_naming_the_lock(images, tmp_path):
    out = tmp_path / "features.h5"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom gluestick_loc.utils.h5 import H5Store\n"
         f"s = H5Store({str(out)!r})\nprint('ready', flush=True)\ntime.sleep(60)\n"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(LockedError, match="features.h5.lock"):
            extract.main(CONF, images, out)
        assert not out.exists() and not out.with_name("features.h5.parts").exists()
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    extract.main(CONF, images, out, image_list=["db/im00.png"])  # a killed holder frees the lock
    assert out.exists() and not out.with_name("features.h5.lock").exists()


def test_merge_waits_for_running_shards(tmp_path):
    out = tmp_path / "f.h5"
    shard = H5Store(out, shard="0/2")
    shard.write("a", {"x": np.zeros(2)})
    with pytest.raises(LockedError, match="shard-0-of-2.lock"):
        H5Store(out)
    shard.close()
    with H5Store(out) as store:
        assert "a" in store
    with h5py.File(out) as h5:
        assert list_entries(h5) == ["a"]


# ----------------------------------------------------------------------------- Dask


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_fails_fast_and_writes_nothing(images, tmp_path):
    pytest.importorskip("distributed")
    out = tmp_path / "out" / "features.h5"
    t0 = time.time()
    with pytest.raises(SchedulerError, match=r"No Dask scheduler answers at 'tcp://127.0.0.1:\d+'"):
        extract.main(CONF, images, out, executor={"scheduler": f"tcp://127.0.0.1:{_free_port()}",
                                                  "connect_timeout": 2})
    assert time.time() - t0 < 15
    assert not (tmp_path / "out").exists()


def test_dask_run_equals_the_local_run(cluster, images, pairs_file, reference, tmp_path):
    ex = {"scheduler": cluster[0].scheduler_address, "chunk_size": 3}
    feats = extract.main(CONF, images, tmp_path / "features.h5", executor=ex)
    assert_same(feats, reference[0], rtol=1e-5)  # workers run 1 torch thread: float rounding may differ
    matches = match.main(CONF, pairs_file, reference[0], tmp_path / "matches.h5", executor=ex)
    assert_same(matches, reference[1], rtol=1e-5)

    def plane(name):  # a closure: Dask ships it by value, as it does a dataset's geometry loader
        K = np.array([[150.0, 0, 96], [0, 150, 72], [0, 0, 1]])
        return {"depth": np.full((144, 192), 2.0 + int(name[-6:-4]) / 10), "K": K, "world_from_cam": np.eye(4)}

    db = [n for n in extract.list_images(images) if n.startswith("db/")]
    local = lift_db.main(reference[0], tmp_path / "lifted_local.h5", db, plane)
    dask = lift_db.main(reference[0], tmp_path / "lifted_dask.h5", db, plane, executor=ex)
    assert local == dask and local["points_lifted"] > 0
    assert_same(tmp_path / "lifted_dask.h5", tmp_path / "lifted_local.h5")


def _kill_one_worker_when(pid: int, parts: Path, delay: float, killed: list):
    t0 = time.time()
    while time.time() - t0 < 60 and not (parts.is_dir() and any(parts.glob("part-*.h5"))):
        time.sleep(0.01)
    time.sleep(delay)
    os.kill(pid, signal.SIGKILL)
    killed.append(pid)


@pytest.mark.parametrize("stage", ["extract", "match"])
def test_worker_killed_mid_run_changes_nothing(cluster_to_kill, images, pairs_file, reference, tmp_path, stage):
    c, client = cluster_to_kill
    ex = {"scheduler": c.scheduler_address, "chunk_size": 1}
    undisturbed = tmp_path / "undisturbed.h5"
    out = tmp_path / "disturbed.h5"
    run = ((lambda path: extract.main(CONF, images, path, executor=ex)) if stage == "extract" else
           (lambda path: match.main(CONF, pairs_file, reference[0], path, executor=ex)))
    run(undisturbed)
    killed: list = []
    pid = max(client.run(os.getpid).values())  # asked here: a Dask client is not for other threads
    killer = threading.Thread(target=_kill_one_worker_when,
                              args=(pid, out.with_name(out.name + ".parts"), 0.05, killed))
    killer.start()
    run(out)
    killer.join()
    assert killed, "no worker was killed"
    assert_same(out, undisturbed)


def test_imap_returns_small_results_locally_and_on_dask(cluster):
    def work(units):  # e.g. localization: a log entry per query
        for u in units:
            yield u, {"name": u, "pid": os.getpid()}

    units = [f"query/{i}.jpg" for i in range(7)]
    local = dict(executors.imap(work, units))
    stats = executors.RunStats()
    dask = dict(executors.imap(work, units, ExecutorConfig.make({"scheduler": cluster[0].scheduler_address,
                                                                 "chunk_size": 3}), stats=stats))
    assert sorted(local) == sorted(dask) == units
    assert {v["pid"] for v in local.values()} == {os.getpid()}
    assert os.getpid() not in {v["pid"] for v in dask.values()} and stats.units == 7


# ----------------------------------------------------------------------------- localization


LOC_ARGS = ["features=weightfree", "extractor.max_num_keypoints=512", "retrieval.num_pairs=3",
            "figures.num_queries=0", "variants={points_lines: {method: hybrid}}"]


def _without_timings(path: Path) -> list[dict]:
    import json

    entries = [json.loads(line) for line in path.read_text().splitlines()]
    return [{k: v for k, v in e.items() if not k.startswith("time_")} for e in entries]


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A small synthetic 7-Scenes room and its undisturbed local pipeline run."""
    from gluestick_loc.datasets import synthetic
    from gluestick_loc.datasets.scene import sevenscenes_scene
    from gluestick_loc import pipeline
    from gluestick_loc.config import load_config, to_dict

    data = tmp_path_factory.mktemp("room_data")
    synthetic.generate("7scenes", "room", data, seed=0, num_db=8, num_query=6, scale=0.5)
    conf = load_config("localization/sevenscenes", LOC_ARGS, kind="localization")
    scene = sevenscenes_scene(data, "room", to_dict(conf.dataset), conf.evaluation.thresholds)
    out = tmp_path_factory.mktemp("room_ref")
    pipeline.run_scene(scene, conf, out)
    return data, conf, scene, out


def _localize(room, outdir: Path, executor=None):
    from gluestick_loc.stages import localize
    from gluestick_loc.pipeline import variant_localize_conf

    _, conf, scene, ref = room
    return localize.main(variant_localize_conf(conf, conf.variants.points_lines), scene, ref / "pairs.txt",
                         ref / "features.h5", ref / "matches.h5", ref / "lifted.h5", outdir, executor=executor)


def test_localize_on_dask_equals_the_local_run(cluster, room):
    ref = room[3] / "points_lines"
    out = room[3].parent / "loc_dask"
    metrics = _localize(room, out, {"scheduler": cluster[0].scheduler_address, "chunk_size": 2})
    assert metrics["num_queries"] == 6
    assert (out / "results.txt").read_bytes() == (ref / "results.txt").read_bytes()
    assert _without_timings(out / "logs.jsonl") == _without_timings(ref / "logs.jsonl")  # query order
    assert (out / "results.txt_logs.pkl").is_file() and not (out / "logs.jsonl.parts").exists()


def test_localize_shards_leave_journals_and_a_final_run_merges(room, tmp_path):
    from gluestick_loc.utils.lock import FileLock

    ref = room[3] / "points_lines"
    out = tmp_path / "loc"
    assert _localize(room, out, {"shard": "0/2"}) is None
    assert not (out / "results.txt").exists() and (out / "logs.jsonl.parts" / "shard-0-of-2.jsonl").is_file()
    with pytest.raises(ShardError, match="N=2"):
        _localize(room, out, {"shard": "1/3"})
    with FileLock(out / "logs.jsonl.lock"):  # a run writing the same output right now
        with pytest.raises(LockedError, match="logs.jsonl"):
            _localize(room, out, {"shard": "1/2"})
    assert _localize(room, out, {"shard": "1/2"}) is None
    done = sum(len(_without_timings(p)) for p in (out / "logs.jsonl.parts").glob("shard-*.jsonl"))
    assert done == 6  # the two slices cover the queries once
    metrics = _localize(room, out)  # merges; localizes nothing more
    assert metrics["num_queries"] == 6 and not (out / "logs.jsonl.parts").exists()
    assert (out / "results.txt").read_bytes() == (ref / "results.txt").read_bytes()
    assert _without_timings(out / "logs.jsonl") == _without_timings(ref / "logs.jsonl")


def _kill_when_file_appears(pid: int, folder: Path, pattern: str, killed: list):
    t0 = time.time()
    while time.time() - t0 < 60 and not (folder.is_dir() and any(folder.glob(pattern))):
        time.sleep(0.005)
    os.kill(pid, signal.SIGKILL)
    killed.append(pid)


def test_worker_killed_during_localization_changes_nothing(cluster_to_kill, room):
    c, client = cluster_to_kill
    ref = room[3] / "points_lines"
    out = room[3].parent / "loc_killed"
    killed: list = []
    pid = max(client.run(os.getpid).values())
    killer = threading.Thread(target=_kill_when_file_appears, args=(pid, out / "hloc_loc", "*/*.pkl", killed))
    killer.start()
    _localize(room, out, {"scheduler": c.scheduler_address, "chunk_size": 1})
    killer.join()
    assert killed, "no worker was killed"
    assert (out / "results.txt").read_bytes() == (ref / "results.txt").read_bytes()
    assert _without_timings(out / "logs.jsonl") == _without_timings(ref / "logs.jsonl")


def test_pipeline_as_a_job_array_one_stage_at_a_time(room, tmp_path):
    """What a SLURM array does: for each stage, 2 shards then the merging run (``until``)."""
    from gluestick_loc import pipeline
    from gluestick_loc.config import load_config

    _, conf, scene, ref = room
    out = tmp_path / "array"
    for stage in pipeline.STAGES:
        for i in range(2):
            sharded = load_config("localization/sevenscenes", LOC_ARGS + [f"executor.shard={i}/2"], kind="localization")
            assert pipeline.run_scene(scene, sharded, out, until=stage) == {}
        merged = pipeline.run_scene(scene, conf, out, until=stage)
    assert merged["points_lines"]["num_queries"] == 6
    for name in ("pairs.txt", "points_lines/results.txt"):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name
    assert_same(out / "features.h5", ref / "features.h5")
    assert_same(out / "matches.h5", ref / "matches.h5")
    assert not list(out.rglob("*.parts"))


def test_inloc_localization_on_dask_equals_the_local_run(cluster, tmp_path):
    """InLoc's query cameras come from each query's image (EXIF, size): the closure travels to the
    workers and gives the same poses there."""
    from gluestick_loc import pipeline
    from gluestick_loc.config import load_config, to_dict
    from gluestick_loc.datasets import synthetic
    from gluestick_loc.stages import localize
    from gluestick_loc.datasets.scene import inloc_scene

    root = synthetic.generate("inloc", "room", tmp_path / "inloc", seed=0, num_db=12, num_query=3, scale=0.5)
    conf = load_config("localization/inloc", ["features=weightfree", "extractor.max_num_keypoints=512",
                                              "retrieval.num_pairs=6", "figures.num_queries=0",
                                              "variants={points_lines: {method: hybrid}}"], kind="localization")
    scene = inloc_scene(root, None, None, conf.evaluation.thresholds)
    out = tmp_path / "out"
    local = pipeline.run_scene(scene, conf, out)["points_lines"]
    lconf = pipeline.variant_localize_conf(conf, conf.variants.points_lines)
    dask = localize.main(lconf, scene, out / "pairs.txt", out / "features.h5", out / "matches.h5", out / "lifted.h5",
                         tmp_path / "dask", executor={"scheduler": cluster[0].scheduler_address, "chunk_size": 1})
    assert dask["num_queries"] == local["num_queries"] == 3 and local["num_failed"] < 3  # some poses to compare
    assert (tmp_path / "dask" / "results.txt").read_bytes() == (out / "points_lines" / "results.txt").read_bytes()


def test_workers_beyond_the_cpus_are_capped_with_a_warning(caplog):
    """Issue 28 item 6: --workers 100000 started to spawn 100 000 processes."""
    import logging

    with caplog.at_level(logging.WARNING, logger="gluestick_loc.executors"):
        conf = executors.ExecutorConfig.make({"kind": "dask", "workers": 100_000})
    assert conf.workers == executors.max_workers() >= 1
    assert "100000" in caplog.text and "cap" in caplog.text
    caplog.clear()
    assert executors.ExecutorConfig.make({"kind": "dask", "workers": 1}).workers == 1 and not caplog.text
    # an existing cluster has its own machines: not capped here
    assert executors.ExecutorConfig.make({"scheduler": "tcp://10.0.0.5:8786", "workers": 64}).workers == 64
    assert executors.memory_per_worker(2) * 2 <= executors.memory_per_worker(1) + 1
