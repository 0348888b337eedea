"""Scale benchmark: the stages on synthetic InLoc databases of N cutouts, on 1 and 2 Dask workers.

    python -m gluestick_loc.benchmarks.speed --scale [--sizes 100 300 1000] [--cutout-scale 0.5]
        [--queries 10] [--pairs-per-query 10] [--speedup-sizes 100 300 1000] [--out outputs/scale]

For every N it generates (once, then reuses) an InLoc-layout database with
:func:`gluestick_loc.datasets.synthetic.generate` (36 cutouts per scan: yaw step 30 degrees at
pitches -30, 0, 30, as in InLoc; ``--cutout-scale`` times 640x480 pixels), retrieval pairs by the
known poses (the ``--pairs-per-query`` cutouts nearest in position and viewing direction to each
query), and for 1 and 2 workers of a fresh ``distributed.LocalCluster`` (one torch thread each)
times, through :mod:`gluestick_loc.executors` and the stages' own units:

* extract (seconds per image, all cutouts and queries), match (per pair), lift (per database
  image), localize (per query: the hybrid RANSAC with the InLoc config's options, its logs and
  results) -- including the merge of the parts into the output;
* peak resident memory of each worker process (``ru_maxrss``; includes torch itself);
* the speed-up of 2 workers over 1 (throughput ratio, both runs in this one invocation);
* an incremental run: the features file of all but 1 % of the images, then the last 1 % added in
  this process, timed against the full extraction of the rest.

Writes ``scale.json`` and ``scale.png`` (seconds per unit and speed-up against N) into ``--out``
and prints a Markdown table. Record the machine's load next to the figures: the speed-up of 2
workers over 1 needs two idle cores.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

import numpy as np

from .. import executors
from ..config import load_config, to_dict
from ..datasets import inloc, synthetic
from ..datasets.pairs import write_pairs
from ..stages.extract import ExtractWork
from ..stages.lift import LiftWork
from ..stages.match import MatchWork, pair_key
from ..utils.fs import atomic_write_json, atomic_write_text
from ..utils.h5 import H5Store

logger = logging.getLogger(__name__)
PITCHES = (-30, 0, 30)
STAGES = ("extract", "match", "lift", "localize")


def dataset(root: Path, num_db: int, num_query: int, scale: float, seed: int = 0) -> Path:
    """The synthetic InLoc database of ``num_db`` cutouts below ``root`` (generated when absent)."""
    m = synthetic.finished_metadata(root) or {}
    if (m.get("seed"), m.get("num_db"), m.get("num_query"), m.get("bench_scale")) == (seed, num_db, num_query, scale):
        return root
    t0 = time.time()
    synthetic.generate("inloc", "room", root, seed, num_db, num_query, scale=scale, cutout_pitches=PITCHES)
    atomic_write_json(root / "synthetic.json", {**synthetic.read_metadata(root), "bench_scale": scale})
    logger.info("Generated %d cutouts + %d queries in %s (%.0f s)", num_db, num_query, root, time.time() - t0)
    return root


def pose_pairs(root: Path, k: int) -> list[tuple[str, str]]:
    """Each query with the ``k`` cutouts nearest to its true pose (distance + viewing direction)."""
    cutouts, queries = inloc.list_cutouts(root), inloc.list_queries(root)
    gt = inloc.read_poses(root / inloc.GT_POSES_FILE)
    centres, dirs = [], []
    for name in cutouts:
        c = inloc.parse_cutout_name(name)
        T = inloc.read_alignment(inloc.alignment_path(root, name)) @ synthetic._scan_from_cutout(c.yaw, c.pitch)
        centres.append(T[:3, 3])
        dirs.append(T[:3, 2])
    centres, dirs = np.array(centres), np.array(dirs)
    pairs = []
    for q in queries:
        cam_from_world = gt[Path(q).name]
        R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        score = np.linalg.norm(centres - (-R.T @ t), axis=1) + 2.0 * (1.0 - dirs @ R[2])
        pairs += [(q, cutouts[i]) for i in np.argsort(score, kind="stable")[:k]]
    return pairs


def geometry_loader(root: Path):
    """InLoc geometry of a cutout by name (picklable: a closure over a path)."""
    root = Path(root)

    def load(name: str) -> dict:
        mat = inloc.xyz_path(root, name)
        return {"xyz": inloc.read_xyz(mat), "T": inloc.read_alignment(inloc.alignment_path(root, name)),
                "source": str(mat)}

    return load


def _stage(work, units, out: Path, ex: executors.ExecutorConfig, desc: str, key=executors.unit_key) -> dict:
    """Run ``units`` into a fresh ``out`` and merge; seconds (with the merge) and worker peak RSS."""
    with H5Store(out, overwrite=True) as store:
        t0 = time.perf_counter()
        stats = executors.run(work, executors.plan(units, store, ex, key=key), store, ex, desc=desc)
    seconds = time.perf_counter() - t0
    return {"units": len(units), "seconds": seconds, "per_unit_s": seconds / max(len(units), 1),
            "peak_rss_mb": stats.peak_rss_mb}


def _localize(root: Path, work_dir: Path, pairs: list[tuple[str, str]], ex: executors.ExecutorConfig,
              conf) -> dict:
    """The localization stage (hybrid RANSAC, the InLoc config's options) on a fresh output."""
    import shutil

    from ..stages import localize
    from ..datasets.scene import inloc_scene

    pairs_path = write_pairs(work_dir / "pairs.txt", pairs)
    lconf = load_config("localization/inloc", kind="localization").localization
    scene = inloc_scene(root, pairs_path)
    out = work_dir / "localize"
    shutil.rmtree(out, ignore_errors=True)
    stats = executors.RunStats()
    t0 = time.perf_counter()
    metrics = localize.main(to_dict(lconf), scene, pairs_path, work_dir / "features.h5", work_dir / "matches.h5",
                            work_dir / "lifted.h5", out, figures={"num_queries": 0}, executor=ex, stats=stats)
    seconds = time.perf_counter() - t0
    return {"units": len(scene.query_names), "seconds": seconds, "per_unit_s": seconds / max(len(scene.query_names), 1),
            "peak_rss_mb": stats.peak_rss_mb, "recall": metrics.get("recall")}


def run_size(n: int, workers: int, args, conf) -> dict:
    root = dataset(args.out / "data" / f"inloc-{n}", n, args.queries, args.cutout_scale)
    work_dir = args.out / "runs" / f"{n}-w{workers}"
    work_dir.mkdir(parents=True, exist_ok=True)
    images = inloc.list_cutouts(root) + inloc.list_queries(root)
    pairs = pose_pairs(root, args.pairs_per_query)
    ex = executors.ExecutorConfig.make({"kind": "dask", "workers": workers, "chunk_size": args.chunk_size})
    executors.shutdown()
    client = executors.get_client(ex)  # a fresh cluster: its workers' peak memory is this run's
    client.wait_for_workers(workers, timeout=300)
    load = os.getloadavg()
    result = {"num_db": n, "num_query": len(images) - n, "workers": workers, "loadavg_before": load}
    feats = work_dir / "features.h5"
    result["extract"] = _stage(ExtractWork(to_dict(conf.extractor), str(root)), images, feats, ex, "extract")
    mconf = {"matcher": to_dict(conf.matcher), "extractor": to_dict(conf.extractor), "rotations": 1}
    result["match"] = _stage(MatchWork(mconf, str(feats)), pairs, work_dir / "matches.h5", ex, "match", key=pair_key)
    lift = LiftWork(str(feats), geometry_loader(root), None, int((conf.get("lift_db") or {}).get("line_fill_px", 0)))
    result["lift"] = _stage(lift, inloc.list_cutouts(root), work_dir / "lifted.h5", ex, "lift db")
    result["localize"] = _localize(root, work_dir, pairs, ex, conf)
    result["loadavg_after"] = os.getloadavg()
    rss = [v for s in STAGES for v in result[s]["peak_rss_mb"].values()]
    result["peak_rss_mb_per_worker"] = max(rss) if rss else None
    executors.shutdown()
    return result


def incremental(n: int, args, conf) -> dict:
    """Full extraction of all but 1 % of the cutouts, then the remaining 1 % added (local)."""
    from ..stages import extract

    root = dataset(args.out / "data" / f"inloc-{n}", n, args.queries, args.cutout_scale)
    names = inloc.list_cutouts(root)
    extra = max(1, len(names) // 100)
    out = args.out / "runs" / f"{n}-incremental" / "features.h5"
    if out.exists():
        out.unlink()
    t0 = time.perf_counter()
    extract.main(conf, root, out, image_list=names[:-extra])
    full = time.perf_counter() - t0
    t0 = time.perf_counter()
    extract.main(conf, root, out, image_list=names)
    inc = time.perf_counter() - t0
    return {"num_db": n, "full_images": len(names) - extra, "added_images": extra, "full_s": full,
            "incremental_s": inc, "ratio": inc / full, "file_mb": out.stat().st_size / 1e6}


def _same(a: Path, b: Path) -> bool:
    import h5py

    from ..utils.h5 import list_entries

    with h5py.File(a, "r") as ha, h5py.File(b, "r") as hb:
        names = list_entries(ha)
        if sorted(names) != sorted(list_entries(hb)):
            return False
        return all(sorted(ha[n]) == sorted(hb[n]) and all(np.array_equal(ha[n][k][()], hb[n][k][()]) for k in ha[n])
                   for n in names)


def kill_trials(trials: int, args, conf, n: int = 24, seed: int = 0) -> dict:
    """Extract + match on 2 workers, one worker SIGKILLed at a random moment of extract (even
    trials) or match (odd trials); the files must equal those of an undisturbed run every time."""
    import signal
    import threading

    rng = np.random.default_rng(seed)
    root = dataset(args.out / "data" / f"inloc-{n}", n, 4, args.cutout_scale)
    images = inloc.list_cutouts(root) + inloc.list_queries(root)
    pairs = pose_pairs(root, 6)
    ex = executors.ExecutorConfig.make({"kind": "dask", "workers": 2, "chunk_size": 2})
    mconf = {"matcher": to_dict(conf.matcher), "extractor": to_dict(conf.extractor), "rotations": 1}
    client = executors.get_client(ex)
    client.wait_for_workers(2, timeout=300)
    base = args.out / "runs" / "kill"
    base.mkdir(parents=True, exist_ok=True)

    def both(d: Path):
        t = [time.perf_counter()]
        _stage(ExtractWork(to_dict(conf.extractor), str(root)), images, d / "features.h5", ex, "extract")
        t.append(time.perf_counter())
        _stage(MatchWork(mconf, str(d / "features.h5")), pairs, d / "matches.h5", ex, "match", key=pair_key)
        t.append(time.perf_counter())
        return t[1] - t[0], t[2] - t[1]

    ref_times = both(base / "undisturbed")
    out = {"trials": [], "undisturbed_s": ref_times}
    stages = {"extract": lambda d: _stage(ExtractWork(to_dict(conf.extractor), str(root)), images,
                                          d / "features.h5", ex, "extract"),
              "match": lambda d: _stage(MatchWork(mconf, str(d / "features.h5")), pairs, d / "matches.h5", ex,
                                        "match", key=pair_key)}
    for k in range(trials):
        d = base / f"trial-{k}"
        d.mkdir(exist_ok=True)
        # A fresh cluster per trial: the survivor finishes the killed worker's tasks, so the
        # result does not depend on how fast the nanny brings the killed worker back.
        executors.shutdown()
        client = executors.get_client(ex)
        client.wait_for_workers(2, timeout=600)
        record = {}
        target = ("extract", "match")[k % 2]
        for (stage, fn), t_ref in zip(stages.items(), ref_times):
            if stage != target:
                fn(d)
                continue
            delay = float(rng.uniform(0.1, 0.9) * t_ref)
            victim = int(rng.choice(sorted(client.run(os.getpid).values())))
            running = threading.Event()
            hit = []

            def killer(victim=victim, delay=delay, running=running, hit=hit):
                time.sleep(delay)
                if running.is_set():
                    os.kill(victim, signal.SIGKILL)
                    hit.append(True)

            th = threading.Thread(target=killer)
            running.set()
            th.start()
            fn(d)
            running.clear()
            th.join()
            record.update(stage=stage, kill_after_s=delay, killed_mid_run=bool(hit))
        record["identical"] = bool(_same(d / "features.h5", base / "undisturbed" / "features.h5")
                                   and _same(d / "matches.h5", base / "undisturbed" / "matches.h5"))
        out["trials"].append(record)
        logger.info("Kill trial %d: %s", k, record)
    out["identical"] = sum(t["identical"] for t in out["trials"])
    executors.shutdown()
    return out


def merge_cost(out: Path, sizes=(100, 1000), added: int = 10, repeats: int = 3) -> list[dict]:
    """Seconds to merge ``added`` feature-sized entries into a file of N (the journaled in-place
    append of :class:`~gluestick_loc.utils.h5.H5Store`), next to copying the file first (what
    the merge did before), alternating the two in one run."""
    import shutil

    import h5py

    rng = np.random.default_rng(0)

    def entry():
        n = 1000
        return {"keypoints": rng.uniform(0, 640, (n, 2)).astype(np.float32),
                "descriptors": rng.normal(size=(128, n)).astype(np.float32),
                "scores": rng.uniform(size=n).astype(np.float32), "lines": rng.uniform(0, 640, (250, 2, 2)).astype(np.float32)}

    rows = []
    for n in sizes:
        path = out / f"merge-{n}.h5"
        if not path.exists():
            with H5Store(path, overwrite=True, flush_every=64) as store:
                for i in range(n):
                    store.write(f"db/{i:05d}.jpg", entry())
        journaled, copied = [], []
        for r in range(repeats):
            with H5Store(path) as store:
                for i in range(added):
                    store.write(f"new{r}/{i:03d}.jpg", entry())
                store.flush()
                t0 = time.perf_counter()
            journaled.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            tmp = path.with_name(path.name + ".copy")
            shutil.copyfile(path, tmp)
            with h5py.File(tmp, "a") as h5:
                for i in range(added):
                    g = h5.create_group(f"copy{r}/{i:03d}.jpg")
                    for k, v in entry().items():
                        g.create_dataset(k, data=v)
            os.replace(tmp, path.with_name(path.name + ".copied"))
            copied.append(time.perf_counter() - t0)
        rows.append({"num_entries": n, "file_mb": path.stat().st_size / 1e6, "added": added,
                     "journaled_merge_s": float(np.median(journaled)), "copy_then_append_s": float(np.median(copied))})
        path.with_name(path.name + ".copied").unlink(missing_ok=True)
    return rows


def table(results: list[dict]) -> str:
    head = ("| N | workers | extract s/img | match s/pair | lift s/img | localize s/query | peak RSS/worker MB | "
            "speed-up extract+match | load before |")
    rows = [head, "|" + "---|" * 9]
    by = {(r["num_db"], r["workers"]): r for r in results}
    for r in results:
        one = by.get((r["num_db"], 1))
        speed = "-"
        if one is not None and r["workers"] != 1:
            t1 = one["extract"]["seconds"] + one["match"]["seconds"]
            tw = r["extract"]["seconds"] + r["match"]["seconds"]
            speed = f"{t1 / tw:.2f}x"
        rows.append(f"| {r['num_db']} | {r['workers']} | {r['extract']['per_unit_s']:.3f} | "
                    f"{r['match']['per_unit_s']:.3f} | {r['lift']['per_unit_s']:.3f} | "
                    f"{r['localize']['per_unit_s']:.3f} | "
                    f"{r['peak_rss_mb_per_worker']:.0f} | {speed} | {r['loadavg_before'][0]:.1f} |")
    return "\n".join(rows) + "\n"


_COLOURS = [(200, 80, 0), (0, 140, 255), (40, 160, 40), (40, 40, 220), (180, 60, 180), (90, 90, 90),
            (0, 200, 200), (120, 60, 0)]  # BGR, one per series of a panel


def _panel(canvas: np.ndarray, box, title: str, series) -> None:
    """Lines of ``series`` [(label, xs, ys)] against log x in ``box`` (x0, y0, w, h) of a BGR canvas."""
    import cv2

    x0, y0, w, h = box
    xs_all = [x for _, xs, _ in series for x in xs]
    ys_all = [y for _, _, ys in series for y in ys if y is not None]
    if not xs_all or not ys_all:
        return
    lx0, lx1 = np.log10(min(xs_all)) - 0.1, np.log10(max(xs_all)) + 0.1
    y1 = max(ys_all) * 1.15 or 1.0
    font = cv2.FONT_HERSHEY_SIMPLEX

    def px(x, y):
        return (int(x0 + (np.log10(x) - lx0) / (lx1 - lx0) * w), int(y0 + h - y / y1 * h))

    cv2.rectangle(canvas, (x0, y0), (x0 + w, y0 + h), (0, 0, 0), 1)
    cv2.putText(canvas, title, (x0, y0 - 8), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for k in range(5):
        v = y1 * k / 4
        y = px(min(xs_all), v)[1]
        cv2.line(canvas, (x0, y), (x0 + w, y), (225, 225, 225), 1)
        cv2.putText(canvas, f"{v:.3g}", (x0 - 55, y + 4), font, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    for x in sorted(set(xs_all)):
        cx = px(x, 0)[0]
        cv2.putText(canvas, str(x), (cx - 12, y0 + h + 16), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, "database cutouts N (log)", (x0 + w // 2 - 80, y0 + h + 34), font, 0.42, (0, 0, 0), 1,
                cv2.LINE_AA)
    for i, (label, xs, ys) in enumerate(series):
        colour = _COLOURS[i % len(_COLOURS)]
        pts = [px(x, y) for x, y in zip(xs, ys) if y is not None]
        for a, b in zip(pts, pts[1:]):
            cv2.line(canvas, a, b, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(canvas, p, 4, colour, -1, cv2.LINE_AA)
        cv2.line(canvas, (x0 + 10, y0 + 16 + 16 * i), (x0 + 30, y0 + 16 + 16 * i), colour, 2)
        cv2.putText(canvas, label, (x0 + 36, y0 + 20 + 16 * i), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)


def plot(results: list[dict], path: Path) -> None:
    """``scale.png``: seconds per unit, peak memory per worker, speed-up of 2 workers, against N."""
    import cv2

    canvas = np.full((380, 1320, 3), 255, np.uint8)
    per_unit, memory, speed = [], [], []
    by = {(r["num_db"], r["workers"]): r for r in results}
    for w in sorted({r["workers"] for r in results}):
        rs = sorted((r for r in results if r["workers"] == w), key=lambda r: r["num_db"])
        ns = [r["num_db"] for r in rs]
        for stage in STAGES:
            per_unit.append((f"{stage}, {w} worker{'s' if w > 1 else ''}", ns, [r[stage]["per_unit_s"] for r in rs]))
        memory.append((f"{w} worker{'s' if w > 1 else ''}", ns, [r["peak_rss_mb_per_worker"] for r in rs]))
    ns = sorted({n for n, w in by if w == 2 and (n, 1) in by})
    if ns:
        speed.append(("2 workers / 1 (extract+match)", ns,
                      [(by[n, 1]["extract"]["seconds"] + by[n, 1]["match"]["seconds"])
                       / (by[n, 2]["extract"]["seconds"] + by[n, 2]["match"]["seconds"]) for n in ns]))
    _panel(canvas, (70, 40, 340, 280), "seconds per unit", per_unit)
    _panel(canvas, (510, 40, 340, 280), "peak RSS per worker (MB)", memory)
    _panel(canvas, (950, 40, 340, 280), "speed-up of 2 workers over 1", speed)
    if not cv2.imwrite(str(path), canvas):
        raise OSError(f"Could not write {path}")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scale", action="store_true", help="(the flag that selects this benchmark)")
    p.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000])
    p.add_argument("--speedup-sizes", type=int, nargs="*", default=None,
                   help="sizes also run with 1 worker for the speed-up (default: all)")
    p.add_argument("--cutout-scale", type=float, default=0.5, help="cutout size factor of 640x480")
    p.add_argument("--queries", type=int, default=10)
    p.add_argument("--pairs-per-query", type=int, default=10)
    p.add_argument("--chunk-size", type=int, default=4)
    p.add_argument("--incremental-size", type=int, default=None, help="N of the incremental run (default: largest)")
    p.add_argument("--kill-trials", type=int, default=0,
                   help="only run this many trials that SIGKILL a worker at a random moment of extract and match")
    p.add_argument("--merge-cost", action="store_true", help="only time merging 10 entries into files of 100 and 1000")
    p.add_argument("--config", default="weightfree")
    p.add_argument("--out", type=Path, default=Path("outputs/scale"))
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s] %(message)s")
    conf = load_config(a.config)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.kill_trials:
        res = kill_trials(a.kill_trials, a, conf)
        atomic_write_text(a.out / "kill_trials.json", json.dumps(res, indent=2) + "\n")
        print(f"{res['identical']}/{len(res['trials'])} trials with a killed worker gave files identical to the "
              "undisturbed run")
        return res
    if a.merge_cost:
        rows = merge_cost(a.out)
        atomic_write_text(a.out / "merge_cost.json", json.dumps({"rows": rows, "loadavg": os.getloadavg()}, indent=2) + "\n")
        print("| entries in file | file MB | merge of 10 (journal) s | copy + append (before) s |\n|---|---|---|---|")
        for r in rows:
            print(f"| {r['num_entries']} | {r['file_mb']:.0f} | {r['journaled_merge_s']:.3f} | {r['copy_then_append_s']:.3f} |")
        return {"merge_cost": rows}
    speed_sizes = set(a.sizes if a.speedup_sizes is None else a.speedup_sizes)
    report = {"config": a.config, "cutout_size": [round(640 * a.cutout_scale), round(480 * a.cutout_scale)],
              "cpu_count": os.cpu_count(), "uptime_start": Path("/proc/loadavg").read_text().strip(), "runs": []}
    for n in a.sizes:
        for w in ((1, 2) if n in speed_sizes else (2,)):
            report["runs"].append(run_size(n, w, a, conf))
            atomic_write_text(a.out / "scale.json", json.dumps(report, indent=2) + "\n")
    report["incremental"] = incremental(a.incremental_size or max(a.sizes), a, conf)
    report["uptime_end"] = Path("/proc/loadavg").read_text().strip()
    atomic_write_text(a.out / "scale.json", json.dumps(report, indent=2) + "\n")
    plot(report["runs"], a.out / "scale.png")
    md = table(report["runs"])
    inc = report["incremental"]
    md += (f"\nIncremental: {inc['added_images']} images added to {inc['full_images']} in {inc['incremental_s']:.1f} s, "
           f"{100 * inc['ratio']:.1f} % of the {inc['full_s']:.0f} s full run.\n")
    (a.out / "scale.md").write_text(md)
    print(md)
    return report


if __name__ == "__main__":
    main()
