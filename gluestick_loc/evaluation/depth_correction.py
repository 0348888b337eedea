"""Depth correction of a triangulated COLMAP model (the "dense" rows of the hloc comparison).

hloc's 7-Scenes recipe moves each triangulated point onto the rendered depth of the database
images (``create_gt_sfm.correct_sfm_with_gt_depth``). Its code calls pycolmap's
``Camera.img_from_cam`` with (N, 2) normalised points, which pycolmap 3.13+ refuses (it takes
(N, 3) camera points), so the correction is done here with the current pycolmap API, by the same
rule: every observation of a point is projected into its image, the image's depth is sampled
there (bilinear, nearest where a bilinear neighbour has no depth) and the pixel is lifted to the
world with it; observations that fall outside the image or on a pixel without depth are removed
from the track. A point takes the mean of its observations' lifts (hloc keeps the last image's);
a point left with fewer than two observations is deleted.

Conventions: COLMAP pixel coordinates (centre of the top-left pixel at (0.5, 0.5)); depth maps
(H, W) z-depth in metres, NaN where invalid.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

import numpy as np

logger = logging.getLogger(__name__)


def sample_depth(depth: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Depth (N,) at COLMAP pixel coordinates ``xy`` (N, 2): bilinear between the four nearest
    pixel centres, the nearest pixel's where one of them has no depth; NaN outside the image."""
    h, w = depth.shape
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    u, v = xy[:, 0] - 0.5, xy[:, 1] - 0.5  # pixel-index coordinates
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    out = np.full(len(xy), np.nan)
    if not inside.any():
        return out
    u, v = u[inside], v[inside]
    u0, v0 = np.minimum(np.floor(u).astype(np.int64), w - 2 if w > 1 else 0), \
        np.minimum(np.floor(v).astype(np.int64), h - 2 if h > 1 else 0)
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    a, b = u - u0, v - v0
    d00, d01, d10, d11 = depth[v0, u0], depth[v0, u1], depth[v1, u0], depth[v1, u1]
    bilinear = (1 - a) * (1 - b) * d00 + a * (1 - b) * d01 + (1 - a) * b * d10 + a * b * d11
    nearest = depth[np.rint(v).astype(np.int64), np.rint(u).astype(np.int64)]
    out[inside] = np.where(np.isfinite(bilinear), bilinear, nearest)
    return out


def correct_with_depth(model_dir: str | Path, depth_of: Callable[[str], np.ndarray], out_dir: str | Path) -> dict:
    """Write ``model_dir``'s model to ``out_dir`` with its points moved onto the images' depth.

    ``depth_of(image name)`` gives the image's depth (metres, NaN invalid). Images without 3D
    points are kept as they are. Returns ``{"points_before", "points_after",
    "observations_removed"}``.
    """
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    before = rec.num_points3D()
    lifts: dict[int, list[np.ndarray]] = {}
    removed = 0
    for image_id, image in rec.images.items():
        obs = [(k, p.point3D_id) for k, p in enumerate(image.points2D) if p.has_point3D()]
        if not obs:
            continue
        idx = np.array([k for k, _ in obs], np.int64)
        ids = np.array([pid for _, pid in obs], np.int64)
        camera = rec.cameras[image.camera_id]
        cam_from_world = image.cam_from_world()
        pc = np.stack([cam_from_world * rec.points3D[int(pid)].xyz for pid in ids])
        valid = pc[:, 2] > 1e-6
        xy = np.full((len(ids), 2), np.nan)
        if valid.any():
            xy[valid] = camera.img_from_cam(pc[valid])
        depth = np.asarray(depth_of(image.name), np.float64)
        d = np.full(len(ids), np.nan)
        d[valid] = sample_depth(depth, xy[valid])
        ok = valid & np.isfinite(d) & (d > 0)
        if ok.any():
            rays = camera.cam_from_img(xy[ok])  # normalised (x, y)
            p_cam = np.concatenate([rays, np.ones((len(rays), 1))], 1) * d[ok, None]
            world_from_cam = cam_from_world.inverse()
            for pid, p in zip(ids[ok], p_cam):
                lifts.setdefault(int(pid), []).append(world_from_cam * p)
        for k in idx[~ok]:
            if rec.images[image_id].points2D[int(k)].has_point3D():
                rec.delete_observation(image_id, int(k))
                removed += 1
    for pid, xyz in lifts.items():
        if rec.exists_point3D(pid):
            rec.points3D[pid].xyz = np.mean(xyz, 0)
    for pid in [pid for pid, p in rec.points3D.items() if pid not in lifts or p.track.length() < 2]:
        rec.delete_point3D(pid)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(out_dir))
    stats = {"points_before": before, "points_after": rec.num_points3D(), "observations_removed": removed}
    logger.info("Depth correction of %s -> %s: %s", model_dir, out_dir, stats)
    return stats
