"""All models, built by name from a configuration.

Extractors map a uint8 grayscale image (H, W) to a FeatureDict (see ``gluestick_loc.features``);
matchers map two FeatureDicts to a MatchDict.
"""

from __future__ import annotations

import importlib

EXTRACTORS = {
    "superpoint_wireframe": ("gluestick_loc.models.wireframe", "SuperPointWireframe"),
    "sift_wireframe": ("gluestick_loc.models.sift", "SIFTWireframe"),
}
MATCHERS = {
    "gluestick": ("gluestick_loc.models.matcher", "GlueStickMatcher"),
    "nn_endpoints": ("gluestick_loc.models.nn_endpoints", "NNEndpointsMatcher"),
}


def _build(registry: dict, kind: str, conf):
    # imported here: the LSD helper process imports this package and needs no config machinery
    from ..config import to_dict

    conf = to_dict(conf)
    name = conf.pop("name", None)
    if name not in registry:
        raise ValueError(f"Unknown {kind} '{name}'; choose one of {sorted(registry)}")
    module, cls = registry[name]
    return getattr(importlib.import_module(module), cls)(conf)


def variant_schema(kind: str, name) -> type:
    """The config schema of the ``kind`` ("extractor" | "matcher") named ``name``: its class's
    ``default_conf`` and ``name``; every matcher also has the ``verification`` and ``support``
    sections (geometric verification and abstention follow any matcher, see :func:`build_matcher`).
    An unknown name is a ConfigError naming the choices."""
    from ..config import ConfigError, schema

    registry = {"extractor": EXTRACTORS, "matcher": MATCHERS}[kind]
    if name not in registry:
        raise ConfigError(f"{kind}.name: unknown {kind} {name!r}; choose one of {sorted(registry)}")
    module, cls = registry[name]
    defaults = {**getattr(importlib.import_module(module), cls).default_conf, "name": name}
    if kind == "matcher":
        from ..abstention import SupportConf
        from ..verification import DEFAULT_CONF as VERIFICATION

        defaults["verification"] = VERIFICATION
        defaults["support"] = SupportConf().to_dict()
    return schema(f"{kind}_{name}", defaults)


def build_extractor(conf):
    """``conf.name`` in EXTRACTORS; the other keys go to the extractor."""
    return _build(EXTRACTORS, "extractor", conf)


def build_matcher(conf):
    """``conf.name`` in MATCHERS; the other keys go to the matcher, except ``verification`` and
    ``support``: with ``verification.model`` set, its MatchDicts pass through
    ``gluestick_loc.verification``, then, with ``support.min_support`` > 0, through the joint
    point-line abstention of ``gluestick_loc.abstention`` (on the verified matches)."""
    from ..abstention import SupportConf, SupportedMatcher
    from ..config import to_dict
    from ..verification import VerifiedMatcher

    conf = to_dict(conf)
    verification = conf.pop("verification", None) or {}
    support = SupportConf.make(conf.pop("support", None))
    matcher = _build(MATCHERS, "matcher", conf)
    matcher = VerifiedMatcher(matcher, verification) if verification.get("model") else matcher
    return SupportedMatcher(matcher, support) if support.active else matcher
