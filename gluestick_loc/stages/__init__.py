"""The stages of a localization run, in pipeline order, each a module with its ``main()``:

1. :mod:`~gluestick_loc.stages.extract`  images -> features.h5 (points, lines, wireframe)
2. :mod:`~gluestick_loc.stages.pairs`    the pairs to match: a given retrieval file or weight-free retrieval
3. :mod:`~gluestick_loc.stages.match`    pairs + features.h5 -> matches.h5 (points and lines)
4. :mod:`~gluestick_loc.stages.lift`     database features + depth / XYZ -> lifted.h5 (3D points and lines)
5. :mod:`~gluestick_loc.stages.localize`  matches + lifted.h5 -> poses (hybrid RANSAC per query)

Each reads the files the previous one wrote, skips what a previous run already holds (checked
against the record of what made it: :mod:`gluestick_loc.provenance`), hands the rest to an
executor (:mod:`gluestick_loc.executors`) and merges the parts atomically. The solvers, RANSAC,
scoring and refinement they call live in :mod:`gluestick_loc.localization` (one query:
:mod:`gluestick_loc.localization.localize`).
"""
