"""Choose localization's matcher settings on localization validation scenes, default and hard.

    python -m gluestick_loc.evaluation.localization_settings [--out outputs/localization_settings]
        [--seeds 5 6] [--features sift_gluestick] [--quick]

Localization verifies matches against the 3D map with its hybrid RANSAC, so the thresholds and
the pair-level support it matches with (``localization_matcher`` of a features config) are
chosen here, on localization recall, not inherited from two-view abstention. Per validation
scene (synthetic 7-Scenes stairs and room and InLoc-layout stairs, each ``default`` and
``hard``, at seeds that no reported table uses) the stages run once up to the lifted database
with the loosest candidate (the lowest point threshold, no support rule). Each candidate is then
applied to those matches exactly -- a match above a higher threshold is the same mutual nearest
neighbour, and the support rule only empties pairs (:mod:`gluestick_loc.abstention`) -- and the
queries are localized with points + lines and with points only.

Writes ``results.json`` (every scene x candidate x variant) and ``results.md`` (recall per
candidate, and the rule that picked one) in ``--out``. The pick: the highest points + lines
recall averaged over every validation scene, default and hard alike; ties go to the stricter
candidate (higher point threshold, then higher support).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import h5py
import numpy as np

from ..abstention import SupportConf, apply
from ..cli import cli_errors
from ..config import load_config, to_dict
from ..datasets import synthetic
from ..stages import localize
from .localization import threshold_key
from ..datasets.scene import inloc_scene, sevenscenes_scene
from ..pipeline import run_scene, variant_localize_conf
from ..utils.fs import atomic_write_json, atomic_write_text
from ..utils.h5 import list_entries

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Candidate:
    """One setting of localization's matcher: point / line thresholds and the pair support."""

    name: str
    point_threshold: float
    line_threshold: float
    support: SupportConf

    def overrides(self) -> list[str]:
        s = self.support
        return [f"localization_matcher.filter_threshold={self.point_threshold}",
                f"localization_matcher.line_filter_threshold={self.line_threshold}",
                f"localization_matcher.support.min_support={s.min_support}",
                f"localization_matcher.support.line_weight={s.line_weight}",
                f"localization_matcher.support.line_threshold={s.line_threshold}"]


def _c(name: str, tp: float, min_support: float = 0.0, w: float = 0.0, tl: float = 0.0) -> Candidate:
    return Candidate(name, tp, 0.05, SupportConf(min_support, w, tl))


CANDIDATES = [
    _c("0.4 + 15 points (two-view rule)", 0.4, 15),
    _c("0.4, no support", 0.4),
    _c("0.3, no support", 0.3),
    _c("0.2, no support", 0.2),
    _c("0.2 + 15 points", 0.2, 15),
    _c("0.2 + joint 10 (lines x0.5 >= 0.3)", 0.2, 10, 0.5, 0.3),
    _c("0.2 + joint 15 (lines x0.5 >= 0.3)", 0.2, 15, 0.5, 0.3),
    _c("0.3 + joint 10 (lines x0.5 >= 0.3)", 0.3, 10, 0.5, 0.3),
    _c("0.2 + joint 6 (lines x1 >= 0.2)", 0.2, 6, 1.0, 0.2),
]
VARIANTS = {"points_lines": {"method": "hybrid", "use_points": True, "use_lines": True},
            "points": {"method": "hybrid", "use_points": True, "use_lines": False}}
# (layout, scene): validation scenes; 7-Scenes at 5 cm / 5 deg, InLoc at 0.25 m / 10 deg
SCENES = (("7scenes", "stairs"), ("7scenes", "room"), ("inloc", "stairs"))
VALIDATION_SEEDS = (5, 6)  # the reported tables use seeds 0-2; training uses neither (see docs)


def filter_matches(src: Path, dst: Path, cand: Candidate) -> None:
    """``src`` matches.h5 (made with thresholds at most the candidate's and no support rule) with
    the candidate applied: point / line matches below its thresholds removed, then its support
    rule. Written to a temporary name and renamed."""
    tmp = dst.with_name(dst.name + ".tmp")
    with h5py.File(src, "r") as fin, h5py.File(tmp, "w") as fout:
        for name in list_entries(fin):
            g = fin[name]
            m = {k: g[k][()] for k in g.keys()}
            if "matches0" in m:
                low = m["matching_scores0"] <= cand.point_threshold  # the network keeps score > threshold
                m["matches0"] = np.where(low, -1, m["matches0"])
                m["matching_scores0"] = np.where(low, 0, m["matching_scores0"]).astype(np.float32)
            if "line_matches0" in m:
                low = m["line_matching_scores0"] <= cand.line_threshold
                m["line_matches0"] = np.where(low, -1, m["line_matches0"])
                m["line_matching_scores0"] = np.where(low, 0, m["line_matching_scores0"]).astype(np.float32)
            apply(m, cand.support)
            out = fout.require_group(name)
            out.attrs.update(dict(g.attrs))  # e.g. the entry's input digest
            for k, v in m.items():
                out.create_dataset(k, data=v)
    tmp.replace(dst)


def _scene(layout: str, scene: str, root: Path, conf):
    if layout == "7scenes":
        return sevenscenes_scene(root, scene, to_dict(conf.dataset), conf.evaluation.thresholds)
    return inloc_scene(root, None, None, conf.evaluation.thresholds)


def run_validation_scene(layout: str, scene: str, preset: str, seed: int, out: Path, features: str,
                         candidates: Sequence[Candidate], num_query: int, scale: float) -> list[dict[str, Any]]:
    """Every candidate on one validation scene; returns one record per candidate and variant."""
    name = f"{layout}_{scene}_{preset}_s{seed}"
    data = out / "data" / name
    root = data / scene if layout == "7scenes" else data
    if synthetic.finished_metadata(root) is None:
        shutil.rmtree(data, ignore_errors=True)
        synthetic.generate(layout, scene, data, seed=seed, num_query=num_query, scale=scale, preset=preset)
    config = "localization/sevenscenes" if layout == "7scenes" else "localization/inloc"
    loosest = min(candidates, key=lambda c: (c.point_threshold, c.line_threshold))
    base = [f"features={features}", "figures.num_queries=0", *loosest.overrides(),
            "localization_matcher.support.min_support=0"]
    conf = load_config(config, base, kind="localization")
    task = _scene(layout, scene, data, conf)
    work = out / "runs" / name
    run_scene(task, conf, work, None, until="lift")
    threshold = [tuple(t) for t in conf.evaluation.thresholds][0]
    records = []
    for k, cand in enumerate(candidates):
        cdir = work / f"candidate-{k}"
        cdir.mkdir(parents=True, exist_ok=True)
        filter_matches(work / "matches.h5", cdir / "matches.h5", cand)
        for vname, variant in VARIANTS.items():
            metrics = localize.main(variant_localize_conf(conf, variant), task, work / "pairs.txt",
                                    work / "features.h5", cdir / "matches.h5", work / "lifted.h5", cdir / vname,
                                    variant["method"], {"num_queries": 0})
            recall = 100.0 * metrics["recall"][threshold_key(*threshold)]
            records.append({"scene": name, "layout": layout, "preset": preset, "seed": seed, "candidate": cand.name,
                            "variant": vname, "recall": recall, "num_failed": metrics["num_failed"],
                            "num_queries": metrics["num_queries"]})
            logger.info("%s | %s | %s: %.1f %%", name, cand.name, vname, recall)
    return records


def pick(records: list[dict], candidates: Sequence[Candidate]) -> tuple[str, dict[str, dict[str, float]]]:
    """The candidate the module docstring's rule picks, and the means it was picked on."""
    means: dict[str, dict[str, float]] = {}
    for cand in candidates:
        rows = [r for r in records if r["candidate"] == cand.name and r["variant"] == "points_lines"]
        means[cand.name] = {p: float(np.mean([r["recall"] for r in rows if r["preset"] == p]))
                            for p in ("default", "hard") if any(r["preset"] == p for r in rows)}
    for cand in candidates:
        rows = [r["recall"] for r in records if r["candidate"] == cand.name and r["variant"] == "points_lines"]
        means[cand.name]["all"] = float(np.mean(rows))
    chosen = max(candidates, key=lambda c: (round(means[c.name]["all"], 6), c.point_threshold, c.support.min_support))
    return chosen.name, means


def markdown(records: list[dict], candidates: Sequence[Candidate], chosen: str | None, means: Mapping) -> str:
    """The recall table; ``chosen`` None: a comparison of settings (no pick is made or marked)."""
    scenes = list(dict.fromkeys(r["scene"] for r in records))
    head = "| candidate | " + " | ".join(scenes) + " | mean default | mean hard | mean |"
    what = "validation scene" if chosen is not None else "scene (a comparison: no setting is chosen here)"
    lines = [f"Recall of points + lines / points only (%) per {what}.", "", head,
             "|" + "---|" * (len(scenes) + 4)]
    for cand in candidates:
        cells = []
        for s in scenes:
            pl = [r for r in records if r["scene"] == s and r["candidate"] == cand.name and r["variant"] == "points_lines"]
            po = [r for r in records if r["scene"] == s and r["candidate"] == cand.name and r["variant"] == "points"]
            cells.append(f"{pl[0]['recall']:.0f} / {po[0]['recall']:.0f}" if pl and po else "-")
        m = means[cand.name]
        mark = "**" if cand.name == chosen else ""
        lines.append(f"| {mark}{cand.name}{mark} | " + " | ".join(cells)
                     + "".join(f" | {m[p]:.1f}" if p in m else " | -" for p in ("default", "hard")) + f" | {m['all']:.1f} |")
    if chosen is not None:
        lines += ["", f"Picked: **{chosen}** (highest points + lines recall averaged over all validation scenes; "
                      "ties to the stricter)."]
    return "\n".join(lines) + "\n"


@cli_errors
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("outputs") / "localization_settings")
    p.add_argument("--seeds", type=int, nargs="+", default=list(VALIDATION_SEEDS))
    p.add_argument("--features", default="sift_gluestick", help="features config whose matcher is tuned")
    p.add_argument("--presets", nargs="+", default=["default", "hard"], choices=["default", "hard"])
    p.add_argument("--scenes", nargs="+", default=[f"{a}/{b}" for a, b in SCENES],
                   help="layout/scene pairs, e.g. 7scenes/stairs inloc/stairs")
    p.add_argument("--num-query", type=int, default=None, help="queries per scene (default: 20 for 7-Scenes, 10 for InLoc)")
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--candidates", nargs="+", type=int, help="indices into CANDIDATES (default: all); with "
                   "--seeds of reported tables this compares settings, it does not choose them")
    p.add_argument("--quick", action="store_true", help="smoke-test sizes (numbers not meaningful)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s %(levelname)s] %(message)s",
                        datefmt="%H:%M:%S")
    scenes = []
    for s in args.scenes:
        layout, _, scene = s.partition("/")
        if layout not in synthetic.LAYOUTS or scene not in synthetic.SCENES:
            raise ValueError(f"--scenes {s!r}: expected layout/scene with layout in {synthetic.LAYOUTS} "
                             f"and scene in {synthetic.SCENES}")
        scenes.append((layout, scene))
    scale = 0.4 if args.quick else args.scale
    candidates = [CANDIDATES[i] for i in args.candidates] if args.candidates else CANDIDATES
    records: list[dict] = []
    for seed in args.seeds:
        for preset in args.presets:
            for layout, scene in scenes:
                n = 3 if args.quick else args.num_query or (20 if layout == "7scenes" else 10)
                records += run_validation_scene(layout, scene, preset, seed, args.out, args.features,
                                                candidates, n, scale)
    chosen, means = pick(records, candidates)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "results.json", {
        "features": args.features, "seeds": args.seeds, "presets": args.presets, "scenes": args.scenes,
        "candidates": [{"name": c.name, "point_threshold": c.point_threshold, "line_threshold": c.line_threshold,
                        "support": c.support.to_dict()} for c in candidates],
        "records": records, "means": means, "chosen": chosen, "comparison": bool(args.candidates)})
    md = markdown(records, candidates, None if args.candidates else chosen, means)
    atomic_write_text(args.out / "results.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def markdown_from_json(data: Mapping[str, Any]) -> str:
    """:func:`markdown` of a ``results.json`` this module wrote (the docs' tables are made so)."""
    cands = [Candidate(c["name"], c["point_threshold"], c["line_threshold"], SupportConf.make(c["support"]))
             for c in data["candidates"]]
    return markdown(data["records"], cands, None if data.get("comparison") else data["chosen"], data["means"])
