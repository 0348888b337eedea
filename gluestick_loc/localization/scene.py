"""One localization scene: its images, cameras, poses and database geometry.

A dataset layout (:mod:`gluestick_loc.datasets.sevenscenes`, :mod:`~gluestick_loc.datasets.inloc`)
turns its files into a :class:`Scene`; the stages then run on it from files
(``extract`` -> pairs -> ``match`` -> ``lift_db`` -> :func:`gluestick_loc.localization.localize.main`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from .. import provenance, retrieval
from ..datasets.pairs import parse_pairs
from ..utils.fs import atomic_write_text
from ..utils.geometry import Pose

logger = logging.getLogger(__name__)


@dataclass
class Scene:
    """One localization problem.

    name: label, e.g. ``7scenes/room``. image_root: folder the image names are relative to.
    query_camera(name) -> COLMAP camera dict. db_pose(name) -> world-to-camera pose of a
    database image (fallback for failed queries; may raise). db_geometry(name) -> lifting
    geometry (see :mod:`gluestick_loc.localization.lift_db`). gt: ``{result name: pose}`` or None.
    result_name(name) -> the name written to results.txt. thresholds: recall thresholds
    ((metres, degrees), ...). gt_errors: messages about queries left out of the evaluation.
    geometry_id: what db_geometry and query_camera read (dataset settings), recorded in the
    provenance of the lifted database and the localization.
    """

    name: str
    image_root: Path
    db_names: list[str]
    query_names: list[str]
    query_camera: Callable[[str], dict]
    db_pose: Callable[[str], Any]
    db_geometry: Callable[[str], Mapping]
    gt: dict[str, Pose] | None
    thresholds: Sequence[Sequence[float]]
    result_name: Callable[[str], str] = lambda n: n
    gt_errors: list[str] = field(default_factory=list)
    geometry_id: Mapping | None = None


def check_pairs(pairs: list[tuple[str, str]], scene: Scene, source: str) -> list[tuple[str, str]]:
    """Drop pairs whose query is not a scene query or whose image file does not exist, saying so."""
    queries = set(scene.query_names)
    exists: dict[str, bool] = {}

    def ok(n: str) -> bool:
        if n not in exists:
            exists[n] = (scene.image_root / n).is_file()
        return exists[n]

    kept, bad = [], {}
    for q, r in pairs:
        if q not in queries:
            bad.setdefault(q, "not a query of this dataset" if ok(q) else "image file does not exist")
        elif not ok(r):
            bad.setdefault(r, "image file does not exist")
        else:
            kept.append((q, r))
    for n, why in list(bad.items())[:20]:
        logger.warning("Pairs file %s: image %s is skipped: %s (%s)", source, n, why, scene.image_root / n)
    if bad:
        logger.warning("Pairs file %s: %d images skipped, %d of %d pairs kept.", source, len(bad), len(kept), len(pairs))
    return kept


def scene_pairs(scene: Scene, export_path: str | Path, given: str | Path | None = None, num_pairs: int = 10,
                retrieval_conf: Mapping | None = None, cache_path: str | Path | None = None) -> Path:
    """The pairs file of a scene: the checked ``given`` pairs, or weight-free retrieval pairs
    (``num_pairs`` per query). Written atomically; retrieval pairs with their provenance, checked
    given pairs rewritten only when their content changes (downstream stages digest the pairs
    by content)."""
    export_path = Path(export_path)
    if given is None:
        return retrieval.main(scene.image_root, scene.query_names, scene.db_names, export_path, k=num_pairs,
                              conf=retrieval_conf, cache_path=cache_path)
    text = "".join(f"{q} {r}\n" for q, r in check_pairs(parse_pairs(given), scene, str(given)))
    provenance.discard(export_path)  # a given file: its content is its provenance
    if not export_path.is_file() or export_path.read_bytes() != text.encode():
        atomic_write_text(export_path, text)
    return export_path
