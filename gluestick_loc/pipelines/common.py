"""What the dataset adapters share: config loading, command-line helpers and logging.

The stages of one scene run in :func:`gluestick_loc.pipeline.run_scene`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

from omegaconf import DictConfig

from gluestick_loc.config import load_config

logger = logging.getLogger("pipelines")


def load_pipeline_config(config: str | Path, overrides: Sequence[str] = ()) -> DictConfig:
    """A localization config (``configs/localization/*.yaml``) over its ``features`` config
    (extractor + matcher, default ``sift_gluestick``), with ``key=value`` overrides applied last."""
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
