"""The matching evaluations of several configurations on shared data, with tables and figures.

    conf = load_eval_config(quick=True, sets=["depth.num_pairs=6"])      # configs/matching_eval.yaml
    out = main(conf, ["sift_gluestick", "opencv_sift"], ["depth", "homography"], "outputs/matching_eval")

Evaluations: ``depth`` (line PR/AP on synthetic RGB-D pairs, :mod:`.depth_pairs`), ``homography``
(warped photos, upright and rotated; the rotated ones with and without ``rotations=4``,
:mod:`.homography`), ``rotation`` (pure rotations, :mod:`.rotation`), ``unrelated`` (pairs of
different places, :mod:`.unrelated`; with ``homography`` also the precision-abstention view). The
configuration name ``opencv_sift`` is the OpenCV SIFT + ratio-test baseline (:mod:`.sift_baseline`,
points only); every other name is a features config (``sift_gluestick``, a YAML path). A
configuration whose weights are missing is skipped with a note in the table.

The sizes are a ``matching_eval`` config (:class:`MatchingEvalConf`; its ``quick`` block holds
smoke-test sizes). Everything is checked before any data is generated or any model built: the
evaluation config, every configuration with its overrides (``CONFIG:KEY=VALUE``, ``all:KEY=VALUE``).

Outputs in ``out``: ``results.md``, ``results.json`` (all numbers, per pair; :mod:`.tables`),
``pr_depth_<config>.png``, ``pr_homography_<config>.png``, ``abstention_points.png`` /
``abstention_lines.png``, ``gt_depth_example.png`` (line GT of the first depth pair) and the
generated synthetic data under ``<out>/data``.
"""

from __future__ import annotations

import copy
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

import numpy as np
from omegaconf import DictConfig, OmegaConf

from ..config import ConfigError, Layers, check_choices, check_section, load_config, register_kind, resolve_path, to_dict
from ..datasets.synthetic import SCENES
from ..utils.fs import atomic_write_text
from . import depth_pairs, homography, rotation, unrelated
from .matching import LENGTH_BINS, OVERLAP_BINS, strip_curves
from .sift_baseline import NAME as SIFT_BASELINE, SIFTRatioMatcher
from .tables import format_markdown, jsonable

logger = logging.getLogger(__name__)

EVALS = ("depth", "homography", "rotation", "unrelated")
ABSTENTION_THRESHOLDS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


# ----------------------------------------------------------------------------------------------
# Config (kind "matching_eval"; the shipped values are in configs/matching_eval.yaml)
# ----------------------------------------------------------------------------------------------


@dataclass
class DepthEvalConf:
    scene: str = "room"  # synthetic scene (room | stairs)
    num_frames: int = 36  # frames generated (2/3 database sequences, 1/3 query sequences)
    scale: float = 1.0  # 1.0 = 640x480
    num_pairs: int = 24  # pairs kept, balanced over the overlap bins
    min_overlap: float = 0.1
    max_overlap: float = 0.9


@dataclass
class HomographyEvalConf:
    images: str = "tests/data/sacre_coeur"  # folder of .jpg (relative: to the checkout's root)
    skip_images: int = 0  # leave out the first photos (sorted by name)
    num_images: Optional[int] = None  # null: all photos
    max_size: int = 512  # photos downscaled to this longer side
    num_warps: int = 2  # upright warps per photo
    rotated: bool = True  # also one rotated warp per photo, matched with rotations 1 and 4
    threshold: float = 3.0  # RANSAC inlier threshold (px)


@dataclass
class RotationEvalConf:
    scene: str = "room"
    num_pairs: int = 20
    width: int = 640
    height: int = 480
    fov_deg: float = 80.0
    threshold_px: float = 2.0  # RANSAC inlier threshold, an angle through the focal length


@dataclass
class UnrelatedEvalConf:
    other_photos: str = "tests/data/gluestick_pair"  # photos of another place than the homography photos
    num_frames: int = 24  # frames rendered per synthetic scene
    scale: float = 1.0
    num_synthetic: int = 6  # frames per scene used
    num_procedural: int = 4  # procedural/photo pairs
    num_no_overlap: int = 8  # same-room pairs with zero overlap (reported apart)


@dataclass
class MatchingEvalConf:
    seed: int = 0  # of every block's data
    depth: DepthEvalConf = field(default_factory=DepthEvalConf)
    homography: HomographyEvalConf = field(default_factory=HomographyEvalConf)
    rotation: RotationEvalConf = field(default_factory=RotationEvalConf)
    unrelated: UnrelatedEvalConf = field(default_factory=UnrelatedEvalConf)
    quick: Dict[str, Any] = field(default_factory=dict)  # smoke-test sizes over the above (same keys)


def check_matching_eval_conf(conf: DictConfig, layers: Layers) -> None:
    """The ``quick`` block (partial blocks with the config's own keys) and the scene names."""
    quick = check_section(conf.quick, MatchingEvalConf, "quick.", layers)
    check_choices(conf, {"depth.scene": SCENES, "rotation.scene": SCENES}, layers)
    check_choices(quick, {"depth.scene": SCENES, "rotation.scene": SCENES}, layers, "quick.")


register_kind("matching_eval", lambda layers: MatchingEvalConf, check_matching_eval_conf)


def load_eval_config(path: str | Path | None = None, quick: bool = False, sets: Sequence[str] = ()) -> DictConfig:
    """The evaluation config (default: the shipped ``matching_eval``), its ``quick`` block merged
    when ``quick``, then the ``KEY=VALUE`` overrides ``sets``. Raises ConfigError naming the key."""
    conf = to_dict(load_config(path or "matching_eval", kind="matching_eval"))
    block = conf.pop("quick")
    if quick:
        conf = to_dict(OmegaConf.merge(conf, block))
    return load_config(conf, list(sets), kind="matching_eval")


def per_config_overrides(configs: Sequence[str], overrides: Sequence[str]) -> dict[str, list[str]]:
    """``CONFIG:KEY=VALUE`` items (``all:`` for every configuration) as ``{config: [KEY=VALUE]}``."""
    out: dict[str, list[str]] = {c: [] for c in configs}
    for o in overrides:
        target, sep, kv = o.partition(":")
        if not sep or "=" not in kv:
            raise ConfigError(f"--override must look like CONFIG:KEY=VALUE, got {o!r}")
        for c in configs if target == "all" else [target]:
            if c not in out:
                raise ConfigError(f"--override names configuration {c!r}, not in --configs {list(configs)}")
            out[c].append(kv)
    return out


def check_configs(configs: Sequence[str], overrides: dict[str, list[str]]) -> None:
    """Every configuration with its overrides against the features schema (no model is built)."""
    for c in configs:
        if c == SIFT_BASELINE:
            if overrides[c]:
                raise ConfigError(f"{SIFT_BASELINE} takes no overrides, got {overrides[c]}")
            continue
        load_config(c, overrides[c])


# ----------------------------------------------------------------------------------------------
# Matchers and data (the data is shared by all configurations)
# ----------------------------------------------------------------------------------------------


def build_matcher(name: str, overrides: Sequence[str]):
    """(Matcher with rotations=1, the same with rotations=4), or (None, reason) when weights are missing."""
    from ..api import Matcher
    from ..weights import MissingWeightsError

    if name == SIFT_BASELINE:
        m = SIFTRatioMatcher()
        return m, m  # rotation invariant: rotations=4 would change nothing
    try:
        m = Matcher(name, list(overrides), rotations=1)
    except (MissingWeightsError, FileNotFoundError) as err:
        return None, f"skipped: {str(err).splitlines()[0]}"
    m4 = copy.copy(m)  # shares the models; only the rotation search differs
    m4.rotations = 4
    return m, m4


def prepare_depth(conf, seed: int, out: Path) -> dict:
    """Synthetic RGB-D frames under ``out/data/depth`` and the pairs chosen by overlap."""
    t = time.time()
    root = depth_pairs.prepare_dataset(out / "data" / "depth", conf.scene, seed, conf.num_frames, conf.scale)
    pairs = depth_pairs.find_pairs(root, conf.num_pairs, conf.min_overlap, conf.max_overlap)
    return {"root": root, "pairs": pairs, "time_s": time.time() - t}


def held_out_photos(conf) -> list[Path]:
    """The homography evaluation's photos (sorted by name, after ``skip_images`` / ``num_images``)."""
    folder = resolve_path(conf.images)
    paths = sorted(folder.glob("*.jpg"))
    if not paths:
        raise FileNotFoundError(f"No .jpg photos in {folder}")
    paths = paths[int(conf.skip_images or 0):]
    if not paths:
        raise FileNotFoundError(f"homography.skip_images={conf.skip_images} leaves no photo of {folder}")
    if conf.num_images:
        paths = paths[: int(conf.num_images)]
    return paths


def prepare_homography(conf, seed: int) -> dict:
    """Upright warps of the photos, and one rotated warp per photo when ``conf.rotated``."""
    paths = held_out_photos(conf)
    upright = homography.make_pairs(paths, conf.num_warps, seed, conf.max_size)
    rotated = homography.make_pairs(paths, 1, seed, conf.max_size, rotated=True) if conf.rotated else []
    return {"upright": upright, "rotated": rotated}


def prepare_unrelated(conf, hconf, seed: int, out: Path) -> dict:
    """Pairs of different places: the homography photos, ``other_photos``, a rendered room and stairs."""
    t = time.time()
    folder = resolve_path(conf.other_photos)
    other = sorted(folder.glob("*.jpg"))
    if not other:
        raise FileNotFoundError(f"unrelated.other_photos: no .jpg photos in {folder}")
    data = out / "data" / "unrelated"
    room = depth_pairs.prepare_dataset(data / "room", "room", seed, conf.num_frames, conf.scale)
    stairs = depth_pairs.prepare_dataset(data / "stairs", "stairs", seed, conf.num_frames, conf.scale)
    pairs = unrelated.make_pairs(held_out_photos(hconf), other, room, stairs, seed, hconf.max_size,
                                 conf.num_synthetic, conf.num_procedural, conf.num_no_overlap)
    return {"pairs": pairs, "time_s": time.time() - t}


def prepare_rotation(conf, seed: int) -> dict:
    """Rendered pure-rotation pairs and their camera."""
    t = time.time()
    pairs, camera = rotation.make_pairs(conf.num_pairs, seed, conf.scene, conf.width, conf.height, conf.fov_deg)
    return {"pairs": pairs, "camera": camera, "time_s": time.time() - t}


# ----------------------------------------------------------------------------------------------
# Runs of one configuration
# ----------------------------------------------------------------------------------------------


def _rp(summary: dict) -> tuple[np.ndarray, np.ndarray]:
    return summary["curve"]["recall"], summary["curve"]["precision"]


def run_depth(matcher, data: dict, out: Path, name: str, example: dict) -> dict:
    """Line PR/AP on the RGB-D pairs; draws ``pr_depth_<name>.png`` and, once per run (``example``),
    the line GT of the first pair."""
    from ..viz.pr_curves import draw_pr_curves

    def on_pair(img0, img1, res, info):
        if "depth" not in example:
            from ..viz.line_gt import draw_line_gt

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


def run_homography(matcher, matcher4, data: dict, conf, out: Path, name: str, records: dict) -> dict:
    """Upright pairs, and rotated ones with rotations 1 and 4; keeps the upright match records in
    ``records`` (for the abstention view) and draws ``pr_homography_<name>.png``."""
    from ..viz.pr_curves import draw_pr_curves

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
    """Matches on pairs of different places (per-pair scores as lists, for JSON)."""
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
    """Rotation errors and AUCs on the pure-rotation pairs."""
    r = rotation.evaluate(matcher, data["pairs"], data["camera"], conf.threshold_px)
    r.pop("line_record")
    return r


# ----------------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------------


def main(conf: DictConfig, configs: Sequence[str], evals: Sequence[str], out: str | Path,
         overrides: Sequence[str] = (), quick: bool = False) -> dict:
    """Run ``evals`` for every configuration on shared data and write the tables and figures.

    ``conf``: an evaluation config (:func:`load_eval_config`); ``overrides``: ``CONFIG:KEY=VALUE``;
    ``quick`` only labels the tables (the sizes come from ``conf``). Returns ``{"results",
    "skipped", "meta", "markdown"}``.
    """
    bad = [e for e in evals if e not in EVALS]
    if bad:
        raise ConfigError(f"Unknown evaluations {bad}; choose from {EVALS}")
    conf = load_eval_config(conf) if not isinstance(conf, DictConfig) else conf
    per_config = per_config_overrides(configs, overrides)
    check_configs(configs, per_config)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    seed = int(conf.seed)

    matchers, skipped = {}, {}
    for c in configs:
        m, m4 = build_matcher(c, per_config[c])
        if m is None:
            skipped[c] = m4
            logger.warning("%s: %s", c, m4)
        else:
            matchers[c] = (m, m4)

    data, example = {}, {}
    results: dict[str, dict] = {c: {} for c in matchers}
    if matchers:
        if "depth" in evals:
            data["depth"] = prepare_depth(conf.depth, seed, out)
        if "homography" in evals:
            data["homography"] = prepare_homography(conf.homography, seed)
        if "rotation" in evals:
            data["rotation"] = prepare_rotation(conf.rotation, seed)
        if "unrelated" in evals:
            data["unrelated"] = prepare_unrelated(conf.unrelated, conf.homography, seed, out)
    records: dict[str, dict] = {c: {} for c in matchers}
    for c, (m, m4) in matchers.items():
        safe = c.replace("/", "_").replace(".yaml", "")
        if "depth" in evals:
            logger.info("%s: depth pairs ...", c)
            results[c]["depth"] = run_depth(m, data["depth"], out, safe, example)
        if "homography" in evals:
            logger.info("%s: homography ...", c)
            results[c]["homography"] = run_homography(m, m4, data["homography"], conf.homography, out, safe,
                                                      records[c])
        if "rotation" in evals:
            logger.info("%s: rotation ...", c)
            results[c]["rotation"] = run_rotation(m, data["rotation"], conf.rotation)
        if "unrelated" in evals:
            logger.info("%s: unrelated pairs ...", c)
            results[c]["unrelated"] = run_unrelated(m, data["unrelated"])
            if "homography" in evals:
                results[c]["abstention"] = abstention(records[c], results[c]["unrelated"])
    for kind in ("points", "lines"):
        curves = {c: r["abstention"][kind] for c, r in results.items() if "abstention" in r
                  and (kind == "points" or c != SIFT_BASELINE)}
        if curves:
            unrelated.draw_abstention(curves, out / f"abstention_{kind}.png",
                                      f"{kind}: precision on warped photos vs abstention")
    eval_config = {k: v for k, v in to_dict(conf).items() if k != "quick"}
    for e in EVALS:  # each block records the seed its data was made with
        eval_config[e]["seed"] = seed
    meta = {"seed": seed, "quick": bool(quick), "time_s": time.time() - t_start, "eval_config": eval_config,
            "data_time_s": {k: v.get("time_s") for k, v in data.items() if isinstance(v, dict)}}
    md = format_markdown(results, skipped, meta)
    atomic_write_text(out / "results.md", md + "\n")
    atomic_write_text(out / "results.json", json.dumps(jsonable({"meta": meta, "skipped": skipped,
                                                                 "results": results}), indent=1) + "\n")
    return {"results": results, "skipped": skipped, "meta": meta, "markdown": md}
