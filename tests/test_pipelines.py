"""End-to-end runs of the localization pipelines on generated miniature datasets.

Each dataset is tiny (half-size frames, a few queries) so that extraction, matching, lifting
and localization of all tests take well under two minutes on two cores.
"""

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from omegaconf import OmegaConf
import scipy.io

from gluestick_loc.datasets import inloc, synthetic
from gluestick_loc.datasets.pairs import parse_pairs, write_pairs
from gluestick_loc.localization.results import read_hloc_logs, read_results
from gluestick_loc.datasets.scene import cutout_pose
from gluestick_loc.pipelines import inloc as inloc_pipeline
from gluestick_loc.pipelines import run as batch
from gluestick_loc.pipelines import sevenscenes

FAST = ["retrieval.num_pairs=4", "figures.num_queries=1"]


@pytest.fixture(scope="module")
def mini7(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data7")
    synthetic.generate("7scenes", "room", root, seed=0, num_db=30, num_query=4, scale=0.5)
    return root


@pytest.fixture(scope="module")
def run7(mini7, tmp_path_factory) -> Path:
    """One run of the 7-Scenes entry point, through its command line."""
    out = tmp_path_factory.mktemp("batch") / "mini7"
    sevenscenes.main(["--dataset", str(mini7), "--outputs", str(out), *FAST])
    return out


def test_sevenscenes_writes_hloc_results_logs_metrics_and_figures(mini7, run7):
    scene = run7 / "room"
    queries = [f"seq-0{s}/frame-00000{i}.color.png" for s in (3, 4) for i in (0, 1)]
    for variant in ("points_lines", "points_colmap"):
        results = read_results(scene / variant / "results.txt")
        assert list(results) == queries  # complete, hloc names, query order
        logs = [json.loads(ln) for ln in (scene / variant / "logs.jsonl").read_text().splitlines()]
        assert [e["name"] for e in logs] == queries
        metrics = json.loads((scene / variant / "metrics.json").read_text())
        assert metrics["num_queries"] == 4 and "5cm_5deg" in metrics["recall"]
        hloc_logs = read_hloc_logs(scene / variant / "results.txt")  # what hloc's visualize_loc reads
        assert list(hloc_logs["loc"]) == queries
        for e in hloc_logs["loc"].values():
            n = len(e["keypoints_query"])
            assert e["keypoints_db"].shape == (n, 2) and e["PnP_ret"]["inlier_mask"].shape == (n,)
            assert e["indices_db"].shape == (n,) and (e["indices_db"] < len(e["db"])).all()
    hybrid = json.loads((scene / "points_lines" / "metrics.json").read_text())
    assert hybrid["recall"]["5cm_5deg"] >= 0.5
    assert hybrid["mean_inliers_lines"] > 0
    assert len(list((scene / "points_lines" / "figures").glob("*.png"))) == 1
    assert "| 7scenes/room | points+lines" in (run7 / "summary.md").read_text()
    stats = json.loads((scene / "lift_stats.json").read_text())
    assert stats["points_lifted"] > 0 and stats["num_failed_images"] == 0
    assert "7scenes/room" in (scene / "report.html").read_text()  # the run's report (tests/test_report.py)


def test_rerun_skips_finished_work(mini7, run7):
    scene = run7 / "room"
    files = [scene / n for n in ("features.h5", "matches.h5", "lifted.h5", "pairs.txt", "points_lines/logs.jsonl")]
    before = [f.stat().st_mtime_ns for f in files]
    sevenscenes.run(mini7, run7, overrides=FAST)
    assert [f.stat().st_mtime_ns for f in files] == before
    # Changed lifting settings: lifting and localization are redone, extraction and matching kept.
    sevenscenes.run(mini7, run7, overrides=FAST + ["lift_db.line_fill_px=0"], variants=["points_lines"])
    after = [f.stat().st_mtime_ns for f in files]
    assert after[:2] == before[:2] and after[2] != before[2] and after[4] != before[4]
    sevenscenes.run(mini7, run7, overrides=FAST)  # back to the settings the other tests expect


def test_bad_input_is_reported_and_the_run_goes_on(mini7, run7, tmp_path, caplog):
    data = tmp_path / "data"
    shutil.copytree(mini7, data)
    room = data / "room"
    (room / "seq-01/frame-000001.depth.png").unlink()  # missing depth
    small = np.zeros((10, 10), np.uint16) + 1000
    cv2.imwrite(str(room / "seq-01/frame-000002.depth.png"), small)  # mis-sized depth
    cv2.imwrite(str(room / "seq-01/frame-000003.depth.png"), np.zeros((240, 320), np.uint16))  # all invalid
    (room / "seq-01/frame-000004.pose.txt").write_text("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    (room / "seq-01/frame-000005.pose.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")  # not rigid
    blank = "seq-03/frame-000000.color.png"
    cv2.imwrite(str(room / blank), np.full((240, 320, 3), 127, np.uint8))  # a query without matches
    (room / "seq-04/frame-000001.pose.txt").write_text("nan\n")  # query ground truth unusable
    pairs = parse_pairs(run7 / "room" / "pairs.txt") + [("seq-04/frame-000000.color.png", "seq-09/frame-000000.color.png")]
    pairs_file = write_pairs(tmp_path / "pairs.txt", pairs)

    with caplog.at_level(logging.WARNING):
        out = tmp_path / "out"
        res = sevenscenes.run(data, out, pairs=str(pairs_file), overrides=FAST, variants=["points_lines"])
    text = caplog.text
    for needle in ("frame-000001.depth.png", "frame-000002.depth.png", "frame-000003.depth.png",
                   "frame-000004.pose.txt", "frame-000005.pose.txt", "seq-09/frame-000000.color.png",
                   "seq-04/frame-000001.pose.txt"):
        assert needle in text, needle
    metrics = res["7scenes/room"]["points_lines"]
    assert blank in metrics["failures"]
    assert metrics["num_queries"] == 4
    assert metrics["per_query"][blank] == [float("inf")] * 2
    assert "seq-04/frame-000001.color.png" not in metrics["per_query"]  # no usable ground truth
    assert len(read_results(out / "room" / "points_lines" / "results.txt")) == 4  # fallback keeps it complete
    log = {json.loads(ln)["name"]: json.loads(ln) for ln in (out / "room/points_lines/logs.jsonl").read_text().splitlines()}
    assert not log[blank]["success"] and log[blank]["reason"]
    stats = json.loads((out / "room" / "lift_stats.json").read_text())
    assert stats["num_failed_images"] >= 4


def test_batch_runs_variants_and_writes_the_summary(mini7, run7, tmp_path):
    """The batch reuses the 7-Scenes run's features and matches (same output folder). Its own
    ``overrides`` go to every entry, before the entry's."""
    conf = tmp_path / "batch.yaml"
    conf.write_text(f"""
outputs: {run7.parent}
overrides: [{FAST[0]}, figures.num_queries=0]
variants:
  points_lines: {{label: points+lines, method: hybrid}}
  points: {{label: points only, method: hybrid, use_lines: false}}
  lines: {{label: lines only, method: hybrid, use_points: false}}
datasets:
  - name: {run7.name}
    type: sevenscenes
    path: {mini7}
    scenes: [room]
    overrides: [{FAST[1]}]
""")
    batch.main(["--config", str(conf)])
    saved = OmegaConf.load(run7 / "room" / "config.yaml")
    assert saved.retrieval.num_pairs == 4 and saved.figures.num_queries == 1  # the entry's last
    summary = json.loads((run7.parent / "summary.json").read_text())
    assert [(r["task"], r["variant"]) for r in summary] == [
        (f"{run7.name}/room", v) for v in ("points_lines", "points", "lines")]
    lines_only = [json.loads(ln) for ln in (run7 / "room/lines/logs.jsonl").read_text().splitlines()]
    assert all(e["num_points"] == 0 for e in lines_only)
    assert "lines only" in (run7.parent / "summary.md").read_text()
    assert f'href="{run7.name}/room/report.html"' in (run7.parent / "index.html").read_text()


def test_inloc_pipeline_with_given_pairs(tmp_path, caplog):
    root = synthetic.generate("inloc", "room", tmp_path / "inloc", seed=0, num_db=12, num_query=3, scale=0.5)
    queries = sorted(p.relative_to(root).as_posix() for p in (root / "query/iphone7").glob("*.JPG"))
    cutouts = sorted(p.relative_to(root).as_posix() for p in (root / "database/cutouts").rglob("*.jpg"))
    pairs = [(q, c) for q in queries for c in cutouts[::2]] + [(queries[0], "database/cutouts/DUC1/009/DUC_cutout_009_0_0.jpg")]
    pairs_file = write_pairs(tmp_path / "pairs-query-netvlad.txt", pairs)
    broken = cutouts[2]
    scipy.io.savemat(root / f"{broken}.mat", {"XYZ": np.zeros((2, 2, 3))})  # a .mat without XYZcut
    with caplog.at_level(logging.WARNING):
        inloc_pipeline.main(["--dataset", str(root), "--outputs", str(tmp_path / "out"), "--pairs", str(pairs_file),
                             "--variants", "points_lines", "figures.num_queries=0"])
    assert "DUC_cutout_009_0_0.jpg" in caplog.text
    assert f"{broken}.mat has no 'XYZcut'" in caplog.text
    results = read_results(tmp_path / "out/points_lines/results.txt")
    assert list(results) == [Path(q).name for q in queries]  # hloc's InLoc names: basenames
    metrics = json.loads((tmp_path / "out/points_lines/metrics.json").read_text())
    assert set(metrics["recall"]) == {"0.25m_10deg", "0.5m_10deg", "1m_10deg"}
    assert metrics["recall"]["1m_10deg"] >= 1 / 3
    info = json.loads((tmp_path / "out/scene.json").read_text())  # the report's cameras: scan positions
    assert info["db_cameras"] and all(set(c) == {"center"} for c in info["db_cameras"].values())
    assert (tmp_path / "out/report.html").is_file()


def test_inloc_fallback_pose_of_a_cutout_comes_from_its_xyzcut(tmp_path):
    root = synthetic.generate("inloc", "room", tmp_path, seed=1, num_db=2, num_query=1, scale=0.25)
    cutout = sorted(p.relative_to(root).as_posix() for p in (root / "database/cutouts").rglob("*.jpg"))[0]
    P = inloc.read_alignment(inloc.alignment_path(root, cutout))
    pose = cutout_pose(root, cutout)
    np.testing.assert_allclose(pose.center, P[:3, 3], atol=1e-3)  # the scanner sits at the scan origin


def test_sevenscenes_with_rendered_depth_sfm_poses_and_a_query_list(mini7, run7, tmp_path):
    """The real 7-Scenes setup of hloc/LIMAP: depth from a rendered-depth folder, poses from a
    COLMAP model, queries from list_test.txt; the frames' own depth and pose files are gone."""
    data = tmp_path / "data"
    shutil.copytree(mini7, data)
    room = data / "room"
    from gluestick_loc.datasets import sevenscenes as ss
    from gluestick_loc.utils.geometry import Pose

    frames = ss.list_frames(room)
    images, depth_dir = [], tmp_path / "depth" / "7scenes_room"
    for i, name in enumerate(frames):
        p = Pose.from_world_from_cam(ss.read_pose(ss.pose_path(room, name)))
        images.append(f"{i + 1} {' '.join(f'{v:.17g}' for v in (*p.q, *p.t))} 1 {name}\n\n")
        if name.startswith(("seq-01", "seq-02")):
            target = ss.rendered_depth_path(depth_dir, name)
            target.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(target), cv2.imread(str(ss.depth_path(room, name)), cv2.IMREAD_ANYDEPTH))
        ss.depth_path(room, name).unlink()
        ss.pose_path(room, name).unlink()
    model = tmp_path / "sfm" / "room" / "triangulated"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("1 PINHOLE 320 240 262.5 262.5 160 120\n")
    (model / "images.txt").write_text("".join(images))
    (model / "points3D.txt").write_text("")
    (tmp_path / "sfm" / "room" / "list_test.txt").write_text("seq-03/frame-000000.color.png\nseq-04/frame-000001.color.png\n")
    out = tmp_path / "out"
    shutil.copytree(run7 / "room", out / "room")  # features and matches of the same images
    overrides = FAST + [f"dataset.depth_dir={tmp_path}/depth/7scenes_{{scene}}",
                        f"dataset.sfm_model={tmp_path}/sfm/{{scene}}/triangulated",
                        f"dataset.test_list={tmp_path}/sfm/{{scene}}/list_test.txt"]
    res = sevenscenes.run(data, out, overrides=overrides, variants=["points_lines"])
    metrics = res["7scenes/room"]["points_lines"]
    assert metrics["num_queries"] == 2 and metrics["num_evaluated"] == 2
    assert metrics["recall"]["5cm_5deg"] >= 0.5
    stats = json.loads((out / "room" / "lift_stats.json").read_text())
    assert stats["num_failed_images"] == 0 and stats["points_lifted"] > 0


def test_cli_shard_of_one_stage_leaves_parts_and_a_bad_shard_is_one_line(mini7, tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    base = [sys.executable, "-m", "pipelines.sevenscenes", "--dataset", str(mini7), "--outputs", str(tmp_path),
            "features=weightfree", *FAST]
    ok = subprocess.run(base + ["--until", "extract", "--shard", "1/3"], capture_output=True, text=True, cwd=root,
                        timeout=600)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert list((tmp_path / "room" / "features.h5.parts").glob("part-*.h5")) and not (tmp_path / "room" / "features.h5").exists()
    bad = subprocess.run(base + ["--until", "extract", "--shard", "3/3"], capture_output=True, text=True, cwd=root,
                         timeout=600)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "out of range" in bad.stderr.strip().splitlines()[-1]
    early = subprocess.run(base + ["--until", "match", "--shard", "1/3"], capture_output=True, text=True, cwd=root,
                           timeout=600)  # the next stage's shard before extract's shards were merged
    assert early.returncode == 2 and "Traceback" not in early.stderr
    last = early.stderr.strip().splitlines()[-1]
    assert "features.h5 is not merged yet" in last and "--until extract without --shard" in last


def test_cli_unreachable_scheduler_fails_fast_and_writes_nothing(mini7, tmp_path):
    import socket
    import subprocess
    import sys

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run([sys.executable, "-m", "pipelines.sevenscenes", "--dataset", str(mini7), "--outputs",
                           str(tmp_path / "out"), "features=weightfree", "executor.connect_timeout=2",
                           "--scheduler", f"tcp://127.0.0.1:{port}"], capture_output=True, text=True, cwd=root,
                          timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "No Dask scheduler answers" in proc.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "out").exists()


def test_demo_regenerates_a_scene_a_stopped_run_left_half_generated(tmp_path, monkeypatch):
    """``make demo`` keeps a generated stairs scene, but one a stopped generation left behind
    (its INCOMPLETE marker, split files already written) is removed and generated again."""
    from gluestick_loc.pipelines import demo

    calls = []

    def generate(layout, scene, out_dir, **kw):  # records what the demo asks for (a real one takes ~20 s)
        calls.append((layout, scene, kw.get("seed")))
        shutil.rmtree(Path(out_dir) / scene, ignore_errors=True)  # as generate() replaces an earlier one
        (Path(out_dir) / scene).mkdir(parents=True)
        (Path(out_dir) / scene / "TestSplit.txt").write_text("sequence3\n")

    monkeypatch.setattr(synthetic, "generate", generate)
    scene = tmp_path / "data" / "7scenes" / "stairs"
    scene.mkdir(parents=True)
    (scene / "TestSplit.txt").write_text("sequence3\n")
    (scene / synthetic.INCOMPLETE).write_text("generation started, not finished\n")
    assert demo.demo_data(tmp_path) == tmp_path / "data" / "7scenes"
    assert calls == [("7scenes", "stairs", 0)]
    assert demo.demo_data(tmp_path) == tmp_path / "data" / "7scenes" and len(calls) == 1  # finished: kept


def test_localization_benchmark_times_queries_against_a_built_database(mini7, run7):
    """benchmark --localization's core on a built scene: every step timed, the queries localized,
    the top-k pairs matched two at a time as the scene config says, or one at a time when asked;
    with --compare-adaptive each query also with the adaptive matcher, its pairs' blocks reported."""
    from gluestick_loc.benchmarks import speed as benchmark

    two = benchmark.time_localization(run7 / "room", mini7 / "room", num_queries=2)
    one = benchmark.time_localization(run7 / "room", mini7 / "room", num_queries=2, pair_threads=1)
    assert (two["pair_threads"], one["pair_threads"]) == (2, 1)
    for r in (two, one):
        (m,) = r["matchers"].values()
        assert set(m["median_ms"]) == {"extract", "read_db", "match", "gather", "pose", "total"}
        assert all(v > 0 for k, v in m["median_ms"].items() if k != "gather")
        assert len(m["queries"]) == 2 and all(q["num_db"] == 4 for q in m["queries"])
        assert r["peak_mem_mb"] is None or r["peak_mem_mb"] > 0
    # the same matches either way, so the same queries localize
    runs = [next(iter(r["matchers"].values()))["queries"] for r in (two, one)]
    assert [q["success"] for q in runs[0]] == [q["success"] for q in runs[1]]
    assert any(q["success"] for q in runs[0])
    both = benchmark.time_localization(run7 / "room", mini7 / "room", num_queries=2, compare_adaptive=True)
    assert set(both["matchers"]) == {"adaptive", "non-adaptive", "speedup"}
    pairs = [p for q in both["matchers"]["adaptive"]["queries"] for p in q["pairs"]]
    assert len(pairs) == 8 and all(1 <= p["blocks"] <= 4 and len(p["nodes_per_block"]) == p["blocks"] for p in pairs)
    assert all(q["pairs"] == [] for q in both["matchers"]["non-adaptive"]["queries"])
    summary = benchmark.adaptive_summary(both["matchers"]["adaptive"]["queries"])
    assert sum(summary["blocks_histogram"].values()) == 8
    # one padded batch of a query's pairs gives each pair its own matches (the benchmark compares)
    batched = benchmark.time_batched_pairs(run7 / "room", mini7 / "room", num_queries=1, repeats=1)
    assert batched["pairs"] == 4 and batched["identical_matches"] == 4 and batched["max_score_difference"] < 1e-4
    assert set(batched["median_ms"]) == {"one by one", "2 at a time (threads)", "one padded batch"}


def test_correspondences_are_judged_at_the_ground_truth_pose(mini7, run7, tmp_path):
    """evaluation.correspondences scores a run's gathered correspondences at the true poses: every
    query is in one class, and a localized query has at least min_inliers right ones."""
    import json

    from gluestick_loc.evaluation import correspondences

    results = correspondences.main(["--run", str(run7 / "room"), "--sevenscenes", str(mini7), "--scene", "room",
                                    "--json", str(tmp_path / "c.json")])
    (room,) = results
    assert room["queries"] == 4 and sum(room["classes"].values()) == 4
    for row in room["rows"]:
        assert row["right_points"] <= row["points"] and row["right_lines"] <= row["lines"]
        assert sum(v[0] for v in row["per_db"].values()) == row["right_points"]
        if row["class"] == "localized":
            assert row["right_points"] + row["right_lines"] >= 10
    assert json.loads((tmp_path / "c.json").read_text())["runs"][0]["classes"] == room["classes"]
    with pytest.raises(SystemExit):  # a folder that is not a run: one line, exit 2
        correspondences.main(["--run", str(tmp_path), "--sevenscenes", str(mini7), "--scene", "room"])


def test_confidence_heads_train_on_a_run_and_the_evaluation_compares_them(run7, tmp_path):
    """training.heads learns from a localization run's pairs (labels: the frozen matcher's own
    outputs); evaluation.adaptive then matches the same pairs with and without adaptivity."""
    import json

    from gluestick_loc.evaluation import adaptive as evaluation
    from gluestick_loc.models.adaptive import load_heads
    from gluestick_loc.training import heads

    out = tmp_path / "heads.pt"
    report = heads.main(["--runs", str(run7 / "room"), "--val-runs", str(run7 / "room"), "--max-pairs", "6",
                         "--steps", "30", "--out", str(out)])
    assert report["train_pairs"] == 6 and len(report["val"]) == 3  # 4 blocks: heads after the first 3
    assert json.loads(out.with_suffix(".json").read_text())["val_pairs"] == 6
    assert len(load_heads(out, 128, 4, None).heads) == 3
    result = evaluation.main(["--runs", str(run7 / "room"), "--max-pairs", "4", "--threads", "1", "--grid",
                              f"heads=\"{out}\"", "prune_threshold=0.01,1.0", "--json", str(tmp_path / "a.json")])
    never, everything = result["settings"]
    assert result["reference"]["pairs"] == 4 and never["pairs"] == 4
    assert never["cut_early"] == 0 and everything["cut_early"] == 4  # 1.0 prunes every node: no match
    assert everything["per_run"][str(run7 / "room")]["cut_early"] == 4
    assert "| non-adaptive |" in evaluation.markdown(json.loads((tmp_path / "a.json").read_text()))
