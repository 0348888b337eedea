"""What adaptivity costs and saves, pair by pair, against the non-adaptive network.

    python -m gluestick_loc.evaluation.adaptive --runs RUN [RUN ...] [--features sift_gluestick]
        [--use localization] [--grid exit_share=0.9,0.95 prune_threshold=0.01,0.02 ...] [--json FILE]

A RUN is a scene folder of a localization run (``features.h5`` with the database and query
features, ``pairs.txt``). Every pair is matched by the non-adaptive network and by the adaptive
one under each setting of the grid (one after the other, in the same process, same threads), and
the table reports per setting: milliseconds per pair (median and total), blocks run, nodes per
block, the share of the non-adaptive point and line matches kept (recall) and of the adaptive
matches that are not non-adaptive ones (extra), pairs cut early, and pairs cut that would have
passed the use's pair-level support (``matcher.support``: the pair abstains there anyway below it).
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ..cli import cli_errors


def _agreement(ref: np.ndarray, got: np.ndarray) -> tuple[int, int, int]:
    """(reference matches, of them also in ``got``, matches of ``got`` not in ``ref``) of matches0 arrays."""
    r, g = ref >= 0, got >= 0
    same = int((r & g & (ref == got)).sum())
    return int(r.sum()), same, int(g.sum()) - same


def evaluate(matcher_conf: dict, support: dict, runs: list[Path], settings: list[dict], max_pairs: int | None = None,
             seed: int = 0) -> dict[str, Any]:
    """Per setting (an ``adaptive`` dict, merged over ``matcher_conf['adaptive']``) the figures
    of the module doc, over the pairs of ``runs``."""
    from ..abstention import SupportConf, support as pair_support
    from ..datasets.pairs import parse_pairs
    from ..features import from_storage
    from ..models.matcher import GlueStickMatcher
    from ..utils.h5 import open_h5, read_group

    sconf = SupportConf.make(support)
    base = {**matcher_conf, "adaptive": {**matcher_conf.get("adaptive", {}), "enabled": False}}
    reference = GlueStickMatcher(base)
    adaptive = [GlueStickMatcher({**matcher_conf, "adaptive": {**matcher_conf.get("adaptive", {}), **s, "enabled": True}})
                for s in settings]
    for s, m in zip(settings, adaptive):
        if m.model.confidence_heads is None:
            raise FileNotFoundError(f"Adaptive setting {s}: the matcher has no confidence heads (see the warning above)")
    rng = np.random.default_rng(seed)
    rows: list[list[dict]] = [[] for _ in range(len(settings) + 1)]
    for run in runs:
        pairs = parse_pairs(run / "pairs.txt")
        if max_pairs is not None and len(pairs) > max_pairs:
            pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), max_pairs, replace=False))]
        with open_h5(run / "features.h5") as fh:
            feats = {}
            for name in {n for p in pairs for n in p}:
                if name not in fh:
                    raise KeyError(f"{run / 'features.h5'} has no features of {name!r} (named in {run / 'pairs.txt'})")
                feats[name] = from_storage(read_group(fh, name, fh.filename), name)
        reference(feats[pairs[0][0]], feats[pairs[0][1]])  # warm-up
        for q, d in tqdm(pairs, desc=f"adaptive {run.name}", unit="pair"):
            outs = []
            for i, m in enumerate([reference, *adaptive]):
                t = time.perf_counter()
                out = m(feats[q], feats[d])
                outs.append((out, (time.perf_counter() - t) * 1e3))
            ref = outs[0][0]
            passes = pair_support(ref, sconf) >= sconf.min_support
            for i, (out, ms) in enumerate(outs):
                stats = out.get("adaptive", {})
                points = _agreement(ref["matches0"], out["matches0"])
                lines = _agreement(ref["line_matches0"], out["line_matches0"])
                rows[i].append({"run": str(run), "pair": f"{q} {d}", "ms": ms, "blocks": stats.get("blocks"),
                                "nodes_per_block": stats.get("nodes_per_block"), "abstained": stats.get("abstained", False),
                                "passes": bool(passes), "points": points, "lines": lines})

    def summary(r: list[dict]) -> dict[str, Any]:
        kept = [x for x in r if x["passes"]]  # recall over the pairs the use keeps
        pts = np.array([x["points"] for x in kept]).reshape(-1, 3).sum(0)
        lns = np.array([x["lines"] for x in kept]).reshape(-1, 3).sum(0)
        blocks = [x["blocks"] for x in r if x["blocks"] is not None]
        first = [x["nodes_per_block"][0] for x in r if x["nodes_per_block"]]
        last = [x["nodes_per_block"][-1] for x in r if x["nodes_per_block"]]
        return {"pairs": len(r), "ms_median": statistics.median(x["ms"] for x in r), "ms_total": sum(x["ms"] for x in r),
                "blocks_mean": float(np.mean(blocks)) if blocks else None,
                "exit_histogram": {str(b): blocks.count(b) for b in sorted(set(blocks))},
                "nodes_last_block_share": float(np.sum(last) / np.sum(first)) if first else None,
                "point_recall": float(pts[1] / max(pts[0], 1)), "point_extra": float(pts[2] / max(pts[0], 1)),
                "line_recall": float(lns[1] / max(lns[0], 1)), "line_extra": float(lns[2] / max(lns[0], 1)),
                "cut_early": sum(x["abstained"] for x in r),
                "cut_but_passes": sum(x["abstained"] and x["passes"] for x in r),
                "pairs_passing": len(kept)}

    out = {"runs": [str(r) for r in runs], "support": sconf.to_dict(), "reference": summary(rows[0]),
           "settings": [{"adaptive": s, **summary(r)} for s, r in zip(settings, rows[1:])],
           "threads": torch.get_num_threads()}
    ref_total = out["reference"]["ms_total"]
    for s, r in zip(out["settings"], rows[1:]):
        s["speedup"] = ref_total / s["ms_total"] if s["ms_total"] else None
        s["per_run"] = per_run(rows[0], r)
    out["pairs"] = {"reference": rows[0], **{json.dumps(s, sort_keys=True): r for s, r in zip(settings, rows[1:])}}
    return out


def per_run(reference: list[dict], rows: list[dict]) -> dict[str, dict[str, Any]]:
    """Per run of a setting's pair rows (aligned with the reference's): pairs, speed-up (total
    milliseconds of the reference over the setting's), pairs cut early and cut but passing. What
    early abstention saves depends on how many retrieved images show something else."""
    out: dict[str, dict[str, Any]] = {}
    for ref, row in zip(reference, rows):
        r = out.setdefault(row["run"], {"pairs": 0, "ms_reference": 0.0, "ms": 0.0, "cut_early": 0, "cut_but_passes": 0})
        r["pairs"] += 1
        r["ms_reference"] += ref["ms"]
        r["ms"] += row["ms"]
        r["cut_early"] += bool(row["abstained"])
        r["cut_but_passes"] += bool(row["abstained"] and row["passes"])
    for r in out.values():
        r["speedup"] = r["ms_reference"] / r["ms"] if r["ms"] else None
    return out


def parse_grid(items: list[str]) -> list[dict]:
    """``key=v1,v2`` items -> every combination as a list of dicts (numbers parsed)."""
    keys, values = [], []
    for item in items:
        if "=" not in item:
            raise ValueError(f"--grid items are key=v1,v2,...; got {item!r}")
        k, v = item.split("=", 1)
        keys.append(k)
        values.append([json.loads(x) for x in v.split(",")])
    return [dict(zip(keys, combo)) for combo in itertools.product(*values)] or [{}]


def markdown(result: dict) -> str:
    """The table of a ``--json`` result with its caption (``docs_tables`` generator), then, when the
    result has them, the speed-up and the cut pairs of every setting per run."""
    text = (table(result) + f"\n\n{result['reference']['pairs']} pairs of {len(result['runs'])} runs, "
            f"{result['threads']} threads; recall and extra over the {result['reference']['pairs_passing']} pairs "
            f"that pass the use's support ({result['support']['min_support']:g}); speed-up: total milliseconds of the "
            f"non-adaptive network over the adaptive one in the same run.\n")
    if all("per_run" in s for s in result["settings"]) and len(result["runs"]) > 1:
        text += "\n" + run_table(result) + "\n\nPer run: speed-up, pairs cut early / cut but passing, of its pairs.\n"
    return text


def run_table(result: dict) -> str:
    """Per run (rows) and setting (columns, named by the keys that vary): speed-up, cut / cut but passing."""
    varied = varied_keys(result)
    names = [", ".join(f"{k}={v}" for k, v in s["adaptive"].items() if k in varied) or "defaults"
             for s in result["settings"]]
    lines = ["| run | pairs | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for run, first in result["settings"][0]["per_run"].items():
        cells = [f"{r['speedup']:.2f}x, {r['cut_early']} / {r['cut_but_passes']}"
                 for r in (s["per_run"][run] for s in result["settings"])]
        lines.append(f"| {run} | {first['pairs']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def varied_keys(result: dict) -> set[str]:
    """The adaptive keys whose value differs between the settings (all keys with one setting)."""
    keys = {k for s in result["settings"] for k in s["adaptive"]}
    if len(result["settings"]) < 2:
        return keys
    return {k for k in keys if len({json.dumps(s["adaptive"].get(k)) for s in result["settings"]}) > 1}


def table(result: dict) -> str:
    lines = ["| setting | ms / pair (median) | speed-up (total) | blocks | nodes left | point recall | point extra "
             "| line recall | line extra | cut early | cut but passing |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    r = result["reference"]
    lines.append(f"| non-adaptive | {r['ms_median']:.1f} | 1.00x | {r['blocks_mean'] or '-'} | 1.00 | 1.000 | 0.000 "
                 f"| 1.000 | 0.000 | 0 | 0 / {r['pairs_passing']} |")
    for s in result["settings"]:
        name = ", ".join(f"{k}={v}" for k, v in s["adaptive"].items()) or "defaults"
        lines.append(f"| {name} | {s['ms_median']:.1f} | {s['speedup']:.2f}x | {s['blocks_mean']:.2f} | "
                     f"{s['nodes_last_block_share']:.2f} | {s['point_recall']:.3f} | {s['point_extra']:.3f} | "
                     f"{s['line_recall']:.3f} | {s['line_extra']:.3f} | {s['cut_early']} | "
                     f"{s['cut_but_passes']} / {s['pairs_passing']} |")
    return "\n".join(lines)


@cli_errors
def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=Path, nargs="+", required=True)
    p.add_argument("--features", default="sift_gluestick")
    p.add_argument("--use", choices=("two_view", "localization"), default="localization",
                   help="whose matcher settings (localization: localization_matcher over matcher)")
    p.add_argument("--grid", nargs="*", default=[], help="adaptive settings to compare, key=v1,v2 ...")
    p.add_argument("--max-pairs", type=int, default=None, help="pairs per run (random subset)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    for run in a.runs:
        for name in ("features.h5", "pairs.txt"):
            if not (run / name).is_file():
                raise FileNotFoundError(f"{run / name} not found: --runs takes scene folders of a localization run")
    from ..config import load_config, to_dict
    from ..matcher_use import for_localization

    torch.set_num_threads(a.threads)
    conf = load_config(a.features)
    conf = to_dict(for_localization(conf) if a.use == "localization" else conf)
    mconf = conf["matcher"]
    if mconf.get("name") != "gluestick":
        raise ValueError(f"--features {a.features}: its matcher is {mconf.get('name')!r}, not gluestick")
    support = mconf.get("support") or {}
    mconf = {k: v for k, v in mconf.items() if k not in ("name", "support", "verification")}
    result = evaluate({**mconf, "device": "cpu"}, support, a.runs, parse_grid(a.grid), a.max_pairs)
    print(table(result))
    if a.json:
        from ..utils.fs import atomic_write_json
        from ..utils.machine import run_record

        atomic_write_json(a.json, {**result, **run_record("gluestick_loc.evaluation.adaptive", argv)})
    return result


if __name__ == "__main__":
    main()
