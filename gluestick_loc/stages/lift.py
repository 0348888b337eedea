"""Stage 4: lift every database image's keypoints and lines to 3D world coordinates.

    features.h5 + per-image geometry (depth + pose, or an XYZ map) -> lifted.h5

One group per database image (the image name), datasets:

=================  =================  =================================================
points3D           float32 (N, 3)     world point per feature node, NaN where not lifted
points_valid       bool (N,)
lines3D            float32 (L, 2, 3)  world endpoints per line (endpoint k lifted from
                                      the side of 2D endpoint k), NaN where not lifted
lines_valid        bool (L,)
line_stats         int64 (6,)         counts, in the order of ``LINE_STAT_KEYS``
error              bytes              why nothing was lifted ('' when fine)
=================  =================  =================================================

Lines are lifted from the detector's sub-pixel segments (``orig_lines``). With ``line_fill_px``
> 0, depth holes within that many pixels of valid depth are filled with the nearest foreground
depth for the lines (never for the points): sensor-style depth is invalid exactly along occlusion
edges, where most strong lines lie (on the synthetic stairs this lifts ~95 % of the lines
instead of ~40 %). Geometry comes from a
callable ``load_geometry(name) -> dict`` supplied by the dataset, returning either

* ``{"depth": (H, W) metres, "K": (3, 3) COLMAP convention, "world_from_cam": (4, 4)}`` or
* ``{"xyz": (H, W, 3), "T": (4, 4) world_from_xyz frame or None}`` (InLoc ``XYZcut``),

plus optionally ``"source"``: the file it came from, named in messages, and ``"rendered": True``
for a depth map rendered from a model (hloc's 7-Scenes depth): it has no holes at occlusion
edges, so samples there take the foreground depth (``lifting.depth_edge_step``) instead of a
bilinear mean that lies on neither surface. A database image whose
geometry cannot be loaded or does not match the image size (missing or mis-sized depth, a
``.mat`` without ``XYZcut``, a non-rigid pose) is logged with the file named, stored with nothing
lifted, and the stage goes on. Resumable and crash-safe (:class:`~gluestick_loc.utils.h5.H5Store`).
The units (database images) run in this process, on Dask or as one shard of a job array
(:mod:`gluestick_loc.executors`); each reads its features and geometry from the files itself, so
memory per worker does not grow with the database.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import cv2
import numpy as np

from .. import executors, provenance
from ..features import from_storage
from ..lifting import LineLiftConfig, lift_lines, lift_lines_xyz, lift_points, lift_points_xyz
from ..utils.h5 import H5Store, open_h5, read_digests, read_group

logger = logging.getLogger(__name__)
# The code whose edits change this stage's outputs (provenance.code_digest).
CODE = ("lifting", "stages.lift", "utils.geometry", "datasets")

LINE_STAT_KEYS = ("num_lines", "num_lifted", "dropped_degenerate_2d", "dropped_few_valid_samples",
                  "dropped_low_inlier_ratio", "dropped_degenerate_3d")
LINE_KEY = "orig_lines"


class GeometryError(ValueError):
    """Depth / XYZ / pose of a database image that cannot be used."""


def check_rigid(T: np.ndarray, source: str = "pose", tol: float = 1e-3) -> np.ndarray:
    """A finite 4x4 rigid transform (R orthonormal with det +1, last row 0 0 0 1), else GeometryError."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise GeometryError(f"{source}: pose is not a finite 4x4 matrix")
    R = T[:3, :3]
    if (np.abs(R @ R.T - np.eye(3)).max() > tol or abs(np.linalg.det(R) - 1) > tol
            or np.abs(T[3] - [0, 0, 0, 1]).max() > tol):
        raise GeometryError(f"{source}: pose is not a rigid transform (rotation not orthonormal or last row "
                            f"not 0 0 0 1)")
    return T


DEPTH_RANGE_M = (0.05, 500.0)  # the median valid depth of a real scene, metres


def check_depth_unit(depth: np.ndarray, source: str = "depth") -> None:
    """Refuse a depth map (metres, NaN / <= 0 invalid) whose median valid depth lies outside
    ``DEPTH_RANGE_M``: a map in another unit (metres read as millimetres gives ~0.002, raw
    millimetres ~2000), GeometryError naming ``source``."""
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size == 0:
        return  # nothing to lift: reported as such by the stage
    med = float(np.median(valid))
    lo, hi = DEPTH_RANGE_M
    if not lo <= med <= hi:
        raise GeometryError(f"{source}: median depth {med:.4g} m is outside {lo:g}-{hi:g} m: the depth is in "
                            "another unit (7-Scenes depth files hold millimetres) or not a depth map")


def fill_depth_holes(depth: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) depth whose invalid pixels within ``radius`` px of valid ones take the smallest
    (foreground) valid depth of their (2r+1)^2 neighbourhood; other pixels unchanged."""
    valid = np.isfinite(depth) & (depth > 0)
    if radius <= 0 or valid.all():
        return depth
    d = np.where(valid, depth, np.inf).astype(np.float32)
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    near = cv2.erode(d, k, borderType=cv2.BORDER_REPLICATE)  # grey erosion = min filter
    return np.where(valid, depth, np.where(np.isfinite(near), near, np.nan))


def lift_image(feats: Mapping[str, np.ndarray], geometry: Mapping, line_conf=None,
               line_fill_px: int = 0) -> dict[str, np.ndarray]:
    """Lift one database image. ``feats`` a FeatureDict; ``geometry`` as in the module doc.

    ``line_fill_px``: for lines only, depth holes up to this many pixels from valid depth are
    filled with the nearest foreground depth (:func:`fill_depth_holes`). Sensor depth is
    missing exactly along occlusion edges, where the strongest lines lie; the filled depth
    belongs to the occluding surface the edge bounds. Points always use the raw depth.

    Returns the stored entry (see the module doc). Raises GeometryError for unusable geometry.
    """
    src = str(geometry.get("source", "geometry"))
    W, H = (int(v) for v in np.asarray(feats["image_size"]).reshape(2))
    kpts, lines = feats["keypoints"], feats[LINE_KEY]
    if "depth" in geometry:
        depth = np.asarray(geometry["depth"], dtype=np.float64)
        if depth.ndim != 2 or depth.shape != (H, W):
            raise GeometryError(f"{src}: depth map has shape {depth.shape}, the image is {H}x{W} (H x W)")
        check_depth_unit(depth, src)
        T = check_rigid(geometry["world_from_cam"], src)
        conf = LineLiftConfig.make(line_conf)
        if not geometry.get("rendered", False):  # sensor depth: its holes mark the depth edges
            conf = replace(conf, depth_edge_step=None)
        P, pv = lift_points(kpts, depth, geometry["K"], T, depth_edge_step=conf.depth_edge_step)
        Lw, lv, stats = lift_lines(lines, fill_depth_holes(depth, int(line_fill_px)), geometry["K"], T, conf)
    elif "xyz" in geometry:
        xyz = np.asarray(geometry["xyz"], dtype=np.float64)
        if xyz.ndim != 3 or xyz.shape[:2] != (H, W) or xyz.shape[2] != 3:
            raise GeometryError(f"{src}: XYZ map has shape {xyz.shape}, the image is {H}x{W}x3")
        T = geometry.get("T")
        T = None if T is None else check_rigid(T, src)
        P, pv = lift_points_xyz(kpts, xyz, T)
        Lw, lv, stats = lift_lines_xyz(lines, xyz, T, line_conf)
    else:
        raise GeometryError(f"{src}: geometry has neither 'depth' nor 'xyz'")
    return {
        "points3D": P.astype(np.float32), "points_valid": pv.astype(bool),
        "lines3D": Lw.astype(np.float32), "lines_valid": lv.astype(bool),
        "line_stats": np.array([int(stats.get(k, 0)) for k in LINE_STAT_KEYS], dtype=np.int64),
        "error": np.bytes_(b""),
    }


def empty_entry(feats: Mapping[str, np.ndarray], error: str) -> dict[str, np.ndarray]:
    """Entry of an image whose geometry was unusable: nothing lifted, the reason kept."""
    n, L = len(feats["keypoints"]), len(feats[LINE_KEY])
    return {
        "points3D": np.full((n, 3), np.nan, np.float32), "points_valid": np.zeros(n, bool),
        "lines3D": np.full((L, 2, 3), np.nan, np.float32), "lines_valid": np.zeros(L, bool),
        "line_stats": np.array([L] + [0] * (len(LINE_STAT_KEYS) - 1), dtype=np.int64),
        "error": np.bytes_(error.encode("utf-8", "replace")[:1000]),
    }


@dataclass
class LiftWork:
    """Lifted entries of database images (what a worker gets: paths, the geometry loader, settings)."""

    features_path: str
    load_geometry: Callable[[str], Mapping]
    line_conf: Any = None
    line_fill_px: int = 0

    def __call__(self, names: Sequence[str]):
        with open_h5(self.features_path) as fh:
            for name in names:
                feats = from_storage(read_group(fh, name, self.features_path), f"{self.features_path}:{name}")
                try:
                    entry = lift_image(feats, self.load_geometry(name), self.line_conf, self.line_fill_px)
                    if not entry["points_valid"].any() and not entry["lines_valid"].any():
                        logger.warning("Database image %s: nothing lifted (all depth invalid?)", name)
                except (GeometryError, FileNotFoundError, OSError, ValueError, KeyError) as err:
                    logger.warning("Database image %s is skipped for lifting: %s", name, err)
                    entry = empty_entry(feats, str(err))
                yield name, entry


def main(features_path: str | Path, export_path: str | Path, names: Sequence[str],
         load_geometry: Callable[[str], Mapping], line_conf=None, overwrite: bool = False,
         line_fill_px: int = 0, geometry_id: Mapping | None = None,
         executor: executors.ExecutorConfig | Mapping | None = None,
         geometry_files: Callable[[str], Sequence[str | Path]] | None = None) -> dict | None:
    """Lift the database images ``names`` (all in ``features_path``) into ``export_path``.

    ``geometry_id``: what ``load_geometry`` reads (e.g. the dataset settings), recorded in the
    provenance with the lifting settings and the features' digest: an existing file made from
    other features or settings is recomputed (:mod:`gluestick_loc.provenance`).
    ``geometry_files(name)``: the files ``load_geometry(name)`` reads (depth, pose, XYZcut); each
    entry records their stamps and its feature entry's digest, and an entry whose image, depth
    or pose changed since is lifted again (the log names it).
    ``load_geometry`` must be picklable for the Dask executor (a module-level function or a
    closure over paths).

    Returns statistics over all ``names`` (also the ones lifted by an earlier run):
    ``num_images``, ``num_failed_images``, ``points``/``points_lifted``, line counts by
    ``LINE_STAT_KEYS`` and ``errors`` {name: message}; None for a shard (the statistics come
    with the final, merging run).
    """
    export_path = Path(export_path)
    ex = executors.ExecutorConfig.make(executor)
    if not names:
        raise ValueError(f"No database image to lift into {export_path}: the scene has none")
    with open_h5(features_path) as fh:
        missing = [n for n in names if n not in fh]
        feature_digests = read_digests(fh, names) if not missing else {}
    if missing:
        raise KeyError(f"{len(missing)} database images are not in {features_path}, e.g. {missing[:3]}")
    executors.connect(ex)
    prov = provenance_of(features_path, line_conf, line_fill_px, geometry_id)
    overwrite = provenance.overwrite_flag(export_path, prov, overwrite, ex.shard)
    digests = {n: provenance.unit_digest("lift", str(feature_digests.get(n)),
                                         provenance.files_stamp(geometry_files(n)) if geometry_files else "")
               for n in names}
    with H5Store(export_path, overwrite=overwrite, shard=ex.shard) as store:
        todo = executors.plan(names, store, ex, digests=digests, what="database images")
        if todo:
            provenance.begin(export_path, prov)
            work = LiftWork(str(features_path), load_geometry, line_conf, int(line_fill_px))
            executors.run(work, todo, store, ex, desc="lift db", unit="img", digests=digests)
    if ex.shard:
        return None
    provenance.record(export_path, prov, units=digests)
    stats = summarize(export_path, names)
    logger.info("Lifted %d/%d points and %d/%d lines of %d database images (%d unusable) into %s.",
                stats["points_lifted"], stats["points"], stats["num_lifted"], stats["num_lines"],
                stats["num_images"], stats["num_failed_images"], export_path)
    dropped = {k: stats[k] for k in LINE_STAT_KEYS if k.startswith("dropped")}
    logger.info("Dropped lines: %s", dropped)
    return stats


def provenance_of(features_path: str | Path, line_conf=None, line_fill_px: int = 0,
                  geometry_id: Mapping | None = None) -> provenance.Provenance:
    """What makes a lifted file: the features, the lifting settings, the geometry's source."""
    settings = {"lifting": line_conf, "line_fill_px": int(line_fill_px), "geometry": geometry_id}
    return provenance.Provenance("lift", settings, {"features": provenance.input_digest(features_path)},
                                 provenance.code_versions(("numpy", "scipy", "opencv"), CODE))


def summarize(lifted_path: str | Path, names: Sequence[str]) -> dict:
    """Dropped / lifted counts over the images ``names`` of a lifted file."""
    stats = {"num_images": len(names), "num_failed_images": 0, "points": 0, "points_lifted": 0,
             **{k: 0 for k in LINE_STAT_KEYS}, "errors": {}}
    with open_h5(lifted_path) as h5:
        for n in names:
            g = h5[n]
            err = g["error"][()].decode("utf-8", "replace") if "error" in g else ""
            if err:
                stats["num_failed_images"] += 1
                stats["errors"][n] = err
            pv = g["points_valid"][()]
            stats["points"] += int(pv.size)
            stats["points_lifted"] += int(pv.sum())
            for k, v in zip(LINE_STAT_KEYS, g["line_stats"][()]):
                stats[k] += int(v)
    return stats


def read_lifted(h5, name: str) -> dict[str, np.ndarray]:
    """The lifted entry of ``name`` from an open lifted file."""
    return read_group(h5, name, h5.filename)
