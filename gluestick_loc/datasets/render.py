"""A small vectorised ray-caster for scenes made of textured planar quads.

Geometry: every primitive is a parallelogram ``p0 + u * e1 + v * e2`` with ``u, v`` in [0, 1]
(rectangles when ``e1 ⟂ e2``). Each quad carries a material (a procedural texture with a mip
pyramid) and a texture repeat count along ``u`` and ``v`` (tiling materials repeat, posters are
stretched once over the quad).

Cameras: OpenCV axes (x right, y down, z forward) and COLMAP pixel convention: the centre of the
pixel in column ``i`` and row ``j`` is at ``(i + 0.5, j + 0.5)``, so its ray in camera coordinates
is ``((i + 0.5 - cx) / fx, (j + 0.5 - cy) / fy, 1)``. Poses passed here are ``world_from_cam``
4x4 matrices (camera-to-world, x_world = R @ x_cam + t).

Everything is vectorised over pixels and quads with numpy; a 640x480 frame of ~150 quads takes
a fraction of a second on one core.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import functools

import cv2
import numpy as np

NEAR = 1e-3  # metres along the ray; hits closer than this are ignored


# ----------------------------------------------------------------------------- materials


@dataclass
class Material:
    """A texture with its mip pyramid.

    Attributes:
        pyramid: list of float32 (H_l, W_l, 3) albedo images in [0, 1], level 0 full size,
            each next level half the size of the previous.
        tile: whether texture coordinates wrap (tiling patterns) or clamp (posters).
    """

    pyramid: list[np.ndarray]
    tile: bool

    @staticmethod
    def from_image(image: np.ndarray, tile: bool) -> "Material":
        """Build the pyramid from a (H, W, 3) float or uint8 image by 2x2 area averaging."""
        img = np.asarray(image)
        if img.dtype == np.uint8:
            img = img.astype(np.float32) / 255.0
        img = np.ascontiguousarray(img, dtype=np.float32)
        pyramid = [img]
        while min(pyramid[-1].shape[:2]) >= 4:
            pyramid.append(cv2.resize(pyramid[-1], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
        return Material(pyramid, tile)


def _sample_bilinear(tex: np.ndarray, x: np.ndarray, y: np.ndarray, tile: bool) -> np.ndarray:
    """Bilinear lookup of (H, W, 3) ``tex`` at texel coordinates (x, y), texel centres at +0.5."""
    h, w = tex.shape[:2]
    x = x - 0.5
    y = y - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    if tile:
        xa, xb = x0 % w, (x0 + 1) % w
        ya, yb = (y0 % h) * w, ((y0 + 1) % h) * w
    else:
        xa, xb = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
        ya, yb = np.clip(y0, 0, h - 1) * w, np.clip(y0 + 1, 0, h - 1) * w
    flat = tex.reshape(-1, 3)
    top = flat.take(ya + xa, axis=0) * (1 - fx) + flat.take(ya + xb, axis=0) * fx
    bot = flat.take(yb + xa, axis=0) * (1 - fx) + flat.take(yb + xb, axis=0) * fx
    return top * (1 - fy) + bot * fy


# ----------------------------------------------------------------------------- scene


@dataclass
class Scene:
    """Quads, materials and lights.

    Attributes:
        p0, e1, e2: float64 (Q, 3) quad corner and edge vectors in world coordinates (metres).
        material: int64 (Q,) index into ``materials``.
        repeat: float64 (Q, 2) texture repeats along u and v.
        materials: list of Material.
        lights: float64 (K, 3) point light positions; ``ambient`` and ``light_gain`` set the
            shading ``ambient + light_gain * sum_k max(0, n.l_k) / (1 + (r_k / light_range)^2)``.
    """

    p0: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    e1: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    e2: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    material: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    repeat: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    materials: list[Material] = field(default_factory=list)
    lights: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ambient: float = 0.45
    light_gain: float = 0.6
    light_range: float = 4.0

    @property
    def num_quads(self) -> int:
        return len(self.p0)

    def add_material(self, material: Material) -> int:
        self.materials.append(material)
        return len(self.materials) - 1

    def add_quad(self, p0, e1, e2, material: int, texels_per_metre: float | None = None) -> None:
        """Add the parallelogram ``p0 + u e1 + v e2``.

        With ``texels_per_metre`` the (tiling) texture repeats at that density; without it the
        texture is stretched once over the quad.
        """
        p0, e1, e2 = (np.asarray(a, np.float64).reshape(1, 3) for a in (p0, e1, e2))
        if texels_per_metre is None:
            rep = np.ones((1, 2))
        else:
            th, tw = self.materials[material].pyramid[0].shape[:2]
            rep = np.array([[np.linalg.norm(e1) * texels_per_metre / tw,
                             np.linalg.norm(e2) * texels_per_metre / th]])
        self.p0 = np.concatenate([self.p0, p0])
        self.e1 = np.concatenate([self.e1, e1])
        self.e2 = np.concatenate([self.e2, e2])
        self.material = np.concatenate([self.material, [material]]).astype(np.int64)
        self.repeat = np.concatenate([self.repeat, rep])

    def add_box(self, lo, hi, material: int, texels_per_metre: float | None = None,
                skip_bottom: bool = True) -> None:
        """Axis-aligned box [lo, hi] as its 6 (or 5, without the bottom) faces."""
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        dx, dy, dz = hi - lo
        X, Y, Z = np.array([dx, 0, 0]), np.array([0, dy, 0]), np.array([0, 0, dz])
        faces = [
            (lo, X, Z), (lo + Y, X, Z),  # y = lo, y = hi
            (lo, Y, Z), (lo + X, Y, Z),  # x = lo, x = hi
            (lo + Z, X, Y),  # top
        ]
        if not skip_bottom:
            faces.append((lo, X, Y))
        for p, a, b in faces:
            self.add_quad(p, a, b, material, texels_per_metre)

    def add_oriented_box(self, start, end, width: float, height: float, material: int,
                         up=(0.0, 0.0, 1.0)) -> None:
        """A beam of cross-section ``width x height`` along the segment start -> end (4 sides)."""
        start = np.asarray(start, np.float64)
        end = np.asarray(end, np.float64)
        axis = end - start
        side = np.cross(axis, up)
        side = side / np.linalg.norm(side) * width
        upv = np.cross(side, axis)
        upv = upv / np.linalg.norm(upv) * height
        p = start - side / 2 - upv / 2
        for q0, a, b in [(p, axis, side), (p + upv, axis, side), (p, axis, upv), (p + side, axis, upv)]:
            self.add_quad(q0, a, b, material)


# ----------------------------------------------------------------------------- ray casting


def _ray_terms(scene: Scene, origin: np.ndarray):
    """Per-quad terms for rays from ``origin``: hit parameter and quad coordinates are
    ``t = num / (d . n)``, ``u = au + t (d . bu)``, ``v = av + t (d . bv)``."""
    n = np.cross(scene.e1, scene.e2)  # (Q, 3)
    nn = np.einsum("qi,qi->q", n, n)
    w = origin[None] - scene.p0  # (Q, 3)
    # Plane: (w + t d) . n = 0. Quad coordinates from the triple products
    # u = ((w + t d) x e2) . n / |n|^2 and v = (e1 x (w + t d)) . n / |n|^2, both linear in t.
    num = -np.einsum("qi,qi->q", w, n)
    au = np.einsum("qi,qi->q", np.cross(w, scene.e2), n) / nn
    bu = np.cross(scene.e2, n) / nn[:, None]
    av = np.einsum("qi,qi->q", np.cross(scene.e1, w), n) / nn
    bv = np.cross(n, scene.e1) / nn[:, None]
    return n, num, au, bu, av, bv


def _cast(terms, dirs: np.ndarray, quads: np.ndarray):
    """Nearest hit of ``dirs`` (P, 3) among the quad indices ``quads``; see :func:`raycast`."""
    n, num, au, bu, av, bv = (a[quads] for a in terms)
    P = len(dirs)
    if len(quads) == 0:
        return np.full(P, np.inf), np.full(P, -1, np.int64), np.zeros(P), np.zeros(P)
    den = dirs @ n.T  # (P, Q)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num[None] / den
    u = au[None] + t * (dirs @ bu.T)
    v = av[None] + t * (dirs @ bv.T)
    valid = (t > NEAR) & (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
    t = np.where(valid, t, np.inf)
    idx = np.argmin(t, axis=1)
    rows = np.arange(P)
    tmin = t[rows, idx]
    hit = np.isfinite(tmin)
    return (tmin, np.where(hit, quads[idx], -1), np.where(hit, u[rows, idx], 0.0),
            np.where(hit, v[rows, idx], 0.0))


def raycast(scene: Scene, origin: np.ndarray, dirs: np.ndarray, chunk: int = 8192):
    """Nearest positive hit of rays ``origin + t * dirs`` with all quads (brute force).

    Args:
        origin: (3,) common ray origin (camera centre) in world coordinates.
        dirs: (P, 3) ray directions, not necessarily unit length.
    Returns:
        t: float64 (P,) ray parameter of the hit (distance = t * |dir|), inf where no hit.
        quad: int64 (P,) index of the hit quad, -1 where no hit.
        u, v: float64 (P,) quad coordinates of the hit in [0, 1].
    """
    origin = np.asarray(origin, np.float64).reshape(3)
    dirs = np.asarray(dirs, np.float64).reshape(-1, 3)
    terms = _ray_terms(scene, origin)
    quads = np.arange(scene.num_quads)
    outs = [_cast(terms, dirs[s:s + chunk], quads) for s in range(0, len(dirs), chunk)]
    if not outs:
        return np.zeros(0), np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
    return tuple(np.concatenate(o) for o in zip(*outs))


def _tile_candidates(scene: Scene, world_from_cam: np.ndarray, corners_cam: np.ndarray) -> np.ndarray:
    """(T, Q) bool: quads that may be seen through each tile.

    ``corners_cam`` (T, 4, 3) are the camera-frame rays through each tile's corners, in order
    around the tile. A quad is culled when all its corners lie outside one side plane of the
    tile's frustum (planes through the camera centre; the quad is convex, so this is exact
    culling, never a false rejection).
    """
    R, c = world_from_cam[:3, :3], world_from_cam[:3, 3]
    qc = np.stack([scene.p0, scene.p0 + scene.e1, scene.p0 + scene.e1 + scene.e2, scene.p0 + scene.e2], 1)
    qc = (qc - c) @ R  # (Q, 4, 3) camera frame
    planes = np.cross(corners_cam, np.roll(corners_cam, -1, axis=1))  # (T, 4, 3) inward normals
    side = np.einsum("tpi,qki->tpqk", planes, qc)  # (T, 4 planes, Q, 4 corners)
    outside = np.all(side < 0, axis=3).any(axis=1)
    behind = np.all(qc[..., 2] <= NEAR, axis=1)
    return ~outside & ~behind[None]


def raycast_view(scene: Scene, world_from_cam: np.ndarray, width: int, height: int,
                 fx: float, fy: float, cx: float, cy: float, tile: int = 32):
    """:func:`raycast` for all pixel-centre rays of a pinhole view, with per-tile frustum culling.

    Returns (t, quad, u, v), each (H, W); with z = 1 camera rays, ``t`` is the z-depth.
    """
    T = np.asarray(world_from_cam, np.float64)
    R, c = T[:3, :3], T[:3, 3]
    terms = _ray_terms(scene, c)
    ty, tx = -(-height // tile), -(-width // tile)
    # Tile corners in pixels (a margin of one pixel keeps culling conservative).
    x0 = np.arange(tx) * tile - 1.0
    y0 = np.arange(ty) * tile - 1.0
    X0, Y0 = np.meshgrid(x0, y0)
    X1, Y1 = X0 + tile + 2, Y0 + tile + 2
    px = np.stack([X0, X1, X1, X0], -1).reshape(-1, 4)
    py = np.stack([Y0, Y0, Y1, Y1], -1).reshape(-1, 4)
    corners = np.stack([(px - cx) / fx, (py - cy) / fy, np.ones_like(px)], -1)
    cand = _tile_candidates(scene, T, corners)
    t_img = np.full((height, width), np.inf)
    q_img = np.full((height, width), -1, np.int64)
    u_img = np.zeros((height, width))
    v_img = np.zeros((height, width))
    for k in range(len(cand)):
        i, j = divmod(k, tx)
        r0, r1 = i * tile, min((i + 1) * tile, height)
        c0, c1 = j * tile, min((j + 1) * tile, width)
        jj, ii = np.meshgrid(np.arange(c0, c1) + 0.5, np.arange(r0, r1) + 0.5)
        rays = np.stack([(jj - cx) / fx, (ii - cy) / fy, np.ones_like(jj)], -1).reshape(-1, 3)
        t, q, u, v = _cast(terms, rays @ R.T, np.nonzero(cand[k])[0])
        shape = (r1 - r0, c1 - c0)
        t_img[r0:r1, c0:c1] = t.reshape(shape)
        q_img[r0:r1, c0:c1] = q.reshape(shape)
        u_img[r0:r1, c0:c1] = u.reshape(shape)
        v_img[r0:r1, c0:c1] = v.reshape(shape)
    return t_img, q_img, u_img, v_img


@functools.lru_cache(maxsize=8)
def pixel_rays(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(H*W, 3) camera-frame rays with z = 1 through the pixel centres, row-major order.

    Cached; the returned array is read-only.
    """
    i, j = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.stack([(i - cx) / fx, (j - cy) / fy, np.ones_like(i)], -1).reshape(-1, 3)
    rays.flags.writeable = False
    return rays


@dataclass
class Render:
    """Output of :func:`render_view`.

    Attributes:
        rgb: float32 (H, W, 3) linear colour in [0, 1] before any camera effects.
        depth: float64 (H, W) z-depth in the camera frame (metres), inf where no hit.
        points: float64 (H, W, 3) world coordinates of the hits, NaN where no hit.
        quad: int64 (H, W) hit quad index, -1 where no hit.
    """

    rgb: np.ndarray
    depth: np.ndarray
    points: np.ndarray
    quad: np.ndarray


def render_view(scene: Scene, world_from_cam: np.ndarray, width: int, height: int,
                fx: float, fy: float, cx: float, cy: float) -> Render:
    """Ray-cast one pinhole view (COLMAP pixel convention, see the module docstring)."""
    T = np.asarray(world_from_cam, np.float64)
    R, c = T[:3, :3], T[:3, 3]
    # Camera z = 1, so t is the z-depth. (einsum: a BLAS call for a 3x3 product is slower.)
    dirs = np.einsum("pi,ji->pj", pixel_rays(width, height, fx, fy, cx, cy), R)
    t, q, u, v = (a.reshape(-1) for a in raycast_view(scene, T, width, height, fx, fy, cx, cy))
    hit = np.flatnonzero(q >= 0)
    points = np.full((len(t), 3), np.nan)
    points[hit] = c + t[hit, None] * dirs[hit]
    rgb = np.zeros((len(t), 3), np.float32)
    if len(hit) == len(t):  # closed scenes: every ray hits, skip the gathers
        rgb = _shade(scene, dirs, t, q, u, v, points, fx)
    elif len(hit):
        rgb[hit] = _shade(scene, dirs[hit], t[hit], q[hit], u[hit], v[hit], points[hit], fx)
    return Render(rgb.reshape(height, width, 3), t.reshape(height, width),
                  points.reshape(height, width, 3), q.reshape(height, width))


def _groups(keys: np.ndarray):
    """Yield (key, indices) for each distinct value of the int array ``keys`` (one sort)."""
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    bounds = np.flatnonzero(np.diff(sorted_keys)) + 1
    for idx in np.split(order, bounds):
        if len(idx):
            yield int(keys[idx[0]]), idx


def _shade(scene: Scene, dirs, t, q, u, v, points, focal: float) -> np.ndarray:
    """Albedo (mip-mapped texture lookup) times diffuse point-light shading for hit rays."""
    albedo = np.empty((len(t), 3), np.float32)
    n = np.cross(scene.e1, scene.e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    nq = n[q].astype(np.float32)
    d32 = dirs.astype(np.float32)
    dlen = np.sqrt(np.einsum("pi,pi->p", d32, d32))
    ndotd = np.einsum("pi,pi->p", nq, d32)
    # World footprint of one pixel on the surface; the 1/cos stretch is capped so grazing
    # surfaces are not blurred away entirely.
    footprint_m = t.astype(np.float32) * dlen / focal / np.maximum(np.abs(ndotd) / dlen, 0.25)
    len_u = np.linalg.norm(scene.e1, axis=1)
    len_v = np.linalg.norm(scene.e2, axis=1)
    for m, sel in _groups(scene.material[q]):
        mat = scene.materials[m]
        h0, w0 = mat.pyramid[0].shape[:2]
        qs = q[sel]
        tu = u[sel] * scene.repeat[qs, 0] * w0  # level-0 texel coordinates
        tv = v[sel] * scene.repeat[qs, 1] * h0
        density = np.maximum(scene.repeat[qs, 0] * w0 / len_u[qs], scene.repeat[qs, 1] * h0 / len_v[qs])
        fp = footprint_m[sel] * density
        level = np.clip(np.round(np.log2(np.maximum(fp, 1.0))), 0, len(mat.pyramid) - 1).astype(np.int64)
        for lvl, s2 in _groups(level):
            tex = mat.pyramid[lvl]
            sh, sw = tex.shape[:2]
            albedo[sel[s2]] = _sample_bilinear(tex, tu[s2] * (sw / w0), tv[s2] * (sh / h0), mat.tile)

    # Normals facing the camera, then diffuse shading from the point lights.
    nf = nq * -np.sign(ndotd)[:, None]
    p32 = points.astype(np.float32)
    shade = np.full(len(t), scene.ambient, np.float32)
    for light in scene.lights.astype(np.float32):
        lv = light[None] - p32
        r = np.sqrt(np.einsum("pi,pi->p", lv, lv))
        ndotl = np.maximum(np.einsum("pi,pi->p", nf, lv) / np.maximum(r, 1e-6), 0)
        shade += scene.light_gain * ndotl / (1 + (r / scene.light_range) ** 2)
    albedo *= shade[:, None]
    return albedo


# ----------------------------------------------------------------------------- poses


def look_at(center, target, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """world_from_cam 4x4 for a camera at ``center`` looking at ``target`` (OpenCV axes).

    The camera y axis (image down) points as close to ``-up`` as possible; ``roll`` (radians)
    rotates the camera about its optical axis.
    """
    center = np.asarray(center, np.float64)
    z = np.asarray(target, np.float64) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    cr, sr = np.cos(roll), np.sin(roll)
    R = R @ np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = center
    return T


# ----------------------------------------------------------------------------- procedural textures
# All take a numpy Generator and return float32 (H, W, 3) RGB albedo in [0, 1].


def _color(rng: np.random.Generator, lo: float = 0.1, hi: float = 0.95) -> tuple[float, float, float]:
    return tuple(float(x) for x in rng.uniform(lo, hi, 3))


def smooth_noise(rng: np.random.Generator, h: int, w: int, cell: int) -> np.ndarray:
    """(H, W) float32 value noise in about [-1, 1]: a random grid of ``cell``-px cells, bicubic.

    Periodic (tiles without seams) when ``cell`` divides H and W: the grid is interpolated
    from a 3x3 tiling of itself and the centre copy is kept.
    """
    if h % cell == 0 and w % cell == 0:
        gh, gw = h // cell, w // cell
        grid = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
        big = cv2.resize(np.tile(grid, (3, 3)), (3 * w, 3 * h), interpolation=cv2.INTER_CUBIC)
        return np.ascontiguousarray(big[h:2 * h, w:2 * w])
    gh, gw = max(2, h // cell + 2), max(2, w // cell + 2)
    grid = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
    big = cv2.resize(grid, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC)
    return big[:h, :w]


def flat(rng: np.random.Generator, color, h: int = 128, w: int = 128, contrast: float = 0.02) -> np.ndarray:
    """A flat colour with very low-contrast smooth noise (painted walls); tiles seamlessly enough
    at this contrast."""
    n = smooth_noise(rng, h, w, 32) * contrast + smooth_noise(rng, h, w, 8) * contrast * 0.5
    return np.clip(np.asarray(color, np.float32)[None, None] * (1 + n[..., None]), 0, 1)


def noise_texture(rng: np.random.Generator, h: int = 256, w: int = 256, contrast: float = 0.25) -> np.ndarray:
    """Multi-scale coloured noise (plaster, carpet)."""
    base = np.asarray(_color(rng, 0.3, 0.8), np.float32)
    n = sum(smooth_noise(rng, h, w, c) * a for c, a in [(64, 1.0), (16, 0.5), (4, 0.35)])
    tint = np.stack([smooth_noise(rng, h, w, 32) for _ in range(3)], -1) * 0.15
    return np.clip(base * (1 + contrast * n[..., None] + tint), 0, 1)


def bricks(rng: np.random.Generator, h: int = 256, w: int = 256, rows: int = 8, cols: int = 4) -> np.ndarray:
    """Running-bond bricks with light mortar: strong straight edges. Tiles seamlessly."""
    img = np.zeros((h, w, 3), np.float32)
    mortar = np.asarray(_color(rng, 0.7, 0.85), np.float32)
    img[:] = mortar
    base = np.asarray([rng.uniform(0.45, 0.7), rng.uniform(0.2, 0.35), rng.uniform(0.12, 0.25)], np.float32)
    bh, bw = h // rows, w // cols
    gap = max(2, bh // 8)
    for r in range(rows):
        off = (bw // 2) * (r % 2)
        for c in range(-1, cols + 1):
            x0 = c * bw + off
            col = np.clip(base * rng.uniform(0.75, 1.25), 0, 1)
            y0 = r * bh
            xs = np.arange(x0 + gap, x0 + bw) % w
            img[np.ix_(np.arange(y0 + gap, y0 + bh), xs)] = col
    n = smooth_noise(rng, h, w, 8) * 0.08
    return np.clip(img * (1 + n[..., None]), 0, 1)


def tiles(rng: np.random.Generator, n: int = 4, tile_px: int = 64, contrast: float = 1.0) -> np.ndarray:
    """Square floor tiles with dark grout and per-tile colour jitter. Tiles seamlessly."""
    size = n * tile_px
    a = np.asarray(_color(rng, 0.5, 0.9), np.float32)
    b = np.asarray(_color(rng, 0.2, 0.6), np.float32)
    img = np.zeros((size, size, 3), np.float32)
    for i in range(n):
        for j in range(n):
            col = a if (i + j) % 2 == 0 else a * (1 - 0.35 * contrast) + b * 0.35 * contrast
            col = col * rng.uniform(1 - 0.1 * contrast, 1 + 0.1 * contrast)
            img[i * tile_px:(i + 1) * tile_px, j * tile_px:(j + 1) * tile_px] = col
    g = max(2, tile_px // 16)
    grout = np.asarray(_color(rng, 0.15, 0.3), np.float32)
    grout = a * (1 - contrast) + grout * contrast
    for k in range(n):
        img[k * tile_px:k * tile_px + g] = grout
        img[:, k * tile_px:k * tile_px + g] = grout
    img *= 1 + contrast * 0.06 * smooth_noise(rng, size, size, 4)[..., None]
    return np.clip(img, 0, 1)


def wood(rng: np.random.Generator, h: int = 256, w: int = 256) -> np.ndarray:
    """Wood grain: warped sinusoidal stripes along x plus plank seams."""
    base = np.asarray([rng.uniform(0.45, 0.65), rng.uniform(0.3, 0.42), rng.uniform(0.15, 0.25)], np.float32)
    yy = np.arange(h, dtype=np.float32)[:, None] + 12 * smooth_noise(rng, h, w, 64)
    # A whole number of stripes per texture height keeps the grain periodic.
    grain = 0.5 + 0.5 * np.sin(yy * (2 * np.pi * int(rng.integers(12, 25)) / h))
    img = base * (0.8 + 0.3 * grain[..., None])
    plank = h // 4
    for k in range(4):
        img[k * plank:k * plank + 2] *= 0.5
    return np.clip(img, 0, 1)


def poster(rng: np.random.Generator, h: int = 384, w: int = 288) -> np.ndarray:
    """A poster: coloured background, random rectangles, circles, lines and rows of text-like blobs."""
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = np.asarray(_color(rng, 0.5, 1.0)) * 255
    for _ in range(int(rng.integers(3, 7))):
        x0, y0 = int(rng.integers(0, w - 20)), int(rng.integers(0, h - 20))
        x1, y1 = x0 + int(rng.integers(20, w // 2)), y0 + int(rng.integers(20, h // 3))
        cv2.rectangle(img, (x0, y0), (x1, y1), tuple(int(c * 255) for c in _color(rng)), -1)
    for _ in range(int(rng.integers(2, 6))):
        ctr = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(img, ctr, int(rng.integers(8, w // 4)), tuple(int(c * 255) for c in _color(rng)), -1,
                   lineType=cv2.LINE_AA)
    for _ in range(int(rng.integers(2, 5))):
        p = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        q = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.line(img, p, q, tuple(int(c * 255) for c in _color(rng, 0, 0.4)), int(rng.integers(2, 6)),
                 lineType=cv2.LINE_AA)
    # Text-like blobs: rows of dark rounded words.
    ink = tuple(int(c * 255) for c in _color(rng, 0.0, 0.25))
    y = int(rng.integers(h // 2, h - 60))
    while y < h - 12:
        x = 12
        while x < w - 30:
            wl = int(rng.integers(8, 40))
            cv2.rectangle(img, (x, y), (min(x + wl, w - 12), y + 6), ink, -1)
            x += wl + int(rng.integers(5, 10))
        y += int(rng.integers(12, 18))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (245, 245, 245), 6)  # white border
    return img.astype(np.float32) / 255.0


def bookshelf(rng: np.random.Generator, h: int = 256, w: int = 256, shelves: int = 4) -> np.ndarray:
    """Rows of book spines of random width and colour separated by shelf boards."""
    img = np.zeros((h, w, 3), np.float32)
    board = np.asarray(_color(rng, 0.3, 0.5), np.float32)
    img[:] = board
    sh = h // shelves
    for s in range(shelves):
        x = 0
        while x < w:
            bw = int(rng.integers(6, 20))
            top = s * sh + int(rng.integers(6, sh // 3))
            img[top:(s + 1) * sh - 5, x:x + bw - 1] = _color(rng, 0.05, 0.9)
            x += bw
    return img
