"""Checkout entry points: ``python -m pipelines.sevenscenes`` runs
:mod:`gluestick_loc.pipelines.sevenscenes` (likewise ``inloc``, ``run``, ``matching_eval``,
``train``, ``demo``, ``hloc_7scenes``).

Only the checkout has this folder; the wheel installs one top-level package, ``gluestick_loc``
(from an install: ``python -m gluestick_loc.pipelines.sevenscenes``). The submodules are found in
``gluestick_loc/pipelines`` (then in this folder), so each command keeps its one source there.
"""

import gluestick_loc.pipelines as _pipelines

__path__ = [*_pipelines.__path__, *__path__]
