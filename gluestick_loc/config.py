"""Configurations: YAML files in ``gluestick_loc/configs/`` (package data), checked against a schema.

    conf = load_config("sift_gluestick", ["matcher.filter_threshold=0.1"])        # kind "features"
    conf = load_config("localization/sevenscenes", overrides, kind="localization")
    conf = load_config("train/sift_small", overrides, kind="train")                 # kind_of() says which

A config is a name (``sift_gluestick``, ``localization/inloc``; ``configs/x.yaml`` works too), a YAML
path or a dict, plus ``key=value`` overrides (OmegaConf dotlist). It is merged into a structured
OmegaConf config in struct mode: an unknown key (a typo), a key of another variant, a value of the
wrong type or an unknown variant name (``extractor.name``, ``matcher.name``) raises
:class:`ConfigError` naming the key, where it came from (file or override) and the valid keys,
before any work starts.

Where keys are declared -- adding one is a one-line change in one place, the module that owns it.
Each kind is registered (:func:`register_kind`) by the module that owns its schema, looked up by
name in ``KIND_MODULES`` and imported when first used, so this module imports none of them:

* ``features`` (gluestick_loc/stages/match.py): ``extractor.*`` / ``matcher.*`` from the ``default_conf``
  of the model class (``variant_schema`` in gluestick_loc/models/__init__.py; a key's type is the
  type of its default, ``None``: any), ``executor.*`` from ``ExecutorConfig`` (executors.py);
* ``localization`` (gluestick_loc/pipeline.py): the features keys plus ``RetrievalConfig``,
  ``LineLiftConfig``, ``LocalizeConfig`` and the RANSAC defaults, each from its own module;
* ``batch`` (pipelines/run.py), ``matching_eval`` (evaluation/suite.py), ``train``
  (training/conf.py; its ``extractor``, ``model`` and pool sections keep only the keys they set:
  they identify feature caches and checkpoints).

This module holds what they share: reading files and overrides, :func:`schema` (a dataclass from
a dict of defaults), :func:`check_section`, :func:`check_choices`, :func:`merge_checked` and the
one-line messages.

A required key (``???`` in a schema) that no layer sets is an error naming it.

``allow_pickle`` is not a config key: pickled checkpoints load only with a command line's
``--allow-pickle`` flag (see :func:`gluestick_loc.cli.allow_pickle`).
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import os
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import yaml  # omegaconf's own YAML reader
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from .cli import BadInput

PACKAGE_DIR = Path(__file__).resolve().parent
CONFIG_DIR = PACKAGE_DIR / "configs"
# The default extractor + matcher of every entry point: RootSIFT + LSD wireframe matched by the
# GlueStick this project trained and ships (no download). ``weightfree`` is the network-free
# heuristic, ``gluestick`` the authors' SuperPoint + GlueStick.
DEFAULT_CONFIG = "sift_gluestick"
# Keys that no config file may set, and why.
FORBIDDEN_KEYS = {
    "allow_pickle": "pickled checkpoints can run arbitrary code; they load only with the command "
                    "line's --allow-pickle flag, never from a config",
}
# Keys of an earlier layout and what replaced them (an old config fails with the new key's name).
RENAMED_KEYS = {
    "matcher.min_point_matches": "matcher.support.min_support (joint point-line support; "
                                 "matcher.support.line_weight=0 counts points only, as the old key did)",
    "autocast": "mixed_precision (null | bf16 | auto, the matcher's key and values; autocast: bfloat16 is "
                "mixed_precision: bf16)",
}
# Matcher keys whose value depends on the use: two-view pair matching (``matcher``: Matcher,
# match_pair, the hloc plug-in, the matching evaluation) or localization (``localization_matcher``,
# applied over ``matcher`` by the localization pipelines; see gluestick_loc/abstention.py).
# Localization never verifies pairs two-view: its hybrid RANSAC against the 3D map does.
TWO_VIEW_ONLY = ("verification",)


class ConfigError(BadInput):
    """A config names an unknown key or variant, or gives a value of the wrong type."""


Layers = List[Tuple[str, DictConfig]]  # (source: a file or an override, its keys), in merge order


# ---------------------------------------------------------------------------------- files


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


def kind_of(name: str) -> str | None:
    """The schema kind of a shipped config: ``localization/*`` -> "localization", ``train/*`` ->
    "train", ``batch`` and ``batch_*`` -> "batch", ``matching_eval`` -> "matching_eval", any other -> "features"."""
    name = Path(name).with_suffix("").as_posix().removeprefix("configs/")
    if name.startswith("localization/"):
        return "localization"
    if name.startswith("train/"):
        return "train"
    if name == "batch" or name.startswith("batch_"):
        return "batch"
    if name == "matching_eval":
        return name
    return "features"


def find_config(name_or_path: str | os.PathLike) -> Path:
    """A YAML path as given, else the shipped ``configs/<name>.yaml`` (``configs/`` prefix optional)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    rel = Path(*p.parts[1:]) if len(p.parts) > 1 and p.parts[0] == "configs" else p
    for cand in (CONFIG_DIR / rel, CONFIG_DIR / f"{rel}.yaml"):
        if cand.is_file():
            return cand
    raise ConfigError(f"Config '{name_or_path}' not found (not a file, not in {CONFIG_DIR}). "
                      f"Known: {known_configs()}")


def _read(source, what: str) -> DictConfig:
    """A config file or mapping as a plain DictConfig; YAML errors name the file."""
    if isinstance(source, DictConfig):
        return OmegaConf.create(OmegaConf.to_container(source))
    if isinstance(source, Mapping):
        return OmegaConf.create(dict(source))
    path = find_config(source)
    try:
        conf = OmegaConf.load(path)
    except (OmegaConfBaseException, yaml.YAMLError, ValueError, OSError) as err:
        raise ConfigError(f"Cannot read config {path}: {' '.join(str(err).split())}") from None
    if not isinstance(conf, DictConfig):
        raise ConfigError(f"Config {path} must be a mapping of keys, not a {type(conf).__name__}")
    return conf


MAX_ECHO = 120  # characters of a value quoted back in a message


def shorten(text: str, limit: int = MAX_ECHO) -> str:
    """``text``, or its first characters and its length when longer than ``limit``."""
    text = str(text)
    return text if len(text) <= limit else f"{text[:limit - 40]}... ({len(text)} characters)"


def _dotlist(overrides: Iterable[str]) -> Layers:
    layers = []
    for o in overrides:
        if "=" not in o or not o.split("=", 1)[0].strip():
            raise ConfigError(f"Override {shorten(repr(o))} must look like key=value")
        try:
            layers.append((f"override '{shorten(o)}'", OmegaConf.from_dotlist([o])))
        except OmegaConfBaseException as err:
            raise ConfigError(f"Override {shorten(repr(o))}: {shorten(' '.join(str(err).split()), 400)}") from None
    return layers


# ---------------------------------------------------------------------------------- schemas


def type_of(value) -> Any:
    """OmegaConf field type of a default value (every field also accepts null)."""
    if isinstance(value, bool):
        return Optional[bool]
    if isinstance(value, int):
        return Optional[int]
    if isinstance(value, float):
        return Optional[float]
    if isinstance(value, str):
        return Optional[str]
    if isinstance(value, (list, tuple)):
        kinds = {type(v) for v in value}
        if kinds and kinds <= {int, float} and kinds != {bool}:
            return Optional[List[float if float in kinds else int]]
        if kinds == {str}:
            return Optional[List[str]]
        return Optional[List[Any]]
    return Any


def schema(name: str, defaults: Mapping[str, Any] | Any, nested: Mapping[str, Any] | None = None) -> type:
    """A structured-config dataclass with the keys, types and defaults of ``defaults`` (a dict or a
    dataclass instance). Non-empty dict defaults become nested schemas; ``nested`` replaces the schema
    of some keys (a dataclass or a dict of defaults)."""
    if dataclasses.is_dataclass(defaults):
        defaults = {f.name: getattr(defaults, f.name) for f in dataclasses.fields(defaults)}
    nested = dict(nested or {})
    fields = []
    for key, value in defaults.items():
        if key in FORBIDDEN_KEYS:
            continue
        if key in nested or (isinstance(value, Mapping) and value):
            sub = nested.get(key, value)
            sub = sub if isinstance(sub, type) else schema(f"{name}_{key}", sub)
            fields.append((key, sub, field(default_factory=sub)))
        elif isinstance(value, Mapping):
            fields.append((key, Dict[str, Any], field(default_factory=dict)))
        elif isinstance(value, (list, tuple)):
            fields.append((key, type_of(value), field(default_factory=lambda v=value: list(v))))
        else:
            fields.append((key, type_of(value), field(default=value)))
    return make_dataclass(name, fields)


# ---------------------------------------------------------------------------------- kinds

@dataclass(frozen=True)
class Kind:
    """A config kind, registered by the module that owns its schema (:func:`register_kind`).

    ``schema(layers)``: the structured-config dataclass the layers merge into (it may depend on
    them, e.g. on ``extractor.name``); ``check(conf, layers)``: what a type cannot express, raising
    ConfigError naming the key; it may return the config to use instead (None: ``conf``)."""

    schema: Callable[[Layers], type]
    check: Optional[Callable[[DictConfig, Layers], Optional[DictConfig]]] = None


# kind -> the module that defines its schema and registers it, imported when the kind is first used
KIND_MODULES = {
    "features": "gluestick_loc.stages.match",
    "localization": "gluestick_loc.pipeline",
    "batch": "gluestick_loc.pipelines.run",
    "matching_eval": "gluestick_loc.evaluation.suite",
    "train": "gluestick_loc.training.conf",
}
KINDS = (*KIND_MODULES, None)  # None: no schema, a plain merge
_REGISTRY: Dict[str, Kind] = {}


def register_kind(name: str, schema: Callable[[Layers], type],
                  check: Optional[Callable[[DictConfig, Layers], Optional[DictConfig]]] = None) -> None:
    """Declare the schema (and checks) of the config kind ``name``; called by the owning module
    (``KIND_MODULES``) when it is imported."""
    _REGISTRY[name] = Kind(schema, check)


def get_kind(name: str) -> Kind:
    """The registered kind ``name``, importing its module (``KIND_MODULES``) on first use."""
    if name not in _REGISTRY:
        if name not in KIND_MODULES:
            raise ValueError(f"Unknown config kind {name!r}; one of {KINDS}")
        importlib.import_module(KIND_MODULES[name])
    return _REGISTRY[name]


def merged(layers: Layers) -> DictConfig:
    """The layers merged without a schema (to read a key that selects the schema, e.g. a variant name)."""
    return OmegaConf.merge(*[c for _, c in layers]) if layers else OmegaConf.create()


def _valid_keys(conf: DictConfig, full_key: str) -> tuple[str, list[str]]:
    """The section holding ``full_key`` and its valid keys."""
    parts = [p for p in str(full_key).replace("[", ".").replace("]", "").split(".") if p]
    node = conf
    path = []
    for p in parts[:-1]:
        try:
            child = node[int(p)] if isinstance(node, ListConfig) else node.get(p)
        except (ValueError, IndexError, OmegaConfBaseException):
            break
        if not isinstance(child, (DictConfig, ListConfig)):
            break
        node, path = child, path + [p]
    keys = sorted(str(k) for k in node.keys()) if isinstance(node, DictConfig) else []
    return ".".join(path) or "the top level", keys


def _explain(err: OmegaConfBaseException, conf: DictConfig, source: str, prefix: str = "") -> ConfigError:
    """One line for an OmegaConf merge error of ``conf``; ``prefix``: where ``conf`` sits in the config."""
    key = getattr(err, "full_key", None) or getattr(err, "key", None) or "?"
    last = str(key).split(".")[-1]
    if last in FORBIDDEN_KEYS:
        return ConfigError(f"{prefix}{key} ({source}) is not allowed in a config: {FORBIDDEN_KEYS[last]}")
    for old, new in RENAMED_KEYS.items():
        if f"{prefix}{key}".endswith(old):
            return ConfigError(f"Config key '{prefix}{key}' ({source}) was replaced by {new}")
    where, valid = _valid_keys(conf, key)
    if prefix:
        where = prefix.rstrip(".") if where == "the top level" else prefix + where
    msg = str(err).split("\n")[0]
    if "not in" in msg or "Key '" in msg and "not" in msg:
        return ConfigError(f"Unknown config key '{prefix}{key}' ({source}); valid keys of {where}: {valid}")
    return ConfigError(f"Config key '{prefix}{key}' ({source}): {shorten(' '.join(msg.split()), 400)}")


def origin(layers: Layers, key: str) -> str:
    """The layer (file or override) that last set ``key`` (dotted), else the last layer's."""
    for source, layer in reversed(layers):
        if OmegaConf.select(layer, key, default=None) is not None:
            return source
    return layers[-1][0] if layers else "defaults"


def _refuse_missing(conf: DictConfig, layers: Layers, prefix: str = "") -> None:
    """A required key (``???`` in the schema) that no layer set."""
    missing = sorted(OmegaConf.missing_keys(conf))
    if missing:
        where = origin(layers, prefix.rstrip(".")) if prefix else (layers[-1][0] if layers else "defaults")
        raise ConfigError(f"Config key '{prefix}{missing[0]}' is required ({where}); set it in the file or "
                          f"with {prefix}{missing[0]}=VALUE" + (f" (also missing: {[prefix + m for m in missing[1:]]})"
                                                                if len(missing) > 1 else ""))


def check_section(given, cls: type, prefix: str, layers: Layers) -> DictConfig:
    """``given`` (a section that keeps only the keys it sets) against the schema ``cls``: unknown
    keys, wrong types and required keys, named ``<prefix><key>``. Returns the checked merge."""
    checked = OmegaConf.structured(cls)
    OmegaConf.set_struct(checked, True)
    _open_dicts(checked)
    try:
        checked = OmegaConf.merge(checked, given if given is not None else {})
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or getattr(err, "key", None) or ""
        raise _explain(err, checked, origin(layers, f"{prefix}{key}".rstrip(".")), prefix) from None
    except (TypeError, ValueError) as err:
        raise ConfigError(f"Config section '{prefix.rstrip('.')}' ({origin(layers, prefix.rstrip('.'))}): {err}") from None
    _refuse_missing(checked, layers, prefix)
    return checked




def merge_checked(target: DictConfig, given, prefix: str, valid: list[str], source: str) -> DictConfig:
    """``OmegaConf.merge(target, given)``; a bad key or value is one ConfigError naming it."""
    try:
        return OmegaConf.merge(target, given)
    except OmegaConfBaseException as err:
        key = prefix + (getattr(err, "full_key", "") or "")
        if "not in" in str(err):
            raise ConfigError(f"Unknown config key '{key}' ({source}); valid keys: {valid}") from None
        raise ConfigError(f"Config key '{key}' ({source}): {' '.join(str(err).split())}") from None



def check_choices(conf: DictConfig, choices: Mapping[str, tuple], layers: Layers,
                   prefix: str = "") -> None:
    """Keys (dotted, under ``prefix`` in the config) whose value must be one of a few."""
    for key, allowed in choices.items():
        value = OmegaConf.select(conf, key)
        if value not in allowed:
            raise ConfigError(f"{prefix}{key} ({origin(layers, prefix + key)}) must be "
                              f"{' or '.join(repr(c) for c in allowed)}, got {value!r}")



def _refuse_forbidden(node, source: str, prefix: str = "") -> None:
    """FORBIDDEN_KEYS at any depth, whatever the kind (also in sections a schema leaves free-form)."""
    if isinstance(node, DictConfig):
        for key in node:
            if str(key) in FORBIDDEN_KEYS:
                raise ConfigError(f"{prefix}{key} ({source}) is not allowed in a config: {FORBIDDEN_KEYS[str(key)]}")
            _refuse_forbidden(node._get_node(key), source, f"{prefix}{key}.")
    elif isinstance(node, ListConfig):
        for i in range(len(node)):
            _refuse_forbidden(node._get_node(i), source, f"{prefix}{i}.")


def _open_dicts(node: DictConfig) -> None:
    """Struct mode for the schema's sections, not for its free-form ``Dict`` fields (e.g. variants)."""
    for key in node:
        child = node._get_node(key)
        if isinstance(child, DictConfig) and not child._is_none():
            if OmegaConf.get_type(child) is dict:
                OmegaConf.set_struct(child, False)
            else:
                _open_dicts(child)


def load_config(name_or_path: str | os.PathLike | DictConfig | dict | None = None,
                overrides: Iterable[str] = (), kind: str | None = "features",
                sections: Sequence[str] | None = None) -> DictConfig:
    """The config ``name_or_path`` (a shipped name, a YAML path, a dict) with ``key=value`` overrides,
    checked against the schema of ``kind`` and returned in struct mode (see the module docstring).

    ``kind="localization"``: the file's ``features`` config (default ``sift_gluestick``) is merged
    first. ``kind=None``: no schema, a plain merge. ``sections`` (kind ``features``): the sections
    the caller reads (e.g. ``("extractor",)`` for extract); a config that leaves out the others
    gets them from the default config. Raises :class:`ConfigError`.
    """
    overrides = list(overrides)
    if isinstance(name_or_path, DictConfig) and OmegaConf.is_struct(name_or_path) and not overrides:
        return name_or_path  # checked already
    layers: Layers = []
    if name_or_path is not None:
        label = "dict" if isinstance(name_or_path, (Mapping, DictConfig)) else str(find_config(name_or_path))
        layers.append((label, _read(name_or_path, label)))
    layers += _dotlist(overrides)
    for source, layer in layers:
        _refuse_forbidden(layer, source)
    if kind == "features" and sections is not None:
        plain = merged(layers)
        unused = [s for s in ("extractor", "matcher") if s not in sections and not (
            isinstance(plain.get(s), DictConfig) and plain[s].get("name") is not None)]
        if unused:
            default = _read(DEFAULT_CONFIG, str(find_config(DEFAULT_CONFIG)))
            layers.insert(0, (f"{find_config(DEFAULT_CONFIG)} ({', '.join(unused)})",
                              OmegaConf.create({s: default.get(s) for s in unused})))
    if kind == "localization":  # layers[0]: the features config it names (its check tells them apart)
        features = merged(layers).get("features") or DEFAULT_CONFIG
        layers.insert(0, (str(find_config(features)), _read(features, str(features))))
    _refuse_other_use(kind, layers)
    if kind is None:
        return OmegaConf.merge(OmegaConf.create(), *[c for _, c in layers])
    spec = get_kind(kind)
    cls = spec.schema(layers)
    try:
        conf = OmegaConf.structured(cls)
    except OmegaConfBaseException as err:  # a model's default_conf that OmegaConf cannot type
        raise TypeError(f"Config schema {cls.__name__}: {err}") from None
    OmegaConf.set_struct(conf, True)
    _open_dicts(conf)
    for source, layer in layers:
        try:
            conf = OmegaConf.merge(conf, layer)
        except OmegaConfBaseException as err:
            raise _explain(err, conf, source) from None
        except TypeError as err:  # e.g. a mapping given where the schema has a list
            raise ConfigError(f"Config {source}: {err} (a mapping where a list is expected, or the reverse)") from None
    _refuse_missing(conf, layers)
    if spec.check is not None:
        conf = spec.check(conf, layers) or conf
    return conf


def _refuse_other_use(kind: str | None, layers: Layers) -> None:
    """A two-view command's overrides may not set ``localization_matcher``, nor any layer
    ``localization_matcher.verification``; each refusal names the key and the section it belongs to
    (a localization config's two-view keys: ``gluestick_loc.match.refuse_two_view_values``)."""
    if kind == "features":
        for source, layer in layers:
            if source.startswith("override") and "localization_matcher" in layer:
                raise ConfigError(f"localization_matcher ({source}) is a localization setting (pipelines.sevenscenes, "
                                  f"pipelines.inloc, pipelines.run); two-view matching reads matcher.*")
    for source, layer in layers:
        own = layer.get("localization_matcher")
        if isinstance(own, DictConfig):
            for key in own:
                if key in TWO_VIEW_ONLY:
                    raise ConfigError(f"localization_matcher.{key} ({source}): localization never verifies pairs "
                                      f"two-view (a two-view setting: matcher.{key})")



def to_dict(conf: DictConfig | dict | None) -> dict:
    if conf is None:
        return {}
    if isinstance(conf, DictConfig):
        return OmegaConf.to_container(conf, resolve=True)  # type: ignore[return-value]
    return dict(conf)


# ---------------------------------------------------------------------------------- options

_BASES: Dict[Any, DictConfig] = {}  # the structured config of each defaults, built once
# Recent merges (options given per call on a hot path, e.g. the RANSAC options of every query):
# (defaults, given) as text -> the merged result, handed out as a copy.
_MERGED: Dict[Tuple[Any, str], Any] = {}
MERGE_CACHE_SIZE = 256


def _defaults_key(defaults: Mapping[str, Any] | type, what: str) -> Any:
    return defaults if isinstance(defaults, type) else (what, repr(sorted(defaults.items(), key=str)))


def _base(defaults: Mapping[str, Any] | type, what: str) -> DictConfig:
    key = _defaults_key(defaults, what)
    if key not in _BASES:
        cls = defaults if isinstance(defaults, type) else schema("_".join(what.split()) or "options", defaults)
        base = OmegaConf.structured(cls)
        OmegaConf.set_struct(base, True)
        _open_dicts(base)
        _BASES[key] = base
    return _BASES[key]


def _plain(value: Any) -> Any:
    """numpy scalars as Python numbers, containers element-wise (what OmegaConf takes)."""
    if hasattr(value, "item") and getattr(value, "shape", None) == ():
        return value.item()
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def merge_options(defaults: Mapping[str, Any] | type, given: Any, what: str, ignore: Sequence[str] = ()):
    """The one way a module's options are merged and checked: ``given`` (None, a dict, a DictConfig,
    or an instance of the dataclass ``defaults``) over ``defaults`` (a dict of defaults, e.g. a
    model's ``default_conf``: its schema is :func:`schema`'s; or an options dataclass), through
    their structured config in struct mode, as the config files are. Returns a plain dict (an
    instance of the dataclass). ``ignore``: top-level keys dropped from ``given`` (e.g. a model's
    registry ``name``). Raises ConfigError: ``Unknown <what> ['key']; valid: [...]`` for unknown
    keys (all of them), ``<what> 'key': ...`` for a value of the wrong type."""
    if isinstance(defaults, type) and isinstance(given, defaults):
        return given
    if isinstance(given, DictConfig):
        given = OmegaConf.to_container(given, resolve=True)
    elif dataclasses.is_dataclass(given) and not isinstance(given, type):
        given = dataclasses.asdict(given)
    if given is not None and not isinstance(given, Mapping):
        raise ConfigError(f"{what} must be a mapping of keys, got {type(given).__name__}")
    given = {k: _plain(v) for k, v in (given or {}).items() if k not in ignore}
    memo = (_defaults_key(defaults, what), repr(sorted(given.items(), key=str)))
    if memo in _MERGED:
        return copy.deepcopy(_MERGED[memo])
    base = _base(defaults, what)
    unknown = sorted(str(k) for k in given if k not in base)
    if unknown:
        raise ConfigError(f"Unknown {what} {unknown}; valid: {sorted(str(k) for k in base)}")
    try:
        merged = OmegaConf.merge(base, given)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or getattr(err, "key", None) or "?"
        where, valid = _valid_keys(base, key)
        if "not in" in str(err) or "Key '" in str(err) and "not" in str(err):
            raise ConfigError(f"Unknown {what} ['{key}']; valid keys of {where}: {valid}") from None
        raise ConfigError(f"{what} '{key}': {shorten(str(err).splitlines()[0], 300)}") from None
    out = OmegaConf.to_object(merged) if isinstance(defaults, type) else OmegaConf.to_container(merged)
    if len(_MERGED) >= MERGE_CACHE_SIZE:
        _MERGED.clear()
    _MERGED[memo] = copy.deepcopy(out)
    return out
