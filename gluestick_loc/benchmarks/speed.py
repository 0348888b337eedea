"""Speed of the matcher network, the front-end and one localization query.

    python -m gluestick_loc.benchmarks.speed [--repeats 5] [--threads 2] [--bf16] [--json FILE]
        [--matcher-config sift_gluestick]
    python -m gluestick_loc.benchmarks.speed --localization [--outputs outputs] [--queries 5]
        [--compare-adaptive [--figure PNG]] [--batched-pairs]
    python -m gluestick_loc.benchmarks.speed --frontend [--repeats 5]   (the front-ends against variants)
    python -m gluestick_loc.benchmarks.speed --scale [--sizes 100 300 1000] ...   (gluestick_loc.benchmarks.scale)

Prints median milliseconds and peak resident memory for

* GlueStick, the full default model (256-d, 9 self + 9 cross layers, random weights: the run
  time does not depend on the values), at 512/128, 1000/250 and 2000/500 nodes/lines per image
  (nodes inside a 640x480 image, junction nodes first, every junction index < 2L);
  ``--bf16`` also times the bfloat16 mode; ``--matcher-config NAME`` times the GlueStick of a config instead (e.g. the
  shipped 128-d, 4-block model of ``sift_gluestick``);
* the SuperPoint + LSD + wireframe front-end on a deterministic 640x480 image (random
  SuperPoint weights: with them SuperPoint fills its keypoint budget, the slowest case);

and torch's thread count. Peak memory is the process's peak resident set (VmHWM, reset before
the timed runs where Linux allows it), so it includes the ~300 MB of torch itself.

``--localization`` times single queries end to end against a built database: the synthetic
stairs scene of ``python -m pipelines.demo`` (its ``{outputs}/demo/stairs/stairs`` folder:
config.yaml, features.h5 of the database, lifted.h5, pairs.txt), with the demo's (default)
configuration: extract the query image, match it with its top ``num_db`` retrieved database
images, gather the 2D-3D correspondences, hybrid RANSAC. Each step's median over the queries.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from ..datasets.synthetic_inputs import random_pair, synthetic_image
from ..models.gluestick import GlueStick
from ..models.wireframe import SuperPointWireframe
from ..cli import cli_errors
from ..utils.fs import atomic_write_text
from ..utils.machine import run_record

MATCHER_SIZES = ((512, 128), (1000, 250), (2000, 500))

FRONTEND_PHOTO = "gluestick_pair_img1.jpg"  # the facade photo shipped with the package


def _rss_mb(field: str = "VmRSS") -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    try:  # Linux: writing 5 resets the peak resident set size (VmHWM) of this process
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def time_matcher(num_nodes: int, num_lines: int, repeats: int = 5, conf: dict | None = None) -> dict:
    """Median wall time of one forward pass of the default GlueStick model (random weights),
    under ``torch.inference_mode``. Returns
    ``median_ms``, ``times_ms`` (every repeat, after one warm-up run), ``peak_mem_mb`` (None
    where /proc is missing), ``base_mem_mb`` and ``threads``.
    """
    torch.manual_seed(0)
    model = GlueStick(conf).eval()
    data = random_pair(num_nodes, num_lines, model.conf["input_dim"])
    with torch.inference_mode():
        model(data)  # warm-up: allocator, kernel selection
        base = _rss_mb("VmRSS")
        peak_ok = _reset_peak_rss()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(data)
            times.append((time.perf_counter() - t0) * 1e3)
    return {
        "median_ms": statistics.median(times),
        "times_ms": times,
        "peak_mem_mb": _rss_mb("VmHWM") if peak_ok else None,
        "base_mem_mb": base,
        "threads": torch.get_num_threads(),
    }


def time_frontend(repeats: int = 5, image: np.ndarray | None = None, num_threads: int | None = 2,
                  warmup: int = 1) -> dict[str, float]:
    """Time SuperPointWireframe (random SuperPoint weights) on ``image`` (default: the
    deterministic 640x480 synthetic_image()).

    Returns median_ms (median wall time of one call over ``repeats`` calls after
    ``warmup`` untimed calls), min_ms, and peak_mem_mb: the peak resident memory of the
    process during the timed calls (VmHWM after resetting it; the whole-process peak
    where the kernel does not allow the reset). ``num_threads`` sets torch's intra-op
    threads for the run (restored afterwards); None leaves it unchanged.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    image = synthetic_image() if image is None else image
    previous_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    try:
        extractor = SuperPointWireframe({"allow_random_weights": True})
        for _ in range(warmup):
            extractor(image)
        _reset_peak_rss()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            feats = extractor(image)
            times.append(time.perf_counter() - start)
        peak = _rss_mb("VmHWM")
    finally:
        torch.set_num_threads(previous_threads)
    return {
        "median_ms": float(np.median(times) * 1e3),
        "min_ms": float(np.min(times) * 1e3),
        "peak_mem_mb": float(peak) if peak is not None else float("nan"),
        "num_nodes": int(len(feats["keypoints"])),
        "num_lines": int(len(feats["lines"])),
    }


FRONTEND_VARIANTS = {  # name: (LSD through lsd_core's direct call, LSD overlapped with the detector)
    "default": (True, True),
    "sequential": (True, False),
    "pytlsd": (False, True),
}


def time_frontend_variants(repeats: int = 5, num_threads: int = 2) -> list[dict]:
    """The front-ends as shipped against two variants, alternating call by call in this one run:
    ``sequential`` waits for the LSD lines before running the keypoint detector
    (:data:`gluestick_loc.models.lsd.OVERLAP`), ``pytlsd`` lets ``pytlsd.lsd`` sub-sample the
    image itself (``GLUESTICK_LOC_LSD_DIRECT=0``, its own LSD helper process).

    Cases: SIFTWireframe (the default) at 640x480 and 1600x1200 (the shipped facade photo
    resized) and SuperPointWireframe (random weights) at 640x480. Rows: extractor, size,
    median ms per variant, the speed-up of the default over each, whether every variant gave
    the default's features bit for bit, and the process's peak resident MB over the rows."""
    from ..models import lsd
    from ..models.sift import SIFTWireframe
    from ..utils.io import read_image

    photo = read_image(Path(__file__).resolve().parents[1] / "assets" / "train_images" / FRONTEND_PHOTO)
    previous = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    helpers = {direct: lsd._LsdWorker({"GLUESTICK_LOC_LSD_DIRECT": "1" if direct else "0"}) for direct in (True, False)}
    saved = lsd._worker
    rows = []
    try:
        cases = [("SIFTWireframe", SIFTWireframe(), (640, 480)), ("SIFTWireframe", SIFTWireframe(), (1600, 1200)),
                 ("SuperPointWireframe", SuperPointWireframe({"allow_random_weights": True}), (640, 480))]
        for name, extractor, size in cases:
            image = cv2.resize(photo, size, interpolation=cv2.INTER_AREA)
            times: dict[str, list[float]] = {v: [] for v in FRONTEND_VARIANTS}
            out: dict[str, dict] = {}
            _reset_peak_rss()
            for i in range(repeats + 1):
                names = list(FRONTEND_VARIANTS)
                for v in names[i % len(names):] + names[:i % len(names)]:  # rotate the order
                    direct, lsd.OVERLAP = FRONTEND_VARIANTS[v]
                    lsd._worker = helpers[direct]
                    t0 = time.perf_counter()
                    out[v] = extractor(image)
                    if i:  # the first round warms up (and starts both helpers)
                        times[v].append(time.perf_counter() - t0)
            ref = out["default"]
            same = all(np.array_equal(np.asarray(ref[k]), np.asarray(o[k])) for o in out.values() for k in ref)
            ms = {v: 1e3 * statistics.median(t) for v, t in times.items()}
            rows.append({"extractor": name, "size": list(size), "median_ms": ms,
                         "speedup": {v: ms[v] / ms["default"] for v in ms if v != "default"},
                         "same_features": bool(same), "peak_mem_mb": _rss_mb("VmHWM")})
    finally:
        lsd.OVERLAP = True
        lsd._worker = saved
        for helper in helpers.values():
            helper.close()
        torch.set_num_threads(previous)
    return rows


def time_localization(scene_out: Path, scene_data: Path, num_queries: int = 5, pair_threads: int | None = None,
                      compare_adaptive: bool = False) -> dict:
    """Time ``num_queries`` queries end to end against the database built in ``scene_out``.

    scene_out: a scene folder of ``pipelines.sevenscenes`` (config.yaml, features.h5, lifted.h5,
    pairs.txt); scene_data: its dataset folder (the query images, synthetic.json's camera, the
    database depth and poses for pose verification). The top-10 pairs are matched
    ``pair_threads`` at a time (default: the scene config's, as the match stage does; see
    :func:`gluestick_loc.stages.match.match_concurrently`); ``pose`` is the hybrid RANSAC with
    pose verification where the config enables it (``estimate_verified``).

    The matcher is the run's (``config.yaml``) with the ``adaptive`` settings of its features
    config's localization matcher. ``compare_adaptive``: every query runs twice, adaptive and
    non-adaptive, alternating which goes first, in the same process (the speed-up is then a
    ratio of one run). Returns per matcher: per-step median ms (extract, read_db, match, gather,
    pose, total), the per-query rows (with, adaptive, each pair's blocks, nodes per block and
    whether it was cut early), and the peak resident memory during the timed queries.
    """
    from omegaconf import OmegaConf

    from ..config import load_config, to_dict
    from ..datasets.pairs import pairs_by_query, parse_pairs
    from ..datasets.scene import sevenscenes_scene
    from ..features import from_storage
    from ..localization import pose_verification
    from ..localization.localize import LocalizeConfig, estimate, estimate_verified, gather
    from ..matcher_use import for_localization
    from ..stages.localize import _LRU
    from ..stages.lift import read_lifted
    from ..stages.match import PAIR_THREADS, match_concurrently
    from ..models import build_extractor, build_matcher
    from ..utils.h5 import open_h5, read_group
    from ..utils.io import read_image

    need = ["config.yaml", "features.h5", "lifted.h5", "pairs.txt"]
    missing = [n for n in need if not (scene_out / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{scene_out} lacks {missing}: build the demo database first "
                                f"(python -m gluestick_loc.pipelines.demo --outputs <dir>)")
    meta = scene_data / "synthetic.json"
    if not meta.is_file():
        raise FileNotFoundError(f"{meta} not found: --localization times the demo's synthetic scene")
    camera = json.loads(meta.read_text())["camera"]
    from ..datasets.sevenscenes import camera_from_config

    camera = camera_from_config(camera)
    conf = OmegaConf.load(scene_out / "config.yaml")
    extractor = build_extractor(conf.extractor)
    adaptive = to_dict(for_localization(load_config(str(conf.get("features") or "sift_gluestick"))).matcher).get("adaptive", {})
    matcher_conf = {**to_dict(conf.matcher), "adaptive": adaptive}
    if compare_adaptive:
        matchers = {"adaptive": build_matcher({**matcher_conf, "adaptive": {**adaptive, "enabled": True}}),
                    "non-adaptive": build_matcher({**matcher_conf, "adaptive": {**adaptive, "enabled": False}})}
        if matchers["adaptive"].model.confidence_heads is None:
            raise FileNotFoundError("--compare-adaptive: the matcher has no confidence heads (see the warning above)")
    else:
        matchers = {"adaptive" if adaptive.get("enabled") else "non-adaptive": build_matcher(matcher_conf)}
    lconf = LocalizeConfig.make(OmegaConf.to_container(conf.localization, resolve=True))
    pv = lconf.verification()
    views = None
    if pv.enabled:
        scene = sevenscenes_scene(scene_data.parent, scene_data.name)
        views = _LRU(pose_verification.db_view_loader(scene.image_root, scene.db_geometry, pv), size=64)
    pair_threads = int(conf.get("pair_threads", PAIR_THREADS) if pair_threads is None else pair_threads)
    retrieved = pairs_by_query(parse_pairs(scene_out / "pairs.txt"))
    queries = sorted(retrieved)[:num_queries]
    if not queries:
        raise ValueError(f"{scene_out / 'pairs.txt'} has no pairs")
    rows: dict[str, list[dict]] = {k: [] for k in matchers}
    with open_h5(scene_out / "features.h5") as fh, open_h5(scene_out / "lifted.h5") as lh:
        def one(q: str, matcher) -> dict:
            t = [time.perf_counter()]
            feats = extractor(read_image(scene_data / q, grayscale=True))
            t.append(time.perf_counter())
            dbs = [d for d in retrieved[q][: lconf.num_db] if d in lh]
            db = [(d, from_storage(read_group(fh, d, fh.filename), d), read_lifted(lh, d)) for d in dbs]
            t.append(time.perf_counter())
            preds = list(match_concurrently(matcher, [(feats, f) for _, f, _ in db], pair_threads))
            items = [(d, pred, lifted) for pred, (d, _, lifted) in zip(preds, db)]
            t.append(time.perf_counter())
            corr = gather(feats, items, lconf)
            t.append(time.perf_counter())
            if views is not None:
                pose, info, _ = estimate_verified(
                    corr, camera, lconf, lambda: [views[d] for d in dbs[: pv.num_db]],
                    lambda: pose_verification.query_values(read_image(scene_data / q), camera, pv))
            else:
                pose, info = estimate(corr, camera, lconf)
            t.append(time.perf_counter())
            ms = np.diff(t) * 1e3
            pairs = [p.get("adaptive") for p in preds]
            return {"query": q, "num_db": len(dbs), "success": pose is not None,
                    **dict(zip(("extract", "read_db", "match", "gather", "pose"), ms.tolist())),
                    "total": float(ms.sum()),
                    "pairs": [dict(db=d, **a) for d, a in zip(dbs, pairs) if a is not None]}

        for m in matchers.values():
            one(queries[0], m)  # warm-up: weights, allocator, helper processes
        _reset_peak_rss()
        for i, q in enumerate(queries):
            order = list(matchers) if i % 2 == 0 else list(matchers)[::-1]
            for name in order:
                rows[name].append(one(q, matchers[name]))
        peak = _rss_mb("VmHWM")
    steps = ("extract", "read_db", "match", "gather", "pose", "total")
    out = {name: {"median_ms": {k: float(np.median([r[k] for r in rs])) for k in steps}, "queries": rs}
           for name, rs in rows.items()}
    if compare_adaptive:
        m_on, m_off = out["adaptive"]["median_ms"], out["non-adaptive"]["median_ms"]
        out["speedup"] = {k: m_off[k] / m_on[k] for k in ("match", "total")}
    return {"matchers": out, "peak_mem_mb": peak, "threads": torch.get_num_threads(), "pair_threads": pair_threads,
            "pose_verification": bool(pv.enabled), "extractor": str(conf.extractor.name),
            "matcher": str(conf.matcher.name), "adaptive": adaptive}


def time_batched_pairs(scene_out: Path, scene_data: Path, num_queries: int = 5, repeats: int = 3) -> dict:
    """The network on one query's retrieved pairs three ways, in one run: one pair after the other,
    two pairs at a time in threads (the match stage's ``pair_threads: 2``), and all of them as one
    padded batch (``pad_pairs``: masks in attention, line messages and the dual-softmax).

    The query and database features are those of the demo database (``time_localization``'s
    folders); only the network's forward pass is timed (no verification, no abstention). Returns
    per way the median ms per query over ``repeats`` x ``num_queries``, and how far the batched
    predictions are from the pair-by-pair ones: pairs with identical point and line matches, and the
    largest difference of a match score.
    """
    from omegaconf import OmegaConf

    from ..config import to_dict
    from ..datasets.pairs import pairs_by_query, parse_pairs
    from ..features import from_storage
    from ..models import build_extractor
    from ..models.matcher import GlueStickMatcher
    from ..models.padding import pad_pairs
    from ..stages.match import match_concurrently
    from ..utils.h5 import open_h5, read_group
    from ..utils.io import read_image

    conf = OmegaConf.load(scene_out / "config.yaml")
    mconf = {k: v for k, v in to_dict(conf.matcher).items() if k not in ("name", "verification", "support")}
    if conf.matcher.name != "gluestick":
        raise ValueError(f"--batched-pairs times GlueStick; {scene_out} matches with {conf.matcher.name!r}")
    net = GlueStickMatcher({**mconf, "device": "cpu", "adaptive": {}})
    model, extractor = net.model, build_extractor(conf.extractor)
    num_db = int(conf.localization.num_db)
    retrieved = pairs_by_query(parse_pairs(scene_out / "pairs.txt"))
    queries = sorted(retrieved)[:num_queries]
    times: dict[str, list[float]] = {"one by one": [], "2 at a time (threads)": [], "one padded batch": []}
    same, pairs, worst = 0, 0, 0.0
    with open_h5(scene_out / "features.h5") as fh, torch.inference_mode():
        for q in queries:
            f0 = net._to_batch(extractor(read_image(scene_data / q, grayscale=True)), 0)
            datas = [{**f0, **net._to_batch(from_storage(read_group(fh, d, fh.filename), d), 1)}
                     for d in retrieved[q][:num_db]]
            padded = pad_pairs(datas)

            def forward(d, _):  # inference mode is per thread
                with torch.inference_mode():
                    return model(d)

            ways = {"one by one": lambda: [model(d) for d in datas],
                    "2 at a time (threads)": lambda: list(match_concurrently(forward, [(d, None) for d in datas], 2)),
                    "one padded batch": lambda: model(padded)}
            for f in ways.values():
                f()  # warm-up
            for r in range(repeats):
                for name in (list(ways) if r % 2 == 0 else list(ways)[::-1]):
                    t0 = time.perf_counter()
                    out = ways[name]()
                    times[name].append((time.perf_counter() - t0) * 1e3)
                    if name == "one by one":
                        single = out
                    elif name == "one padded batch":
                        batch = out
            for j, (d, p) in enumerate(zip(datas, single)):
                n1, l1 = d["keypoints1"].shape[1], d["lines1"].shape[1]
                eq = (torch.equal(batch["matches0"][j], p["matches0"][0])
                      and torch.equal(batch["matches1"][j, :n1], p["matches1"][0])
                      and torch.equal(batch["line_matches0"][j], p["line_matches0"][0])
                      and torch.equal(batch["line_matches1"][j, :l1], p["line_matches1"][0]))
                same += bool(eq)
                pairs += 1
                worst = max(worst, float((batch["match_scores0"][j] - p["match_scores0"][0]).abs().max()))
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {"median_ms": med, "speedup_over_one_by_one": {k: med["one by one"] / v for k, v in med.items()},
            "pairs": pairs, "identical_matches": same, "max_score_difference": worst, "queries": len(queries),
            "repeats": repeats, "threads": torch.get_num_threads()}


def adaptive_summary(rows: list[dict]) -> dict:
    """Over the queries' pairs: blocks-run histogram, mean nodes entering each block, pairs cut early."""
    pairs = [p for r in rows for p in r.get("pairs", [])]
    if not pairs:
        return {}
    hist: dict[str, int] = {}
    for p in pairs:
        hist[str(p["blocks"])] = hist.get(str(p["blocks"]), 0) + 1
    depth = max(len(p["nodes_per_block"]) for p in pairs)
    nodes = [float(np.mean([p["nodes_per_block"][k] for p in pairs if len(p["nodes_per_block"]) > k]))
             for k in range(depth)]
    return {"pairs": len(pairs), "blocks_histogram": dict(sorted(hist.items())), "mean_nodes_per_block": nodes,
            "cut_early": sum(p["abstained"] for p in pairs)}


def draw_exit_histogram(summary: dict, path: Path, num_blocks: int) -> Path:
    """A PNG bar chart: pairs per number of blocks run (the last bar: cut early, as its own bar)."""
    from ..viz.canvas import put_text, write_png
    from ..viz.plot import blank

    hist = summary.get("blocks_histogram", {})
    labels = [str(b) for b in range(1, num_blocks + 1)]
    counts = [hist.get(b, 0) for b in labels]
    w, h, left, bottom, top = 520, 320, 60, 50, 40
    canvas = blank(w, h)
    peak = max(counts + [1])
    bar = (w - left - 20) // len(labels)
    for i, c in enumerate(counts):
        x0 = left + i * bar + 8
        y0 = h - bottom - int((h - bottom - top) * c / peak)
        canvas[y0: h - bottom, x0: x0 + bar - 16] = (70, 120, 200)
        put_text(canvas, str(c), (x0, max(y0 - 6, top - 4)))
        put_text(canvas, labels[i], (x0 + (bar - 16) // 2 - 4, h - bottom + 18))
    put_text(canvas, f"blocks run per pair ({summary.get('pairs', 0)} pairs, {summary.get('cut_early', 0)} cut early)",
             (left - 40, 22), scale=0.5)
    put_text(canvas, "blocks", (w // 2 - 20, h - 12))
    return write_png(path, canvas)


def localization_markdown(record: dict) -> str:
    """The per-step table of a ``--localization [--compare-adaptive]`` record, with the adaptive
    matcher's blocks and nodes (``docs_tables`` generator "speed_localization")."""
    ms = {k: v for k, v in record["matchers"].items() if k != "speedup"}
    names = list(ms)
    rows = ["| step | " + " | ".join(f"{n}, median ms" for n in names) + " |", "|---|" + "---:|" * len(names)]
    for k in ("extract", "read_db", "match", "gather", "pose", "total"):
        rows.append(f"| {k} | " + " | ".join(f"{ms[n]['median_ms'][k]:.0f}" for n in names) + " |")
    text = "\n".join(rows) + "\n\n"
    queries = len(ms[names[0]]["queries"])
    text += (f"{queries} queries, {record['threads']} threads, pairs {record['pair_threads']} at a time, pose verification "
             f"{'on' if record['pose_verification'] else 'off'}; localized: "
             + ", ".join(f"{n} {sum(q['success'] for q in ms[n]['queries'])}" for n in names) + ".")
    if "speedup" in record["matchers"]:
        up = record["matchers"]["speedup"]
        text += f" Adaptive over non-adaptive in this run: matching {up['match']:.2f}x, end to end {up['total']:.2f}x."
    summary = record.get("adaptive_summary") or {}
    if summary:
        settings = {k: v for k, v in (record.get("adaptive") or {}).items() if k not in ("enabled", "heads")}
        text += (f" Adaptive matcher ({', '.join(f'{k} {v:g}' for k, v in settings.items())}): blocks run per pair "
                 f"{summary['blocks_histogram']} over {summary['pairs']} pairs, {summary['cut_early']} cut early; mean nodes "
                 f"entering each block {' / '.join(f'{n:.0f}' for n in summary['mean_nodes_per_block'])}.")
    return text + "\n"


def batched_markdown(record: dict) -> str:
    """The table of a ``--localization --batched-pairs`` record (``docs_tables`` generator "batched_pairs")."""
    rows = ["| a query's pairs through the network | median ms per query | speed-up |", "|---|---:|---:|"]
    for k, v in record["median_ms"].items():
        rows.append(f"| {k} | {v:.0f} | {record['speedup_over_one_by_one'][k]:.2f}x |")
    return ("\n".join(rows) + f"\n\n{record['queries']} queries x {record['repeats']} repeats, {record['threads']} threads, "
            f"the ways alternating; one padded batch against one by one: {record['identical_matches']} of "
            f"{record['pairs']} pairs with identical point and line matches, largest match-score difference "
            f"{record['max_score_difference']:.1e}.\n")


@cli_errors
def main(argv=None) -> dict:
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    if "--scale" in argv:  # the scale-out benchmark has its own options
        from . import scale as benchmark_scale

        return benchmark_scale.main(argv)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--localization", action="store_true",
                   help="time single queries end to end against the demo's built stairs database")
    p.add_argument("--outputs", type=Path, default=Path("outputs"), help="--localization: the demo's --outputs")
    p.add_argument("--queries", type=int, default=5, help="--localization: number of queries timed")
    p.add_argument("--pair-threads", type=int, default=None,
                   help="--localization: pairs matched at once (default: the scene config's pair_threads)")
    p.add_argument("--compare-adaptive", action="store_true",
                   help="--localization: every query with the adaptive and the non-adaptive matcher, alternating")
    p.add_argument("--batched-pairs", action="store_true",
                   help="--localization: the network on each query's pairs one by one, two at a time and as one "
                        "padded batch")
    p.add_argument("--figure", type=Path, default=None,
                   help="--localization: PNG of the blocks-run histogram of the adaptive matcher")
    p.add_argument("--frontend", action="store_true",
                   help="only the front-ends, against LSD run before the detector and LSD's own sub-sampling")
    p.add_argument("--bf16", action="store_true", help="also time mixed_precision=bf16")
    p.add_argument("--json", type=Path, help="write the results here")
    p.add_argument("--matcher-config", default=None,
                   help="time the GlueStick of this config instead of the full model (e.g. sift_gluestick; "
                        "random weights of its size)")
    a = p.parse_args(argv)
    if a.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {a.threads}")
    if a.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {a.repeats}")
    if a.frontend:
        rows = time_frontend_variants(a.repeats, a.threads)
        print(f"torch {torch.__version__}, {a.threads} threads; the variants alternate call by call in this run")
        print("| extractor | image | default ms | LSD sequential ms | pytlsd sub-sampling ms | speed-up over each "
              "| same features | peak MB |\n|---|---|---|---|---|---|---|---|")
        for r in rows:
            m, up = r["median_ms"], r["speedup"]
            print(f"| {r['extractor']} | {r['size'][0]}x{r['size'][1]} | {m['default']:.0f} | {m['sequential']:.0f} | "
                  f"{m['pytlsd']:.0f} | {up['sequential']:.2f}x / {up['pytlsd']:.2f}x | "
                  f"{'yes' if r['same_features'] else 'NO'} | {r['peak_mem_mb'] or float('nan'):.0f} |")
        if a.json:
            atomic_write_text(a.json, json.dumps({"frontend": rows}, indent=2))
        return {"frontend": rows}
    if a.localization:
        if a.queries < 1:
            raise ValueError(f"--queries must be >= 1, got {a.queries}")
        if a.pair_threads is not None and a.pair_threads < 1:
            raise ValueError(f"--pair-threads must be >= 1, got {a.pair_threads}")
        torch.set_num_threads(a.threads)
        if a.batched_pairs:
            r = time_batched_pairs(a.outputs / "demo" / "stairs" / "stairs", a.outputs / "data" / "7scenes" / "stairs",
                                   a.queries, a.repeats)
            print(f"torch {torch.__version__}, {r['threads']} threads; {r['queries']} queries x {r['repeats']} "
                  f"repeats, the network only, the ways alternating in this run")
            print("| pairs of one query | median ms | speed-up |\n|---|---|---|")
            for k, v in r["median_ms"].items():
                print(f"| {k} | {v:.0f} | {r['speedup_over_one_by_one'][k]:.2f}x |")
            print(f"padded batch against one by one: {r['identical_matches']} of {r['pairs']} pairs with identical "
                  f"point and line matches, largest match-score difference {r['max_score_difference']:.1e}")
            if a.json:
                atomic_write_text(a.json, json.dumps({**r, **run_record("gluestick_loc.benchmarks.speed", argv)},
                                                     indent=2))
            return r
        r = time_localization(a.outputs / "demo" / "stairs" / "stairs", a.outputs / "data" / "7scenes" / "stairs",
                              a.queries, a.pair_threads, a.compare_adaptive)
        ms = r["matchers"]
        names = [n for n in ms if n != "speedup"]
        some = ms[names[0]]["queries"]
        print(f"torch {torch.__version__}, {r['threads']} threads, pairs {r['pair_threads']} at a time; "
              f"{r['extractor']} + {r['matcher']}, {len(some)} queries, "
              f"pose verification {'on' if r['pose_verification'] else 'off'}; "
              + ", ".join(f"{n}: {sum(q['success'] for q in ms[n]['queries'])} localized" for n in names))
        print("| step | " + " | ".join(f"{n} median ms" for n in names) + " |\n|---|" + "---|" * len(names))
        for k in ("extract", "read_db", "match", "gather", "pose", "total"):
            print(f"| {k} | " + " | ".join(f"{ms[n]['median_ms'][k]:.0f}" for n in names) + " |")
        if "speedup" in ms:
            print(f"adaptive against non-adaptive in this run: matching {ms['speedup']['match']:.2f}x, "
                  f"end to end {ms['speedup']['total']:.2f}x")
        print(f"peak MB (process): {r['peak_mem_mb'] or float('nan'):.0f}")
        if "adaptive" in ms:
            summary = adaptive_summary(ms["adaptive"]["queries"])
            r["adaptive_summary"] = summary
            print("| query | pairs | blocks run per pair | nodes per block (mean) | cut early | match ms |\n"
                  "|---|---|---|---|---|---|")
            for q in ms["adaptive"]["queries"]:
                ps = q["pairs"]
                nodes = [np.mean([p["nodes_per_block"][k] for p in ps if len(p["nodes_per_block"]) > k])
                         for k in range(max((len(p["nodes_per_block"]) for p in ps), default=0))]
                print(f"| {q['query']} | {len(ps)} | {' '.join(str(p['blocks']) for p in ps)} | "
                      f"{' / '.join(f'{n:.0f}' for n in nodes)} | {sum(p['abstained'] for p in ps)} | {q['match']:.0f} |")
            print(f"blocks run per pair: {summary.get('blocks_histogram')}; cut early {summary.get('cut_early')} "
                  f"of {summary.get('pairs')} pairs")
            if a.figure:
                from ..models.gluestick import GlueStick  # noqa: F401  (the network's block count)
                blocks = max((len(p["nodes_per_block"]) for q in ms["adaptive"]["queries"] for p in q["pairs"]), default=1)
                blocks = max(blocks, max((int(b) for b in summary.get("blocks_histogram", {})), default=1))
                print(f"Wrote {draw_exit_histogram(summary, a.figure, blocks)}")
        if a.json:
            atomic_write_text(a.json, json.dumps({**r, **run_record("gluestick_loc.benchmarks.speed", argv)}, indent=2))
        return r
    base, title = {}, "full model"
    if a.matcher_config:
        from ..config import load_config, to_dict

        m = to_dict(load_config(a.matcher_config).matcher)
        if m.get("name") != "gluestick":
            raise SystemExit(f"config {a.matcher_config!r} has no GlueStick matcher (matcher.name={m.get('name')!r})")
        base = {k: v for k, v in m.items() if k in GlueStick.default_conf and k != "weights"}
        base.pop("name", None)
        title = f"{a.matcher_config}: {base.get('descriptor_dim')}-d, {len(base.get('GNN_layers', [])) // 2} blocks"
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    results: dict = {"threads": torch.get_num_threads(), "matcher": [], "frontend": None}
    modes = [("fp32", base)] + ([("bf16", {**base, "mixed_precision": "bf16"})] if a.bf16 else [])
    print(f"| matcher ({title}) | mode | median ms | peak MB |\n|---|---|---|---|")
    for n, l in MATCHER_SIZES:
        for mode, conf in modes:
            r = time_matcher(n, l, a.repeats, conf)
            results["matcher"].append({"nodes": n, "lines": l, "mode": mode, **r})
            print(f"| {n} nodes / {l} lines | {mode} | {r['median_ms']:.0f} | {r['peak_mem_mb'] or float('nan'):.0f} |")
    fr = time_frontend(a.repeats, num_threads=a.threads)
    results["frontend"] = fr
    print(f"| front-end 640x480 ({fr['num_nodes']} nodes, {fr['num_lines']} lines) | fp32 | "
          f"{fr['median_ms']:.0f} | {fr['peak_mem_mb']:.0f} |")
    if a.json:
        atomic_write_text(a.json, json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
