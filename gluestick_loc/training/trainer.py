"""GlueStick training loop: pools of cached pairs, Adam, validation, crash-safe checkpoints.

One run = one configuration (``configs/train/*.yaml``), one output folder::

    <output_dir>/last.pt          training state (model, optimizer, step, conf), rewritten atomically
    <output_dir>/best.pt          the same for the best validation score so far
    <output_dir>/metrics.jsonl    one JSON object per line: {"type": "train" | "val" | "baseline", "step", ...}
    <output_dir>/model.pt         the best model in the official layout {'model': {'matcher.<key>': tensor}}
    <output_dir>/model_conf.json  its GlueStick conf (input_dim, descriptor_dim, keypoint_encoder, GNN_layers, ...)

Resume. A run whose output folder holds ``last.pt`` continues from it. The state of step ``s``
is a pure function of (conf, seed, s): the pair of step ``s`` and its image swap are drawn from
``default_rng([seed, 99, s])`` (with ``train.batch_size: k > 1``, pair ``j > 0`` of the step from
``default_rng([seed, 99, s, j])``; the k pairs are padded into one batch, ``pad_pairs``), model init from ``torch.manual_seed(seed)``, and the checkpoint
holds everything that changes (weights, BatchNorm statistics, Adam moments). So a run killed at
any point and resumed reaches the same weights as an uninterrupted one. Files are written to a
temporary name, fsynced and renamed, so a SIGKILL never leaves a half-written checkpoint. Metrics
logged after the last checkpoint are dropped on resume (they are logged again).

Initialisation: ``init: random`` (default; ``torch.manual_seed(seed)``), ``init: nn`` (the
calibrated nearest-neighbour matcher, :mod:`gluestick_loc.training.init`, calibrated on up to 16
pairs of each training pool) or ``init_from: <checkpoint>`` (e.g. the pre-trained model before
fine-tuning; with ``init_from_prefix: true`` a shallower model takes the checkpoint's first blocks). A resumed run takes its weights from ``last.pt`` whatever the initialisation.

Curriculum (homography pre-training): pool pairs are sorted by difficulty; step ``s`` of ``S``
draws from the first ``n * min(1, f0 + (1 - f0) * s / (r * S))`` pairs (``curriculum: [f0, r]``).

Validation every ``val.every`` steps on held-out pools: point precision / recall (pooled over
pairs, matches = mutual nearest neighbours above ``filter_threshold``), line AP (pooled PR curve
ordered by line match score, :class:`gluestick_loc.evaluation.matching.MatchRecord`), validation
loss; the heuristic :class:`gluestick_loc.models.nn_endpoints.NNEndpointsMatcher` is scored once on
the same pairs (``type: baseline``) for reference.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from ..config import load_config, merge_options, to_dict
from ..utils.fs import atomic_write, atomic_write_text
from ..evaluation.matching import MatchRecord, line_lengths
from ..gt import IGNORE
from ..models.gluestick import GlueStick, check_state_dict, load_checkpoint, resolve_mixed_precision
from ..models.padding import pad_pairs
from ..models.sift import SIFTWireframe
from . import data as tdata
from .cache import build_cache, fingerprint, pack_pair, unpack_pair
from .conf import CHOICES, DEFAULT_TRAIN, TrainingConf, ValConf  # noqa: F401  (also read from here)
from .init import nn_init
from .loss import gluestick_loss

MODEL_SIZE_KEYS = ("input_dim", "input_projection", "descriptor_dim", "keypoint_encoder", "GNN_layers", "num_line_iterations",
                   "line_attention", "bottleneck_dim")


def truncated_state(state: Mapping[str, torch.Tensor], model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """``state`` without the GNN blocks beyond the model's (``init_from_prefix: true``): a model with
    the first k blocks of a deeper checkpoint starts from them. Only ``gnn.layers.<i>`` /
    ``gnn.line_layers.<i>`` keys may be dropped; anything else must still fit exactly."""
    keys = set(model.state_dict())
    drop = [k for k in state if k not in keys and k.split(".")[:2] in (["gnn", "layers"], ["gnn", "line_layers"])]
    return {k: v for k, v in state.items() if k not in drop}


class ResumeError(ValueError):
    """The checkpoint in the output folder does not belong to this configuration."""


# ----------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------


def atomic_torch_save(obj: Any, path: Path) -> None:
    """torch.save to ``<path>.tmp``, fsync, rename over ``path``."""
    atomic_write(path, lambda fh: torch.save(obj, fh))


def export_model(state_dict: Mapping[str, torch.Tensor], model_conf: Mapping[str, Any], path: Path,
                 half: bool = False) -> None:
    """Write ``{'model': {'matcher.<key>': tensor}}`` (loadable with weights_only=True) and its conf JSON.

    ``half`` stores float tensors as float16 (half the file; they load into a float32 model).
    """
    model = {}
    for k, v in state_dict.items():
        v = v.detach().cpu().clone()
        if half and v.is_floating_point():
            v = v.half()
        model[f"matcher.{k}"] = v
    atomic_torch_save({"model": model}, Path(path))
    conf = {k: model_conf[k] for k in (*MODEL_SIZE_KEYS, "filter_threshold")}
    atomic_write_text(Path(path).with_name(Path(path).stem + "_conf.json"), json.dumps(conf, indent=2) + "\n")


def model_size(conf: Mapping[str, Any]) -> dict[str, Any]:
    return {k: conf[k] for k in MODEL_SIZE_KEYS}


def frontend(conf: Mapping[str, Any]) -> dict[str, Any]:
    """What the features of a run depend on besides the data: the extractor settings and the node cap."""
    return {"extractor": {k: v for k, v in sorted(_extractor_conf(conf).items())},
            "max_nodes": int(conf.get("max_nodes", TrainingConf.max_nodes))}


# ----------------------------------------------------------------------------------------------
# Pools
# ----------------------------------------------------------------------------------------------


def _extractor_conf(conf: Mapping[str, Any]) -> dict[str, Any]:
    c = dict(conf.get("extractor") or {})
    c.pop("name", None)
    return c


class _HomographyFn:
    """Picklable ``make_fn`` for :func:`build_cache`: builds the extractor and the photos once."""

    def __init__(self, pool: Mapping[str, Any], extractor_conf: Mapping[str, Any], max_nodes: int, seed: int):
        self.pool, self.ext, self.max_nodes, self.seed = dict(pool), dict(extractor_conf), max_nodes, seed

    def __call__(self):
        ext = SIFTWireframe(self.ext)
        photos = tdata.load_photos(self.pool["images"], int(self.pool.get("max_size", tdata.HOMOGRAPHY["max_size"]))) \
            if self.pool.get("images") else []
        names = [tdata.photo_place(p) for p in tdata.list_images(self.pool["images"])] if photos else []
        select = self.pool.get("select")
        if select is not None:
            photos = photos[int(select[0]):int(select[1])]
            names = names[int(select[0]):int(select[1])]
        num = int(self.pool["num_pairs"])

        def fn(i: int) -> dict:
            s = tdata.homography_sample(i, num, self.pool, photos, self.seed, names)
            f0 = tdata.cap_features(ext(s["image0"]), self.max_nodes)
            f1 = tdata.cap_features(ext(s["image1"]), self.max_nodes)
            labels = tdata.homography_labels(f0, f1, s["H"], ignore_radius=self.pool.get("point_ignore_radius", tdata.HOMOGRAPHY["point_ignore_radius"]),
                                             occlusion_mask=s["occlusion_mask"])
            return pack_pair(f0, f1, labels, {"difficulty": s["difficulty"], "source": s["source"].encode(),
                                              "occluded": s["occlusion_mask"] is not None})
        return fn


class _DepthFn:
    def __init__(self, pairs: list, extractor_conf: Mapping[str, Any], max_nodes: int,
                 ignore_radius: float | None = 5.0):
        self.pairs, self.ext, self.max_nodes = [(str(r), a, b, o) for r, a, b, o in pairs], dict(extractor_conf), \
            max_nodes
        self.ignore_radius = ignore_radius

    def __call__(self):
        ext = SIFTWireframe(self.ext)
        memo: dict[tuple[str, str], dict] = {}  # the frames of the current scene (pairs share frames)

        def features(root: str, name: str, image: np.ndarray) -> dict:
            if memo and next(iter(memo))[0] != root:
                memo.clear()
            if (root, name) not in memo:
                memo[(root, name)] = tdata.cap_features(ext(image), self.max_nodes)
            return memo[(root, name)]

        def fn(i: int) -> dict:
            root, a, b, o = self.pairs[i]
            s = tdata.depth_sample(Path(root), a, b)
            f0, f1 = features(root, a, s["image0"]), features(root, b, s["image1"])
            return pack_pair(f0, f1, tdata.depth_labels(f0, f1, s, self.ignore_radius), {"overlap": o})
        return fn


def _pool_seed(pool: Mapping[str, Any], conf: Mapping[str, Any]) -> int:
    """A pool's own ``seed``, else the configuration's."""
    seed = pool.get("seed")
    return int(conf.get("seed", TrainingConf.seed) if seed is None else seed)


def load_pool(name: str, pool: Mapping[str, Any], conf: Mapping[str, Any]) -> list[dict]:
    """Build (or read) the cached entries of one pool."""
    ext_conf = _extractor_conf(conf)
    max_nodes = int(conf.get("max_nodes", TrainingConf.max_nodes))
    seed = _pool_seed(pool, conf)
    workers = int(conf.get("workers", TrainingConf.workers))
    cache_dir = Path(conf["cache_dir"])
    cache_dir.mkdir(parents=True, exist_ok=True)
    pool_key = {k: v for k, v in pool.items() if k != "weight"}  # the sampling weight does not change features
    if pool["kind"] == "homography":
        settings = {"pool": pool_key, "extractor": ext_conf, "max_nodes": max_nodes, "seed": seed}
        path = cache_dir / f"{name}-{fingerprint(settings)}.h5"
        return build_cache(path, int(pool["num_pairs"]), _HomographyFn(pool, ext_conf, max_nodes, seed),
                           workers, desc=name)
    pairs = tdata.prepare_depth_scenes(pool)
    if not pairs:
        raise tdata.MissingDataError(f"pool {name!r}: no RGB-D pair in {pool['data_dir']} passes the overlap range")
    settings = {"pool": pool_key, "pairs": [(str(p[0].name), p[1], p[2]) for p in pairs], "extractor": ext_conf,
                "max_nodes": max_nodes}
    path = cache_dir / f"{name}-{fingerprint(settings)}.h5"
    ignore = pool.get("point_ignore_radius", tdata.DEPTH["point_ignore_radius"])  # in pool_key: the fingerprint
    entries = build_cache(path, len(pairs), _DepthFn(pairs, ext_conf, max_nodes, ignore), workers, desc=name)
    for e, (root, *_rest) in zip(entries, pairs):
        e["source"] = np.asarray(Path(root).parent.name.encode())  # the scene (e.g. room_seed3)
    return entries


def load_pools(pools: Mapping[str, Mapping[str, Any]], conf: Mapping[str, Any]) -> dict[str, list[dict]]:
    """Every pool of a section; negative pools last, from the entries of their sources."""
    out = {name: load_pool(name, p, conf) for name, p in pools.items() if p["kind"] != "negative"}
    for name, p in pools.items():
        if p["kind"] == "negative":
            seed = _pool_seed(p, conf)
            out[name] = tdata.negative_pairs({s: out[s] for s in p["sources"]}, int(p["num_pairs"]), seed)
    return {name: out[name] for name in pools}


def to_batch(f0: Mapping, f1: Mapping, labels: Mapping, device: torch.device) -> tuple[dict, dict]:
    """Cached pair -> GlueStick input dict (batch of 1) and label tensors."""
    data = {}
    for i, f in enumerate((f0, f1)):
        def t(a, dtype=torch.float32):
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device)[None]
        data[f"keypoints{i}"] = t(f["keypoints"])
        data[f"keypoint_scores{i}"] = t(f["scores"])
        data[f"descriptors{i}"] = t(f["descriptors"])
        data[f"lines{i}"] = t(np.asarray(f["lines"]).reshape(-1, 2, 2))
        data[f"lines_junc_idx{i}"] = t(np.asarray(f["lines_junc_idx"]).reshape(-1, 2), torch.int64)
        data[f"line_scores{i}"] = t(f["line_scores"])
        data[f"image_size{i}"] = t(f["image_size"])
    gt = {k: torch.as_tensor(np.asarray(v), dtype=torch.int64, device=device) for k, v in labels.items()}
    return data, gt


def to_padded_batch(pairs: Sequence[tuple[Mapping, Mapping, Mapping]], device: torch.device) -> tuple[dict, dict]:
    """Cached pairs (f0, f1, labels) -> one padded GlueStick batch (``pad_pairs``) and label tensors
    [B, N_i] / [B, L_i], padded with IGNORE. A pair without lines in one image has its line labels
    IGNOREd too, so that its loss is the point term alone, as when it is trained on its own."""
    batches = [to_batch(f0, f1, lab, device) for f0, f1, lab in pairs]
    data = pad_pairs([d for d, _ in batches])
    gt = {}
    for key, size_key in (("gt_matches0", "keypoints0"), ("gt_matches1", "keypoints1"),
                          ("gt_line_matches0", "lines0"), ("gt_line_matches1", "lines1")):
        n = data[size_key].shape[1]
        rows = []
        for d, g in batches:
            t = g[key].reshape(-1)
            if key.startswith("gt_line") and (d["lines0"].shape[1] == 0 or d["lines1"].shape[1] == 0):
                t = torch.full_like(t, IGNORE)
            rows.append(torch.cat([t, t.new_full((n - t.numel(),), IGNORE)]))
        gt[key] = torch.stack(rows)
    return data, gt


def swap_pair(f0: dict, f1: dict, labels: Mapping) -> tuple[dict, dict, dict]:
    """Image 1 becomes image 0 (labels swap with them)."""
    return f1, f0, {"gt_matches0": labels["gt_matches1"], "gt_matches1": labels["gt_matches0"],
                    "gt_line_matches0": labels["gt_line_matches1"], "gt_line_matches1": labels["gt_line_matches0"]}


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------


class PairScores:
    """Pooled point precision / recall and line AP over validation pairs."""

    def __init__(self):
        self.tp = self.npred = self.ngt = 0
        self.pairs = self.point_matches = self.line_matches = 0
        self.lines = MatchRecord()
        self.losses: list[float] = []

    def add(self, matches0, gt0, gt1, line_matches0, line_scores0, lgt0, lgt1, lines0) -> None:
        from ..evaluation.matching import classify_matches

        _, correct, valid = classify_matches(np.asarray(matches0, np.int64), gt0, gt1)
        self.pairs += 1
        self.point_matches += int((np.asarray(matches0) >= 0).sum())
        self.line_matches += int((np.asarray(line_matches0) >= 0).sum())
        self.tp += int(correct.sum())
        self.npred += int(valid.sum())
        self.ngt += int((np.asarray(gt0) >= 0).sum())
        self.lines.add(np.asarray(line_matches0, np.int64), np.asarray(line_scores0, np.float64), lgt0, lgt1,
                       lengths0=line_lengths(lines0))

    def summary(self) -> dict[str, float]:
        s = self.lines.summary()
        out = {"point_precision": self.tp / self.npred if self.npred else 0.0,
               "point_recall": self.tp / self.ngt if self.ngt else 0.0,
               "line_ap": s["ap"], "line_precision": s["precision"], "line_recall": s["recall"],
               "points_per_pair": self.point_matches / max(1, self.pairs),
               "lines_per_pair": self.line_matches / max(1, self.pairs)}
        if self.losses:
            out["loss"] = float(np.mean(self.losses))
        return out


NEGATIVE_SCALE = 15.0  # matches per unrelated pair that count as a complete failure to abstain


def validation_score(metrics: Mapping[str, Mapping[str, float]], negative: Sequence[str] = ()) -> float:
    """One number to rank checkpoints: the mean over validation pools of a score in [0, 2].

    Pools with correspondences: line AP + point precision. Negative pools (``negative`` names
    them; every match wrong): ``2 - min(1, p / 15) - min(1, l / 15)`` for ``p`` point and ``l``
    line matches per pair, so that 15 fabricated matches per pair cost as much as a zero AP.
    """
    vals = []
    for name, m in metrics.items():
        if name in negative:
            vals.append(2 - min(1.0, m["points_per_pair"] / NEGATIVE_SCALE)
                        - min(1.0, m["lines_per_pair"] / NEGATIVE_SCALE))
        else:
            vals.append(m["line_ap"] + m["point_precision"])
    return float(np.mean(vals)) if vals else -math.inf


# ----------------------------------------------------------------------------------------------
# Trainer
# ----------------------------------------------------------------------------------------------


def use_bf16(value: str | None, device: torch.device) -> bool:
    """Whether the network trains under a bfloat16 autocast (``mixed_precision``): ``bf16`` asks for
    it and is refused on a device that would emulate it (slower than float32: a CPU without AMX or
    AVX512-BF16), ``auto`` takes it only where native, ``null`` never (see ``native_bf16``)."""
    return resolve_mixed_precision(value, device) == "bf16"


class Trainer:
    """``Trainer(conf).run()`` trains one configuration (module docstring for the layout)."""

    def __init__(self, conf: Mapping[str, Any] | Any, progress: bool = True):
        """``conf``: a training configuration (dict or OmegaConf), checked against its schema
        (:class:`TrainingConf`) first: an unknown key or a wrong type raises ConfigError."""
        self.conf = conf = to_dict(load_config(conf, kind="train"))
        self.train_conf = dict(conf["train"])
        self.seed = int(conf["seed"])
        self.progress = progress
        self.out = Path(conf["output_dir"])
        self.model_conf = merge_options(GlueStick.default_conf, conf["model"], "GlueStick conf keys")
        self.model_conf["weights"] = None
        dev = conf["device"]
        self.device = torch.device("cuda" if dev == "auto" and torch.cuda.is_available() else
                                   ("cpu" if dev == "auto" else dev))
        if conf["threads"]:
            torch.set_num_threads(int(conf["threads"]))
        # Cheap checks first: nothing is extracted or trained with a configuration that cannot finish.
        self.resume_state = self._read_resume()
        val_pools = conf["val"]["pools"]
        for section in (conf["data"], val_pools):
            for name, pool in section.items():
                tdata.check_pool_data(name, pool, section)
        tdata.refuse_reserved_images(conf)  # evaluation images never train, validate or tune
        self.negative_val = [n for n, p in val_pools.items() if p.get("kind") == "negative"]
        self.autocast = use_bf16(conf["mixed_precision"], self.device)
        init = conf["init_from"]
        if init and self.resume_state is None and not Path(init).is_file():
            raise FileNotFoundError(f"init_from checkpoint not found: {init}")
        self.init_kind = conf["init"]
        if self.init_kind == "nn":
            if init:
                raise ValueError("init: nn and init_from exclude each other (init_from loads all the weights)")
            d_in, d, proj = (self.model_conf.get(k) for k in ("input_dim", "descriptor_dim", "input_projection"))
            if d_in > d or (d_in != d and not proj):
                raise ValueError(f"init: nn needs model.descriptor_dim == model.input_dim, or a wider descriptor_dim with "
                                 f"model.input_projection: true; got {d}, {d_in}, input_projection {bool(proj)}")

    # -------------------------------------------------------------------------------------------
    def _read_resume(self) -> dict | None:
        path = self.out / "last.pt"
        if not path.is_file():
            return None
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # noqa: BLE001 - any unreadable file gets the same advice
            raise ResumeError(f"Cannot read checkpoint {path} to resume ({err}). Delete it or choose another "
                              f"output_dir.") from err
        saved = state.get("model_size")
        if saved != model_size(self.model_conf):
            raise ResumeError(
                f"Cannot resume {path}: it holds a model of size {saved}, the configuration asks for "
                f"{model_size(self.model_conf)}. Use another output_dir for a different model, or restore "
                f"the model settings of that run.")
        saved_fe = state.get("frontend")
        if saved_fe is not None and json.loads(saved_fe) != frontend(self.conf):
            raise ResumeError(
                f"Cannot resume {path}: it was trained on features of another front-end {json.loads(saved_fe)}, "
                f"the configuration asks for {frontend(self.conf)}. Use another output_dir, or restore the "
                f"extractor / max_nodes settings of that run.")
        saved_bs, bs = int(state.get("batch_size", 1)), int(self.conf["train"]["batch_size"])
        if saved_bs != bs:
            raise ResumeError(f"Cannot resume {path}: it was trained with train.batch_size={saved_bs}, the "
                              f"configuration asks for {bs} (the pairs of every step would change). Use another "
                              f"output_dir, or restore train.batch_size={saved_bs}.")
        return state

    def _log(self, record: dict) -> None:
        with open(self.out / "metrics.jsonl", "a") as fh:
            fh.write(json.dumps(record) + "\n")

    def _truncate_log(self, step: int) -> None:
        path = self.out / "metrics.jsonl"
        if not path.is_file():
            return
        keep = []
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill
            if rec.get("step", 0) <= step:
                keep.append(line)
        atomic_write_text(path, "".join(k + "\n" for k in keep))

    # -------------------------------------------------------------------------------------------
    def _checkpoint(self, path: Path, step: int, best: float, elapsed: float) -> None:
        atomic_torch_save({
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "step": step,
            "best_score": best,
            "elapsed_s": elapsed,
            "model_size": model_size(self.model_conf),
            "frontend": json.dumps(frontend(self.conf)),
            "batch_size": int(self.train_conf["batch_size"]),
            "model_conf": json.dumps({k: self.model_conf[k] for k in (*MODEL_SIZE_KEYS, "filter_threshold")}),
            "conf": json.dumps(self.conf, default=str),
        }, path)

    def _pool_prefix(self, pool_len: int, step: int, total: int) -> int:
        cur = self.train_conf["curriculum"]
        if not cur:
            return pool_len
        f0, r = float(cur[0]), float(cur[1])
        frac = min(1.0, f0 + (1 - f0) * step / max(1.0, r * total))
        return max(1, min(pool_len, int(math.ceil(pool_len * frac))))

    def lr_at(self, step: int, total: int) -> float:
        """Learning rate of step ``step`` (1-based) of ``total``: a pure function, so resume is exact."""
        tc = self.train_conf
        lr = float(tc["lr"])
        warm = int(tc["warmup_steps"])
        if step <= warm:
            return lr * step / warm
        if tc["lr_schedule"] == "constant":
            return lr
        frac = min(1.0, max(0.0, (step - 1 - warm) / max(1, total - 1 - warm)))
        low = lr * float(tc["lr_min_factor"])
        return low + 0.5 * (lr - low) * (1 + math.cos(math.pi * frac))

    def _sample(self, step: int, total: int, j: int = 0) -> tuple[dict, dict, dict]:
        """Pair ``j`` of step ``step`` (a pure function of seed, step and j)."""
        rng = np.random.default_rng([self.seed, 99, step] if j == 0 else [self.seed, 99, step, j])
        names = list(self.pools)
        w = np.array([float(self.conf["data"][n].get("weight", tdata.SECTION_KEYS["data"]["weight"])) for n in names])
        name = names[int(rng.choice(len(names), p=w / w.sum()))]
        pool = self.pools[name]
        idx = int(rng.integers(0, self._pool_prefix(len(pool), step, total)))
        f0, f1, labels = unpack_pair(pool[idx])
        if rng.uniform() < float(self.train_conf["swap_prob"]):
            f0, f1, labels = swap_pair(f0, f1, labels)
        return f0, f1, labels

    # -------------------------------------------------------------------------------------------
    def _predict(self, entries: list[dict]):
        """(features0, features1, labels, label tensors, prediction) of every pair with nodes in both images."""
        for e in entries:
            f0, f1, lab = unpack_pair(e)
            if len(f0["keypoints"]) == 0 or len(f1["keypoints"]) == 0:
                continue
            data, gt = to_batch(f0, f1, lab, self.device)
            yield f0, f1, lab, gt, self.model(data)

    def scored_val_pools(self) -> dict[str, list[dict]]:
        """The validation pools that are scored (``score: false`` marks a pool that only feeds a
        negative pool, e.g. photos of another place than the validation photos)."""
        pools = self.conf["val"]["pools"]
        return {n: e for n, e in self.val_pools.items() if pools.get(n, {}).get("score", tdata.SECTION_KEYS["val.pools"]["score"])}

    @torch.no_grad()
    def validate(self) -> dict[str, dict[str, float]]:
        self.model.eval()
        out = {}
        for name, entries in self.scored_val_pools().items():
            scores = PairScores()
            for f0, f1, lab, gt, pred in self._predict(entries):
                scores.losses.append(float(gluestick_loss(pred, gt, self.train_conf["loss_balancing"])["total"]))
                scores.add(pred["matches0"][0].cpu().numpy(), lab["gt_matches0"], lab["gt_matches1"],
                           pred["line_matches0"][0].cpu().numpy(), pred["line_match_scores0"][0].cpu().numpy(),
                           lab["gt_line_matches0"], lab["gt_line_matches1"], f0["lines"])
            out[name] = scores.summary()
        self.model.train()
        return out

    @torch.no_grad()
    def sweep_thresholds(self, points: list[float], lines: list[float], min_points: Sequence[int] = (0,)
                         ) -> list[dict[str, Any]]:
        """Validation metrics of the current model over a grid of matching thresholds.

        The network runs once per pair; matches are re-derived from its assignments (mutual
        nearest neighbours above the point / line threshold, then the minimum-support rule: a
        pair with fewer than ``k`` point matches gets none, nor any line match), so a sweep costs
        one validation. Returns one record per (pool, point threshold, line threshold, k): point
        precision / recall, line AP / precision / recall and the matches per pair
        (``points_per_pair``, ``lines_per_pair``; on a negative pool every one is wrong).
        Thresholds are chosen here, on the validation pools, never on the evaluation pairs.
        """
        from ..models.gluestick import mutual_matches

        self.model.eval()
        grid = [(tp, tl, int(k)) for tp in points for tl in lines for k in min_points]
        out = []
        for name, entries in self.scored_val_pools().items():
            scores = {g: PairScores() for g in grid}
            for f0, f1, lab, _, pred in self._predict(entries):
                g = (lab["gt_matches0"], lab["gt_matches1"])
                lg = (lab["gt_line_matches0"], lab["gt_line_matches1"])
                n_lines0, n_lines1 = len(f0["lines"]), len(f1["lines"])
                pts = {tp: mutual_matches(pred["log_assignment"], float(tp))[0][0].cpu().numpy() for tp in points}
                lns = {}
                for tl in lines:
                    lns[tl] = (np.full(n_lines0, -1), np.zeros(n_lines0))
                    if n_lines0 and n_lines1:  # else no line assignment (no dustbins)
                        m0, _, s0, _ = mutual_matches(pred["line_log_assignment"], float(tl))
                        lns[tl] = (m0[0].cpu().numpy(), s0[0].cpu().numpy())
                for (tp, tl, k), sc in scores.items():
                    m0, lm = pts[tp], lns[tl]
                    if int((m0 >= 0).sum()) < k:  # abstain on the pair
                        m0, lm = np.full_like(m0, -1), (np.full(n_lines0, -1), np.zeros(n_lines0))
                    sc.add(m0, *g, *lm, *lg, f0["lines"])
            for (tp, tl, k), sc in scores.items():
                m = sc.summary()
                out.append({"pool": name, "point_threshold": tp, "line_threshold": tl, "min_point_matches": k,
                            **{key: m[key] for key in ("point_precision", "point_recall", "points_per_pair",
                                                       "line_ap", "line_precision", "line_recall",
                                                       "lines_per_pair")}})
        self.model.train()
        return out

    def baseline(self, matcher_conf: Mapping[str, Any] | None = None, min_points: int = 0) -> dict[str, dict[str, float]]:
        """The heuristic matcher (``NNEndpointsMatcher(matcher_conf)``) on the validation pools (same
        metrics); a pair with fewer than ``min_points`` point matches abstains."""
        from ..abstention import SupportedMatcher
        from ..models.nn_endpoints import NNEndpointsMatcher

        matcher = SupportedMatcher(NNEndpointsMatcher(matcher_conf), {"min_support": min_points, "line_weight": 0.0})
        out = {}
        for name, entries in self.scored_val_pools().items():
            scores = PairScores()
            for e in entries:
                f0, f1, lab = unpack_pair(e)
                m = matcher(f0, f1)
                scores.add(m["matches0"], lab["gt_matches0"], lab["gt_matches1"], m["line_matches0"],
                           m["line_matching_scores0"], lab["gt_line_matches0"], lab["gt_line_matches1"], f0["lines"])
            out[name] = scores.summary()
        return out

    def sweep(self, points: Sequence[float], lines: Sequence[float], min_points: Sequence[int] = (0,),
              weights: str | Path | None = None) -> list[dict[str, Any]]:
        """The threshold sweep of a trained model (``weights``, default ``<output_dir>/model.pt``) on
        the validation pools (:meth:`sweep_thresholds`), then the heuristic matcher with each line
        threshold and minimum support (records with ``"matcher": "nn_endpoints"``). No training."""
        self.setup(initialise=False, training_pools=False)  # the weights come from the checkpoint
        self.model.load_state_dict(load_checkpoint(weights or self.out / "model.pt"))
        records = self.sweep_thresholds(list(points), list(lines), min_points)
        for t in lines:
            for k in min_points:
                for pool, m in self.baseline({"line_threshold": t}, min_points=k).items():
                    records.append({"pool": pool, "matcher": "nn_endpoints", "line_threshold": t,
                                    "min_point_matches": k, **m})
        return records

    def prepare(self) -> dict[str, int]:
        """Build the feature caches of every pool (no training); returns ``{pool: number of pairs}``."""
        self.setup(initialise=False)
        return {name: len(p) for name, p in {**self.pools, **self.val_pools}.items()}

    # -------------------------------------------------------------------------------------------
    def setup(self, initialise: bool = True, training_pools: bool = True) -> None:
        """Model, optimizer and pools (built or read from the cache). ``initialise=False`` skips
        ``init: nn`` (for callers that load weights themselves or only need the caches);
        ``training_pools=False`` builds the validation pools only (threshold sweeps)."""
        torch.manual_seed(self.seed)
        self.model = GlueStick(self.model_conf).to(self.device)
        init = self.conf["init_from"]
        if init and self.resume_state is None:
            state = load_checkpoint(init)
            if self.conf["init_from_prefix"]:
                state = truncated_state(state, self.model)
            check_state_dict(self.model, state, source=f"init_from checkpoint {init}")
            self.model.load_state_dict({k: v.float() for k, v in state.items()})
        self.model.train()
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=float(self.train_conf["lr"]))
        self.out.mkdir(parents=True, exist_ok=True)
        self.pools = load_pools(self.conf["data"], self.conf) if training_pools else {}
        for name, pool in self.pools.items():
            if not pool:
                raise tdata.MissingDataError(f"training pool {name!r} is empty")
        self.val_pools = load_pools(self.conf["val"]["pools"], self.conf)
        self.init_values = None
        if initialise and self.init_kind == "nn" and self.resume_state is None:
            self.init_values = nn_init(self.model, self.calibration_pairs())
            self.model.train()

    def calibration_pairs(self, per_pool: int = 16) -> list[tuple[dict, dict, dict]]:
        """Up to ``per_pool`` pairs of each training pool, evenly spaced (deterministic)."""
        out = []
        for pool in self.pools.values():
            idx = np.unique(np.linspace(0, len(pool) - 1, min(per_pool, len(pool))).round().astype(int))
            out += [unpack_pair(pool[int(i)]) for i in idx]
        return out

    def run(self) -> dict[str, Any]:
        """Train to ``train.steps`` (or ``max_minutes``); returns the last validation metrics."""
        self.setup()
        tc = self.train_conf
        total = int(tc["steps"])
        step, best, elapsed0 = 0, -math.inf, 0.0
        if self.resume_state is not None:
            st = self.resume_state
            self.model.load_state_dict(st["model"])
            self.optimizer.load_state_dict(st["optimizer"])
            step, best, elapsed0 = int(st["step"]), float(st["best_score"]), float(st.get("elapsed_s", 0.0))
            self._truncate_log(step)
        else:
            (self.out / "metrics.jsonl").unlink(missing_ok=True)
            if self.init_values is not None:
                self._log({"type": "init", "step": 0, "init": "nn", **self.init_values})
            if self.val_pools:
                self._log({"type": "baseline", "step": 0, "matcher": "nn_endpoints", **self.baseline()})
        atomic_write_text(self.out / "config.json", json.dumps(self.conf, indent=2, default=str) + "\n")
        val_every = int(self.conf["val"]["every"])
        t_start = time.time() - elapsed0
        max_s = float(tc["max_minutes"]) * 60 if tc["max_minutes"] else math.inf
        acc: dict[str, list[float]] = {"loss": [], "points": [], "lines": []}
        last_val: dict = {}
        bar = tqdm(total=total, initial=step, desc="train", unit="step", dynamic_ncols=True, disable=not self.progress)
        if step == 0 and val_every and self.val_pools:
            last_val = self.validate()
            self._log({"type": "val", "step": 0, "time_s": 0.0, **last_val})
        while step < total:
            pairs = [p for p in (self._sample(step, total, j) for j in range(int(tc["batch_size"])))
                     if len(p[0]["keypoints"]) and len(p[1]["keypoints"])]
            step += 1
            lr = self.lr_at(step, total)
            if pairs:
                data, gt = to_batch(*pairs[0], self.device) if len(pairs) == 1 else to_padded_batch(pairs, self.device)
                # bf16 autocast covers the GNN's GEMMs; the similarities, the dual-softmax
                # (GlueStick._match) and the loss stay float32
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.autocast):
                    pred = self.model(data)
                loss = gluestick_loss(pred, gt, tc["loss_balancing"])
                self.optimizer.zero_grad(set_to_none=True)
                if loss["total"].requires_grad and torch.isfinite(loss["total"]):
                    loss["total"].backward()
                    if tc["clip_grad"]:
                        torch.nn.utils.clip_grad_norm_(self.model.parameters(), float(tc["clip_grad"]))
                    for group in self.optimizer.param_groups:
                        group["lr"] = lr
                    self.optimizer.step()
                acc["loss"].append(float(loss["total"].detach()))
                acc["points"].append(float(loss["points"]))
                acc["lines"].append(float(loss["lines"]))
            bar.update()
            elapsed = time.time() - t_start
            out_of_time = elapsed > max_s
            if step % int(tc["log_every"]) == 0 and acc["loss"]:
                rec = {k: float(np.nanmean(v)) if np.isfinite(v).any() else None for k, v in acc.items()}
                self._log({"type": "train", "step": step, "time_s": elapsed, "lr": lr, **rec})
                bar.set_postfix(loss=f"{rec['loss']:.3f}")
                acc = {k: [] for k in acc}
            if val_every and self.val_pools and (step % val_every == 0 or step == total or out_of_time):
                last_val = self.validate()
                self._log({"type": "val", "step": step, "time_s": elapsed, **last_val})
                score = validation_score(last_val, self.negative_val)
                if score > best:
                    best = score
                    self._checkpoint(self.out / "best.pt", step, best, elapsed)
            if step % int(tc["checkpoint_every"]) == 0 or step == total or out_of_time:
                self._checkpoint(self.out / "last.pt", step, best, elapsed)
            if out_of_time:
                break
        bar.close()
        self.export()
        return {"step": step, "val": last_val, "best_score": best}

    def export(self) -> Path:
        """``model.pt`` + ``model_conf.json`` from best.pt (or last.pt without validation)."""
        src = self.out / ("best.pt" if (self.out / "best.pt").is_file() else "last.pt")
        state = torch.load(src, map_location="cpu", weights_only=True)["model"]
        path = self.out / "model.pt"
        export_model(state, self.model_conf, path, half=bool(self.conf["export_half"]))
        return path
