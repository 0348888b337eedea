"""Configurations: OmegaConf YAML files in ``gluestick_loc/configs/`` (package data) with dotlist overrides."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

from omegaconf import DictConfig, OmegaConf

PACKAGE_DIR = Path(__file__).resolve().parent
CONFIG_DIR = PACKAGE_DIR / "configs"
# The default extractor + matcher of every entry point: RootSIFT + LSD wireframe matched by the
# GlueStick this project trained and ships (no download). ``weightfree`` is the network-free
# heuristic, ``gluestick`` the authors' SuperPoint + GlueStick.
DEFAULT_CONFIG = "sift_gluestick"


def resolve_path(path: str | os.PathLike) -> Path:
    """``path`` as given when it exists or is absolute, else relative to the folder holding the
    package (the checkout's root, or site-packages for an installed wheel), where config values
    such as ``gluestick_loc/assets/train_images`` point."""
    p = Path(path).expanduser()
    if p.is_absolute() or p.exists():
        return p
    alt = PACKAGE_DIR.parent / p
    return alt if alt.exists() else p


def known_configs() -> list[str]:
    """Names of the shipped configs, e.g. ``sift_gluestick``, ``localization/inloc``."""
    return sorted(q.relative_to(CONFIG_DIR).with_suffix("").as_posix() for q in CONFIG_DIR.rglob("*.yaml"))


def find_config(name_or_path: str | os.PathLike) -> Path:
    """A YAML path as given, else the shipped ``configs/<name>.yaml`` (the ``configs/`` prefix and
    the ``.yaml`` suffix are optional: ``batch``, ``configs/batch.yaml``)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    rel = Path(*p.parts[1:]) if len(p.parts) > 1 and p.parts[0] == "configs" else p
    for cand in (CONFIG_DIR / rel, CONFIG_DIR / f"{rel}.yaml"):
        if cand.is_file():
            return cand
    raise FileNotFoundError(f"Config '{name_or_path}' not found (not a file, not in {CONFIG_DIR}). "
                            f"Known: {known_configs()}")


def load_config(name_or_path: str | os.PathLike | DictConfig | dict | None = None,
                overrides: Iterable[str] = (), base: dict | DictConfig | None = None) -> DictConfig:
    """Load a YAML config (or take a dict), merge it over ``base``, apply ``key=value`` overrides."""
    parts = [OmegaConf.create(base or {})]
    if isinstance(name_or_path, (dict, DictConfig)):
        parts.append(OmegaConf.create(name_or_path))
    elif name_or_path is not None:
        parts.append(OmegaConf.load(find_config(name_or_path)))
    overrides = list(overrides)
    bad = [o for o in overrides if "=" not in o]
    if bad:
        raise ValueError(f"Overrides must look like key=value, got {bad}")
    parts.append(OmegaConf.from_dotlist(overrides))
    return OmegaConf.merge(*parts)


def to_dict(conf: DictConfig | dict | None) -> dict:
    if conf is None:
        return {}
    if isinstance(conf, DictConfig):
        return OmegaConf.to_container(conf, resolve=True)  # type: ignore[return-value]
    return dict(conf)


def dataclass_from_conf(cls, conf, what: str):
    """An options dataclass from None (defaults), an instance, or a mapping of its fields.

    Unknown keys raise a ValueError naming ``what`` and the valid keys.
    """
    from dataclasses import fields

    if conf is None:
        return cls()
    if isinstance(conf, cls):
        return conf
    conf = to_dict(conf) if isinstance(conf, DictConfig) else dict(conf)
    names = {f.name for f in fields(cls)}
    unknown = set(conf) - names
    if unknown:
        raise ValueError(f"Unknown {what} options {sorted(unknown)}; valid: {sorted(names)}")
    return cls(**conf)
