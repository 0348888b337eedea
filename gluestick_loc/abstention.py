"""Pair-level abstention from joint point and line evidence.

A matcher asked to match two images of different places still returns its most confident
nearest neighbours; a pair of one place whose frames are blurred, dark or texture-poor returns
few point matches but many line matches. The decision "is this a pair at all" therefore counts
both (``SupportConf``)::

    support = #point matches + line_weight * #line matches with score >= line_threshold

and a pair whose support falls below ``min_support`` gets no match at all, points or lines. It
runs on the final MatchDict: after geometric verification where the matcher verifies (so the
line matches counted are those consistent with the verified epipolar geometry or homography),
on the network's matches where it does not (localization, whose hybrid RANSAC against the 3D
map verifies). ``min_support: 0`` is off.

Which settings serve which use, and how they were chosen, is in docs/abstention.md.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import numpy as np


@dataclass(frozen=True)
class SupportConf:
    """The minimum support of a pair (see the module docstring); every default is "off"."""

    min_support: float = 0.0  # 0: never abstain
    line_weight: float = 1.0  # what one line match counts against one point match
    line_threshold: float = 0.0  # a line match counts only with at least this score

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"support.{f.name} must be a finite number, got {v!r}")
        if self.min_support < 0:
            raise ValueError(f"support.min_support must be >= 0 (0: off), got {self.min_support}")
        if self.line_weight < 0:
            raise ValueError(f"support.line_weight must be >= 0, got {self.line_weight}")
        if not 0.0 <= self.line_threshold < 1.0:
            raise ValueError(f"support.line_threshold must be in [0, 1) (a match score), got {self.line_threshold}")

    @classmethod
    def make(cls, conf: "SupportConf | Mapping[str, Any] | None") -> "SupportConf":
        """From None (off), an instance or a mapping of its keys, through the project's one merger
        (``config.merge_options``: an unknown key or a wrong type is a ConfigError naming it)."""
        if conf is None:
            return cls()
        from .config import merge_options

        return merge_options(cls, conf, "support keys")

    @property
    def active(self) -> bool:
        return self.min_support > 0

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def support(matches: Mapping[str, Any], conf: SupportConf) -> float:
    """The joint support of one MatchDict: its point matches plus ``line_weight`` times its line
    matches scoring at least ``line_threshold`` (``matches0`` (N0,), ``line_matches0`` (L0,),
    ``line_matching_scores0`` (L0,); -1 = unmatched)."""
    n_points = int((np.asarray(matches["matches0"]) >= 0).sum())
    lm = np.asarray(matches.get("line_matches0", np.zeros(0)))
    if not len(lm):
        return float(n_points)
    ls = np.asarray(matches.get("line_matching_scores0", np.ones(len(lm))))
    n_lines = int(((lm >= 0) & (ls >= conf.line_threshold)).sum())
    return n_points + conf.line_weight * n_lines


def abstain(matches: dict[str, Any]) -> dict[str, Any]:
    """``matches`` with every point and line match removed, in place (scores set to 0)."""
    for k in ("matches0", "matches1", "line_matches0", "line_matches1"):
        if k in matches:
            matches[k][:] = -1
    for k in ("matching_scores0", "matching_scores1", "line_matching_scores0", "line_matching_scores1"):
        if k in matches:
            matches[k][:] = 0
    return matches


def apply(matches: dict[str, Any], conf: SupportConf) -> dict[str, Any]:
    """``matches``, emptied in place when its support is below ``conf.min_support``."""
    if conf.active and support(matches, conf) < conf.min_support:
        abstain(matches)
    return matches


class SupportedMatcher:
    """A matcher whose MatchDicts pass through :func:`apply` (attributes delegate to it)."""

    def __init__(self, matcher, conf: SupportConf | Mapping[str, Any] | None):
        self.matcher = matcher
        self.support = SupportConf.make(conf)

    def __call__(self, feats0, feats1, **kwargs):
        return apply(self.matcher(feats0, feats1, **kwargs), self.support)

    def __getattr__(self, name):  # only called for names this wrapper lacks
        if "matcher" not in self.__dict__:  # e.g. during unpickling
            raise AttributeError(name)
        return getattr(self.__dict__["matcher"], name)
