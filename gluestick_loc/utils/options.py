"""Flat option dicts: defaults merged with a caller's overrides, unknown keys refused."""

from __future__ import annotations

from typing import Any, Mapping


def merge_options(defaults: Mapping[str, Any], conf: Mapping[str, Any] | None, what: str) -> dict[str, Any]:
    """``defaults`` updated with ``conf`` (a new dict); ValueError naming ``what``, the unknown
    keys and the valid ones (e.g. ``what="verification keys"``)."""
    merged = dict(defaults)
    if conf:
        unknown = set(conf) - set(defaults)
        if unknown:
            raise ValueError(f"unknown {what} {sorted(unknown)}; valid: {sorted(defaults)}")
        merged.update(conf)
    return merged
