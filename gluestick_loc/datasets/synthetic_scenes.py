"""The two synthetic scenes as textured planar quads, and the camera paths through them.

* ``room``: a well textured 6 x 5 x 2.8 m room (posters, brick and plaster walls, tiled floor,
  bookshelf, furniture boxes) where keypoints work well.
* ``stairs``: a 4 x 8 x 5 m stairwell built to be hard for points the way 7-Scenes *Stairs* is:
  large flat-colour walls with only mild shading and faint texture, a flight of identical
  steps, railings, door frames and skirting boards -- many strong straight edges, few corners.

World frame: metres, z up; camera poses are world_from_cam (4, 4) with OpenCV axes.
:mod:`.synthetic` renders them (:mod:`.render`) into the 7-Scenes or InLoc layout.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np

from . import difficulty as difficulty_mod
from . import render
from .difficulty import Difficulty
from .render import Material, Scene, look_at
from .textures import TextureSource

SCENES = ("room", "stairs")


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
