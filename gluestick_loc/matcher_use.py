"""The matcher of each use: two-view matching (``matcher``) or localization (``localization_matcher``
over ``matcher``, never verified two-view: its hybrid RANSAC against the 3D map verifies).

A features config holds both: Matcher, match_pair, the hloc plug-in and the matching evaluation
read ``matcher``; the localization pipelines, and ``gluestick_loc.match --use localization``,
match with :func:`for_localization`'s. A localization config's own layers may not change a
two-view key (:func:`refuse_two_view_values`); the message names the key to set instead.
"""

from __future__ import annotations

import logging

from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

from .abstention import SupportConf
from .config import TWO_VIEW_ONLY, ConfigError, Layers, merge_checked, origin, to_dict
from .models import variant_schema

logger = logging.getLogger(__name__)
USES = ("two_view", "localization")
# Keys of one matcher only (GlueStick's confidence heads): a dataset config written for the default
# matcher may set them, and another matcher runs without them; an override naming one is an error.
MATCHER_SPECIFIC = ("adaptive",)
# Matcher keys whose value depends on the use (``localization_matcher`` may set them).
PER_USE = ("support", "filter_threshold", "line_filter_threshold", "line_threshold", "ratio_threshold", "adaptive")


def for_localization(conf: DictConfig) -> DictConfig:
    """A loaded features (or localization) config with the matcher localization matches with:
    ``localization_matcher`` over ``matcher``, verification off (a no-op on a localization config,
    whose matcher is that already). For stages run outside the pipelines, e.g. ``gluestick_loc.match
    --use localization`` before hloc's ``localize_sfm``."""
    return localization_matcher(conf, [])


def refuse_two_view_values(conf: DictConfig, feature_layers: Layers,
                           own_layers: Layers) -> None:
    """A localization config's own layers (its file and overrides, not the features config it names)
    may set a two-view matcher key (PER_USE, TWO_VIEW_ONLY) only to the value localization uses
    anyway: the features config's ``localization_matcher`` over its ``matcher``, unverified -- as a
    run's saved ``config.yaml`` does. Any other value is refused, naming the key to use instead."""
    base = OmegaConf.structured(variant_schema("matcher", conf.matcher.name))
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


def localization_matcher(conf: DictConfig, layers: Layers) -> DictConfig:
    """``matcher`` with ``localization_matcher`` merged over it and verification off: what the
    localization pipelines match with. Its keys are checked against the matcher's schema."""
    drop_matcher_specific(conf, layers)
    own = conf.get("localization_matcher") or {}
    for key in own:
        if key not in conf.matcher:
            raise ConfigError(f"Unknown config key 'localization_matcher.{key}' ({origin(layers, 'localization_matcher.' + str(key))}); "
                              f"valid keys: the keys of matcher {conf.matcher.name!r}, {sorted(conf.matcher.keys())}")
    checked = merge_checked(conf.matcher, own, "localization_matcher.", sorted(conf.matcher.keys()),
                             origin(layers, "localization_matcher"))
    check_support(checked, "localization_matcher", layers)
    checked.verification.model = None
    with open_dict(conf):
        conf.matcher = checked
    return conf


def drop_matcher_specific(conf: DictConfig, layers: Layers) -> None:
    """Take out of ``conf.localization_matcher`` the MATCHER_SPECIFIC keys the matcher does not
    have, when a config file set them (``localization/inloc``'s early abstention, with a features
    config of another matcher); a log line says so. Set by an override, they stay and are refused."""
    own = conf.get("localization_matcher")
    if not isinstance(own, DictConfig):
        return
    for key in [k for k in MATCHER_SPECIFIC if k in own and k not in conf.matcher]:
        source = origin(layers, f"localization_matcher.{key}")
        if source.startswith("override"):
            continue
        logger.info("localization_matcher.%s (%s) is a setting of the GlueStick matcher; matcher %r runs without it",
                    key, source, conf.matcher.name)
        with open_dict(own):
            del own[key]


def check_support(matcher: DictConfig, section: str, layers: Layers) -> None:
    """``<section>.support`` against :class:`gluestick_loc.abstention.SupportConf`'s ranges."""
    if "support" not in matcher:
        return
    try:
        SupportConf.make(to_dict(matcher.support))
    except ValueError as err:
        raise ConfigError(f"{section}.{err} ({origin(layers, section + '.support')})") from None
