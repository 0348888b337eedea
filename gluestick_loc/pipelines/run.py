"""Config-driven batch over datasets, scenes and method variants.

    python -m pipelines.run --config configs/batch.yaml [key=value ...]

The batch config lists ``datasets`` (each: ``type`` sevenscenes | inloc, ``path``, optional
``generate`` to create a synthetic dataset there when it is absent, ``scenes``, ``pairs``,
``gt``, ``config``, ``overrides``), ``overrides`` for every entry (before the entry's own, e.g.
``'overrides=[localization_matcher.adaptive.enabled=true]'`` on the command line) and ``variants`` (method variants applied to every dataset,
replacing the dataset config's own; e.g. points+lines, points-only, lines-only, the pycolmap
baseline). A top-level ``executor`` section (``kind: dask``, ``workers``, ``scheduler``; see
``gluestick_loc.executors``) runs the units of every dataset's stages there. Synthetic datasets
come from :func:`gluestick_loc.datasets.synthetic.ensure_dataset`. Every step is resumable, so
rerunning a batch only computes what is missing. The
summary table (one row per dataset / scene / variant) is printed and written to
``{outputs}/summary.md`` and ``{outputs}/summary.json``; ``{outputs}/index.html`` links every
scene's ``report.html`` (:mod:`gluestick_loc.report`).
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

from omegaconf import DictConfig, OmegaConf

from gluestick_loc import report
from gluestick_loc.cli import cli_errors
from gluestick_loc.config import ConfigError, Layers, check_choices, check_section, load_config, register_kind, to_dict
from gluestick_loc.datasets.synthetic import LAYOUTS, SCENES, GenerateConf, ensure_dataset
from gluestick_loc.pipeline import check_variants
from gluestick_loc.localization.summary import write_summary

from . import common, inloc, sevenscenes

logger = logging.getLogger("pipelines.run")


# ---------------------------------------------------------------------------------- config (kind "batch")


@dataclass
class BatchDatasetConf:
    name: Optional[str] = None
    type: str = "sevenscenes"  # sevenscenes | inloc
    path: str = "???"
    generate: Optional[Dict[str, Any]] = None
    scenes: Optional[List[str]] = None
    config: Optional[str] = None
    pairs: Optional[str] = None
    gt: Optional[str] = None
    overrides: List[str] = field(default_factory=list)


@dataclass
class BatchConf:
    outputs: Optional[str] = None
    overrides: List[str] = field(default_factory=list)  # every entry's, before the entry's own
    variants: Dict[str, Dict[str, Any]] = field(default_factory=dict)  # checked: VariantConf; {}: each config's
    datasets: List[BatchDatasetConf] = field(default_factory=list)


def _check_datasets(conf: DictConfig, layers: Layers) -> None:
    """At least one dataset entry; each entry's ``generate`` section (``GenerateConf`` of datasets/synthetic.py)."""
    if not conf.datasets:
        raise ConfigError(f"The batch config ({', '.join(src for src, _ in layers) or 'defaults'}) lists no "
                          "datasets: nothing to run. Add a `datasets:` list (see configs/batch.yaml).")
    for i, entry in enumerate(conf.datasets):
        if entry.generate is None:
            continue
        gen = check_section(entry.generate, GenerateConf, f"datasets[{i}].generate.", layers)
        check_choices(gen, {"layout": (None, *LAYOUTS), "scene": (None, *SCENES)}, layers, f"datasets[{i}].generate.")
        unknown = [s for s in gen.scenes or [] if s not in SCENES]
        if unknown:
            raise ConfigError(f"datasets[{i}].generate.scenes: unknown synthetic scenes {unknown}; choose from {SCENES}")



def check_batch_conf(conf: DictConfig, layers: Layers) -> None:
    """The dataset entries, then the variants (as a localization config's)."""
    _check_datasets(conf, layers)
    check_variants(conf.variants, "config")


register_kind("batch", lambda layers: BatchConf, check_batch_conf)


def run_batch(batch_conf, outputs: Path | None = None) -> dict:
    """Run every dataset entry; returns ``{task name: {variant: metrics}}``."""
    outputs = Path(outputs or batch_conf.get("outputs") or "outputs/batch")
    all_results: dict = {}
    variants = batch_conf.get("variants")
    t0 = time.time()
    scene_dirs: list[Path] = []
    confs = []  # every entry's config is checked before any dataset is generated or run
    for entry in batch_conf.datasets:
        if entry.type not in ("sevenscenes", "inloc"):
            raise ValueError(f"Batch entry {entry.get('name') or entry.type}: unknown type {entry.type!r} "
                             "(sevenscenes or inloc)")
        default = sevenscenes.DEFAULT_CONFIG if entry.type == "sevenscenes" else inloc.DEFAULT_CONFIG
        given = [*(batch_conf.get("overrides") or []), *(entry.get("overrides") or [])]
        confs.append(common.load_pipeline_config(entry.get("config") or default, given, default))
    for entry, conf in zip(batch_conf.datasets, confs):
        name = entry.get("name") or entry.type
        root = ensure_dataset(entry.path, entry.type, entry.get("generate"), name)
        if variants:
            conf.variants = OmegaConf.create(to_dict(variants))
        if batch_conf.get("executor"):
            conf.executor = OmegaConf.create(to_dict(batch_conf.executor))
        out = outputs / name
        if entry.type == "sevenscenes":
            res = sevenscenes.run(root, out, entry.get("scenes"), entry.get("pairs"), summary=False, conf=conf)
            scene_dirs += [out / k.split("/", 1)[1] for k in res]  # tasks '7scenes/<scene>'
        else:  # inloc (the types were checked above)
            pairs = Path(entry.pairs) if entry.get("pairs") else None
            gt = Path(entry.gt) if entry.get("gt") else None
            res = inloc.run(root, out, pairs, gt, summary=False, conf=conf)
            scene_dirs.append(out)
        # Tasks are named '<entry>/<scene>' (7-Scenes) or '<entry>' (InLoc: one scene).
        all_results.update({f"{name}/{k.split('/', 1)[1]}" if "/" in k else name: v for k, v in res.items()})
    write_summary(outputs, all_results, to_dict(variants) if variants else None)
    report.after_run(scene_dirs, outputs, always_index=True)  # one report per scene, index.html links them
    logger.info("Batch done in %.1f s; summary in %s", time.time() - t0, outputs / "summary.md")
    return all_results


@cli_errors
def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="batch", help="batch config name or YAML path; an entry's matcher is its "
                   "config's features (config: weightfree or overrides: [features=weightfree])")
    p.add_argument("--outputs", type=Path, help="overrides the config's outputs")
    p.add_argument("overrides", nargs="*", help="batch config overrides key=value")
    a = p.parse_args(argv)
    common.setup_logging()
    run_batch(load_config(a.config, a.overrides, kind="batch"), a.outputs)


if __name__ == "__main__":
    main()
