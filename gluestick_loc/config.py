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

Where keys are declared -- adding one is a one-line change in one place:

* ``extractor.*`` / ``matcher.*``: the ``default_conf`` dict of the model class (registries in
  ``gluestick_loc/models/__init__.py``); a key's type is the type of its default (``None``: any).
* ``retrieval.*``: ``RetrievalConfig`` (retrieval.py) and ``num_pairs`` here; ``lifting.*``:
  ``LineLiftConfig`` (lifting.py); ``localization.*``: ``LocalizeConfig`` (localization/localize.py),
  ``localization.ransac.*``: ``DEFAULT_CONF`` of localization/hybrid_ransac.py.
* ``executor.*``: ``ExecutorConfig`` (executors.py);
* kind ``matching_eval``: ``MatchingEvalConf`` (evaluation/suite.py; its ``quick`` block is checked
  against the same keys);
* kind ``train``: ``TrainingConf`` and ``DEFAULT_TRAIN`` (training/trainer.py); ``extractor.*``
  against ``SIFTWireframe.default_conf``, ``model.*`` against ``GlueStick.default_conf``, each pool of
  ``data`` / ``val.pools`` against the schema of its ``kind`` (``POOL_SCHEMAS``, training/data.py).
  These sections keep only the keys they set: they identify feature caches and checkpoints;
* every other key: the dataclasses and field lists below (``_features_fields``: what the extract
  and match stages read; ``_pipeline_fields``: the localization pipelines; ``BatchConf``).

A required key (``???`` in a schema) that no layer sets is an error naming it.

``allow_pickle`` is not a config key: pickled checkpoints load only with a command line's
``--allow-pickle`` flag (see :func:`gluestick_loc.cli.allow_pickle`).
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence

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
}
# Matcher keys whose value depends on the use: two-view pair matching (``matcher``: Matcher,
# match_pair, the hloc plug-in, the matching evaluation) or localization (``localization_matcher``,
# applied over ``matcher`` by the localization pipelines; see gluestick_loc/abstention.py).
# Localization never verifies pairs two-view: its hybrid RANSAC against the 3D map does.
TWO_VIEW_ONLY = ("verification",)
PER_USE = ("support", "filter_threshold", "line_filter_threshold", "line_threshold", "ratio_threshold")


class ConfigError(BadInput):
    """A config names an unknown key or variant, or gives a value of the wrong type."""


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


def _dotlist(overrides: Iterable[str]) -> list[tuple[str, DictConfig]]:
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


def _type_of(value) -> Any:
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
            fields.append((key, _type_of(value), field(default_factory=lambda v=value: list(v))))
        else:
            fields.append((key, _type_of(value), field(default=value)))
    return make_dataclass(name, fields)


def _variant_schema(kind: str, name) -> type:
    from .models import EXTRACTORS, MATCHERS

    registry = {"extractor": EXTRACTORS, "matcher": MATCHERS}[kind]
    if name not in registry:
        raise ConfigError(f"{kind}.name: unknown {kind} {name!r}; choose one of {sorted(registry)}")
    module, cls = registry[name]
    defaults = {**getattr(importlib.import_module(module), cls).default_conf, "name": name}
    if kind == "matcher":  # every matcher can be followed by geometric verification and abstention
        from .abstention import SupportConf
        from .verification import DEFAULT_CONF as VERIFICATION

        defaults["verification"] = VERIFICATION
        defaults["support"] = SupportConf().to_dict()
    return schema(f"{kind}_{name}", defaults)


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
    variants: Dict[str, Dict[str, Any]] = field(default_factory=dict)  # checked: VariantConf; {}: each config's
    datasets: List[BatchDatasetConf] = field(default_factory=list)


def _features_fields(extractor: type, matcher: type) -> list:
    """FeaturesConf: what the extract and match stages read."""
    from .executors import ExecutorConfig
    from .match import PAIR_THREADS

    executor = schema("ExecutorConf", ExecutorConfig())
    return [
        ("extractor", extractor, field(default_factory=extractor)),
        ("matcher", matcher, field(default_factory=matcher)),
        # the matcher keys localization sets over ``matcher`` (PER_USE); checked against its schema
        ("localization_matcher", Dict[str, Any], field(default_factory=dict)),
        ("rotations", int, field(default=1)),  # 1, or 4: also match image 1 turned by 90/180/270 degrees
        ("pair_threads", int, field(default=PAIR_THREADS)),  # pairs matched at once in one process (gluestick_loc.match)
        ("executor", executor, field(default_factory=executor)),  # gluestick_loc.executors.ExecutorConfig
    ]


def _pipeline_fields() -> list:
    """PipelineConf: the localization pipelines' keys on top of FeaturesConf."""
    from .localization.hybrid_ransac import DEFAULT_CONF as RANSAC_DEFAULTS
    from .lifting import LineLiftConfig
    from .localization.localize import LocalizeConfig
    from .localization.pose_verification import PoseVerificationConfig
    from .retrieval import RetrievalConfig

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


def _training_schema() -> type:
    """TrainingConf with ``train`` typed by DEFAULT_TRAIN."""
    from .training.trainer import DEFAULT_TRAIN, TrainingConf

    loop = schema("TrainLoopConf", DEFAULT_TRAIN)
    return make_dataclass("TrainConf", [("train", loop, field(default_factory=loop))], bases=(TrainingConf,))


KINDS = ("features", "localization", "batch", "matching_eval", "train", None)  # None: no schema, a plain merge


def _schema_of(kind: str | None, layers: list[tuple[str, DictConfig]]) -> type | None:
    if kind is None:
        return None
    if kind == "batch":
        return BatchConf
    if kind == "matching_eval":
        from .evaluation.suite import MatchingEvalConf

        return MatchingEvalConf
    if kind == "train":
        return _training_schema()
    merged = OmegaConf.merge(*[c for _, c in layers]) if layers else OmegaConf.create()
    names = {}
    for part in ("extractor", "matcher"):
        section = merged.get(part)
        names[part] = section.get("name") if isinstance(section, DictConfig) else None
        if names[part] is None:
            given = ", ".join(src for src, _ in layers) or "no config"
            raise ConfigError(f"{part}.name is missing: {given} names no {part} (a {kind} config needs "
                              f"`{part}: {{name: ...}}`{'; extract reads only the extractor section' if part == 'matcher' else ''})")
    fields = _features_fields(_variant_schema("extractor", names["extractor"]),
                              _variant_schema("matcher", names["matcher"]))
    if kind == "localization":
        fields += _pipeline_fields()
    elif kind != "features":
        raise ValueError(f"Unknown config kind {kind!r}; one of {KINDS}")
    return make_dataclass("PipelineConf" if kind == "localization" else "FeaturesConf", fields)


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


def _origin(layers: list[tuple[str, DictConfig]], key: str) -> str:
    """The layer (file or override) that last set ``key`` (dotted), else the last layer's."""
    for source, layer in reversed(layers):
        if OmegaConf.select(layer, key, default=None) is not None:
            return source
    return layers[-1][0] if layers else "defaults"


def _refuse_missing(conf: DictConfig, layers: list[tuple[str, DictConfig]], prefix: str = "") -> None:
    """A required key (``???`` in the schema) that no layer set."""
    missing = sorted(OmegaConf.missing_keys(conf))
    if missing:
        where = _origin(layers, prefix.rstrip(".")) if prefix else (layers[-1][0] if layers else "defaults")
        raise ConfigError(f"Config key '{prefix}{missing[0]}' is required ({where}); set it in the file or "
                          f"with {prefix}{missing[0]}=VALUE" + (f" (also missing: {[prefix + m for m in missing[1:]]})"
                                                                if len(missing) > 1 else ""))


def _check_section(given, cls: type, prefix: str, layers: list[tuple[str, DictConfig]]) -> DictConfig:
    """``given`` (a section that keeps only the keys it sets) against the schema ``cls``: unknown
    keys, wrong types and required keys, named ``<prefix><key>``. Returns the checked merge."""
    checked = OmegaConf.structured(cls)
    OmegaConf.set_struct(checked, True)
    _open_dicts(checked)
    try:
        checked = OmegaConf.merge(checked, given if given is not None else {})
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or getattr(err, "key", None) or ""
        raise _explain(err, checked, _origin(layers, f"{prefix}{key}".rstrip(".")), prefix) from None
    except (TypeError, ValueError) as err:
        raise ConfigError(f"Config section '{prefix.rstrip('.')}' ({_origin(layers, prefix.rstrip('.'))}): {err}") from None
    _refuse_missing(checked, layers, prefix)
    return checked


def _check_training(conf: DictConfig, layers: list[tuple[str, DictConfig]]) -> None:
    """The sections of a training config that keep only the keys they set (see TrainingConf)."""
    from .models.gluestick import GlueStick
    from .training.data import POOL_KINDS, POOL_SCHEMAS, SECTION_KEYS
    from .training.trainer import CHOICES

    _check_choices(conf, CHOICES, layers)

    extractor = _check_section(conf.extractor, _variant_schema("extractor", "sift_wireframe"), "extractor.", layers)
    if extractor.name != "sift_wireframe":
        raise ConfigError(f"extractor.name: training extracts SIFT + LSD wireframe features; it must be "
                          f"'sift_wireframe' or left out, got {extractor.name!r}")
    model = {k: v for k, v in GlueStick.default_conf.items() if k != "weights"}  # weights: init_from
    _check_section(conf.model, schema("TrainModelConf", model), "model.", layers)
    if not conf.data:
        raise ConfigError(f"Config key 'data' ({_origin(layers, 'data')}) names no training pool; a training "
                          f"config needs at least one (kind: {' | '.join(POOL_KINDS)})")
    for section, pools in (("data", conf.data), ("val.pools", conf.val.pools)):
        for name, pool in pools.items():
            prefix = f"{section}.{name}."
            kind = pool.get("kind") if isinstance(pool, Mapping) else None
            if kind not in POOL_SCHEMAS:
                raise ConfigError(f"{prefix}kind ({_origin(layers, prefix + 'kind')}): unknown pool kind {kind!r}; "
                                  f"one of {POOL_KINDS}")
            cls = make_dataclass(f"{kind}_pool", [(k, _type_of(v), field(default=v))
                                                  for k, v in SECTION_KEYS[section].items()],
                                 bases=(POOL_SCHEMAS[kind],))
            _check_section(pool, cls, prefix, layers)


def _merge_checked(target: DictConfig, given, prefix: str, valid: list[str], source: str) -> DictConfig:
    """``OmegaConf.merge(target, given)``; a bad key or value is one ConfigError naming it."""
    try:
        return OmegaConf.merge(target, given)
    except OmegaConfBaseException as err:
        key = prefix + (getattr(err, "full_key", "") or "")
        if "not in" in str(err):
            raise ConfigError(f"Unknown config key '{key}' ({source}); valid keys: {valid}") from None
        raise ConfigError(f"Config key '{key}' ({source}): {' '.join(str(err).split())}") from None


def _check_variants(variants: DictConfig | None, source: str) -> None:
    """Each variant against VariantConf (the config keeps only the keys a variant sets)."""
    from .localization.hybrid_ransac import DEFAULT_CONF as RANSAC_DEFAULTS
    from .localization.localize import DEDUP_MODES

    ransac = schema("VariantRansacConf", RANSAC_DEFAULTS)
    for name, given in (variants or {}).items():
        v = OmegaConf.structured(VariantConf)
        OmegaConf.set_struct(v, True)
        OmegaConf.set_struct(v.ransac, False)  # any keys here; checked against the RANSAC schema below
        v = _merge_checked(v, given, f"variants.{name}.", [f.name for f in dataclasses.fields(VariantConf)], source)
        r = OmegaConf.structured(ransac)
        OmegaConf.set_struct(r, True)
        _merge_checked(r, v.ransac, f"variants.{name}.ransac.", sorted(RANSAC_DEFAULTS), source)
        if v.method not in VARIANT_METHODS:
            raise ConfigError(f"variants.{name}.method: unknown method {v.method!r}; one of {VARIANT_METHODS}")
        if v.dedup is not None and v.dedup not in DEDUP_MODES:
            raise ConfigError(f"variants.{name}.dedup: {v.dedup!r} is not one of {DEDUP_MODES}")


def _check_ransac_values(conf: DictConfig) -> None:
    """The RANSAC options every variant will run with (``localization.ransac`` and the variant's
    own), checked as ``estimate_pose`` checks them, so that a wrong solver name or stopping rule
    stops the run before extraction instead of at the first query."""
    from .localization.hybrid_ransac import merge_conf

    base = to_dict(conf.localization.get("ransac") or {})
    checks = [("localization.ransac", base)]
    for name, v in (conf.get("variants") or {}).items():
        if v.get("ransac"):
            checks.append((f"variants.{name}.ransac", {**base, **to_dict(v.ransac)}))
    for where, options in checks:
        try:
            merge_conf(options)
        except ValueError as err:
            raise ConfigError(f"{where}: {err}") from None


def _check_choices(conf: DictConfig, choices: Mapping[str, tuple], layers: list[tuple[str, DictConfig]],
                   prefix: str = "") -> None:
    """Keys (dotted, under ``prefix`` in the config) whose value must be one of a few."""
    for key, allowed in choices.items():
        value = OmegaConf.select(conf, key)
        if value not in allowed:
            raise ConfigError(f"{prefix}{key} ({_origin(layers, prefix + key)}) must be "
                              f"{' or '.join(repr(c) for c in allowed)}, got {value!r}")


def _check_matching_eval(conf: DictConfig, layers: list[tuple[str, DictConfig]]) -> None:
    """The ``quick`` block (partial blocks with the config's own keys) and the scene names."""
    from .datasets.synthetic import SCENES
    from .evaluation.suite import MatchingEvalConf

    quick = _check_section(conf.quick, MatchingEvalConf, "quick.", layers)
    _check_choices(conf, {"depth.scene": SCENES, "rotation.scene": SCENES}, layers)
    _check_choices(quick, {"depth.scene": SCENES, "rotation.scene": SCENES}, layers, "quick.")


def _check_batch(conf: DictConfig, layers: list[tuple[str, DictConfig]]) -> None:
    """At least one dataset entry; each entry's ``generate`` section (``GenerateConf`` of datasets/synthetic.py)."""
    from .datasets.synthetic import LAYOUTS, SCENES, GenerateConf

    if not conf.datasets:
        raise ConfigError(f"The batch config ({', '.join(src for src, _ in layers) or 'defaults'}) lists no "
                          "datasets: nothing to run. Add a `datasets:` list (see configs/batch.yaml).")
    for i, entry in enumerate(conf.datasets):
        if entry.generate is None:
            continue
        gen = _check_section(entry.generate, GenerateConf, f"datasets[{i}].generate.", layers)
        _check_choices(gen, {"layout": (None, *LAYOUTS), "scene": (None, *SCENES)}, layers, f"datasets[{i}].generate.")
        unknown = [s for s in gen.scenes or [] if s not in SCENES]
        if unknown:
            raise ConfigError(f"datasets[{i}].generate.scenes: unknown synthetic scenes {unknown}; choose from {SCENES}")


def _check_values(conf: DictConfig, kind: str | None = None, layers: list[tuple[str, DictConfig]] = ()) -> None:
    """Checks a type cannot express: required keys, enumerated values, each variant's keys, the
    sections that keep only the keys they set."""
    from .localization.localize import DEDUP_MODES

    layers = list(layers)
    _refuse_missing(conf, layers)
    if kind == "train":
        _check_training(conf, layers)
    if kind == "matching_eval":
        _check_matching_eval(conf, layers)
    if kind == "batch":
        _check_batch(conf, layers)

    if "variants" in conf:
        _check_variants(conf.variants, "config")
    if "localization" in conf:
        _check_ransac_values(conf)
    if "localization" in conf and conf.localization.dedup not in DEDUP_MODES:
        raise ConfigError(f"localization.dedup: {conf.localization.dedup!r} is not one of {DEDUP_MODES}")
    if "matcher" in conf:
        _check_support(conf.matcher, "matcher", layers)
    if "rotations" in conf and conf.rotations not in (1, 4):
        raise ConfigError(f"rotations must be 1 or 4, got {conf.rotations}")
    if "pair_threads" in conf and conf.pair_threads < 1:
        raise ConfigError(f"pair_threads must be >= 1, got {conf.pair_threads}")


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
    layers: list[tuple[str, DictConfig]] = []
    if name_or_path is not None:
        label = "dict" if isinstance(name_or_path, (Mapping, DictConfig)) else str(find_config(name_or_path))
        layers.append((label, _read(name_or_path, label)))
    layers += _dotlist(overrides)
    for source, layer in layers:
        _refuse_forbidden(layer, source)
    n_feature_layers = 0
    if kind == "features" and sections is not None:
        plain = OmegaConf.merge(*[c for _, c in layers]) if layers else OmegaConf.create()
        unused = [s for s in ("extractor", "matcher") if s not in sections and not (
            isinstance(plain.get(s), DictConfig) and plain[s].get("name") is not None)]
        if unused:
            default = _read(DEFAULT_CONFIG, str(find_config(DEFAULT_CONFIG)))
            layers.insert(0, (f"{find_config(DEFAULT_CONFIG)} ({', '.join(unused)})",
                              OmegaConf.create({s: default.get(s) for s in unused})))
    if kind == "localization":
        plain = OmegaConf.merge(*[c for _, c in layers]) if layers else OmegaConf.create()
        features = plain.get("features") or DEFAULT_CONFIG
        layers.insert(0, (str(find_config(features)), _read(features, str(features))))
        n_feature_layers = 1
    _refuse_other_use(kind, layers)
    cls = _schema_of(kind, layers)
    if cls is None:
        return OmegaConf.merge(OmegaConf.create(), *[c for _, c in layers])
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
    _check_values(conf, kind, layers)
    if kind == "localization":
        conf = _localization_matcher(conf, layers)
        _refuse_two_view_values(conf, layers[:n_feature_layers], layers[n_feature_layers:])
    return conf


def _refuse_other_use(kind: str | None, layers: list[tuple[str, DictConfig]]) -> None:
    """A two-view command's overrides may not set ``localization_matcher``, nor any layer
    ``localization_matcher.verification``; each refusal names the key and the section it belongs to
    (a localization config's two-view keys: :func:`_refuse_two_view_values`)."""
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


USES = ("two_view", "localization")


def for_localization(conf: DictConfig) -> DictConfig:
    """A loaded features (or localization) config with the matcher localization matches with:
    ``localization_matcher`` over ``matcher``, verification off (a no-op on a localization config,
    whose matcher is that already). For stages run outside the pipelines, e.g. ``gluestick_loc.match
    --use localization`` before hloc's ``localize_sfm``."""
    return _localization_matcher(conf, [])


def _refuse_two_view_values(conf: DictConfig, feature_layers: list[tuple[str, DictConfig]],
                            own_layers: list[tuple[str, DictConfig]]) -> None:
    """A localization config's own layers (its file and overrides, not the features config it names)
    may set a two-view matcher key (PER_USE, TWO_VIEW_ONLY) only to the value localization uses
    anyway: the features config's ``localization_matcher`` over its ``matcher``, unverified -- as a
    run's saved ``config.yaml`` does. Any other value is refused, naming the key to use instead."""
    base = OmegaConf.structured(_variant_schema("matcher", conf.matcher.name))
    for _, layer in feature_layers:
        base = OmegaConf.merge(base, layer.get("matcher") or {})
    base = OmegaConf.merge(base, conf.get("localization_matcher") or {})
    base.verification.model = None

    def differing(node: DictConfig, ref, prefix: str):
        for key in node:
            value, want = node._get_node(key), ref.get(key) if isinstance(ref, DictConfig) else None
            if isinstance(value, DictConfig) and isinstance(want, DictConfig):
                yield from differing(value, want, f"{prefix}{key}.")
                continue
            a = OmegaConf.to_container(value) if isinstance(value, (DictConfig, ListConfig)) else value._value()
            b = OmegaConf.to_container(want) if isinstance(want, (DictConfig, ListConfig)) else want
            same = a == b or (isinstance(a, (int, float)) and isinstance(b, (int, float)) and float(a) == float(b))
            if not same:
                yield f"{prefix}{key}"

    for source, layer in own_layers:
        matcher = layer.get("matcher")
        if not isinstance(matcher, DictConfig):
            continue
        keys = [k for k in matcher if k in TWO_VIEW_ONLY or k in PER_USE]
        for key in keys:
            bad = next(differing(OmegaConf.create({key: matcher._get_node(key)}), base, ""), None)
            if bad is None:
                continue
            if key in TWO_VIEW_ONLY:
                raise ConfigError(f"matcher.{bad} ({source}) is a two-view setting (features configs: Matcher, "
                                  f"match_pair, the hloc plug-in); localization never verifies pairs two-view, its "
                                  f"hybrid RANSAC against the 3D map does")
            raise ConfigError(f"matcher.{bad} ({source}) is the two-view setting; localization has its own: "
                              f"localization_matcher.{bad}")


def _localization_matcher(conf: DictConfig, layers: list[tuple[str, DictConfig]]) -> DictConfig:
    """``matcher`` with ``localization_matcher`` merged over it and verification off: what the
    localization pipelines match with. Its keys are checked against the matcher's schema."""
    own = conf.get("localization_matcher") or {}
    for key in own:
        if key not in conf.matcher:
            raise ConfigError(f"Unknown config key 'localization_matcher.{key}' ({_origin(layers, 'localization_matcher.' + str(key))}); "
                              f"valid keys: the keys of matcher {conf.matcher.name!r}, {sorted(conf.matcher.keys())}")
    checked = _merge_checked(conf.matcher, own, "localization_matcher.", sorted(conf.matcher.keys()),
                             _origin(layers, "localization_matcher"))
    _check_support(checked, "localization_matcher", layers)
    checked.verification.model = None
    with open_dict(conf):
        conf.matcher = checked
    return conf


def _check_support(matcher: DictConfig, section: str, layers: list[tuple[str, DictConfig]]) -> None:
    """``<section>.support`` against :class:`gluestick_loc.abstention.SupportConf`'s ranges."""
    from .abstention import SupportConf

    if "support" not in matcher:
        return
    try:
        SupportConf.make(to_dict(matcher.support))
    except ValueError as err:
        raise ConfigError(f"{section}.{err} ({_origin(layers, section + '.support')})") from None


def to_dict(conf: DictConfig | dict | None) -> dict:
    if conf is None:
        return {}
    if isinstance(conf, DictConfig):
        return OmegaConf.to_container(conf, resolve=True)  # type: ignore[return-value]
    return dict(conf)


def dataclass_from_conf(cls, conf, what: str):
    """An options dataclass from None (defaults), an instance, or a mapping of its fields.

    Unknown keys raise a ConfigError naming ``what`` and the valid keys.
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
        raise ConfigError(f"Unknown {what} options {sorted(unknown)}; valid: {sorted(names)}")
    return cls(**conf)
