"""Run the matching evaluations for a list of configurations and write tables and figures.

    python -m pipelines.matching_eval [--configs sift_gluestick weightfree gluestick] [--evals depth homography rotation]
        [--out DIR] [--quick] [--eval-config configs/matching_eval.yaml] [--set KEY=VALUE ...]
        [--override CONFIG:KEY=VALUE ...]

Evaluations (``gluestick_loc/evaluation/``): ``depth`` (line PR/AP on synthetic RGB-D pairs),
``homography`` (warped landmark photos, upright and rotated, the latter with and without the
rotation-robust option ``rotations=4``), ``rotation`` (pure rotations), ``unrelated`` (pairs of
different places: matches per pair, share of pairs with >= 15 matches, score distribution; with
``homography`` also the precision-abstention view). The configuration name ``opencv_sift`` is the
plain OpenCV SIFT + ratio-test baseline (:mod:`gluestick_loc.evaluation.sift_baseline`, points only). Sizes come from
``configs/matching_eval.yaml`` (``--set depth.num_pairs=6`` changes one; ``--quick`` applies its
``quick`` block). ``--override gluestick:matcher.weights=PATH`` passes a configuration override to
one configuration (``all:KEY=VALUE`` to every one). A configuration whose weights are missing is
skipped with a note in the table. The GlueStick code path can be exercised without the authors'
weights (numbers then meaningless, no matches pass the threshold)::

    python -m pipelines.matching_eval --quick --configs gluestick \
        --override gluestick:extractor.weights=tests/data/superpoint_golden.pt \
                   gluestick:matcher.allow_random_weights=true

(the small golden GlueStick checkpoint ``tests/data/gluestick_small.pt`` expects 64-d descriptors
and does not fit SuperPoint's 256-d ones.)

Outputs in ``--out`` (default ``outputs/matching_eval``): ``results.md`` (printed too),
``results.json`` (all numbers, per pair), ``pr_depth_<config>.png`` (line PR curves overall, per
length and per overlap bin), ``pr_homography_<config>.png``, ``abstention_points.png`` /
``abstention_lines.png`` (homography precision against the share of matches abstained), ``gt_depth_example.png`` (line GT of
the first depth pair) and the generated synthetic data under ``<out>/data``.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from gluestick_loc.config import DEFAULT_CONFIG, load_config
from gluestick_loc.evaluation import depth_pairs, homography, rotation, unrelated
from gluestick_loc.evaluation.sift_baseline import NAME as SIFT_BASELINE, SIFTRatioMatcher
from gluestick_loc.evaluation.matching import LENGTH_BINS, OVERLAP_BINS, strip_curves
from gluestick_loc.viz.pr_curves import draw_pr_curves
from gluestick_loc.cli import cli_errors

ROOT = Path(__file__).resolve().parent.parent
EVALS = ("depth", "homography", "rotation", "unrelated")
ABSTENTION_THRESHOLDS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


# ----------------------------------------------------------------------------------------------
# Matchers
# ----------------------------------------------------------------------------------------------


def build_matcher(name: str, overrides: list[str]):
    """(Matcher with rotations=1, the same with rotations=4) or (None, reason) when weights are missing."""
    from gluestick_loc.api import Matcher
    from gluestick_loc.weights import MissingWeightsError

    if name == SIFT_BASELINE:
        if overrides:
            raise ValueError(f"{SIFT_BASELINE} takes no overrides, got {overrides}")
        m = SIFTRatioMatcher()
        return m, m  # rotation invariant: rotations=4 would change nothing
    try:
        m = Matcher(name, overrides, rotations=1)
    except (MissingWeightsError, FileNotFoundError) as err:
        return None, f"skipped: {str(err).splitlines()[0]}"
    m4 = copy.copy(m)  # shares the models; only the rotation search differs
    m4.rotations = 4
    return m, m4


# ----------------------------------------------------------------------------------------------
# Data (shared by all configurations)
# ----------------------------------------------------------------------------------------------


def prepare_depth(conf, out: Path) -> dict:
    t = time.time()
    root = depth_pairs.prepare_dataset(out / "data" / "depth", conf.scene, conf.seed, conf.num_frames, conf.scale)
    pairs = depth_pairs.find_pairs(root, conf.num_pairs, conf.min_overlap, conf.max_overlap)
    return {"root": root, "pairs": pairs, "time_s": time.time() - t}


def _folder(path) -> Path:
    path = Path(path)
    return path if path.is_absolute() else ROOT / path


def held_out_photos(conf) -> list[Path]:
    """The homography evaluation's photos (after ``skip_images`` / ``num_images``)."""
    folder = _folder(conf.images)
    paths = sorted(folder.glob("*.jpg"))
    if not paths:
        raise FileNotFoundError(f"No .jpg photos in {folder}")
    paths = paths[int(conf.get("skip_images") or 0):]
    if not paths:
        raise FileNotFoundError(f"homography.skip_images={conf.skip_images} leaves no photo of {folder}")
    if conf.num_images:
        paths = paths[: int(conf.num_images)]
    return paths


def prepare_homography(conf) -> dict:
    paths = held_out_photos(conf)
    upright = homography.make_pairs(paths, conf.num_warps, conf.seed, conf.max_size)
    rotated = homography.make_pairs(paths, 1, conf.seed, conf.max_size, rotated=True) if conf.rotated else []
    return {"upright": upright, "rotated": rotated}


def prepare_unrelated(conf, hconf, out: Path) -> dict:
    t = time.time()
    other = sorted(_folder(conf.other_photos).glob("*.jpg"))
    if not other:
        raise FileNotFoundError(f"unrelated.other_photos: no .jpg photos in {_folder(conf.other_photos)}")
    data = out / "data" / "unrelated"
    room = depth_pairs.prepare_dataset(data / "room", "room", conf.seed, conf.num_frames, conf.scale)
    stairs = depth_pairs.prepare_dataset(data / "stairs", "stairs", conf.seed, conf.num_frames, conf.scale)
    pairs = unrelated.make_pairs(held_out_photos(hconf), other, room, stairs, conf.seed, hconf.max_size,
                                 conf.num_synthetic, conf.num_procedural, conf.num_no_overlap)
    return {"pairs": pairs, "time_s": time.time() - t}


def prepare_rotation(conf) -> dict:
    t = time.time()
    pairs, camera = rotation.make_pairs(conf.num_pairs, conf.seed, conf.scene, conf.width, conf.height, conf.fov_deg)
    return {"pairs": pairs, "camera": camera, "time_s": time.time() - t}


# ----------------------------------------------------------------------------------------------
# Runs
# ----------------------------------------------------------------------------------------------


def run_depth(matcher, data: dict, out: Path, name: str, example: dict) -> dict:
    def on_pair(img0, img1, res, info):
        if "depth" not in example:  # one GT figure per run (the first pair of the first config)
            from gluestick_loc.viz.line_gt import draw_line_gt

            draw_line_gt(img0, img1, res.features0["lines"], res.features1["lines"],
                         info["gt_lines"], info["gt_lines1"], out / "gt_depth_example.png")
            example["depth"] = True

    r = depth_pairs.evaluate(matcher, data["root"], data["pairs"], on_pair=on_pair)
    curves = [(f"all AP {r['lines']['all']['ap']:.3f}",) + _rp(r["lines"]["all"])]
    curves += [(f"{k} AP {r['lines'][f'length/{k}']['ap']:.3f}",) + _rp(r["lines"][f"length/{k}"])
               for k in LENGTH_BINS]
    curves += [(f"overlap {k} AP {r['lines'][f'overlap/{k}']['ap']:.3f}",) + _rp(r["lines"][f"overlap/{k}"])
               for k in OVERLAP_BINS]
    draw_pr_curves(curves, out / f"pr_depth_{name}.png", title=f"Line PR, RGB-D pairs, {name}")
    r.pop("line_record"), r.pop("point_record")
    return strip_curves(r)


def _rp(summary: dict) -> tuple[np.ndarray, np.ndarray]:
    return summary["curve"]["recall"], summary["curve"]["precision"]


def run_homography(matcher, matcher4, data: dict, conf, out: Path, name: str, records: dict) -> dict:
    res = {"upright": homography.evaluate_pairs(matcher, data["upright"], conf.threshold)}
    records["points"], records["lines"] = res["upright"]["point_record"], res["upright"]["line_record"]
    if data["rotated"]:
        res["rotated"] = homography.evaluate_pairs(matcher, data["rotated"], conf.threshold)
        res["rotated_rot4"] = homography.evaluate_pairs(matcher4, data["rotated"], conf.threshold)
    curves = []
    for key, r in res.items():
        r.pop("point_record")
        s = r.pop("line_record").summary()
        curves.append((f"{key} AP {s['ap']:.3f}", s["curve"]["recall"], s["curve"]["precision"]))
    draw_pr_curves(curves, out / f"pr_homography_{name}.png", title=f"Line PR, warped photos, {name}")
    return res


def run_unrelated(matcher, data: dict) -> dict:
    r = unrelated.evaluate(matcher, data["pairs"])
    for p in r["per_pair"]:
        p["points_scores"], p["lines_scores"] = p["points_scores"].tolist(), p["lines_scores"].tolist()
    return r


def abstention(records: dict, unrel: dict) -> dict:
    """Precision-abstention curves of one configuration (upright homography pairs vs unrelated pairs)."""
    pairs = [p for p in unrel["per_pair"] if p["group"] in unrelated.GROUPS]
    out = {}
    for kind in ("points", "lines"):
        a = records[kind].arrays()
        u = np.concatenate([np.asarray(p[f"{kind}_scores"], np.float64) for p in pairs]) if pairs else np.zeros(0)
        out[kind] = unrelated.abstention_curve(a["scores"], a["correct"], u, len(pairs), ABSTENTION_THRESHOLDS)
    return out


def run_rotation(matcher, data: dict, conf) -> dict:
    r = rotation.evaluate(matcher, data["pairs"], data["camera"], conf.threshold_px)
    r.pop("line_record")
    return r


# ----------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------


def _f(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return "-"
    return f"{x:.{digits}f}" if np.isfinite(x) else "inf"


def format_markdown(results: dict, skipped: dict, meta: dict) -> str:
    """All tables as Markdown (numbers in [0, 1] for precision/recall/AP/AUC, errors in px / deg)."""
    lines = ["# Matching evaluation", ""]
    lines.append(f"Seed {meta['seed']}; total run time {meta['time_s']:.0f} s"
                 f"{' (--quick: smoke-test sizes)' if meta['quick'] else ''}.")
    for name, why in skipped.items():
        lines.append(f"* `{name}`: {why}")
    lines.append("")
    have = {e: [n for n in results if e in results[n]] for e in EVALS}
    if have["depth"]:
        n0 = results[have["depth"][0]]["depth"]
        lines += ["## 1. Line matching on RGB-D pairs (ETH3D protocol)", "",
                  f"{n0['num_pairs']} synthetic pairs; GT lines (Sec. 3.4) and points (3 px) from depth + pose.", "",
                  "| config | line AP | line P | line R | short AP | medium AP | long AP | small-overlap AP |"
                  " medium-overlap AP | large-overlap AP | point P | point R | time (s) |",
                  "|---|" + "---|" * 12]
        for n in have["depth"]:
            d = results[n]["depth"]
            L = d["lines"]
            lines.append("| " + " | ".join([n, _f(L["all"]["ap"]), _f(L["all"]["precision"]), _f(L["all"]["recall"])]
                                           + [_f(L[f"length/{k}"]["ap"]) for k in LENGTH_BINS]
                                           + [_f(L[f"overlap/{k}"]["ap"]) for k in OVERLAP_BINS]
                                           + [_f(d["points"]["precision"]), _f(d["points"]["recall"]),
                                              _f(d["time_s"], 0)]) + " |")
        n_gt = {k: n0["lines"][f"length/{k}"]["num_gt"] for k in LENGTH_BINS}
        n_ov = {k: n0["lines"][f"overlap/{k}"]["num_pairs"] for k in OVERLAP_BINS}
        lines += ["", f"GT line matches per length bin: {n_gt}; pairs per overlap bin: {n_ov}.", ""]
    if have["homography"]:
        h0 = results[have["homography"][0]]["homography"]
        lines += ["## 2. Homography estimation on warped photos (HPatches protocol)", "",
                  f"{h0['upright']['num_pairs']} upright pairs"
                  + (f", {h0['rotated']['num_pairs']} rotated pairs (90/180/270 deg)" if "rotated" in h0 else "")
                  + "; AUC of the mean corner error; P/R against the exact GT, mean over pairs.", "",
                  "| config | pairs | estimator | AUC@3px | AUC@5px | AUC@10px | median err (px) |",
                  "|---|---|---|---|---|---|---|"]
        for n in have["homography"]:
            for key, r in results[n]["homography"].items():
                label = {"upright": "upright", "rotated": "rotated, rotations=1",
                         "rotated_rot4": "rotated, rotations=4"}[key]
                for v, m in r["variants"].items():
                    lines.append(f"| {n} | {label} | {v} | {_f(m['auc@3'])} | {_f(m['auc@5'])} | {_f(m['auc@10'])}"
                                 f" | {_f(m['median_error'], 2)} |")
        lines += ["", "| config | pairs | point P | point R | line P | line R | line AP | time (s) |",
                  "|---|---|---|---|---|---|---|---|"]
        for n in have["homography"]:
            for key, r in results[n]["homography"].items():
                lines.append(f"| {n} | {key} | {_f(r['points']['precision'])} | {_f(r['points']['recall'])} | "
                             f"{_f(r['lines']['precision'])} | {_f(r['lines']['recall'])} | {_f(r['lines']['ap'])} | "
                             f"{_f(r['time_s'], 0)} |")
        lines.append("")
    if have["rotation"]:
        r0 = results[have["rotation"][0]]["rotation"]
        ths = rotation.AUC_THRESHOLDS
        lines += ["## 3. Pure rotation estimation", "",
                  f"{r0['num_pairs']} rendered pairs (yaw +-[50, 70] deg, pitch +-[0, 30] deg, 80 deg FOV).", "",
                  "| config | features | mean err (deg) | median err (deg) | " + " | ".join(f"AUC@{t:g}" for t in ths)
                  + " |", "|---|---|---|---|" + "---|" * len(ths)]
        for n in have["rotation"]:
            r = results[n]["rotation"]
            for v, m in r["variants"].items():
                lines.append(f"| {n} | {v} | {_f(m['mean_error'], 2)} | {_f(m['median_error'], 2)} | "
                             + " | ".join(_f(m[f"auc@{t:g}"]) for t in ths) + " |")
        lines += ["", "| config | point P | point R | line P | line R | line AP | time (s) |",
                  "|---|---|---|---|---|---|---|"]
        for n in have["rotation"]:
            r = results[n]["rotation"]
            lines.append(f"| {n} | {_f(r['points']['precision'])} | {_f(r['points']['recall'])} | "
                         f"{_f(r['lines']['precision'])} | {_f(r['lines']['recall'])} | {_f(r['lines']['ap'])} | "
                         f"{_f(r['time_s'], 0)} |")
        lines.append("")
    have_u = [n for n in results if "unrelated" in results[n]]
    if have_u:
        u0 = results[have_u[0]]["unrelated"]
        many = unrelated.MANY
        lines += ["## 4. Unrelated pairs (different places: every match is wrong)", "",
                  "Groups: " + ", ".join(f"{g} ({s['num_pairs']})" for g, s in u0["groups"].items())
                  + f"; `all` = every group but `{unrelated.NO_OVERLAP}`.", "",
                  f"| config | group | points / pair | max | pairs >= {many} points | points > 0.5 | points > 0.9 |"
                  f" lines / pair | max | pairs >= {many} lines | lines > 0.5 | lines > 0.9 |",
                  "|---|---|" + "---|" * 10]
        for n in have_u:
            r = results[n]["unrelated"]
            for g, sm in [("all", r["all"])] + list(r["groups"].items()):
                row = [n, g]
                for kind in ("points", "lines"):
                    k = sm[kind]
                    row += [_f(k["mean_per_pair"], 1), str(k["max_per_pair"]), _f(k[f"share_pairs_ge{many}"], 2),
                            str(k["num_above_0.5"]), str(k["num_above_0.9"])]
                lines.append("| " + " | ".join(row) + " |")
        lines += ["", "Score histograms (all groups but the no-overlap one; ten bins over [0, 1]):", ""]
        for n in have_u:
            a = results[n]["unrelated"]["all"]
            lines.append(f"* `{n}`: points {a['points']['score_hist']}, lines {a['lines']['score_hist']}")
        lines.append("")
    have_a = [n for n in results if "abstention" in results[n]]
    if have_a:
        lines += ["## 5. Precision-abstention (upright warped photos vs unrelated pairs)", "",
                  "A match is kept when its score > t. P: precision of the kept homography matches; kept: their "
                  "share; U: false matches per unrelated pair kept at the same t.", ""]
        for kind in ("points", "lines"):
            ths = results[have_a[0]]["abstention"][kind]["threshold"]
            lines += [f"{kind}:", "", "| config | " + " | ".join(f"t={t:g} P / kept / U" for t in ths) + " |",
                      "|---|" + "---|" * len(ths)]
            for n in have_a:
                c = results[n]["abstention"][kind]
                if kind == "lines" and n == SIFT_BASELINE:
                    continue
                lines.append(f"| {n} | " + " | ".join(f"{_f(p, 3)} / {_f(k, 2)} / {_f(u, 1)}" for p, k, u in
                                                      zip(c["precision"], c["kept"], c["unrelated_per_pair"])) + " |")
            lines.append("")
    return "\n".join(lines)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else str(float(x))
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, Path):
        return str(x)
    return x


# ----------------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------------


def load_eval_config(path: str | Path | None, quick: bool, sets: list[str]):
    conf = load_config(path or "matching_eval", kind=None)
    quick_block = conf.pop("quick", None)
    if quick and quick_block is not None:
        conf = OmegaConf.merge(conf, quick_block)
    conf = OmegaConf.merge(conf, OmegaConf.from_dotlist(list(sets)))
    for e in EVALS:  # every block sees the global seed
        conf[e]["seed"] = conf.seed
    return conf


def run(configs: list[str], evals: list[str], out: str | Path, quick: bool = False, eval_config=None,
        sets: list[str] = (), overrides: list[str] = ()) -> dict:
    """Run everything; returns ``{"results", "skipped", "meta", "markdown"}`` and writes the files."""
    bad = [e for e in evals if e not in EVALS]
    if bad:
        raise ValueError(f"Unknown evaluations {bad}; choose from {EVALS}")
    conf = load_eval_config(eval_config, quick, list(sets))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    per_config: dict[str, list[str]] = {c: [] for c in configs}
    for o in overrides:
        target, sep, kv = o.partition(":")
        if not sep or "=" not in kv:
            raise ValueError(f"--override must look like CONFIG:KEY=VALUE, got {o!r}")
        for c in configs if target == "all" else [target]:
            if c not in per_config:
                raise ValueError(f"--override names configuration {c!r}, not in --configs {configs}")
            per_config[c].append(kv)

    matchers, skipped = {}, {}
    for c in configs:
        m, m4 = build_matcher(c, per_config[c])
        if m is None:
            skipped[c] = m4
            print(f"[matching_eval] {c}: {m4}", file=sys.stderr)
        else:
            matchers[c] = (m, m4)

    data, example = {}, {}
    results: dict[str, dict] = {c: {} for c in matchers}
    if matchers:
        if "depth" in evals:
            data["depth"] = prepare_depth(conf.depth, out)
        if "homography" in evals:
            data["homography"] = prepare_homography(conf.homography)
        if "rotation" in evals:
            data["rotation"] = prepare_rotation(conf.rotation)
        if "unrelated" in evals:
            data["unrelated"] = prepare_unrelated(conf.unrelated, conf.homography, out)
    records: dict[str, dict] = {c: {} for c in matchers}
    for c, (m, m4) in matchers.items():
        safe = c.replace("/", "_").replace(".yaml", "")
        if "depth" in evals:
            print(f"[matching_eval] {c}: depth pairs ...", file=sys.stderr)
            results[c]["depth"] = run_depth(m, data["depth"], out, safe, example)
        if "homography" in evals:
            print(f"[matching_eval] {c}: homography ...", file=sys.stderr)
            results[c]["homography"] = run_homography(m, m4, data["homography"], conf.homography, out, safe,
                                                      records[c])
        if "rotation" in evals:
            print(f"[matching_eval] {c}: rotation ...", file=sys.stderr)
            results[c]["rotation"] = run_rotation(m, data["rotation"], conf.rotation)
        if "unrelated" in evals:
            print(f"[matching_eval] {c}: unrelated pairs ...", file=sys.stderr)
            results[c]["unrelated"] = run_unrelated(m, data["unrelated"])
            if "homography" in evals:
                results[c]["abstention"] = abstention(records[c], results[c]["unrelated"])
    for kind in ("points", "lines"):
        curves = {c: r["abstention"][kind] for c, r in results.items() if "abstention" in r
                  and (kind == "points" or c != SIFT_BASELINE)}
        if curves:
            unrelated.draw_abstention(curves, out / f"abstention_{kind}.png",
                                      f"{kind}: precision on warped photos vs abstention")
    meta = {"seed": int(conf.seed), "quick": bool(quick), "time_s": time.time() - t_start,
            "eval_config": OmegaConf.to_container(conf, resolve=True),
            "data_time_s": {k: v.get("time_s") for k, v in data.items() if isinstance(v, dict)}}
    md = format_markdown(results, skipped, meta)
    (out / "results.md").write_text(md + "\n")
    (out / "results.json").write_text(json.dumps(_jsonable({"meta": meta, "skipped": skipped, "results": results}),
                                                 indent=1) + "\n")
    return {"results": results, "skipped": skipped, "meta": meta, "markdown": md}


@cli_errors
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", nargs="+", default=[DEFAULT_CONFIG, "weightfree", "gluestick", SIFT_BASELINE],
                   help=f"configurations (names in configs/ or YAML paths; {SIFT_BASELINE}: the OpenCV baseline)")
    p.add_argument("--evals", nargs="+", default=list(EVALS), choices=EVALS)
    p.add_argument("--out", type=Path, default=Path("outputs") / "matching_eval")
    p.add_argument("--quick", action="store_true", help="smoke-test sizes (the quick block of the eval config)")
    p.add_argument("--eval-config", type=Path, default=None, help="default: the shipped matching_eval config")
    p.add_argument("--set", dest="sets", nargs="*", default=[], help="eval config overrides KEY=VALUE")
    p.add_argument("--override", dest="overrides", nargs="*", default=[],
                   help="configuration overrides CONFIG:KEY=VALUE (CONFIG may be 'all')")
    args = p.parse_args(argv)
    r = run(args.configs, args.evals, args.out, args.quick, args.eval_config, args.sets, args.overrides)
    print(r["markdown"])
    print(f"\nWrote {args.out / 'results.md'} and results.json", file=sys.stderr)
    return 0 if r["results"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
