"""3D points with tracks for a COLMAP model of posed RGB-D frames, from their depth maps.

The 7-Scenes models hloc reads (``7scenes_sfm_triangulated``) hold triangulated points whose
tracks tie the database images together; hloc's ``pairs_from_covisibility`` and its 7-Scenes
pipeline script build their database pairs from those tracks. For a synthetic scene the
rendered depth gives the same thing exactly: :func:`depth_points` lifts a grid of pixels of
every database image to the world and keeps, for each point, every database image that sees
it (in front of the camera, inside the image, not occluded: the image's own depth agrees);
:func:`add_depth_points` stores them in a model on disk.

Conventions: poses are world_from_cam 4x4 (OpenCV axes); pixel coordinates are COLMAP's (the
centre of the top-left pixel is (0.5, 0.5)); depth maps are (H, W) z-depth in metres, NaN or
non-positive where there is no surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np


@dataclass
class DepthPoints:
    """Points and their tracks.

    xyz: (P, 3) float64 world points. track_point, track_image: (T,) int64, observation t is
    point ``track_point[t]`` seen by image ``track_image[t]`` (index into the frames) at
    ``track_xy[t]`` (T, 2) float64 COLMAP pixels. Every point has at least ``min_track`` images.
    """

    xyz: np.ndarray
    track_point: np.ndarray
    track_image: np.ndarray
    track_xy: np.ndarray


def _project(K: np.ndarray, cam_from_world: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points -> (N, 2) COLMAP pixels and (N,) z in the camera."""
    pc = xyz @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc[:, :2] / z[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, z


def _depth_at(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth of the pixel that contains each COLMAP coordinate (N, 2); NaN outside the image."""
    h, w = depth.shape
    col, row = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.full(len(uv), np.nan)
    out[inside] = depth[row[inside], col[inside]]
    return out


def depth_points(camera: Sequence[float], poses: Sequence[np.ndarray], depth_of: Callable[[int], np.ndarray],
                 stride: int = 16, min_track: int = 2, rel_tol: float = 0.01, abs_tol: float = 0.01) -> DepthPoints:
    """Points lifted from every ``stride``-th pixel of each frame's depth, with their tracks.

    ``camera`` = (w, h, fx, fy, cx, cy) PINHOLE, shared by the frames; ``poses`` (F,) world_from_cam
    4x4; ``depth_of(i)`` frame i's (H, W) depth in metres. A point is seen by frame j where it
    projects inside the image, in front of the camera, and frame j's depth at that pixel is
    within ``rel_tol * z + abs_tol`` of the point's z. Points seen by fewer than ``min_track``
    frames are dropped.
    """
    w, h, fx, fy, cx, cy = (float(v) for v in camera)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    world_from_cam = [np.asarray(T, np.float64) for T in poses]
    cam_from_world = [np.linalg.inv(T) for T in world_from_cam]
    depths = [np.asarray(depth_of(i), np.float64) for i in range(len(poses))]
    # Seeds: a pixel grid (offset by half a stride) of every frame, lifted where it has depth.
    rows, cols = np.mgrid[stride // 2:int(h):stride, stride // 2:int(w):stride]
    rows, cols = rows.ravel(), cols.ravel()
    seeds = []
    for T, depth in zip(world_from_cam, depths):
        z = depth[rows, cols]
        ok = np.isfinite(z) & (z > 0)
        u, v, z = cols[ok] + 0.5, rows[ok] + 0.5, z[ok]
        pc = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)
        seeds.append(pc @ T[:3, :3].T + T[:3, 3])
    xyz = np.concatenate(seeds) if seeds else np.zeros((0, 3))
    obs_point, obs_image, obs_xy = [], [], []
    for j, (Tcw, depth) in enumerate(zip(cam_from_world, depths)):
        uv, z = _project(K, Tcw, xyz)
        d = _depth_at(depth, np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0))
        seen = (z > 1e-6) & np.isfinite(d) & (d > 0) & (np.abs(d - z) <= rel_tol * z + abs_tol)
        idx = np.flatnonzero(seen)
        obs_point.append(idx), obs_image.append(np.full(len(idx), j)), obs_xy.append(uv[idx])
    point = np.concatenate(obs_point).astype(np.int64)
    image = np.concatenate(obs_image).astype(np.int64)
    xy = np.concatenate(obs_xy).reshape(-1, 2)
    count = np.bincount(point, minlength=len(xyz))
    keep = count >= min_track
    new_id = np.cumsum(keep) - 1
    sel = keep[point]
    order = np.lexsort((image[sel], new_id[point[sel]]))
    return DepthPoints(xyz[keep], new_id[point[sel]][order], image[sel][order], xy[sel][order])


def add_to_reconstruction(rec, image_ids: Sequence[int], points: DepthPoints) -> int:
    """Add ``points`` to a pycolmap Reconstruction whose images ``image_ids`` (one per frame of
    :func:`depth_points`, in its order) have no 2D points yet. Returns the number of points added."""
    import pycolmap

    image_ids = np.asarray(image_ids, np.int64)
    point2D_idx = np.zeros(len(points.track_image), np.int64)
    for j, image_id in enumerate(image_ids):
        sel = np.flatnonzero(points.track_image == j)
        image = rec.images[int(image_id)]
        if len(image.points2D):
            raise ValueError(f"image {image.name} already has 2D points")
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in points.track_xy[sel]])
        point2D_idx[sel] = np.arange(len(sel))
    starts = np.searchsorted(points.track_point, np.arange(len(points.xyz) + 1))
    for p in range(len(points.xyz)):
        track = pycolmap.Track()
        for t in range(starts[p], starts[p + 1]):
            track.add_element(int(image_ids[points.track_image[t]]), int(point2D_idx[t]))
        rec.add_point3D(points.xyz[p], track, np.array([128, 128, 128], np.uint8))
    return len(points.xyz)


def add_depth_points(model_dir: str | Path, names: Sequence[str], depth_of: Callable[[str], np.ndarray],
                     **options) -> int:
    """Triangulate the images ``names`` of the COLMAP model in ``model_dir`` (one PINHOLE camera)
    from their depth (``depth_of(name)``: (H, W) metres, NaN = no surface) and write the model
    back with the points; each file is replaced whole (written in a sibling folder, then renamed).
    ``options`` go to :func:`depth_points`. Returns the number of points."""
    import pycolmap

    from ..utils.fs import replace_durably

    model_dir = Path(model_dir)
    rec = pycolmap.Reconstruction(str(model_dir))
    by_name = {im.name: im for im in rec.images.values()}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ValueError(f"COLMAP model {model_dir}: no image named {missing[0]}")
    cameras = {by_name[n].camera_id for n in names}
    cam = rec.cameras[min(cameras)] if cameras else None
    if len(cameras) != 1 or cam.model.name != "PINHOLE":
        raise ValueError(f"COLMAP model {model_dir}: the images must share one PINHOLE camera")
    poses = [np.linalg.inv(np.vstack([by_name[n].cam_from_world().matrix(), [0, 0, 0, 1]])) for n in names]
    options.setdefault("stride", max(4, int(cam.width) // 32))
    points = depth_points((cam.width, cam.height, *cam.params), poses, lambda i: depth_of(names[i]), **options)
    count = add_to_reconstruction(rec, [by_name[n].image_id for n in names], points)
    tmp = model_dir.with_name(model_dir.name + ".points.tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    rec.write(str(tmp))
    for f in sorted(tmp.iterdir()):
        replace_durably(f, model_dir / f.name)
    tmp.rmdir()
    return count
