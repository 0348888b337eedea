"""Train GlueStick's confidence heads with the matcher frozen (``models.adaptive``).

    python -m gluestick_loc.training.heads --features sift_gluestick --runs RUN [RUN ...] \
        --val-runs RUN [RUN ...] [--out gluestick_loc/assets/gluestick_sift_small_heads.pt]

A RUN is a scene folder a localization pipeline wrote (``features.h5`` with the database and the
query features, ``pairs.txt`` of retrieved pairs): the pairs the matcher meets in use, right ones
and wrong ones. The frozen network matches every pair once and records its node states after each
block; the labels are its own outputs, so no ground truth is needed:

* confidence: the node's assignment from that block's states (final projections + dual-softmax)
  equals its final one, point match and, for a junction node, the line matches through it;
* point: the node is in a final point match at ``--point-threshold`` (0.2: the loosest in use);
* line: the node is an endpoint of a final line match (at the matcher's line threshold).

Nodes that are in no final match are subsampled (``--keep-unmatched``) and weighted back, so the
probabilities stay calibrated: their sum estimates the number of matches (early abstention).
Writes the heads and a JSON of per-block validation figures beside them.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..cli import cli_errors
from ..models.adaptive import PROBS, ConfidenceHeads, assignment_features, save_heads
from ..models.assignment import mutual_matches

logger = logging.getLogger(__name__)


def node_labels(model: Any, data: dict, point_threshold: float
                ) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor, torch.Tensor]:
    """Run the frozen network on one pair: the node rows after every block but the last
    ([N0+N1, D] each), their assignment features ([N0+N1, 4] each, ``assignment_features``), the
    labels [num_blocks - 1, N0+N1, 3] (``PROBS`` order) and whether each node is matched at the
    end [N0+N1] (points or lines)."""
    with torch.no_grad():  # not inference_mode: the stored states feed the heads' autograd
        pred = model(data, block_states=True)
    line_thr = model.conf["line_filter_threshold"]
    line_thr = model.conf["filter_threshold"] if line_thr is None else line_thr
    n0, n1 = data["keypoints0"].shape[1], data["keypoints1"].shape[1]
    junc = [data["lines_junc_idx0"].flatten(1, 2), data["lines_junc_idx1"].flatten(1, 2)]
    with_lines = junc[0].shape[1] > 0 and junc[1].shape[1] > 0

    def decisions(p: dict) -> tuple[torch.Tensor, torch.Tensor]:
        m = mutual_matches(p["log_assignment"], point_threshold)
        points = torch.cat([m[0][0], m[1][0]])  # [N0+N1] the other image's node or -1
        lines = (mutual_matches(p["line_log_assignment"], line_thr) if with_lines else None)
        return points, lines

    def line_nodes(lines, values0, values1) -> torch.Tensor:
        """Per node: min over the lines through it of per-line values (1 where no line)."""
        out = torch.ones(n0 + n1)
        if lines is None:
            return out
        for i, (j, v) in enumerate(((junc[0][0], values0), (junc[1][0] + n0, values1))):
            per_end = v.float().repeat_interleave(2)
            out.scatter_reduce_(0, j, per_end, reduce="amin")
        return out

    final_points, final_lines = decisions(pred)
    point_target = (final_points >= 0).float()
    if with_lines:
        lm0, lm1 = final_lines[0][0], final_lines[1][0]
        # a node is a line endpoint of a match when any of its lines is matched: 1 - min(unmatched)
        line_target = 1 - line_nodes(final_lines, (lm0 < 0), (lm1 < 0))
    else:
        line_target = torch.zeros(n0 + n1)
    labels, features = [], []
    states = pred["block_states"][:-1]
    for x in states:
        with torch.no_grad():
            sub = model._match(x[:, :n0], x[:, n0:], junc[0], junc[1], with_lines)
        features.append(assignment_features(sub, junc[0], junc[1], with_lines))
        points, lines = decisions(sub)
        same = (points == final_points).float()
        if with_lines:
            same_lines = line_nodes(lines, lines[0][0] == lm0, lines[1][0] == lm1)
            same = same * same_lines
        labels.append(torch.stack([same, point_target, line_target], 1))
    matched = (point_target > 0) | (line_target > 0)
    return [x[0].float() for x in states], features, torch.stack(labels), matched


def collect(model: Any, runs: Iterable[Path], point_threshold: float, keep_unmatched: float,
            max_pairs: int | None, seed: int) -> dict[str, Any]:
    """States, labels and sample weights of every pair of ``runs`` (see the module doc)."""
    from ..datasets.pairs import parse_pairs
    from ..features import from_storage
    from ..models.matcher import GlueStickMatcher
    from ..utils.h5 import open_h5, read_group

    rng = np.random.default_rng(seed)
    xs: list[list[torch.Tensor]] = []
    fs: list[list[torch.Tensor]] = []
    ys: list[torch.Tensor] = []
    ws: list[torch.Tensor] = []
    pairs_total = 0
    to_batch = GlueStickMatcher._to_batch
    for run in runs:
        pairs = parse_pairs(run / "pairs.txt")
        if max_pairs is not None and len(pairs) > max_pairs:
            pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), max_pairs, replace=False))]
        with open_h5(run / "features.h5") as fh:
            cache: dict[str, dict] = {}

            def feats(name: str) -> dict:
                if name not in cache:
                    if name not in fh:
                        raise KeyError(f"{run / 'features.h5'} has no features of {name!r} (named in pairs.txt)")
                    cache[name] = from_storage(read_group(fh, name, fh.filename), name)
                return cache[name]

            for q, d in tqdm(pairs, desc=f"heads data {run.name}", unit="pair"):
                holder = type("B", (), {"device": torch.device("cpu"), "model": model})()
                data = {**to_batch(holder, feats(q), 0), **to_batch(holder, feats(d), 1)}
                if data["keypoints0"].shape[1] == 0 or data["keypoints1"].shape[1] == 0:
                    continue
                states, features, labels, matched = node_labels(model, data, point_threshold)
                keep = matched | torch.from_numpy(rng.random(len(matched)) < keep_unmatched)
                w = torch.where(matched, 1.0, 1.0 / keep_unmatched)[keep]
                xs.append([s[keep].half() for s in states])
                fs.append([f[keep] for f in features])
                ys.append(labels[:, keep].bool())
                ws.append(w)
                pairs_total += 1
    if not xs:
        raise ValueError("No pair to learn from in the runs given")
    blocks = len(xs[0])
    return {"x": [torch.cat([x[b] for x in xs]) for b in range(blocks)],
            "f": [torch.cat([f[b] for f in fs]) for b in range(blocks)],
            "y": torch.cat(ys, 1), "w": torch.cat(ws), "pairs": pairs_total}


def train(heads: ConfidenceHeads, data: dict[str, Any], steps: int, lr: float, batch: int, seed: int) -> None:
    """Weighted binary cross-entropy of each block's head on its block's states (Adam, cosine
    schedule, ``steps`` random batches)."""
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(heads.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    n = len(data["w"])
    heads.train()
    for _ in tqdm(range(steps), desc="heads train", unit="step", mininterval=5):
        idx = torch.randint(0, n, (batch,), generator=gen)
        loss = 0.0
        for b in range(heads.num_blocks - 1):
            logits = heads(data["x"][b][idx], data["f"][b][idx], b)
            loss = loss + F.binary_cross_entropy_with_logits(
                logits, data["y"][b][idx].float(), weight=data["w"][idx, None].expand_as(logits))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    heads.eval()


def evaluate(heads: ConfidenceHeads, data: dict[str, Any]) -> list[dict[str, float]]:
    """Per block: weighted log-loss, accuracy at 0.5, and the weighted sums of predicted against
    true labels (calibration) per probability."""
    rows = []
    w = data["w"]
    with torch.no_grad():
        for b in range(heads.num_blocks - 1):
            p = torch.sigmoid(heads(data["x"][b], data["f"][b], b))
            y = data["y"][b].float()
            row: dict[str, float] = {"block": b + 1}
            for j, name in enumerate(PROBS):
                row[f"{name}_logloss"] = float(F.binary_cross_entropy(p[:, j], y[:, j], weight=w) )
                row[f"{name}_accuracy"] = float((((p[:, j] > 0.5).float() == y[:, j]).float() * w).sum() / w.sum())
                row[f"{name}_predicted"] = float((p[:, j] * w).sum())
                row[f"{name}_true"] = float((y[:, j] * w).sum())
            rows.append(row)
    return rows


@cli_errors
def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--features", default="sift_gluestick", help="the features config whose matcher gets heads")
    p.add_argument("--runs", type=Path, nargs="+", required=True, help="scene folders of localization runs (training)")
    p.add_argument("--val-runs", type=Path, nargs="+", required=True, help="scene folders for validation")
    p.add_argument("--out", type=Path, default=None, help="heads file (default: <weights stem>_heads.pt)")
    p.add_argument("--point-threshold", type=float, default=0.2)
    p.add_argument("--keep-unmatched", type=float, default=0.25)
    p.add_argument("--max-pairs", type=int, default=None, help="pairs per run (random subset)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--batch", type=int, default=2048)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if not 0 < a.keep_unmatched <= 1:
        raise ValueError(f"--keep-unmatched must be in (0, 1], got {a.keep_unmatched}")
    for run in [*a.runs, *a.val_runs]:
        for name in ("features.h5", "pairs.txt"):
            if not (run / name).is_file():
                raise FileNotFoundError(f"{run / name} not found: --runs / --val-runs take scene folders of a "
                                        f"localization run (features.h5, pairs.txt)")
    from ..config import load_config, to_dict
    from ..models.matcher import GlueStickMatcher

    torch.manual_seed(a.seed)
    conf = to_dict(load_config(a.features))
    if conf["matcher"].get("name") != "gluestick":
        raise ValueError(f"--features {a.features}: its matcher is {conf['matcher'].get('name')!r}, not gluestick")
    mconf = {k: v for k, v in conf["matcher"].items() if k not in ("name", "support", "verification")}
    mconf["adaptive"] = {"enabled": False}
    matcher = GlueStickMatcher({**mconf, "device": "cpu"})
    model, weights = matcher.model, matcher.conf["weights"]
    t0 = time.perf_counter()
    train_data = collect(model, a.runs, a.point_threshold, a.keep_unmatched, a.max_pairs, a.seed)
    val_data = collect(model, a.val_runs, a.point_threshold, 1.0, a.max_pairs, a.seed + 1)
    heads = ConfidenceHeads(model.conf["descriptor_dim"], model.gnn.num_blocks)
    train(heads, train_data, a.steps, a.lr, a.batch, a.seed)
    report = {"features": a.features, "weights": str(weights), "train_runs": [str(r) for r in a.runs],
              "val_runs": [str(r) for r in a.val_runs], "train_pairs": train_data["pairs"],
              "val_pairs": val_data["pairs"], "train_nodes": len(train_data["w"]), "val_nodes": len(val_data["w"]),
              "point_threshold": a.point_threshold, "steps": a.steps, "seconds": time.perf_counter() - t0,
              "train": evaluate(heads, train_data), "val": evaluate(heads, val_data)}
    out = a.out or Path(weights).with_name(Path(weights).stem + "_heads.pt")
    save_heads(heads, out, weights, meta={k: report[k] for k in ("features", "train_pairs", "point_threshold", "steps")})
    from ..utils.fs import atomic_write_json

    atomic_write_json(out.with_suffix(".json"), report)
    for row in report["val"]:
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}))
    print(f"Wrote {out} and {out.with_suffix('.json')}")
    return report


if __name__ == "__main__":
    main()
