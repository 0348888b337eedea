"""Choose the two-view pair support (``matcher.support``) on validation pools, hard pairs included.

    python -m gluestick_loc.evaluation.support_sweep [--config configs/train/abstention.yaml]
        [--features sift_gluestick] [--out outputs/support_sweep] [--set KEY=VALUE ...]

The validation pools of a training configuration (``val.pools``: photos under homographies, RGB-D
pairs of default and ``hard`` synthetic scenes, and a negative pool of images of different places,
every match wrong) are matched once by the features config's two-view matcher -- the network, its
thresholds and its geometric verification, with the support rule off. Each candidate rule of
:data:`CANDIDATES` is then applied to those MatchDicts exactly (it only empties pairs,
:mod:`gluestick_loc.abstention`). No photo of the matching evaluation's held-out split is in these
pools (see the config).

The pick: among the candidates that keep the negative pool at most one point and one line match
per pair with no pair at 15 point matches or more, the one that keeps the most true pairs of the
hard pools (then of all pools); ties go to the stricter. Writes ``results.json`` and ``results.md``.
"""

from __future__ import annotations

import argparse
import copy
import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..abstention import SupportConf, apply
from ..cli import cli_errors
from ..config import load_config, to_dict
from ..utils.fs import atomic_write_json, atomic_write_text

logger = logging.getLogger(__name__)

CANDIDATES: list[SupportConf] = [
    SupportConf(0),
    SupportConf(15, 0.0),  # the points-only rule this replaces
    *[SupportConf(m, w, t) for m in (10, 15, 20) for w in (0.25, 0.5, 1.0) for t in (0.1, 0.3, 0.5)],
]
NEGATIVE_LIMIT = 1.0  # matches per unrelated pair, points and lines alike
NEGATIVE_MAX_POINTS = 15  # no unrelated pair may keep this many point matches


def label(c: SupportConf) -> str:
    if not c.active:
        return "off"
    if c.line_weight == 0:
        return f"{c.min_support:g} points"
    return f"{c.min_support:g}: points + {c.line_weight:g} x lines >= {c.line_threshold:g}"


def match_pools(train_config: str | Path, features: str, sets: Sequence[str] = ()) -> dict[str, list[dict]]:
    """``{pool: [{"matches": MatchDict, "labels": ..., "lines0": (L0,2,2)}]}`` of every scored
    validation pool, matched by ``features``' two-view matcher with its support rule off."""
    from ..models import build_matcher
    from ..training.cache import unpack_pair
    from ..training.trainer import Trainer

    trainer = Trainer(load_config(train_config, list(sets), kind="train"), progress=False)
    trainer.setup(initialise=False, training_pools=False)
    fconf = load_config(features, ["matcher.support.min_support=0"])
    matcher = build_matcher(fconf.matcher)
    out: dict[str, list[dict]] = {}
    for name, entries in trainer.scored_val_pools().items():
        rows = []
        for e in entries:
            f0, f1, lab = unpack_pair(e)
            rows.append({"matches": matcher(f0, f1), "labels": lab, "lines0": f0["lines"]})
        out[name] = rows
        logger.info("Matched validation pool %s: %d pairs", name, len(rows))
    return out


def score(pools: dict[str, list[dict]], cand: SupportConf, negative: Sequence[str]) -> dict[str, dict[str, float]]:
    """Per pool: the trainer's point / line metrics of the candidate's matches, the share of
    pairs kept, and (negative pools) the most point matches any pair kept."""
    from ..training.trainer import PairScores

    out = {}
    for name, rows in pools.items():
        sc = PairScores()
        kept, max_points = 0, 0
        for r in rows:
            m = apply(copy.deepcopy(r["matches"]), cand)
            lab = r["labels"]
            n = int((m["matches0"] >= 0).sum())
            kept += int(n + (m["line_matches0"] >= 0).sum() > 0)
            max_points = max(max_points, n)
            sc.add(m["matches0"], lab["gt_matches0"], lab["gt_matches1"], m["line_matches0"],
                   m["line_matching_scores0"], lab["gt_line_matches0"], lab["gt_line_matches1"], r["lines0"])
        out[name] = {**sc.summary(), "pairs_kept": kept / max(1, len(rows)), "max_points": max_points,
                     "negative": name in negative}
    return out


def pick(results: list[dict], hard: Sequence[str]) -> int:
    """Index of the chosen candidate (module docstring)."""
    ok = []
    for i, r in enumerate(results):
        negs = [m for m in r["pools"].values() if m["negative"]]
        if all(m["points_per_pair"] <= NEGATIVE_LIMIT and m["lines_per_pair"] <= NEGATIVE_LIMIT
               and m["max_points"] < NEGATIVE_MAX_POINTS for m in negs):
            ok.append(i)
    if not ok:
        raise ValueError("No candidate keeps the negative pool within its limits; widen CANDIDATES")

    def key(i):
        pools = results[i]["pools"]
        true = [m for m in pools.values() if not m["negative"]]
        hard_kept = np.mean([pools[h]["pairs_kept"] for h in hard]) if hard else 0.0
        c = results[i]["support"]
        return (round(hard_kept, 6), round(float(np.mean([m["pairs_kept"] for m in true])), 6),
                c["min_support"], -c["line_weight"], c["line_threshold"])

    return max(ok, key=key)


def markdown(results: list[dict], chosen: int) -> str:
    pools = list(results[0]["pools"])
    head = ["| support | " + " | ".join(pools) + " |", "|" + "---|" * (len(pools) + 1)]
    rows = []
    for i, r in enumerate(results):
        cells = []
        for p in pools:
            m = r["pools"][p]
            if m["negative"]:
                cells.append(f"{m['points_per_pair']:.2f} / {m['lines_per_pair']:.2f} per pair, max {m['max_points']}")
            else:
                cells.append(f"kept {100 * m['pairs_kept']:.0f} %, P {m['point_precision']:.3f} / "
                             f"R {m['point_recall']:.3f}, line AP {m['line_ap']:.3f}")
        name = f"**{r['label']}**" if i == chosen else r["label"]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(head + rows) + f"\n\nPicked: **{results[chosen]['label']}**.\n"


@cli_errors
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="train/abstention", help="training config whose val.pools are used")
    p.add_argument("--features", default="sift_gluestick")
    p.add_argument("--out", type=Path, default=Path("outputs") / "support_sweep")
    p.add_argument("--set", dest="sets", nargs="*", default=[], help="training config overrides KEY=VALUE")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s %(levelname)s] %(message)s",
                        datefmt="%H:%M:%S")
    conf = to_dict(load_config(args.config, args.sets, kind="train"))
    val = conf["val"]["pools"]
    negative = [n for n, v in val.items() if v.get("kind") == "negative"]
    hard = [n for n, v in val.items() if v.get("kind") == "depth" and v.get("score", True)
            and all(s.get("preset") == "hard" for s in v.get("scenes", []))]
    pools = match_pools(args.config, args.features, args.sets)
    results = [{"label": label(c), "support": c.to_dict(), "pools": score(pools, c, negative)} for c in CANDIDATES]
    chosen = pick(results, hard)
    md = markdown(results, chosen)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "results.json", {"config": str(args.config), "features": args.features,
                                                  "sets": args.sets, "hard_pools": hard, "negative_pools": negative,
                                                  "results": results, "chosen": results[chosen]})
    atomic_write_text(args.out / "results.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def markdown_from_json(data: dict) -> str:
    """:func:`markdown` of a ``results.json`` this module wrote (the docs' tables are made so)."""
    results = data["results"]
    chosen = next(i for i, r in enumerate(results) if r["label"] == data["chosen"]["label"])
    return markdown(results, chosen)
