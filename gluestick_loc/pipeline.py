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

import dataclasses
import logging
import time
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

from omegaconf import DictConfig, OmegaConf

from . import executors, report
from .config import DEFAULT_CONFIG, ConfigError, Layers, merge_checked, register_kind, schema, to_dict
from .datasets.scene import Scene
from .lifting import LineLiftConfig
from .localization.hybrid_ransac import DEFAULT_CONF as RANSAC_DEFAULTS
from .localization.hybrid_ransac import check_conf as check_ransac_conf
from .localization.localize import DEDUP_MODES, LocalizeConfig
from .localization.pose_verification import PoseVerificationConfig
from .matcher_use import localization_matcher, refuse_two_view_values
from .stages import extract, lift, localize, match
from .stages.pairs import RetrievalConfig, scene_pairs
from .utils.fs import atomic_write_json, atomic_write_text
from .utils.h5 import list_parts, parts_dir_of

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------- config (kind "localization")


@dataclass
class LiftDbConf:
    line_fill_px: int = 0  # lines only: fill depth holes this close to valid depth with the foreground depth


@dataclass
class DatasetConf:  # read by pipelines/sevenscenes.py and pipelines/inloc.py (null: the layout's default)
    scenes: Optional[List[str]] = None
    camera: Optional[Dict[str, Any]] = None
    depth_dir: Optional[str] = None
    sfm_model: Optional[str] = None
    test_list: Optional[str] = None


@dataclass
class VariantConf:  # one method variant of a localization pipeline; null: the localization setting
    label: Optional[str] = None
    method: str = "hybrid"  # hybrid | pycolmap
    use_points: Optional[bool] = None
    use_lines: Optional[bool] = None
    dedup: Optional[str] = None
    num_db: Optional[int] = None
    min_matches: Optional[int] = None
    ransac: Dict[str, Any] = field(default_factory=dict)


VARIANT_METHODS = ("hybrid", "pycolmap")


@dataclass
class EvaluationConf:
    thresholds: List[List[float]] = field(default_factory=list)  # ((metres, degrees), ...)


@dataclass
class FiguresConf:
    num_queries: int = 0  # reprojection figures of the first N localized queries per variant
    queries: List[str] = field(default_factory=list)  # and of these query names


def pipeline_fields() -> list:
    """PipelineConf: the localization pipelines' keys on top of FeaturesConf."""
    retrieval = schema("RetrievalConf", {**dataclasses.asdict(RetrievalConfig()), "num_pairs": 10})
    localization = schema("LocalizationConf", LocalizeConfig(),
                          nested={"ransac": RANSAC_DEFAULTS, "pose_verification": PoseVerificationConfig})
    lifting = schema("LiftingConf", LineLiftConfig())
    return [
        ("features", Optional[str], field(default=DEFAULT_CONFIG)),  # the extractor + matcher config
        ("dataset", DatasetConf, field(default_factory=DatasetConf)),
        ("retrieval", retrieval, field(default_factory=retrieval)),
        ("lifting", lifting, field(default_factory=lifting)),
        ("lift_db", LiftDbConf, field(default_factory=LiftDbConf)),
        ("localization", localization, field(default_factory=localization)),
        ("variants", Dict[str, Dict[str, Any]], field(default_factory=dict)),  # checked: VariantConf
        ("evaluation", EvaluationConf, field(default_factory=EvaluationConf)),
        ("figures", FiguresConf, field(default_factory=FiguresConf)),
    ]



def check_variants(variants: DictConfig | None, source: str) -> None:
    """Each variant against VariantConf (the config keeps only the keys a variant sets)."""
    ransac = schema("VariantRansacConf", RANSAC_DEFAULTS)
    for name, given in (variants or {}).items():
        v = OmegaConf.structured(VariantConf)
        OmegaConf.set_struct(v, True)
        OmegaConf.set_struct(v.ransac, False)  # any keys here; checked against the RANSAC schema below
        v = merge_checked(v, given, f"variants.{name}.", [f.name for f in dataclasses.fields(VariantConf)], source)
        r = OmegaConf.structured(ransac)
        OmegaConf.set_struct(r, True)
        merge_checked(r, v.ransac, f"variants.{name}.ransac.", sorted(RANSAC_DEFAULTS), source)
        if v.method not in VARIANT_METHODS:
            raise ConfigError(f"variants.{name}.method: unknown method {v.method!r}; one of {VARIANT_METHODS}")
        if v.dedup is not None and v.dedup not in DEDUP_MODES:
            raise ConfigError(f"variants.{name}.dedup: {v.dedup!r} is not one of {DEDUP_MODES}")


def _check_ransac_values(conf: DictConfig) -> None:
    """The RANSAC options every variant will run with (``localization.ransac`` and the variant's
    own), checked as ``estimate_pose`` checks them, so that a wrong solver name or stopping rule
    stops the run before extraction instead of at the first query."""
    base = to_dict(conf.localization.get("ransac") or {})
    checks = [("localization.ransac", base)]
    for name, v in (conf.get("variants") or {}).items():
        if v.get("ransac"):
            checks.append((f"variants.{name}.ransac", {**base, **to_dict(v.ransac)}))
    for where, options in checks:
        try:
            check_ransac_conf(options)
        except ValueError as err:
            raise ConfigError(f"{where}: {err}") from None


def check_localization_conf(conf: DictConfig, layers: Layers) -> DictConfig:
    """The values a type cannot check (variants, RANSAC options, ``dedup``, the features keys), then
    the matcher localization matches with (``localization_matcher`` over ``matcher``, unverified).
    ``layers[0]`` is the features config the localization config names (``load_config`` puts it first)."""
    check_variants(conf.variants, "config")
    _check_ransac_values(conf)
    if conf.localization.dedup not in DEDUP_MODES:
        raise ConfigError(f"localization.dedup: {conf.localization.dedup!r} is not one of {DEDUP_MODES}")
    match.check_features_conf(conf, layers)
    conf = localization_matcher(conf, layers)
    refuse_two_view_values(conf, layers[:1], layers[1:])
    return conf


register_kind("localization", lambda layers: make_dataclass(
    "PipelineConf", match.features_fields(layers, "localization") + pipeline_fields()), check_localization_conf)


VARIANT_LOCALIZE_KEYS = ("use_points", "use_lines", "dedup", "num_db", "min_matches", "ransac")


def variant_localize_conf(conf: DictConfig, variant: Mapping) -> LocalizeConfig:
    """The ``localization`` options with the variant's own over them (the keys of a variant that
    are localization keys; ``ransac`` key by key), merged as every config layer is."""
    own = {k: variant[k] for k in VARIANT_LOCALIZE_KEYS if k in variant}
    return LocalizeConfig.make(OmegaConf.merge(conf.localization, own))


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
    executor = executors.from_conf(conf)  # where every stage's units run
    executors.connect(executor)  # a scheduler that does not answer: nothing written
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(conf))
    if executor.shard is None:  # what the report needs of the scene (a shard leaves it to the merge)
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

    sharded = executor.shard is not None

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
