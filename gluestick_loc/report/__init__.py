"""One self-contained HTML report per localization run: where every query landed and why.

    python -m gluestick_loc.report OUTDIR [--max-mb 20]

``OUTDIR`` is a scene's output folder (``{outputs}/{scene}``) or a folder above several (a
pipeline's ``--outputs``, a batch's ``outputs``): each scene gets ``{scene}/report.html`` and,
for more than one, ``OUTDIR/index.html`` links them. The pipelines write them at their end.

A report reads only what the run wrote (:mod:`.data`: ``scene.json``, ``config.yaml``,
``lifted.h5``, and per variant ``logs.jsonl``, ``results.txt``, ``metrics.json``, ``figures/``,
``results.txt_logs.pkl``; :mod:`.figures`: ``matches.h5``, ``features.h5`` and the images) and
shows:

* the recall table of every variant at the scene's thresholds and their cumulative error curves;
* a 3D view (plotly, embedded: no network needed) of the lifted points and line segments, the
  database cameras and, per query, the estimated and the ground-truth camera joined by a segment;
* a sortable table with one row per query of the scene (errors, inliers by type, solver, RANSAC
  iterations and time, the database images that contributed, why a query failed); a row
  highlights its query in 3D and shows its reprojection and match figures.

A page stays under ``--max-mb`` (default 20): the map is subsampled (at most
:data:`MAX_POINTS` points and :data:`MAX_LINES` segments) and the figures stop at what is left,
both with a note. What a run lacks (an interrupted run's queries, an older run's ``scene.json``,
a scene without ground truth) is listed at the top of the page.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from ..cli import BadInput
from ..utils.fs import atomic_write_text
from .data import SCENE_INFO, is_scene_dir, load_map, load_scene, write_scene_info  # noqa: F401
from .template import BODY, CSS, ERRORS, INDEX, SCRIPT

logger = logging.getLogger(__name__)

REPORT = "report.html"
INDEX_FILE = "index.html"
MAX_MB = 20.0
MAX_POINTS = 150_000
MAX_LINES = 30_000
_MARGIN = 400_000  # bytes kept free of figures for the page's own text


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, np.float32).tobytes()).decode()


def map_payload(m: dict) -> dict:
    """The map's coordinates as base64 float32 arrays; segments separated by NaN."""
    P, L = m["points"], m["lines"]
    seg = np.concatenate([L, np.full((len(L), 1, 3), np.nan, np.float32)], axis=1).reshape(-1, 3)
    return {"px": _b64(P[:, 0]), "py": _b64(P[:, 1]), "pz": _b64(P[:, 2]), "lx": _b64(seg[:, 0]),
            "ly": _b64(seg[:, 1]), "lz": _b64(seg[:, 2]), "shown_points": len(P), "shown_lines": len(L),
            "num_points": m["num_points"], "num_lines": m["num_lines"]}


def _frustum_scale(m: dict, scene: dict) -> float:
    """Camera frustum depth: 4 % of the extent of the map (or the cameras), in metres."""
    X = [m["points"].reshape(-1, 3), m["lines"].reshape(-1, 3)]
    X += [np.array([c["center"]]) for c in scene["db_cameras"].values() if "center" in c]
    X = np.concatenate([x for x in X if len(x)]) if any(len(x) for x in X) else np.zeros((0, 3))
    if len(X) < 2:
        return 0.2
    ext = np.percentile(X, 98, axis=0) - np.percentile(X, 2, axis=0)
    return float(max(0.04 * np.linalg.norm(ext), 1e-3))


def _plotly_js() -> str:
    from plotly.offline import get_plotlyjs

    return get_plotlyjs()


def page(scene_dir: str | Path, max_mb: float = MAX_MB, max_points: int = MAX_POINTS,
         max_lines: int = MAX_LINES) -> str:
    """The HTML text of a scene folder's report."""
    from .figures import query_figures

    scene_dir = Path(scene_dir)
    scene = load_scene(scene_dir)
    plotly_js = _plotly_js()
    # The map takes at most half of what plotly.js leaves (16 base64 bytes a point, 48 a segment).
    avail = max_mb * 1e6 - len(plotly_js) - _MARGIN
    share = min(1.0, max(0.0, 0.5 * avail / (16 * max_points + 48 * max_lines)))
    m = load_map(scene_dir / "lifted.h5", int(share * max_points), int(share * max_lines))
    if m["note"]:
        scene["notes"].append(m["note"])
    scene["map"] = map_payload(m)
    scene["frustum_scale"] = _frustum_scale(m, scene)
    for v in scene["variants"].values():
        scene["notes"] += [f"{v['label']}: {n}" for n in v.pop("notes")]
    skeleton = len(plotly_js) + len(json.dumps(scene)) + len(CSS) + len(BODY) + len(SCRIPT) + _MARGIN
    budget = int(max_mb * 1e6) - skeleton
    root = Path(scene["image_root"]) if scene.get("image_root") else None
    if root is not None and not root.is_dir():
        scene["notes"].append(f"the image folder {root} is gone: no figures drawn from images")
        root = None
    scene["figures"], scene["images"], note = query_figures(scene_dir, scene["variants"], root, scene["cameras"],
                                                            max(0, budget))
    if note:
        scene["notes"].append(note)
    data = json.dumps(_clean(scene), allow_nan=False, default=_json_default).replace("</", "<\\/")
    title = html.escape(f"Localization report: {scene['name']}")
    return (f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>{title}</title><style>{CSS}</style>'
            f'{ERRORS}<script id="plotly-js">{plotly_js}</script></head><body>{BODY}'
            f'<script id="data" type="application/json">{data}</script><script>{SCRIPT}</script></body></html>\n')


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON")


def _clean(obj):
    """JSON has no NaN / inf: they become null (an infinite error is a failure)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    return obj


def write_report(scene_dir: str | Path, max_mb: float = MAX_MB) -> Path:
    """Write ``{scene_dir}/report.html`` (atomic) and return its path."""
    scene_dir = Path(scene_dir)
    text = page(scene_dir, max_mb)
    out = atomic_write_text(scene_dir / REPORT, text)
    logger.info("Report of %s: %s (%.1f MB)", scene_dir, out, out.stat().st_size / 1e6)
    return out


def find_scenes(outdir: Path, depth: int = 3) -> list[Path]:
    """Scene output folders at or below ``outdir`` (at most ``depth`` levels down), sorted."""
    if is_scene_dir(outdir):
        return [outdir]
    if depth == 0 or not outdir.is_dir():
        return []
    return [s for c in sorted(outdir.iterdir()) if c.is_dir() for s in find_scenes(c, depth - 1)]


def write_index(outdir: Path, reports: Sequence[Path]) -> Path:
    """``{outdir}/index.html``: a link and the recalls of each scene's report."""
    rows, heads = [], []
    per = []
    for r in reports:
        s = load_scene(r.parent)
        per.append((r, s))
        for v in s["variants"].values():
            heads += [k for k in (v["summary"].get("recall") or {}) if k not in heads]
    for r, s in per:
        link = html.escape(r.relative_to(outdir).as_posix())
        for v in s["variants"].values() or [{"label": "(no results)", "summary": {}}]:
            sm, rec = v["summary"], v["summary"].get("recall") or {}
            rows.append(f'<tr><td class="l"><a href="{link}">{html.escape(s["name"])}</a></td>'
                        f'<td class="l">{html.escape(v["label"])}</td><td>{sm.get("num_queries") or ""}</td>'
                        f'<td>{"" if sm.get("num_failed") is None else sm["num_failed"]}</td>'
                        + "".join(f"<td>{100 * rec[k]:.1f} %</td>" if k in rec else "<td></td>" for k in heads)
                        + "</tr>")
    notes = [f"{s['name']}: {n}" for _, s in per for n in s["notes"]]
    text = INDEX.format(css=CSS, heads="".join(f"<th>recall {html.escape(k)}</th>" for k in heads),
                        rows="".join(rows), notes="".join(f"<li>{html.escape(n)}</li>" for n in notes),
                        notes_style="" if notes else "display:none")
    return atomic_write_text(outdir / INDEX_FILE, text)


def write_reports(scene_dirs: Sequence[Path], index_dir: Path | None = None, max_mb: float = MAX_MB,
                  always_index: bool = False) -> list[Path]:
    """The report of each scene folder and, for more than one (or ``always_index``),
    ``{index_dir}/index.html`` (last in the returned paths)."""
    reports = [write_report(s, max_mb) for s in scene_dirs]
    if index_dir is not None and (len(reports) > 1 or always_index):
        reports.append(write_index(Path(index_dir), reports))
    return reports


def after_run(scene_dirs: Sequence[str | Path], index_dir: str | Path | None = None,
              always_index: bool = False) -> list[Path]:
    """What the pipelines call at their end: :func:`write_reports`, each path logged. A report
    that cannot be written is a warning naming the reason: the run itself has finished."""
    try:
        paths = write_reports([Path(s) for s in scene_dirs], Path(index_dir) if index_dir else None,
                              always_index=always_index)
    except (OSError, ValueError, KeyError) as err:
        logger.warning("No report written: %s", err)
        return []
    for p in paths:
        logger.info("Report: %s", p)
    return paths


def main(outdir: str | Path, max_mb: float = MAX_MB) -> list[Path]:
    """Reports of every scene at or below ``outdir`` (and an index for several); returns the
    paths written (the index last). A folder without any run raises :class:`BadInput`."""
    outdir = Path(outdir)
    if not outdir.is_dir():
        raise BadInput(f"No such output folder: {outdir}")
    scenes = find_scenes(outdir)
    if not scenes:
        raise BadInput(f"No localization run in {outdir}: no {SCENE_INFO}, and no folder below it holds "
                       f"logs.jsonl, results.txt or metrics.json")
    return write_reports(scenes, outdir, max_mb)
