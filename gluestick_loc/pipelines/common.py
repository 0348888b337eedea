"""What the dataset adapters share: config loading, command-line helpers and logging.

The stages of one scene run in :func:`gluestick_loc.pipeline.run_scene`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

from omegaconf import DictConfig

from gluestick_loc.config import kind_of, known_configs, load_config

logger = logging.getLogger("pipelines")


CONFIG_HELP = ("localization config name or YAML path (default %(default)s); a features config picks the "
               "matcher: --config weightfree runs the default with features=weightfree (also sift_gluestick, "
               "gluestick or a features YAML)")


def is_features_config(config) -> bool:
    """Whether ``config`` names a features config (extractor + matcher: ``sift_gluestick``,
    ``weightfree``, a YAML with ``extractor``/``matcher`` and no ``features`` key) rather than a
    localization config."""
    if not isinstance(config, (str, Path)):
        return False
    path = Path(config)
    if path.suffix in (".yaml", ".yml") and path.is_file():
        from omegaconf import OmegaConf

        keys = set(OmegaConf.load(path).keys())
        return bool(keys & {"extractor", "matcher"}) and "features" not in keys and "variants" not in keys
    name = path.with_suffix("").as_posix().removeprefix("configs/")
    return name in known_configs() and kind_of(name) == "features"


def load_pipeline_config(config: str | Path, overrides: Sequence[str] = (), default: str | None = None) -> DictConfig:
    """A localization config (``configs/localization/*.yaml``) over its ``features`` config
    (extractor + matcher, default ``sift_gluestick``), with ``key=value`` overrides applied last.

    With ``default`` (the pipeline's localization config), a features config given as ``config``
    is taken as ``default`` with ``features=<config>`` (one line in the log says so)."""
    if default is not None and is_features_config(config):
        logger.info("--config %s is a features config: running %s with features=%s.", config, default, config)
        overrides, config = [f"features={config}", *overrides], default
    return load_config(config, overrides, kind="localization")  # checked whole, before any work


def executor_overrides(args) -> list[str]:
    """``--executor``/``--workers``/``--scheduler``/``--shard`` as ``executor.*`` overrides."""
    from gluestick_loc import executors

    return [f"executor.{k}={v}" for k, v in executors.cli_overrides(args).items() if v is not None]


def split_overrides(args):
    """Move ``key=value`` items that a greedy list option (``--scenes a b``) swallowed to
    ``args.overrides`` (scene and variant names never contain '=')."""
    for opt in ("scenes", "variants"):
        items = getattr(args, opt, None)
        if items:
            setattr(args, opt, [x for x in items if "=" not in x] or None)
            args.overrides = [x for x in items if "=" in x] + list(args.overrides)
    return args


def setup_logging(level: int = logging.INFO) -> None:
    logging.basicConfig(level=level, format="[%(asctime)s %(name)s %(levelname)s] %(message)s", datefmt="%H:%M:%S")
