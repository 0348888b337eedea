"""Training pairs for GlueStick: homography pairs (pre-training) and RGB-D pairs (fine-tuning).

Every sample is a pure function of ``(seed, index)``: sample ``i`` of a pool draws its randomness
from ``numpy.random.default_rng([seed, kind_id, i])``, so a pool can be built in any order, in
parallel, or resumed after a crash and still be the same pool.

Homography pairs (paper Sec. 4: "increasing the difficulty of the homographies gradually")
---------------------------------------------------------------------------------------------
Source images are photos (``*.jpg`` / ``*.png`` of a folder, e.g. ``gluestick_loc/assets/train_images``)
or procedurally generated images (:func:`procedural_image`: flat-shaded polygons, bars, grids and
ellipses over a smooth textured background, so that both SIFT corners and LSD segments appear).
Sample ``i`` of ``n`` has difficulty ``d = d_min + (d_max - d_min) * i / (n - 1)``; the trainer's
curriculum draws from a growing prefix of the pool, so the homographies get harder over training.

* random crop: the source is rescaled by a random factor and image 0 is a ``crop_size`` window of it
  at a random position;
* homography (:func:`sample_homography`): rotation up to ``10 + 35 d`` degrees, log-scale up to
  ``0.5 d``, corner jitter up to ``0.15 d`` of the size, translation up to ``0.15 d`` of the size.
  Image 1 is the *rescaled source* warped by ``H @ T_crop``, so it also shows content outside
  image 0 (real partial overlap), black only beyond the source;
* photometric augmentation (:func:`photometric`) on both images, stronger with ``d``.

Coordinates are hloc pixels (pixel centres at integers); ``H`` maps image-0 pixels to image-1
pixels, the convention of ``cv2.warpPerspective`` and :mod:`gluestick_loc.gt`.

Occluded pairs (``occlusion: p``): with probability ``p`` a homography pair gets a random
occluder pasted over 30-65 % of image 1 (a procedural image inside a random convex polygon);
every keypoint and line of image 1 under it, and every feature of image 0 that maps under it, is
UNMATCHED (the occluder hides its partner).

Negative pairs (:func:`negative_pairs`): image 0 of one cached pair and image 1 of another, from
different places (:func:`photo_place`, RGB-D scene, or procedural image); every feature UNMATCHED,
so the dustbins learn to reject whole images. They reuse the features of the other pools (no
extraction).

RGB-D pairs
-----------
Synthetic scenes of :mod:`gluestick_loc.datasets.synthetic` in the 7-Scenes layout (generated on
first use, or read from ``data_dir``), pairs chosen by image overlap with
:func:`gluestick_loc.evaluation.depth_pairs.find_pairs`, GT from :func:`gluestick_loc.gt.point_gt_depth`
and :func:`gluestick_loc.gt.line_gt_depth` with the paper's thresholds.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, List, Mapping, Optional, Sequence

import cv2
import numpy as np
from omegaconf import MISSING

from .. import gt as gtlib

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
KIND_IDS = {"homography": 1, "depth": 2, "negative": 3}
POOL_KINDS = ("homography", "depth", "negative")


# ----------------------------------------------------------------------------------------------
# Pool settings: the keys of each kind of pool and their defaults (``???``: required). The
# config schema of ``configs/train/*.yaml`` is built from them; a pool keeps only the keys it
# sets (its settings identify its feature cache), the code reads the rest from ``POOL_DEFAULTS``.
# ----------------------------------------------------------------------------------------------


@dataclass
class DepthScene:
    name: str = MISSING  # synthetic scene (room | stairs)
    seed: int = MISSING  # its generator seed
    preset: Optional[str] = None  # difficulty preset (gluestick_loc.datasets.difficulty); null: default
    textures: Optional[str] = None  # folder of real-image textures (a corpus folder); null: the pool's


@dataclass
class HomographyPool:
    kind: str = "homography"
    num_pairs: int = MISSING
    images: Optional[str] = None  # folder of photos; null: procedural images only
    select: Optional[List[int]] = None  # [start, stop) slice of the folder's sorted photos
    max_size: int = 640  # photos downscaled to this longer side
    procedural_fraction: float = 0.3  # share of procedurally generated source images
    occlusion: Optional[float] = 0.0  # share of pairs with an occluder over image 1
    crop_size: List[int] = field(default_factory=lambda: [384, 288])  # (width, height) of image 0
    difficulty: List[float] = field(default_factory=lambda: [0.0, 1.0])  # of the first and last pair
    point_ignore_radius: Optional[float] = 5.0  # px; null: no IGNORE ring around the GT
    seed: Optional[int] = None  # null: the configuration's seed


@dataclass
class DepthPool:
    kind: str = "depth"
    data_dir: str = MISSING
    scenes: List[DepthScene] = MISSING
    generate: bool = True  # generate a missing scene (false: a missing scene is an error)
    num_frames: int = 36
    scale: float = 0.75
    pairs_per_scene: int = 60
    min_overlap: float = 0.1
    max_overlap: float = 0.9
    point_ignore_radius: Optional[float] = 5.0
    textures: Optional[str] = None  # folder of real-image textures for its scenes; null: procedural


@dataclass
class NegativePool:
    kind: str = "negative"
    sources: List[str] = MISSING  # pools of the same section whose images it pairs
    num_pairs: int = MISSING
    seed: Optional[int] = None


POOL_SCHEMAS = {"homography": HomographyPool, "depth": DepthPool, "negative": NegativePool}
# Keys of a pool that depend on its section: the sampling weight of a training pool, and whether
# a validation pool is scored (``score: false``: it only feeds a negative pool).
SECTION_KEYS = {"data": {"weight": 1.0}, "val.pools": {"score": True}}
POOL_DEFAULTS = {kind: dataclasses.asdict(cls()) for kind, cls in POOL_SCHEMAS.items()}
HOMOGRAPHY, DEPTH = POOL_DEFAULTS["homography"], POOL_DEFAULTS["depth"]


class MissingDataError(FileNotFoundError):
    """A data folder named by a training configuration does not exist or holds no usable data."""


class ReservedImageError(ValueError):
    """A training configuration reads an image reserved for evaluation."""


# ----------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------


def list_images(folder: str | Path) -> list[Path]:
    """Sorted image files of ``folder``; a clear error when the folder is missing or empty."""
    from ..config import resolve_path

    folder = resolve_path(folder)  # relative paths of shipped configs also work from an installed wheel
    if not folder.is_dir():
        raise MissingDataError(f"Training image folder not found: {folder} (check the 'images' entry "
                               f"of the training configuration)")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise MissingDataError(f"No {'/'.join(IMAGE_SUFFIXES)} images in training image folder {folder}")
    return paths


def photo_place(path: str | Path) -> str:
    """The place a photo shows, from its name: the name tokens before the first one with a digit
    (``sacre_coeur_02928139_3448003521.jpg`` -> ``sacre_coeur``, ``gluestick_pair_img1.jpg`` ->
    ``gluestick_pair``), or the folder name when the name starts with a digit token. Photos of one
    place are never paired as negatives."""
    path = Path(path)
    tokens = path.stem.split("_")
    prefix = []
    for t in tokens:
        if any(c.isdigit() for c in t):
            break
        prefix.append(t)
    return "_".join(prefix) or path.parent.name


def pool_photos(pool: Mapping[str, Any]) -> list[Path]:
    """The photo files of a homography pool (``images`` folder, ``select`` [start, stop) slice)."""
    if not pool.get("images"):
        return []
    paths = list_images(pool["images"])
    select = pool.get("select")
    if select is not None:
        paths = paths[int(select[0]):int(select[1])]
    return paths


def load_photos(folder: str | Path, max_size: int = 640) -> list[np.ndarray]:
    """Grayscale uint8 photos of a folder, downscaled (area) to ``max(H, W) <= max_size``."""
    photos = []
    for p in list_images(folder):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise MissingDataError(f"Could not read training image {p}")
        s = max_size / max(img.shape)
        if s < 1:
            img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
        photos.append(img)
    return photos


def procedural_image(rng: np.random.Generator, size_wh: Sequence[int]) -> np.ndarray:
    """A (H, W) uint8 image of random flat shapes over a smooth textured background."""
    w, h = int(size_wh[0]), int(size_wh[1])
    # Background: low-frequency noise (upsampled) plus fine texture, so regions are not flat.
    low = cv2.resize(rng.uniform(0, 255, (max(2, h // 64), max(2, w // 64))).astype(np.float32), (w, h),
                     interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), rng.uniform(0.8, 2.5))
    img = 0.6 * low + 0.4 * 128 + fine * rng.uniform(5, 25)
    for _ in range(int(rng.integers(8, 25))):
        colour = float(rng.uniform(0, 255))
        kind = rng.integers(0, 5)
        if kind == 0:  # convex polygon
            c = rng.uniform([0, 0], [w, h])
            r = rng.uniform(0.04, 0.25) * max(w, h)
            ang = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(3, 8))))
            pts = c + r * np.stack([np.cos(ang), np.sin(ang)], 1) * rng.uniform(0.6, 1.0, (len(ang), 1))
            cv2.fillPoly(img, [pts.astype(np.int32)], colour)
        elif kind == 1:  # rotated rectangle
            rect = (tuple(rng.uniform([0, 0], [w, h])), tuple(rng.uniform(0.05, 0.4, 2) * [w, h]),
                    float(rng.uniform(0, 180)))
            cv2.fillPoly(img, [cv2.boxPoints(rect).astype(np.int32)], colour)
        elif kind == 2:  # thick straight bar
            p = rng.uniform([0, 0], [w, h], (2, 2)).astype(np.int32)
            cv2.line(img, tuple(map(int, p[0])), tuple(map(int, p[1])), colour, int(rng.integers(2, 9)))
        elif kind == 3:  # grid / checkerboard patch
            x0, y0 = rng.uniform([0, 0], [0.8 * w, 0.8 * h])
            cell = rng.uniform(8, 30)
            nx, ny = rng.integers(2, 7, 2)
            for i in range(nx):
                for j in range(ny):
                    if (i + j) % 2 == 0:
                        a = (int(x0 + i * cell), int(y0 + j * cell))
                        cv2.rectangle(img, a, (int(a[0] + cell), int(a[1] + cell)), colour, -1)
        else:  # ellipse
            cv2.ellipse(img, tuple(map(int, rng.uniform([0, 0], [w, h]))),
                        tuple(map(int, rng.uniform(0.02, 0.15, 2) * max(w, h))), float(rng.uniform(0, 180)),
                        0, 360, colour, -1)
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.2))
    return np.clip(img, 0, 255).astype(np.uint8)


def photometric(image: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """Brightness, contrast, gamma, blur and noise scaled by ``strength`` in [0, 1]; uint8 in and out."""
    s = float(np.clip(strength, 0.0, 1.0))
    img = image.astype(np.float32)
    img = (img - 127.5) * rng.uniform(1 - 0.4 * s, 1 + 0.4 * s) + 127.5 + rng.uniform(-40, 40) * s
    img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** np.exp(rng.uniform(-0.4, 0.4) * s)
    sigma = rng.uniform(0.0, 1.5 * s)
    if sigma > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img = img + rng.normal(0.0, rng.uniform(0.0, 6.0 * s) + 1e-6, img.shape).astype(np.float32)
    return (np.clip(img, 0, 255) + 0.5).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# Homography pairs
# ----------------------------------------------------------------------------------------------


def sample_homography(rng: np.random.Generator, size_wh: Sequence[int], difficulty: float) -> np.ndarray:
    """H_1_from_0 (3, 3) about the image centre with magnitudes growing with ``difficulty`` (module doc)."""
    d = float(np.clip(difficulty, 0.0, 1.0))
    w, h = float(size_wh[0]), float(size_wh[1])
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    centre = corners.mean(0)
    a = np.deg2rad(rng.uniform(-1, 1) * (10 + 35 * d))
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    s = np.exp(rng.uniform(-0.5, 0.5) * d)
    dst = centre + s * (corners - centre) @ R.T
    dst += rng.uniform(-0.15, 0.15, (4, 2)) * d * np.array([w, h])
    dst += rng.uniform(-0.15, 0.15, 2) * d * np.array([w, h])
    H = cv2.getPerspectiveTransform(corners.astype(np.float32), dst.astype(np.float32)).astype(np.float64)
    return H / H[2, 2]


def homography_pair(source: np.ndarray, rng: np.random.Generator, crop_wh: Sequence[int], difficulty: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image0, image1, H_1_from_0) from one grayscale source (random crop, warp, photometric)."""
    cw, ch = int(crop_wh[0]), int(crop_wh[1])
    sh, sw = source.shape
    # Rescale so that the crop covers 60-100 % of the shorter relative side.
    fit = max(cw / sw, ch / sh)
    scale = fit / rng.uniform(0.6, 1.0)
    src = cv2.resize(source, (max(cw, round(sw * scale)), max(ch, round(sh * scale))), interpolation=cv2.INTER_AREA
                     if scale < 1 else cv2.INTER_LINEAR)
    x0 = int(rng.integers(0, src.shape[1] - cw + 1))
    y0 = int(rng.integers(0, src.shape[0] - ch + 1))
    img0 = src[y0:y0 + ch, x0:x0 + cw]
    H = sample_homography(rng, (cw, ch), difficulty)
    T = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1]])  # source pixels -> image-0 pixels
    img1 = cv2.warpPerspective(src, H @ T, (cw, ch), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    strength = 0.3 + 0.7 * difficulty
    return photometric(img0, rng, strength), photometric(img1, rng, strength), H


def occlude(image: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Paste a procedural occluder over 30-65 % of ``image`` (H, W): (occluded image, bool mask)."""
    h, w = image.shape
    target = rng.uniform(0.3, 0.65) * h * w
    c = rng.uniform([0.2 * w, 0.2 * h], [0.8 * w, 0.8 * h])
    ang = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(4, 9))))
    unit = np.stack([np.cos(ang) * w, np.sin(ang) * h], 1) * rng.uniform(0.7, 1.0, (len(ang), 1))
    mask = np.zeros((h, w), np.uint8)
    for r in np.linspace(0.15, 1.2, 22):  # grow the polygon until it covers the target area
        mask[:] = 0
        cv2.fillPoly(mask, [(c + r * unit).astype(np.int32)], 1)
        if mask.sum() >= target:
            break
    occluder = procedural_image(rng, (w, h))
    out = np.where(mask > 0, occluder, image).astype(np.uint8)
    return out, mask > 0


def homography_sample(index: int, num: int, conf: Mapping[str, Any], photos: Sequence[np.ndarray], seed: int,
                      names: Sequence[str] | None = None) -> dict[str, Any]:
    """Images and homography of sample ``index`` of a pool of ``num`` (deterministic).

    ``names`` are the places of ``photos`` (:func:`photo_place`); the sample's ``source`` is the
    place of its photo or ``procedural<index>``. ``occlusion_mask`` (H, W) bool of image 1, or None.
    """
    rng = np.random.default_rng([seed, KIND_IDS["homography"], index])
    d_min, d_max = conf.get("difficulty", HOMOGRAPHY["difficulty"])
    d = d_min + (d_max - d_min) * (index / max(1, num - 1))
    crop = tuple(conf.get("crop_size", HOMOGRAPHY["crop_size"]))
    if photos and rng.uniform() >= float(conf.get("procedural_fraction", HOMOGRAPHY["procedural_fraction"])):
        k = int(rng.integers(0, len(photos)))
        source, place = photos[k], (names[k] if names is not None else f"photo{k}")
    else:
        pw, ph = int(crop[0] * 1.6), int(crop[1] * 1.6)
        source, place = procedural_image(rng, (pw, ph)), f"procedural{index}"
    img0, img1, H = homography_pair(source, rng, crop, d)
    mask = None
    p_occ = float(conf.get("occlusion", HOMOGRAPHY["occlusion"]) or 0.0)
    if p_occ > 0:  # a separate generator: pools without occlusion keep their samples
        occ_rng = np.random.default_rng([seed, KIND_IDS["homography"], index, 1])
        if occ_rng.uniform() < p_occ:
            img1, mask = occlude(img1, occ_rng)
    return {"image0": img0, "image1": img1, "H": H, "difficulty": d, "source": place, "occlusion_mask": mask}


def homography_labels(f0: Mapping, f1: Mapping, H: np.ndarray, radius: float = 3.0,
                      ignore_radius: float | None = 5.0, occlusion_mask: np.ndarray | None = None
                      ) -> dict[str, np.ndarray]:
    """GT labels of a homography pair (points within ``radius`` px, lines as in Sec. 3.4).

    Unlike :func:`gluestick_loc.gt.point_gt_homography` (IGNORE outside the other image), a
    keypoint that the homography maps outside the other image is UNMATCHED: a plane has no
    occlusion, so it certainly has no partner, and the dustbin must learn that.
    ``occlusion_mask`` (H1, W1) bool: the occluded pixels of image 1 (module docstring).
    """
    size0, size1 = tuple(f0["image_size"]), tuple(f1["image_size"])
    g0, g1 = gtlib.point_gt_homography(f0["keypoints"], f1["keypoints"], H, size1, radius=radius,
                                       image_size0=size0, ignore_radius=ignore_radius)
    if np.all(np.isfinite(H)) and abs(np.linalg.det(H)) > 1e-12:
        _, in0 = gtlib.warp_homography(np.asarray(f0["keypoints"], np.float64), H, size1)
        _, in1 = gtlib.warp_homography(np.asarray(f1["keypoints"], np.float64), np.linalg.inv(H), size0)
        g0[(g0 == gtlib.IGNORE) & ~in0] = gtlib.UNMATCHED
        g1[(g1 == gtlib.IGNORE) & ~in1] = gtlib.UNMATCHED
    lg0, lg1 = gtlib.line_gt_homography(f0["lines"], f1["lines"], H, size0, size1)
    if occlusion_mask is not None:
        under = lambda xy: _under_mask(xy, occlusion_mask)  # noqa: E731
        warped0, _ = gtlib.warp_homography(np.asarray(f0["keypoints"], np.float64), H, size1)
        for labels0, labels1, hidden0, hidden1 in (
                (g0, g1, under(warped0), under(np.asarray(f1["keypoints"], np.float64))),
                (lg0, lg1, _line_hidden(f0["lines"], H, size1, occlusion_mask),
                 _line_hidden(f1["lines"], None, size1, occlusion_mask))):
            _unmatch(labels0, labels1, hidden0, hidden1)
    return {"gt_matches0": g0, "gt_matches1": g1, "gt_line_matches0": lg0, "gt_line_matches1": lg1}


def _under_mask(xy: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N,) bool: points (N, 2) (NaN = none) that fall on True pixels of ``mask`` (H, W)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    ok = np.all(np.isfinite(xy), 1)
    ij = np.zeros((len(xy), 2), np.int64)
    ij[ok] = np.round(xy[ok]).astype(np.int64)
    ok &= (ij[:, 0] >= 0) & (ij[:, 0] < mask.shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < mask.shape[0])
    out = np.zeros(len(xy), bool)
    out[ok] = mask[ij[ok, 1], ij[ok, 0]]
    return out


def _line_hidden(lines: np.ndarray, H: np.ndarray | None, size1, mask: np.ndarray, k: int = 10) -> np.ndarray:
    """(L,) bool: segments (L, 2, 2) with at least half of ``k`` samples under the mask (after ``H``)."""
    lines = np.asarray(lines, np.float64).reshape(-1, 2, 2)
    if not len(lines):
        return np.zeros(0, bool)
    t = np.linspace(0, 1, k)[None, :, None]
    pts = (lines[:, :1] * (1 - t) + lines[:, 1:] * t).reshape(-1, 2)
    if H is not None:
        pts, _ = gtlib.warp_homography(pts, H, size1)
    return _under_mask(pts, mask).reshape(-1, k).sum(1) * 2 >= k


def _unmatch(g0: np.ndarray, g1: np.ndarray, hidden0: np.ndarray, hidden1: np.ndarray) -> None:
    """In place: hidden features (and the partners of hidden features) become UNMATCHED."""
    partner0 = np.where(g0 >= 0, g0, -1)
    hidden1 = hidden1.copy()
    hidden1[partner0[hidden0 & (partner0 >= 0)]] = True
    hidden0 = hidden0 | ((partner0 >= 0) & hidden1[np.maximum(partner0, 0)])
    g0[hidden0] = gtlib.UNMATCHED
    g1[hidden1] = gtlib.UNMATCHED


# ----------------------------------------------------------------------------------------------
# RGB-D pairs
# ----------------------------------------------------------------------------------------------


def prepare_depth_scenes(conf: Mapping[str, Any]) -> list[tuple[Path, str, str, float]]:
    """Scene roots and their selected pairs ``(root, name0, name1, overlap)``.

    conf: ``data_dir``; ``scenes`` list of ``{name, seed}``; ``num_frames``, ``scale``,
    ``pairs_per_scene``, ``min_overlap``, ``max_overlap``; ``generate`` (default True: generate
    a missing scene; False: a missing scene is an error); ``textures`` (of the pool, or of one
    scene: a folder of real images for the scene's surfaces, :mod:`gluestick_loc.datasets.textures`).
    """
    from ..datasets import synthetic
    from ..evaluation import depth_pairs

    data_dir = Path(conf["data_dir"])
    generate = bool(conf.get("generate", DEPTH["generate"]))
    if not generate and not data_dir.is_dir():
        raise MissingDataError(f"RGB-D data folder not found: {data_dir} (set depth.generate=true to "
                               f"generate the synthetic scenes there)")
    out = []
    for sc in conf["scenes"]:
        name, seed, preset = str(sc["name"]), int(sc["seed"]), sc.get("preset") or None
        textures = sc.get("textures") or conf.get("textures") or None
        sub = data_dir / (f"{name}_seed{seed}" + (f"_{preset}" if preset else "")
                          + (f"_tex-{Path(textures).name}" if textures else ""))
        root = sub / name
        if not generate and synthetic.finished_metadata(root) is None:
            raise MissingDataError(f"RGB-D scene not found: {root} (no synthetic.json, or a generation "
                                   f"left unfinished; set depth.generate=true or point depth.data_dir to the data)")
        root = depth_pairs.prepare_dataset(sub, name, seed, int(conf.get("num_frames", DEPTH["num_frames"])),
                                           float(conf.get("scale", DEPTH["scale"])), preset=preset,
                                           textures=textures)
        pairs = depth_pairs.find_pairs(root, int(conf.get("pairs_per_scene", DEPTH["pairs_per_scene"])),
                                       float(conf.get("min_overlap", DEPTH["min_overlap"])),
                                       float(conf.get("max_overlap", DEPTH["max_overlap"])))
        out += [(root, a, b, o) for a, b, o in pairs]
    return out


def depth_sample(root: Path, name0: str, name1: str) -> dict[str, Any]:
    """Grayscale images, depth maps (metres, NaN invalid), K (COLMAP) and T_1_from_0 of one pair."""
    from ..datasets import sevenscenes
    from ..evaluation import depth_pairs

    _, camera, _ = depth_pairs.load_frames(root)
    K = depth_pairs.camera_matrix(camera)
    size = (camera["width"], camera["height"])
    out: dict[str, Any] = {"K": K}
    for i, n in enumerate((name0, name1)):
        p = sevenscenes.color_path(root, n)
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise MissingDataError(f"Could not read RGB-D frame {p}")
        out[f"image{i}"] = img
        out[f"depth{i}"] = depth_pairs.read_depth_or_empty(root, n, size)
    out["T"] = depth_pairs.relative_pose(sevenscenes.read_pose(sevenscenes.pose_path(root, name0)),
                                         sevenscenes.read_pose(sevenscenes.pose_path(root, name1)))
    return out


def depth_labels(f0: Mapping, f1: Mapping, sample: Mapping, ignore_radius: float | None = 5.0
                 ) -> dict[str, np.ndarray]:
    """GT labels of an RGB-D pair (lines: Sec. 3.4).

    Points: matched within 3 px (occlusion 0.1); keypoints whose reprojection lands 3 to
    ``ignore_radius`` px from the nearest one are IGNORE (the paper's ring), beyond it UNMATCHED.
    ``ignore_radius=None``: no ring, everything beyond 3 px is UNMATCHED (the definition of a
    correct match of the matching evaluation).
    """
    d0, d1, K, T = sample["depth0"], sample["depth1"], sample["K"], sample["T"]
    g0, g1 = gtlib.point_gt_depth(f0["keypoints"], f1["keypoints"], d0, d1, K, K, T, radius=3.0,
                                  t_occlusion=0.1, ignore_radius=ignore_radius)
    lg0, lg1 = gtlib.line_gt_depth(f0["lines"], f1["lines"], d0, d1, K, K, T)
    return {"gt_matches0": g0, "gt_matches1": g1, "gt_line_matches0": lg0, "gt_line_matches1": lg1}


# ----------------------------------------------------------------------------------------------
# Negative pairs
# ----------------------------------------------------------------------------------------------


def negative_pairs(sources: Mapping[str, Sequence[Mapping[str, np.ndarray]]], num: int, seed: int,
                   max_tries: int = 100) -> list[dict[str, np.ndarray]]:
    """``num`` cache entries pairing images of different places; every label UNMATCHED.

    sources: pool name -> cached entries, each with a ``source`` (its place). Pair ``i`` draws
    from ``default_rng([seed, 3, i])``: a pool, an entry and a side for each image, again until the
    two places differ. The entries share the arrays of ``sources`` (no copy).
    """
    from .cache import FEATURE_KEYS

    pools = [list(v) for v in sources.values() if len(v)]
    places = {str(e["source"]) for p in pools for e in p}
    if len(places) < 2:
        raise MissingDataError(f"negative pairs need images of at least two places, the source pools hold "
                               f"{len(places)} ({sorted(places)})")
    out = []
    for i in range(num):
        rng = np.random.default_rng([seed, KIND_IDS["negative"], i])
        for _ in range(max_tries):
            picks = []
            for _side in range(2):
                pool = pools[int(rng.integers(0, len(pools)))]
                picks.append((pool[int(rng.integers(0, len(pool)))], int(rng.integers(0, 2))))
            if str(picks[0][0]["source"]) != str(picks[1][0]["source"]):
                break
        else:
            raise MissingDataError(f"negative pair {i}: no two places found in {max_tries} draws")
        entry: dict[str, np.ndarray] = {}
        for i_out, (e, side) in enumerate(picks):
            for k in FEATURE_KEYS:
                entry[f"{i_out}_{k}"] = e[f"{side}_{k}"]
            entry[f"gt_matches{i_out}"] = np.full(len(e[f"{side}_keypoints"]), gtlib.UNMATCHED, np.int64)
            entry[f"gt_line_matches{i_out}"] = np.full(len(e[f"{side}_lines"]), gtlib.UNMATCHED, np.int64)
        entry["source"] = np.asarray(f"{picks[0][0]['source']}|{picks[1][0]['source']}")
        out.append(entry)
    return out


# ----------------------------------------------------------------------------------------------
# Features
# ----------------------------------------------------------------------------------------------


def cap_features(feats: Mapping[str, Any], max_nodes: int) -> dict[str, Any]:
    """Keep every junction node (``[:num_junctions]``) and the strongest plain keypoints up to ``max_nodes``.

    The plain keypoints of a FeatureDict are sorted by decreasing score, so the cut keeps a prefix;
    ``lines_junc_idx`` only points at junctions and stays valid.
    """
    nj = int(feats["num_junctions"])
    n = len(feats["keypoints"])
    keep = min(n, max(nj, int(max_nodes)))
    out = dict(feats)
    out["keypoints"] = np.asarray(feats["keypoints"], np.float32)[:keep]
    out["scores"] = np.asarray(feats["scores"], np.float32)[:keep]
    out["descriptors"] = np.asarray(feats["descriptors"], np.float32)[:, :keep]
    return out


def pool_places(pool: Mapping[str, Any]) -> set[str]:
    """The places a pool's images come from, known without extraction: photo places, RGB-D
    scenes, and when the pool draws procedural images ``procedural<i>`` for up to two of them
    (every procedural image is a place of its own; two are enough to pair)."""
    if pool.get("kind") == "depth":
        return {f"{sc['name']}_seed{int(sc['seed'])}" for sc in pool.get("scenes") or []}
    photos = pool_photos(pool)
    places = {photo_place(p) for p in photos}
    if float(pool.get("procedural_fraction", HOMOGRAPHY["procedural_fraction"])) > 0 or not photos:
        places |= {f"procedural{i}" for i in range(min(2, int(pool.get("num_pairs", 0))))}
    return places


def check_pool_data(name: str, pool: Mapping[str, Any], section: Mapping[str, Any] | None = None) -> None:
    """Fail early (before any extraction or training) on a missing data folder or a negative pool
    without two places to pair (its keys were checked with the config, ``training.conf``).

    ``section``: the pools of the same section (``data`` or ``val.pools``), which a negative
    pool's ``sources`` must name.
    """
    kind = pool.get("kind")
    if kind == "negative":
        sources = list(pool.get("sources") or [])
        if not sources:
            raise MissingDataError(f"negative pool {name!r} has zero images: 'sources' names no pool "
                                   f"(list the pools whose images it pairs)")
        section = section or {}
        bad = [s for s in sources if s not in section or section[s].get("kind") == "negative"]
        if bad:
            raise MissingDataError(f"negative pool {name!r}: sources {bad} are not homography or depth "
                                   f"pools of the same section (known: {sorted(section)})")
        places = set().union(*(pool_places(section[s]) for s in sources))
        if int(pool.get("num_pairs", 0)) <= 0:
            raise ValueError(f"negative pool {name!r}: num_pairs must be > 0")
        if len(places) < 2:
            raise MissingDataError(f"negative pool {name!r}: its sources show {len(places)} place(s) "
                                   f"{sorted(places)}; negative pairs need images of two different places")
        return
    if kind == "homography":
        if pool.get("images"):
            list_images(pool["images"])
        elif float(pool.get("procedural_fraction", HOMOGRAPHY["procedural_fraction"])) < 1.0:
            raise MissingDataError(f"pool {name!r}: no 'images' folder and procedural_fraction < 1")
    elif kind == "depth":
        if not pool.get("generate", DEPTH["generate"]) and not Path(pool["data_dir"]).is_dir():
            raise MissingDataError(f"pool {name!r}: RGB-D data folder not found: {pool['data_dir']} "
                                   f"(set generate: true to generate the synthetic scenes)")


def reserved_images_used(conf: Mapping[str, Any], threshold: int = 6) -> list[str]:
    """The images reserved for evaluation (``gluestick_loc/assets/corpus_reserved.json``: OpenCV's
    sample data, scikit-image's and scikit-learn's images, the project's own photos) that a
    training configuration would read, one line each: ``<section>.<pool>.<key>: <file> is <reserved
    image>``. Read: every homography pool's ``images`` (its ``select`` slice) and every depth pool's
    and scene's ``textures`` folder, training and validation pools alike; an image is reserved by
    its bytes (sha256) or as a near copy (64-bit DCT hash within ``threshold`` bits)."""
    import hashlib

    from ..config import resolve_path
    from . import corpus_images as ci
    from .corpus import DEFAULT_RESERVED, Reserved

    reserved = Reserved.load(DEFAULT_RESERVED)
    folders: list[tuple[str, list[Path]]] = []
    for section, pools in (("data", conf.get("data") or {}), ("val.pools", (conf.get("val") or {}).get("pools") or {})):
        for name, pool in pools.items():
            if pool.get("kind") == "homography" and pool.get("images"):
                folders.append((f"{section}.{name}.images", pool_photos(pool)))
            if pool.get("kind") == "depth":
                for where, tex in [(f"{section}.{name}.textures", pool.get("textures"))] + [
                        (f"{section}.{name}.scenes[{i}].textures", sc.get("textures"))
                        for i, sc in enumerate(pool.get("scenes") or [])]:
                    if tex:
                        root = resolve_path(tex)
                        folders.append((where, sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)))
    hits, seen = [], set()
    for where, paths in folders:
        for path in paths:
            if (where, path) in seen:
                continue
            seen.add((where, path))
            data = path.read_bytes()
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            h = ci.phash(img) if img is not None else None
            hit = reserved.match(hashlib.sha256(data).hexdigest(), h, threshold)
            if hit:
                hits.append(f"{where}: {path} is {hit}")
    return hits


def refuse_reserved_images(conf: Mapping[str, Any]) -> None:
    """Raise (before any work) when a training configuration reads an image reserved for
    evaluation (:func:`reserved_images_used`), unless it says ``reserved_images: allow`` (the
    configurations of the shipped model, trained before the corpus existed), which only warns."""
    hits = reserved_images_used(conf)
    if not hits:
        return
    listed = "; ".join(hits[:5]) + (f"; and {len(hits) - 5} more" if len(hits) > 5 else "")
    if conf.get("reserved_images", "refuse") == "allow":
        logger.warning("reserved_images: allow: this configuration trains or validates on %d image(s) reserved "
                       "for evaluation (%s)", len(hits), listed)
        return
    raise ReservedImageError(f"The training configuration reads {len(hits)} image(s) reserved for independent "
                             f"evaluation, never for training, validation or tuning: {listed}. Use the corpus "
                             f"(python -m gluestick_loc.training.corpus build) or other images.")
