"""Synthetic RGB-D scenes with exact ground truth, written in the 7-Scenes or InLoc layout.

Two scenes, built from textured planar quads and ray-cast by :mod:`.render`:

* ``room``: a well textured 6 x 5 x 2.8 m room (posters, brick and plaster walls, tiled floor,
  bookshelf, furniture boxes) where keypoints work well.
* ``stairs``: a 4 x 8 x 5 m stairwell built to be hard for points the way 7-Scenes *Stairs* is:
  large flat-colour walls with only mild shading and faint texture, a flight of identical
  steps, railings, door frames and skirting boards -- many strong straight edges, few corners.

World frame: metres, z up. Cameras use OpenCV axes and COLMAP pixel centres (+0.5).

7-Scenes layout (``--layout 7scenes``), root ``{out}/{scene}``::

    seq-01/frame-000000.color.png   640x480 RGB, mild per-frame gain/gamma/white balance + noise
    seq-01/frame-000000.depth.png   uint16 z-depth in mm, registered to colour; 0 = no
                                    measurement (random blobs, depth edges), 65535 = beyond range
    seq-01/frame-000000.pose.txt    4x4 world_from_cam (camera-to-world), tab-separated
    TrainSplit.txt / TestSplit.txt  ``sequence1`` ... lines (database / query sequences)
    synthetic.json                  generator settings and the camera (PINHOLE f=525 c=(320,240))

and beside it, in ``{out}``, what hloc's 7-Scenes pipeline reads (``hloc=False`` skips them)::

    7scenes_sfm_triangulated/{scene}/triangulated/   COLMAP model (pycolmap binary): one PINHOLE
                                    camera, every frame with its known pose, 3D points lifted
                                    from the rendered depth with tracks over the database frames
                                    (:mod:`.colmap_points`)
    7scenes_sfm_triangulated/{scene}/triangulated/list_test.txt   the query frames, one name a line
    depth/7scenes_{scene}/train/depth/seq01_frame-000000.pose.depth.tiff   rendered z-depth of the
                                    database frames, uint16 mm, dense (0 = no surface)

InLoc layout (``--layout inloc``), root ``{out}``::

    database/cutouts/<floor>/<scan>/DUC_cutout_<scan>_<yaw>_<pitch>.jpg  perspective cutouts
    database/cutouts/<floor>/<scan>/DUC_cutout_<scan>_<yaw>_<pitch>.jpg.mat  ``XYZcut`` (H,W,3)
        float32 points in the SCAN frame, NaN = no return
    database/alignments/<floor>/transformations/DUC_trans_<scan>.txt  P_before/P_after_GICP
        (scan-to-world 4x4), P_after_GICP on lines 8-11
    query/iphone7/IMG_XXXX.JPG      1008x756 queries, SIMPLE_PINHOLE f = 4032*28/36/4, c = centre
    query_poses_gt.txt              ``name qw qx qy qz tx ty tz`` world-to-camera (hloc results format)
    synthetic.json                  generator settings and cameras

The floor is ``DUC1`` for ``room`` and ``DUC2`` for ``stairs``. Cutouts are taken from each scan
position at yaw 0, 30, ..., 330 degrees (pitch 0), with a 60 degree horizontal field of view
(:func:`gluestick_loc.datasets.inloc.cutout_camera`); in the scan frame the cutout at yaw ``a``
looks along ``(cos a, sin a, 0)``.

Everything is deterministic under ``seed``.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import cv2
import numpy as np
import scipy.io

from . import difficulty as difficulty_mod
from . import colmap_points, inloc, render, sevenscenes
from .difficulty import Difficulty
from .render import Material, Scene, look_at
from .textures import TextureSource
from ..cli import cli_errors

logger = logging.getLogger(__name__)

SCENES = ("room", "stairs")
LAYOUTS = ("7scenes", "inloc")

SEVENSCENES_SIZE = (640, 480)
SEVENSCENES_FOCAL = 525.0
QUERY_SIZE_INLOC = (1008, 756)
CUTOUT_SIZE_INLOC = (640, 480)  # the real cutouts are 1600x1200; smaller keeps the .mat files small
MAX_DEPTH = {"room": 5.5, "stairs": 6.0}  # metres; farther depth pixels are written as 65535


# ----------------------------------------------------------------------------- scenes


@dataclass
class SceneSpec:
    """A built scene with the paths its cameras follow.

    ``paths(kind, k, n)`` returns world_from_cam poses (n, 4, 4) of sequence ``k`` of the
    ``kind`` "db" or "query"; ``scan_positions(n)`` returns (n, 3) InLoc scanner positions.
    """

    name: str
    scene: Scene
    paths: object
    scan_positions: object
    difficulty: Difficulty = Difficulty()
    textures: Optional[Dict[str, Any]] = None  # TextureSource.record of real-image textures; None: procedural


def _mat(scene: Scene, image: np.ndarray, tile: bool) -> int:
    return scene.add_material(Material.from_image(image, tile))


def build_room(rng: np.random.Generator, repeated: bool = False) -> SceneSpec:
    """The textured room. Cameras stay in x in [2, 4], y in [1.8, 3.2], z in [1.2, 1.7].
    ``repeated``: every poster shows the first one's picture and every wall is brick."""
    W, D, H = 6.0, 5.0, 2.8
    s = Scene(lights=np.array([[2.0, 2.5, 2.6], [4.2, 2.5, 2.6]]), ambient=0.5, light_gain=0.45)
    floor = _mat(s, render.tiles(rng, n=4, tile_px=64), True)
    brick = _mat(s, render.bricks(rng), True)
    plaster = _mat(s, render.noise_texture(rng, contrast=0.3), True)
    plaster2 = _mat(s, render.noise_texture(rng, contrast=0.3), True)
    ceiling = _mat(s, render.flat(rng, (0.9, 0.9, 0.88), contrast=0.05), True)
    X, Y, Z = np.eye(3)
    s.add_quad((0, 0, 0), W * X, D * Y, floor, texels_per_metre=220)
    s.add_quad((0, 0, H), W * X, D * Y, ceiling, texels_per_metre=100)
    if repeated:
        plaster = plaster2 = brick
    s.add_quad((0, 0, 0), W * X, H * Z, plaster, texels_per_metre=150)  # y = 0
    s.add_quad((0, D, 0), W * X, H * Z, brick, texels_per_metre=200)  # y = D
    s.add_quad((0, 0, 0), D * Y, H * Z, brick, texels_per_metre=200)  # x = 0
    s.add_quad((W, 0, 0), D * Y, H * Z, plaster2, texels_per_metre=150)  # x = W

    # Posters, 5 mm off the walls: (wall origin, along-wall axis, offset normal, position along).
    walls = [((0, 0, 0), X, Y, W), ((0, D, 0), X, -Y, W), ((0, 0, 0), Y, X, D), ((W, 0, 0), Y, -X, D)]
    first_poster = None
    for k in range(10):
        origin, along, normal, length = walls[k % 4]
        w = float(rng.uniform(0.5, 0.9))
        h = w * float(rng.uniform(1.1, 1.45))
        a = float(rng.uniform(0.3, length - w - 0.3))
        z = float(rng.uniform(1.0, H - h - 0.1))
        p = np.asarray(origin, float) + a * along + z * Z + 0.005 * normal + 0.001 * k * normal
        img = render.poster(rng)  # drawn in every case, so the rest of the scene stays the same
        first_poster = img if first_poster is None else first_poster
        img = first_poster if repeated else img
        # Textures map (u, v) to (x right, y down) in the image: start at the top-left corner.
        s.add_quad(p + h * Z, w * along, -h * Z, _mat(s, img, False))

    wood1 = _mat(s, render.wood(rng), True)
    wood2 = _mat(s, render.wood(rng), True)
    fabric = _mat(s, render.noise_texture(rng, contrast=0.5), True)
    books = _mat(s, render.bookshelf(rng), False)
    s.add_box((0.05, 1.0, 0.0), (0.45, 2.6, 2.0), wood1, texels_per_metre=250)  # bookshelf
    s.add_quad((0.452, 1.0, 2.0), 1.6 * Y, -2.0 * Z, books)
    s.add_box((4.2, 0.3, 0.0), (5.6, 1.2, 0.75), wood2, texels_per_metre=250)  # table
    s.add_box((5.3, 3.0, 0.0), (5.95, 4.5, 1.2), wood1, texels_per_metre=250)  # cabinet
    s.add_box((1.5, 0.05, 0.0), (3.0, 0.8, 0.8), fabric, texels_per_metre=200)  # sofa
    s.add_box((1.0, 4.3, 0.0), (1.6, 4.9, 0.6), wood2, texels_per_metre=250)  # crates
    s.add_box((1.1, 4.35, 0.6), (1.5, 4.75, 0.95), fabric, texels_per_metre=200)
    s.add_box((3.6, 4.4, 0.0), (4.6, 4.95, 0.9), wood1, texels_per_metre=250)

    def paths(kind: str, k: int, n: int) -> np.ndarray:
        # Database sequences circle the room centre at two radii and heights, queries at others,
        # the camera looking outwards and turning a full circle: overlapping views, new positions.
        params = {"db": [(0.5, 1.5, 0.0, 1), (0.9, 1.3, 0.3, -1), (0.7, 1.45, 0.6, 1)],
                  "query": [(0.7, 1.6, 0.15, 1), (0.3, 1.35, -0.2, -1), (0.85, 1.5, 0.4, 1)]}[kind]
        r, h, yaw0, sense = params[k % len(params)]
        tau = (np.arange(n) + (0.5 if kind == "query" else 0.0)) / max(n, 1)
        out = []
        for t in tau:
            ang = 2 * np.pi * t * sense + yaw0
            c = np.array([3.0 + 1.0 * r * np.cos(ang + 1.0), 2.5 + 0.7 * r * np.sin(ang + 1.0),
                          h + 0.08 * np.sin(4 * np.pi * t)])
            yaw = ang + 0.2 * np.sin(6 * np.pi * t)
            pitch = -0.12 + 0.1 * np.sin(2 * np.pi * 3 * t + k)
            target = c + np.array([np.cos(yaw), np.sin(yaw), np.tan(pitch)])
            out.append(look_at(c, target, roll=0.04 * np.sin(2 * np.pi * 2 * t + k)))
        return np.stack(out)

    def scan_positions(n: int) -> np.ndarray:
        ang = 2 * np.pi * np.arange(n) / max(n, 1) + 0.4
        r = 0.6 if n > 1 else 0.0
        return np.stack([3.0 + r * np.cos(ang), 2.5 + 0.6 * r * np.sin(ang), np.full(n, 1.5)], 1)

    return SceneSpec("room", s, paths, scan_positions)


STEP_RISE, STEP_RUN, NUM_STEPS, STAIRS_Y0, STAIRS_X = 0.18, 0.30, 14, 2.0, (2.6, 4.0)


def _stairs_height(y: np.ndarray) -> np.ndarray:
    """Height of the tread surface at world y (0 on the floor before the stairs)."""
    k = np.floor((np.asarray(y, float) - STAIRS_Y0) / STEP_RUN)
    return np.clip(k + 1, 0, NUM_STEPS) * STEP_RISE


def build_stairs(rng: np.random.Generator, repeated: bool = False) -> SceneSpec:
    """The stairwell. Cameras stay in x in [0.6, 2.0], y in [0.7, 5.8], z in [1.3, 1.8].
    ``repeated``: all walls share one colour and the floor tiles are one tile."""
    W, D, H = 4.0, 8.0, 5.0
    s = Scene(lights=np.array([[1.2, 2.0, 4.6], [2.5, 6.5, 4.6]]), ambient=0.35, light_gain=0.9,
              light_range=3.5)
    X, Y, Z = np.eye(3)
    wall_a = _mat(s, render.flat(rng, (0.86, 0.84, 0.78), contrast=0.02), True)
    wall_b = _mat(s, render.flat(rng, (0.80, 0.82, 0.80), contrast=0.02), True)
    ceiling = _mat(s, render.flat(rng, (0.92, 0.92, 0.9), contrast=0.01), True)
    floor = _mat(s, render.tiles(rng, n=2, tile_px=64, contrast=0.12), True)
    step = _mat(s, render.flat(rng, (0.72, 0.72, 0.70), contrast=0.015), True)
    nosing = _mat(s, render.flat(rng, (0.30, 0.30, 0.32), contrast=0.01), True)
    stringer = _mat(s, render.flat(rng, (0.65, 0.62, 0.58), contrast=0.015), True)
    metal = _mat(s, render.flat(rng, (0.18, 0.18, 0.2), contrast=0.01), True)
    door = _mat(s, render.flat(rng, (0.55, 0.45, 0.35), contrast=0.03), True)
    frame = _mat(s, render.flat(rng, (0.95, 0.95, 0.95), contrast=0.01), True)
    skirting = _mat(s, render.flat(rng, (0.35, 0.33, 0.3), contrast=0.01), True)
    if repeated:
        wall_b = wall_a

    s.add_quad((0, 0, 0), W * X, D * Y, floor, texels_per_metre=110)
    s.add_quad((0, 0, H), W * X, D * Y, ceiling, texels_per_metre=40)
    s.add_quad((0, 0, 0), W * X, H * Z, wall_a, texels_per_metre=40)  # y = 0
    s.add_quad((0, D, 0), W * X, H * Z, wall_b, texels_per_metre=40)  # y = D
    s.add_quad((0, 0, 0), D * Y, H * Z, wall_b, texels_per_metre=40)  # x = 0
    s.add_quad((W, 0, 0), D * Y, H * Z, wall_a, texels_per_metre=40)  # x = W

    x0, x1 = STAIRS_X
    width = x1 - x0
    for k in range(NUM_STEPS):
        y = STAIRS_Y0 + k * STEP_RUN
        top = (k + 1) * STEP_RISE
        s.add_quad((x0, y, top), width * X, STEP_RUN * Y, step, texels_per_metre=60)  # tread
        s.add_quad((x0, y, top - STEP_RISE), width * X, STEP_RISE * Z, step, texels_per_metre=60)  # riser
        s.add_quad((x0, y, top + 0.002), width * X, 0.04 * Y, nosing, texels_per_metre=60)
        s.add_quad((x0, y, 0), STEP_RUN * Y, top * Z, stringer, texels_per_metre=40)  # open side
        # Balusters on the open side, one per step.
        yc = y + STEP_RUN / 2
        s.add_box((x0 + 0.035, yc - 0.015, top), (x0 + 0.065, yc + 0.015, top + 0.9), metal)
    y_land = STAIRS_Y0 + NUM_STEPS * STEP_RUN
    z_land = NUM_STEPS * STEP_RISE
    s.add_quad((x0, y_land, z_land), width * X, (D - y_land) * Y, step, texels_per_metre=60)
    s.add_quad((x0, y_land, 0), (D - y_land) * Y, z_land * Z, stringer, texels_per_metre=40)
    for yb in np.arange(y_land + 0.15, D - 0.05, 0.3):
        s.add_box((x0 + 0.035, yb - 0.015, z_land), (x0 + 0.065, yb + 0.015, z_land + 0.9), metal)
    s.add_oriented_box((x0 + 0.05, STAIRS_Y0, STEP_RISE + 0.93), (x0 + 0.05, y_land, z_land + 0.93),
                       0.05, 0.04, metal)
    s.add_oriented_box((x0 + 0.05, y_land, z_land + 0.93), (x0 + 0.05, D, z_land + 0.93), 0.05, 0.04, metal)

    # Doors with frames: on x = 0 (facing +x), on y = 0 (facing +y), on the landing wall y = D.
    s.add_quad((0.004, 3.0, 2.1), 0.9 * Y, -2.1 * Z, door)
    s.add_box((0.0, 2.92, 0.0), (0.06, 3.0, 2.18), frame)
    s.add_box((0.0, 3.9, 0.0), (0.06, 3.98, 2.18), frame)
    s.add_box((0.0, 2.92, 2.1), (0.06, 3.98, 2.18), frame)
    s.add_quad((1.0, 0.004, 2.1), 0.9 * X, -2.1 * Z, door)
    s.add_box((0.92, 0.0, 0.0), (1.0, 0.06, 2.18), frame)
    s.add_box((1.9, 0.0, 0.0), (1.98, 0.06, 2.18), frame)
    s.add_box((0.92, 0.0, 2.1), (1.98, 0.06, 2.18), frame)
    s.add_quad((2.9, D - 0.004, z_land + 2.1), 0.9 * X, -2.1 * Z, door)
    s.add_box((2.82, D - 0.06, z_land), (2.9, D, z_land + 2.18), frame)
    s.add_box((3.8, D - 0.06, z_land), (3.88, D, z_land + 2.18), frame)
    s.add_box((2.82, D - 0.06, z_land + 2.1), (3.88, D, z_land + 2.18), frame)
    # Skirting boards along the floor-level walls (long straight edges).
    s.add_box((0.0, 0.06, 0.0), (0.012, 2.92, 0.1), skirting)
    s.add_box((0.0, 3.98, 0.0), (0.012, D, 0.1), skirting)
    s.add_box((0.06, 0.0, 0.0), (0.92, 0.012, 0.1), skirting)
    s.add_box((1.98, 0.0, 0.0), (W, 0.012, 0.1), skirting)

    def paths(kind: str, k: int, n: int) -> np.ndarray:
        # Walk along the flight beside the railing, looking at the steps ahead, beside or behind.
        params = {"db": [(1.1, 1.5, 0.0), (1.7, 1.7, 1.3), (0.8, 1.6, 2.1)],
                  "query": [(1.4, 1.6, 0.7), (0.9, 1.45, 2.6), (1.6, 1.55, 1.9)]}[kind]
        xk, hk, phase = params[k % len(params)]
        tau = (np.arange(n) + (0.5 if kind == "query" else 0.0)) / max(n, 1)
        out = []
        for t in tau:
            c = np.array([xk + 0.15 * np.sin(2 * np.pi * t + phase), 0.8 + 4.3 * t,
                          hk + 0.05 * np.sin(6 * np.pi * t)])
            ahead = 1.0 + 1.5 * np.sin(2 * np.pi * 1.5 * t + phase)
            ty = float(np.clip(c[1] + ahead, 0.5, D - 0.3))
            tx = 3.3 + 0.5 * np.sin(2 * np.pi * 2 * t + phase)
            tz = 0.5 * float(_stairs_height(ty)) + 0.5 * c[2] * 0.8
            out.append(look_at(c, (tx, ty, tz), roll=0.03 * np.sin(2 * np.pi * t + phase)))
        return np.stack(out)

    def scan_positions(n: int) -> np.ndarray:
        y = np.linspace(1.0, 5.5, n) if n > 1 else np.array([3.0])
        return np.stack([np.full(n, 1.3), y, np.full(n, 1.5)], 1)

    return SceneSpec("stairs", s, paths, scan_positions)


def build_scene(name: str, seed: int, diff: Difficulty | None = None,
                textures: "TextureSource | str | Path | None" = None) -> SceneSpec:
    """The named scene; textures and layout details are drawn from ``seed``. ``diff`` (None: the
    default difficulty) repeats textures, lowers their contrast and moves the query paths.
    ``textures``: a :class:`~gluestick_loc.datasets.textures.TextureSource` or its folder, whose real
    images replace the procedural textures (same geometry; None: procedural)."""
    if name not in SCENES:
        raise ValueError(f"Unknown synthetic scene {name!r}; choose from {SCENES}")
    diff = diff or Difficulty()
    rng = np.random.default_rng([seed, SCENES.index(name)])
    spec = (build_room if name == "room" else build_stairs)(rng, repeated=diff.repeated_textures)
    if textures is not None:
        source = textures if isinstance(textures, TextureSource) else TextureSource(textures)
        spec.textures = source.record(source.retexture(spec.scene, [seed, SCENES.index(name), 1]))
    if diff.texture_contrast != 1.0:
        spec.scene.materials[:] = [Material.from_image(difficulty_mod.reduce_contrast(m.pyramid[0], diff.texture_contrast),
                                                       m.tile) for m in spec.scene.materials]
    if diff.query_offset != 0.0:
        paths = spec.paths

        def moved(kind: str, k: int, n: int) -> np.ndarray:
            poses = paths(kind, k, n)
            return difficulty_mod.offset_poses(poses, diff.query_offset) if kind == "query" else poses

        spec.paths = moved
    spec.difficulty = diff
    return spec


# ----------------------------------------------------------------------------- sensor effects


def photometric(rgb: np.ndarray, rng: np.random.Generator, blur_sigma: float = 0.6, *, motion_blur: float = 0.0,
                exposure: float = 1.0, gamma: float = 1.0, noise: float = 1.5) -> np.ndarray:
    """Camera effects on a linear (H, W, 3) render: motion blur (px), optics blur, gain (times
    ``exposure``), white balance, gamma (times ``gamma``), noise (``noise`` 8-bit levels);
    returns uint8 RGB. The keyword defaults are the generator's ordinary frames
    (:class:`~gluestick_loc.datasets.difficulty.Difficulty` sets them per sequence)."""
    img = difficulty_mod.motion_blur(rgb, motion_blur, rng)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur_sigma) if blur_sigma > 0 else img
    gain = rng.uniform(0.85, 1.15) * exposure
    wb = rng.uniform(0.94, 1.06, 3).astype(np.float32)
    gam = rng.uniform(0.88, 1.12) * gamma
    img = np.clip(img * gain * wb, 0, 1) ** gam
    img = img + rng.normal(0, noise / 255, img.shape).astype(np.float32)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def _random_blobs(rng: np.random.Generator, h: int, w: int, count: int) -> np.ndarray:
    """(H, W) bool mask of ``count`` random filled ellipses (sensor dropouts)."""
    mask = np.zeros((h, w), np.uint8)
    scale = w / 640
    for _ in range(count):
        ctr = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (max(1, int(rng.uniform(4, 22) * scale)), max(1, int(rng.uniform(4, 22) * scale)))
        cv2.ellipse(mask, ctr, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return mask.astype(bool)


def depth_edges(depth: np.ndarray, rel: float = 0.06) -> np.ndarray:
    """(H, W) bool mask of depth discontinuities: 3x3 max - min above ``rel`` times the depth."""
    d = np.where(np.isfinite(depth), depth, 1e3).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    return (cv2.dilate(d, k) - cv2.erode(d, k)) > rel * d


def depth_to_png16(depth: np.ndarray, rng: np.random.Generator, max_depth: float) -> np.ndarray:
    """Kinect-like uint16 millimetre depth: 0 for blobs, depth edges and no hit, 65535 past range."""
    h, w = depth.shape
    mm = np.zeros((h, w), np.uint16)
    finite = np.isfinite(depth)
    mm[finite] = np.clip(np.round(depth[finite] * 1000), 1, 65534).astype(np.uint16)
    mm[finite & (depth > max_depth)] = 65535
    mm[depth_edges(depth) | _random_blobs(rng, h, w, int(rng.integers(3, 7)))] = 0
    return mm


# ----------------------------------------------------------------------------- writers


def format_pose_7scenes(world_from_cam: np.ndarray) -> str:
    """The 4x4 matrix as 7-Scenes writes it: rows of tab-separated ``%.7e`` values."""
    return "".join("\t".join(f"{x:.7e}" for x in row) + "\t\n" for row in np.asarray(world_from_cam))


def _frame_rng(seed: int, scene: str, *ids: int) -> np.random.Generator:
    """Per-frame noise, holes and photometric changes: distinct for every scene, frame and seed."""
    return np.random.default_rng([seed, 7919, SCENES.index(scene), *ids])


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n")


def hloc_model_dir(out_dir: str | Path, scene: str) -> Path:
    """hloc's ``7scenes_sfm_triangulated/{scene}/triangulated`` below a dataset folder."""
    return Path(out_dir) / "7scenes_sfm_triangulated" / scene / "triangulated"


def hloc_depth_dir(out_dir: str | Path, scene: str) -> Path:
    """hloc's ``depth/7scenes_{scene}`` (``train/depth/*.pose.depth.tiff`` below it)."""
    return Path(out_dir) / "depth" / f"7scenes_{scene}"


def write_rendered_depth(path: Path, depth: np.ndarray) -> None:
    """(H, W) z-depth in metres (inf = no surface) as hloc's rendered depth: uint16 mm TIFF, 0 invalid."""
    mm = np.zeros(depth.shape, np.uint16)
    finite = np.isfinite(depth)
    mm[finite] = np.clip(np.round(depth[finite] * 1000), 1, 65534).astype(np.uint16)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), mm):
        raise OSError(f"Could not write depth {path}")


def write_colmap_model(model_dir: Path, camera: tuple, frames: list[tuple[str, np.ndarray]]):
    """A COLMAP model (binary, written by pycolmap) of ``frames`` = [(name, world_from_cam 4x4)]
    with one PINHOLE ``camera`` = (w, h, fx, fy, cx, cy) (COLMAP pixel centres) and no 3D points.
    Image ids follow the order of ``frames`` from 1. Returns the pycolmap Reconstruction."""
    import pycolmap

    w, h, fx, fy, cx, cy = camera
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=int(w), height=int(h),
                                                    params=[fx, fy, cx, cy], camera_id=1))
    for image_id, (name, world_from_cam) in enumerate(frames, start=1):
        cam_from_world = np.linalg.inv(np.asarray(world_from_cam, np.float64))
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[:3, :3]), cam_from_world[:3, 3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=image_id), pose)
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(model_dir))
    return rec


def _sensor(diff: Difficulty, kind: str, scale: float) -> dict[str, float]:
    """``photometric``'s keyword arguments for a ``kind`` ("db" | "query") frame at ``scale``
    (motion blur is given in pixels of the full-size frames)."""
    out = diff.sequence(kind)
    out["motion_blur"] *= scale
    return out


def generate_7scenes(spec: SceneSpec, root: Path, seed: int, num_db: int, num_query: int,
                     scale: float = 1.0, *, hloc: bool = True) -> Path:
    """Write ``root`` = ``{out}/{scene}`` in the 7-Scenes layout (see the module docstring), and
    with ``hloc`` hloc's model, query list and rendered depth in ``{out}``."""
    w, h = int(round(SEVENSCENES_SIZE[0] * scale)), int(round(SEVENSCENES_SIZE[1] * scale))
    f = SEVENSCENES_FOCAL * scale
    cam = (w, h, f, f, w / 2, h / 2)
    sensor = {kind: _sensor(spec.difficulty, kind, scale) for kind in ("db", "query")}
    n_train_seq = 2 if num_db >= 2 else 1
    n_test_seq = 2 if num_query >= 2 else 1
    split = {"train": [], "test": []}
    frames: dict[str, list[tuple[str, np.ndarray]]] = {"train": [], "test": []}  # hloc's files
    seq_id = 0
    for kind, split_name, nseq, total in (("db", "train", n_train_seq, num_db),
                                          ("query", "test", n_test_seq, num_query)):
        counts = [total // nseq + (1 if i < total % nseq else 0) for i in range(nseq)]
        for k, n in enumerate(counts):
            seq_id += 1
            split[split_name].append(seq_id)
            seq_dir = root / f"seq-{seq_id:02d}"
            seq_dir.mkdir(parents=True, exist_ok=True)
            for i, T in enumerate(spec.paths(kind, k, n)):
                rng = _frame_rng(seed, spec.name, seq_id, i)
                view = render.render_view(spec.scene, T, *cam)
                stem = seq_dir / f"frame-{i:06d}"
                rgb = photometric(view.rgb, rng, blur_sigma=0.6 * max(scale, 0.5), **sensor[kind])
                cv2.imwrite(f"{stem}.color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                cv2.imwrite(f"{stem}.depth.png", depth_to_png16(view.depth, rng, MAX_DEPTH[spec.name]))
                Path(f"{stem}.pose.txt").write_text(format_pose_7scenes(T))
                name = f"seq-{seq_id:02d}/frame-{i:06d}.color.png"
                frames[split_name].append((name, T))
                if hloc and split_name == "train":
                    write_rendered_depth(sevenscenes.rendered_depth_path(hloc_depth_dir(root.parent, spec.name), name),
                                         view.depth)
    (root / "TrainSplit.txt").write_text("".join(f"sequence{i}\n" for i in split["train"]))
    (root / "TestSplit.txt").write_text("".join(f"sequence{i}\n" for i in split["test"]))
    if hloc:
        model = hloc_model_dir(root.parent, spec.name)
        write_colmap_model(model, cam, frames["train"] + frames["test"])
        colmap_points.add_depth_points(model, [name for name, _ in frames["train"]], lambda name: sevenscenes.read_depth(
            name, depth_root=hloc_depth_dir(root.parent, spec.name)))  # tracks over the database frames
        (model / "list_test.txt").write_text("".join(f"{name}\n" for name, _ in frames["test"]))
    _write_json(root / "synthetic.json", {
        "layout": "7scenes", "scene": spec.name, "seed": seed, "num_db": num_db, "num_query": num_query,
        "difficulty": spec.difficulty.to_dict(),
        **({"textures": spec.textures} if spec.textures else {}),
        "camera": {"model": "PINHOLE", "width": w, "height": h, "params": [f, f, w / 2, h / 2]},
        "depth": "uint16 mm z-depth registered to colour; 0 = invalid, 65535 = beyond max_depth",
        "max_depth": MAX_DEPTH[spec.name],
        "pose": "pose.txt holds world_from_cam (camera-to-world), metres, OpenCV camera axes",
    })
    return root


def _random_rotation_z(rng: np.random.Generator) -> np.ndarray:
    """4x4 rotation of a scan frame: a random angle about z and a small tilt."""
    a = rng.uniform(-np.pi, np.pi)
    tilt = rng.normal(0, 0.01, 2)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Rx = cv2.Rodrigues(np.array([tilt[0], tilt[1], 0.0]))[0]
    P = np.eye(4)
    P[:3, :3] = Rz @ Rx
    return P


def format_inloc_transformation(P_before: np.ndarray, P_after: np.ndarray, scan_name: str) -> str:
    """The InLoc alignment text file: a header line, the 4x4 P_before_GICP, a blank line, a header
    line and the 4x4 P_after_GICP on lines 8-11 (space-separated)."""
    def rows(P):
        return "".join(" ".join(f"{x:.10f}" for x in r) + "\n" for r in P)
    return f"{scan_name} P_before_GICP\n" + rows(P_before) + "\n" + "P_after_GICP\n" + rows(P_after)


def _savemat(path: Path, data: dict) -> None:
    """scipy.io.savemat (MATLAB 5, compressed) with a fixed header text: scipy writes the
    creation time into the 116-byte header, which would make repeated runs differ."""
    scipy.io.savemat(path, data, do_compression=True)
    text = b"MATLAB 5.0 MAT-file, written by gluestick_loc.datasets.synthetic"
    with open(path, "r+b") as f:
        f.write(text.ljust(116, b" "))


def _scan_from_cutout(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Cutout camera pose in the scan frame (z up): forward (cos yaw, sin yaw, 0) tilted by pitch."""
    a, p = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    fwd = np.array([np.cos(a) * np.cos(p), np.sin(a) * np.cos(p), np.sin(p)])
    return look_at(np.zeros(3), fwd)


def generate_inloc(spec: SceneSpec, root: Path, seed: int, num_db: int, num_query: int,
                   scale: float = 1.0, yaw_step: int = 30, pitches: Sequence[int] = (0,)) -> Path:
    """Write ``root`` = ``{out}`` in the InLoc layout (see the module docstring). Every scan gets
    the cutouts of yaws ``0, yaw_step, ...`` at each of ``pitches`` (degrees; the real InLoc uses
    yaw step 30 at pitches -30, 0, 30); as many scans as ``num_db`` needs."""
    floor = {"room": "DUC1", "stairs": "DUC2"}[spec.name]
    bldg = "DUC"
    views = [(yaw, int(p)) for p in pitches for yaw in range(0, 360, int(yaw_step))]
    sensor = {kind: _sensor(spec.difficulty, kind, scale) for kind in ("db", "query")}
    num_scans = max(1, -(-num_db // len(views)))
    cw, ch = int(round(CUTOUT_SIZE_INLOC[0] * scale)), int(round(CUTOUT_SIZE_INLOC[1] * scale))
    cut_cam = inloc.cutout_camera(cw, ch)
    cfx, cfy, ccx, ccy = cut_cam["params"]
    layout_rng = np.random.default_rng([seed, 31])
    written = 0
    for s, pos in enumerate(spec.scan_positions(num_scans)):
        scan = f"{s:03d}"
        # The scanner centre is the scan-frame origin, so world = P @ scan maps 0 to `pos`.
        P_after = _random_rotation_z(layout_rng)
        P_after[:3, 3] = pos
        P_before = P_after.copy()
        P_before[:3, 3] += layout_rng.normal(0, 0.05, 3)
        tdir = root / "database" / "alignments" / floor / "transformations"
        tdir.mkdir(parents=True, exist_ok=True)
        (tdir / f"{bldg}_trans_{scan}.txt").write_text(
            format_inloc_transformation(P_before, P_after, f"{bldg}_scan_{scan}.ptx"))
        cdir = root / "database" / "cutouts" / floor / scan
        cdir.mkdir(parents=True, exist_ok=True)
        scan_from_world = np.linalg.inv(P_after)
        for yaw, pitch in views:
            if written >= num_db:
                break
            T = P_after @ _scan_from_cutout(yaw, pitch)  # world_from_cam
            view = render.render_view(spec.scene, T, cw, ch, cfx, cfy, ccx, ccy)
            rng = _frame_rng(seed, spec.name, 1000 + s, yaw) if pitch == 0 else \
                _frame_rng(seed, spec.name, 1000 + s, yaw, 1000 + pitch)
            name = f"{bldg}_cutout_{scan}_{yaw}_{pitch}.jpg"
            rgb = photometric(view.rgb, rng, blur_sigma=0.5 * max(scale, 0.5), **sensor["db"])
            cv2.imwrite(str(cdir / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, 92])
            pts = view.points.reshape(-1, 3)
            xyz = pts @ scan_from_world[:3, :3].T + scan_from_world[:3, 3]
            xyz = xyz.reshape(ch, cw, 3).astype(np.float32)
            holes = _random_blobs(rng, ch, cw, int(rng.integers(2, 5))) | (view.depth > 15.0)
            xyz[holes] = np.nan
            _savemat(cdir / f"{name}.mat", {"XYZcut": xyz})
            written += 1

    qw, qh = int(round(QUERY_SIZE_INLOC[0] * scale)), int(round(QUERY_SIZE_INLOC[1] * scale))
    q_cam = inloc.query_camera(qw, qh)
    qf, qcx, qcy = q_cam["params"]
    qdir = root / "query" / "iphone7"
    qdir.mkdir(parents=True, exist_ok=True)
    n_seq = 2 if num_query >= 2 else 1
    counts = [num_query // n_seq + (1 if i < num_query % n_seq else 0) for i in range(n_seq)]
    gt = {}
    idx = 0
    for k, n in enumerate(counts):
        for T in spec.paths("query", k, n):
            name = f"IMG_{801 + idx:04d}.JPG"
            view = render.render_view(spec.scene, T, qw, qh, qf, qf, qcx, qcy)
            rgb = photometric(view.rgb, _frame_rng(seed, spec.name, 5000, idx), blur_sigma=0.7 * max(scale, 0.5),
                              **sensor["query"])
            cv2.imwrite(str(qdir / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
            gt[name] = np.linalg.inv(T)  # cam_from_world
            idx += 1
    inloc.write_poses(root / inloc.GT_POSES_FILE, gt)
    _write_json(root / "synthetic.json", {
        "layout": "inloc", "scene": spec.name, "seed": seed, "num_db": num_db, "num_query": num_query,
        "difficulty": spec.difficulty.to_dict(),
        **({"textures": spec.textures} if spec.textures else {}),
        "floor": floor, "cutout_camera": cut_cam, "query_camera": q_cam,
        "query_poses": "query_poses_gt.txt: name qw qx qy qz tx ty tz, world-to-camera",
        "cutouts": f"yaw 0..359 step {int(yaw_step)}, pitch {', '.join(map(str, pitches))}; XYZcut in the scan frame, "
                   "world = P_after_GICP @ scan",
    })
    return root


def finished_metadata(root: str | Path) -> dict | None:
    """The ``synthetic.json`` of a dataset root whose generation finished; None when there is
    none, the generation was stopped (INCOMPLETE) or the file cannot be parsed (cut short)."""
    root = Path(root)
    path = root / "synthetic.json"
    if (root / INCOMPLETE).exists() or not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError):
        return None
    return meta if isinstance(meta, dict) else None


def read_metadata(root: str | Path) -> dict:
    """The ``synthetic.json`` of a generated dataset root (cameras, seed, counts)."""
    path = Path(root) / "synthetic.json"
    if not path.is_file():
        raise FileNotFoundError(f"No synthetic dataset metadata: {path}")
    return json.loads(path.read_text())


def generate(layout: str, scene: str, out_dir: str | Path, seed: int = 0, num_db: int | None = None,
             num_query: int = 20, *, scale: float = 1.0, cutout_yaw_step: int = 30,
             cutout_pitches: Sequence[int] = (0,), hloc: bool = True, preset: str | None = None,
             difficulty: Mapping[str, Any] | None = None, textures: str | Path | None = None) -> Path:
    """Generate one synthetic dataset and return its root.

    Args:
        layout: "7scenes" (root ``{out_dir}/{scene}``) or "inloc" (root ``{out_dir}``).
        scene: "room" or "stairs".
        num_db: database frames (7-Scenes: split over 2 training sequences) or cutouts (InLoc:
            12 per scan position); None: the preset's (40; ``hard``: 24 frames, 36 cutouts).
        num_query: query frames (7-Scenes: split over 2 test sequences) or query images (InLoc).
        scale: image size factor (1.0 = 640x480 7-Scenes frames); intrinsics scale with it.
            Small values make miniature datasets for tests.
        cutout_yaw_step, cutout_pitches: InLoc only, the cutouts of each scan (degrees); the
            default 30 / (0,) gives 12 per scan, InLoc's own 30 / (-30, 0, 30) gives 36.
        hloc: 7-Scenes layout only: also write hloc's COLMAP model, ``list_test.txt`` and
            rendered depth in ``out_dir`` (see the module docstring).
        preset: a difficulty preset of :data:`gluestick_loc.datasets.difficulty.PRESETS`
            ("default" | "hard"; None: "default").
        difficulty: keys of :class:`~gluestick_loc.datasets.difficulty.Difficulty` over the preset's.
        textures: a folder of real images (a corpus folder) for every surface's texture; None:
            the procedural textures (see :mod:`gluestick_loc.datasets.textures`).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"Unknown layout {layout!r}; choose from {LAYOUTS}")
    diff = difficulty_mod.resolve(preset, difficulty)
    num_db = difficulty_mod.PRESETS[preset or "default"][1][layout] if num_db is None else num_db
    if num_db < 1 or num_query < 1:
        raise ValueError(f"num_db and num_query must be >= 1, got {num_db}, {num_query}")
    spec = build_scene(scene, seed, diff, textures)
    out_dir = Path(out_dir)
    root = out_dir / scene if layout == "7scenes" else out_dir
    if root.is_dir() and any(root.iterdir()):
        if not ((root / "synthetic.json").is_file() or (root / INCOMPLETE).exists()):
            raise FileExistsError(f"{root} is not empty and holds no generated dataset (no synthetic.json): "
                                  f"choose another folder")
        # an earlier generation (other settings, or unfinished): its extra frames would stay
        logger.info("Removing the dataset generated earlier in %s", root)
        shutil.rmtree(root)
    # Marked unfinished until the last file is written: a run stopped half-way leaves a folder
    # that ensure_dataset regenerates instead of trusting (see INCOMPLETE).
    root.mkdir(parents=True, exist_ok=True)
    (root / INCOMPLETE).write_text("generation started, not finished\n")
    if layout == "7scenes":
        generate_7scenes(spec, root, seed, num_db, num_query, scale, hloc=hloc)
    else:
        generate_inloc(spec, root, seed, num_db, num_query, scale, cutout_yaw_step, tuple(cutout_pitches))
    (root / INCOMPLETE).unlink()
    return root


# A dataset folder holding this file was being generated when its run stopped.
INCOMPLETE = ".generation-incomplete"


@dataclass
class GenerateConf:
    """The keys of a batch entry's ``generate`` section (checked by the batch config's schema);
    null: the default of :func:`generate`."""
    layout: Optional[str] = None  # 7scenes | inloc; null: the layout of the entry's type
    scenes: Optional[List[str]] = None  # room | stairs
    scene: Optional[str] = None  # one scene (when ``scenes`` is not given; default room)
    seed: Optional[int] = None
    num_db: Optional[int] = None
    num_query: Optional[int] = None
    scale: Optional[float] = None
    preset: Optional[str] = None  # difficulty preset: default | hard
    difficulty: Optional[Dict[str, Any]] = None  # Difficulty keys over the preset's
    textures: Optional[str] = None  # folder of real-image textures (a corpus folder); null: procedural


def ensure_dataset(path: str | Path, dataset_type: str, generate_conf: Mapping[str, Any] | None = None,
                   name: str = "") -> Path:
    """The dataset root ``path`` of a batch entry, its synthetic scenes generated first when
    ``generate_conf`` is given and they are absent.

    ``dataset_type``: "sevenscenes" | "inloc" (the default ``layout``); ``generate_conf``: the keys
    of :class:`GenerateConf`. A 7-Scenes scene already at ``path/<scene>`` (an InLoc dataset at
    ``path``) is kept as it is, unless a stopped generation left it unfinished (it holds
    ``INCOMPLETE``): that one is removed and generated again. Raises FileNotFoundError when
    ``path`` does not exist.
    """
    path = Path(path)
    if generate_conf:
        gen = dict(generate_conf)
        layout = gen.get("layout") or ("7scenes" if dataset_type == "sevenscenes" else "inloc")
        scenes = list(gen.get("scenes") or [gen.get("scene") or "room"])
        kw = {k: gen[k] for k in ("seed", "num_db", "num_query", "scale", "preset", "difficulty", "textures")
              if gen.get(k) is not None}
        for scene in scenes:
            target = path / scene if layout == "7scenes" else path
            if (target / INCOMPLETE).exists():  # generate() replaces it
                logger.warning("%s was left half-generated by a stopped run: generating it again", target)
                generate(layout, scene, path, **kw)
            elif not target.exists():
                logger.info("Generating synthetic %s scene %s in %s", layout, scene, target)
                generate(layout, scene, path, **kw)
    if not path.exists():
        raise FileNotFoundError(f"Dataset {name} not found: {path}")
    return path


@cli_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layout", choices=LAYOUTS, required=True)
    parser.add_argument("--scene", choices=SCENES, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-db", type=int, default=None, help="database frames (default: the preset's, 40 / hard 24)")
    parser.add_argument("--num-query", type=int, default=20)
    parser.add_argument("--scale", type=float, default=1.0, help="image size factor")
    parser.add_argument("--cutout-yaw-step", type=int, default=30, help="InLoc: degrees between cutout yaws")
    parser.add_argument("--cutout-pitches", type=int, nargs="+", default=[0], help="InLoc: cutout pitches (degrees)")
    parser.add_argument("--preset", choices=sorted(difficulty_mod.PRESETS), default="default",
                        help="difficulty: hard = motion-blurred database, darker noisier queries beside its "
                             "trajectory, weak repeated textures, 24 database frames (InLoc: 36 cutouts)")
    parser.add_argument("--difficulty", nargs="*", default=[], metavar="KEY=VALUE",
                        help="Difficulty keys over the preset's, e.g. query_exposure=0.4 db_motion_blur=9")
    parser.add_argument("--textures", type=Path, default=None,
                        help="folder of real images (a corpus folder) to texture walls, floors and objects with "
                             "(default: procedural textures)")
    parser.add_argument("--no-hloc", dest="hloc", action="store_false",
                        help="7-Scenes: skip hloc's COLMAP model, list_test.txt and rendered depth")
    args = parser.parse_args(argv)
    start = time.time()
    root = generate(args.layout, args.scene, args.out, args.seed, args.num_db, args.num_query,
                    scale=args.scale, cutout_yaw_step=args.cutout_yaw_step, cutout_pitches=args.cutout_pitches,
                    hloc=args.hloc, preset=args.preset, difficulty=difficulty_mod.parse_overrides(args.difficulty),
                    textures=args.textures)
    print(f"Wrote {args.layout} scene {args.scene!r} to {root} in {time.time() - start:.1f} s")


if __name__ == "__main__":
    main()
