"""One scene from images to poses: the stages in order, each resumable and redone when its
provenance changed (:mod:`gluestick_loc.provenance`). The dataset adapters (``pipelines.sevenscenes``,
``pipelines.inloc``) build a :class:`~gluestick_loc.datasets.scene.Scene` and call
:func:`run_scene`::

    conf = load_config("localization/sevenscenes", overrides, kind="localization")
    metrics = run_scene(sevenscenes_scene(root, "chess", ...), conf, "outputs/chess")

1. ``extract``  database + query features -> ``features.h5`` (:mod:`gluestick_loc.stages.extract`)
2. ``pairs``    the given retrieval pairs (checked: pairs naming images that do not exist are
                dropped with a message) or weight-free retrieval (:mod:`gluestick_loc.stages.pairs`)
                -> ``pairs.txt``
3. ``match``    -> ``matches.h5`` (:mod:`gluestick_loc.stages.match`)
4. ``lift``     database features to 3D -> ``lifted.h5`` (:mod:`gluestick_loc.stages.lift`)
5. ``localize`` per method variant -> ``<variant>/`` (:mod:`gluestick_loc.stages.localize`):
                logs.jsonl, results.txt (hloc format), metrics.json, figures/.

Before the stages, ``scene.json`` records the scene's queries, cameras, ground truth and database
cameras for the report (:mod:`gluestick_loc.report`), which the pipelines write at their end.

Variants (config ``variants``): ``method: hybrid`` (the point+line hybrid RANSAC with the
``localization`` options, ``use_points`` / ``use_lines`` select points+lines, points-only or
lines-only) or ``method: pycolmap`` (the points-only COLMAP baseline on the same matches).
Every stage's units run where the config's ``executor`` section says (:mod:`gluestick_loc.executors`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Mapping, Sequence

from omegaconf import DictConfig, OmegaConf

from . import executors, report
from .config import to_dict
from .localization.localize import LocalizeConfig
from .datasets.scene import Scene
from .stages import extract, lift, localize, match
from .stages.pairs import scene_pairs
from .utils.fs import atomic_write_json, atomic_write_text
from .utils.h5 import list_parts, parts_dir_of

logger = logging.getLogger(__name__)


def variant_localize_conf(conf: DictConfig, variant: Mapping) -> LocalizeConfig:
    """The ``localization`` options with a variant's overrides."""
    base = to_dict(conf.localization)
    for key in ("use_points", "use_lines", "dedup", "num_db", "min_matches"):
        if key in variant:
            base[key] = variant[key]
    if "ransac" in variant:
        base["ransac"] = {**base.get("ransac", {}), **dict(variant["ransac"])}
    return LocalizeConfig.make(base)


STAGES = ("extract", "pairs", "match", "lift", "localize")


def run_scene(task: Scene, conf: DictConfig, out: Path, pairs_path: Path | None = None,
             variants: Sequence[str] | None = None, until: str | None = None) -> dict[str, dict]:
    """The stages in order for one scene, each resumable and redone when its provenance
    changed; returns ``{variant: metrics}`` (empty when stopped early).

    ``until``: the last stage to run (one of :data:`STAGES`). With ``executor.shard`` set,
    every stage runs its slice only and leaves part files, so a job array runs one stage at a
    time: the shards with ``until=<stage>``, then one run with the same ``until`` and no shard
    to merge, then the next stage (see README, "Scale-out")."""
    if until is not None and until not in STAGES:
        raise ValueError(f"Unknown stage {until!r}; one of {', '.join(STAGES)}")
    last = STAGES.index(until or STAGES[-1])
    if pairs_path is None and int(conf.retrieval.num_pairs) < 1:  # before any work, not after matching
        raise ValueError(f"retrieval.num_pairs must be at least 1 (got {conf.retrieval.num_pairs}): no pair, "
                         "nothing to match")
    executors.connect(executors.from_conf(conf))  # a scheduler that does not answer: nothing written
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(conf))
    if executors.from_conf(conf).shard is None:  # what the report needs of the scene (a shard leaves it to the merge)
        report.write_scene_info(task, out)
    all_variants = to_dict(conf.variants)
    names = list(variants) if variants else list(all_variants)
    unknown = [v for v in names if v not in all_variants]
    if unknown:
        raise KeyError(f"Unknown variants {unknown}; the config defines {list(all_variants)}")
    t0 = time.time()
    timing: dict[str, float] = {}

    def timed(step: str, fn, *args, **kwargs):
        t = time.time()
        value = fn(*args, **kwargs)
        timing[step] = round(time.time() - t, 2)
        return value

    executor = to_dict(conf.get("executor")) or None
    sharded = executors.from_conf(conf).shard is not None

    def merged(stage: str, output: Path) -> None:
        """A shard's next stage needs this stage's output whole: its shards must have been merged."""
        if sharded and (not output.exists() or list_parts(parts_dir_of(output))):
            raise ValueError(f"{output} is not merged yet (the {stage} stage's shards left parts in "
                             f"{parts_dir_of(output)}): after all its shards, run --until {stage} without "
                             f"--shard, then the shards of the next stage")

    features = timed("extract", extract.main, conf, task.image_root, out / "features.h5",
                     image_list=list(dict.fromkeys(task.db_names + task.query_names)))
    rconf = {k: v for k, v in to_dict(conf.retrieval).items() if k != "num_pairs"}
    if last < 1:
        return {}
    merged("extract", features)
    pairs = timed("pairs", scene_pairs, task, out / "pairs.txt", pairs_path, int(conf.retrieval.num_pairs),
                  rconf, out / "global-descriptors.h5")
    if last < 2:
        return {}
    matches = timed("match", match.main, conf, pairs, features, out / "matches.h5")
    if last < 3:
        return {}
    merged("match", matches)
    lift_conf = conf.get("lift_db") or {}
    stats = timed("lift", lift.main, features, out / "lifted.h5", task.db_names, task.db_geometry,
                  to_dict(conf.get("lifting")) or None, line_fill_px=int(lift_conf.get("line_fill_px", 0) or 0),
                  geometry_id=task.geometry_id, executor=executor, geometry_files=task.geometry_files)
    if stats is not None:  # None: a shard of the lift step
        atomic_write_json(out / "lift_stats.json", stats)
    if last < 4:
        return {}
    merged("lift", out / "lifted.h5")
    results = {}
    for v in names:
        variant = all_variants[v]
        results[v] = timed(f"localize/{v}", localize.main, variant_localize_conf(conf, variant), task, pairs,
                           features, matches, out / "lifted.h5", out / v, str(variant.get("method", "hybrid")),
                           to_dict(conf.get("figures")), executor=executor)
    timing["total"] = round(time.time() - t0, 2)
    # Seconds of this run per step (a resumed step only counts what it had left to do).
    atomic_write_json(out / "timing.json", timing)
    logger.info("%s done in %.1f s: %s", task.name, time.time() - t0, timing)
    return {v: m for v, m in results.items() if m is not None}  # None: a shard of the localize step
