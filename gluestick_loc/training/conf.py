"""The keys of a training configuration (config kind ``train``, ``configs/train/*.yaml``) and their checks.

:class:`TrainingConf` lists them with their defaults, ``train.*`` is ``DEFAULT_TRAIN``; the
``extractor`` (a :class:`~gluestick_loc.models.sift.SIFTWireframe` conf), ``model`` (a
:class:`~gluestick_loc.models.gluestick.GlueStick` conf) and the pools (``POOL_SCHEMAS`` of
:mod:`gluestick_loc.training.data`) are checked against their own defaults but keep only the keys
they set: they identify feature caches and checkpoints.
"""

from __future__ import annotations

from dataclasses import dataclass, field, make_dataclass
from typing import Any, Dict, Mapping, Optional

from omegaconf import MISSING, DictConfig

from ..config import ConfigError, Layers, check_choices, check_section, origin, register_kind, schema, type_of
from ..models import variant_schema
from ..models.gluestick import GlueStick
from .data import POOL_KINDS, POOL_SCHEMAS, SECTION_KEYS

# ``train.*``: the loop's settings
DEFAULT_TRAIN = {
    "steps": 1000,
    "lr": 1e-4,
    "lr_schedule": "constant",  # "constant" | "cosine": lr -> lr_min_factor * lr over `steps`
    "lr_min_factor": 0.1,
    "warmup_steps": 0,  # linear warm-up from 0 to lr over the first steps (Adam's first steps are lr-sized)
    "clip_grad": 1.0,
    "curriculum": None,  # [f0, r]: see the module docstring
    "loss_balancing": None,
    "swap_prob": 0.5,
    "batch_size": 1,  # pairs per step, padded into one batch (GlueStick's padding masks); the loss is their mean
    "log_every": 25,
    "checkpoint_every": 100,
    "max_minutes": None,  # stop (and save) after this wall-clock time; None: run all steps
}


# Keys whose value is one of a few (checked with the schema).
CHOICES = {"init": ("random", "nn"), "mixed_precision": (None, "bf16", "auto"), "train.lr_schedule": ("constant", "cosine"),
           "reserved_images": ("refuse", "allow")}


@dataclass
class ValConf:
    every: int = 0  # validate every N steps (0: never)
    pools: Dict[str, Dict[str, Any]] = field(default_factory=dict)  # checked: data.POOL_SCHEMAS


@dataclass
class TrainingConf:
    """The keys of a training configuration and their defaults (``???``: required); see the module
    docstring for the sections checked against their own defaults."""
    seed: int = 0
    device: str = "auto"  # auto: cuda when present, else cpu
    threads: Optional[int] = None  # torch CPU threads (null: torch's default)
    workers: int = 1  # feature-extraction processes
    output_dir: str = MISSING
    cache_dir: str = MISSING
    max_nodes: int = 512  # keypoints + junctions per image (junctions always kept)
    export_half: bool = False  # model.pt in float16
    # null | bf16 | auto (bf16 where the device runs it natively): the GNN under a bfloat16 autocast,
    # the same key and values as the matcher's (models.gluestick.resolve_mixed_precision)
    mixed_precision: Optional[str] = None
    init: str = "random"  # random | nn
    init_from: Optional[str] = None  # a checkpoint to start from
    init_from_prefix: bool = False  # a shallower model takes the checkpoint's first blocks
    # refuse | allow: images reserved for evaluation (assets/corpus_reserved.json) in any pool;
    # allow (a warning) only for the configurations of the shipped model, made before the corpus
    reserved_images: str = "refuse"
    extractor: Dict[str, Any] = field(default_factory=dict)
    model: Dict[str, Any] = field(default_factory=dict)
    data: Dict[str, Dict[str, Any]] = field(default_factory=dict)  # training pools (at least one): tdata.POOL_SCHEMAS
    val: ValConf = field(default_factory=ValConf)


def training_schema(layers: Layers = ()) -> type:
    """TrainingConf with ``train`` typed by DEFAULT_TRAIN."""
    loop = schema("TrainLoopConf", DEFAULT_TRAIN)
    return make_dataclass("TrainConf", [("train", loop, field(default_factory=loop))], bases=(TrainingConf,))


def check_training_conf(conf: DictConfig, layers: Layers) -> None:
    """The sections of a training config that keep only the keys they set (see TrainingConf)."""
    check_choices(conf, CHOICES, layers)

    extractor = check_section(conf.extractor, variant_schema("extractor", "sift_wireframe"), "extractor.", layers)
    if extractor.name != "sift_wireframe":
        raise ConfigError(f"extractor.name: training extracts SIFT + LSD wireframe features; it must be "
                          f"'sift_wireframe' or left out, got {extractor.name!r}")
    model = {k: v for k, v in GlueStick.default_conf.items() if k != "weights"}  # weights: init_from
    check_section(conf.model, schema("TrainModelConf", model), "model.", layers)
    if not conf.data:
        raise ConfigError(f"Config key 'data' ({origin(layers, 'data')}) names no training pool; a training "
                          f"config needs at least one (kind: {' | '.join(POOL_KINDS)})")
    for section, pools in (("data", conf.data), ("val.pools", conf.val.pools)):
        for name, pool in pools.items():
            prefix = f"{section}.{name}."
            kind = pool.get("kind") if isinstance(pool, Mapping) else None
            if kind not in POOL_SCHEMAS:
                raise ConfigError(f"{prefix}kind ({origin(layers, prefix + 'kind')}): unknown pool kind {kind!r}; "
                                  f"one of {POOL_KINDS}")
            cls = make_dataclass(f"{kind}_pool", [(k, type_of(v), field(default=v))
                                                  for k, v in SECTION_KEYS[section].items()],
                                 bases=(POOL_SCHEMAS[kind],))
            check_section(pool, cls, prefix, layers)


register_kind("train", training_schema, check_training_conf)
