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

RGB-D pairs
-----------
Synthetic scenes of :mod:`gluestick_loc.datasets.synthetic` in the 7-Scenes layout (generated on
first use, or read from ``data_dir``), pairs chosen by image overlap with
:func:`gluestick_loc.evaluation.depth_pairs.find_pairs`, GT from :func:`gluestick_loc.gt.point_gt_depth`
and :func:`gluestick_loc.gt.line_gt_depth` with the paper's thresholds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

from .. import gt as gtlib

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
KIND_IDS = {"homography": 1, "depth": 2}


class MissingDataError(FileNotFoundError):
    """A data folder named by a training configuration does not exist or holds no usable data."""


# ----------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------


def list_images(folder: str | Path) -> list[Path]:
    """Sorted image files of ``folder``; a clear error when the folder is missing or empty."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingDataError(f"Training image folder not found: {folder} (check the 'images' entry "
                               f"of the training configuration)")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise MissingDataError(f"No {'/'.join(IMAGE_SUFFIXES)} images in training image folder {folder}")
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


def homography_sample(index: int, num: int, conf: Mapping[str, Any], photos: Sequence[np.ndarray], seed: int
                      ) -> dict[str, Any]:
    """Images and homography of sample ``index`` of a pool of ``num`` (deterministic)."""
    rng = np.random.default_rng([seed, KIND_IDS["homography"], index])
    d_min, d_max = conf.get("difficulty", (0.0, 1.0))
    d = d_min + (d_max - d_min) * (index / max(1, num - 1))
    crop = tuple(conf.get("crop_size", (384, 288)))
    if photos and rng.uniform() >= float(conf.get("procedural_fraction", 0.3)):
        source = photos[int(rng.integers(0, len(photos)))]
    else:
        pw, ph = int(crop[0] * 1.6), int(crop[1] * 1.6)
        source = procedural_image(rng, (pw, ph))
    img0, img1, H = homography_pair(source, rng, crop, d)
    return {"image0": img0, "image1": img1, "H": H, "difficulty": d}


def homography_labels(f0: Mapping, f1: Mapping, H: np.ndarray, radius: float = 3.0,
                      ignore_radius: float | None = 5.0) -> dict[str, np.ndarray]:
    """GT labels of a homography pair (points within ``radius`` px, lines as in Sec. 3.4).

    Unlike :func:`gluestick_loc.gt.point_gt_homography` (IGNORE outside the other image), a
    keypoint that the homography maps outside the other image is UNMATCHED: a plane has no
    occlusion, so it certainly has no partner, and the dustbin must learn that.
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
    return {"gt_matches0": g0, "gt_matches1": g1, "gt_line_matches0": lg0, "gt_line_matches1": lg1}


# ----------------------------------------------------------------------------------------------
# RGB-D pairs
# ----------------------------------------------------------------------------------------------


def prepare_depth_scenes(conf: Mapping[str, Any]) -> list[tuple[Path, str, str, float]]:
    """Scene roots and their selected pairs ``(root, name0, name1, overlap)``.

    conf: ``data_dir``; ``scenes`` list of ``{name, seed}``; ``num_frames``, ``scale``,
    ``pairs_per_scene``, ``min_overlap``, ``max_overlap``; ``generate`` (default True: generate
    a missing scene; False: a missing scene is an error).
    """
    from ..evaluation import depth_pairs

    data_dir = Path(conf["data_dir"])
    generate = bool(conf.get("generate", True))
    if not generate and not data_dir.is_dir():
        raise MissingDataError(f"RGB-D data folder not found: {data_dir} (set depth.generate=true to "
                               f"generate the synthetic scenes there)")
    out = []
    for sc in conf["scenes"]:
        name, seed = str(sc["name"]), int(sc["seed"])
        sub = data_dir / f"{name}_seed{seed}"
        root = sub / name
        if not (root / "synthetic.json").is_file():
            if not generate:
                raise MissingDataError(f"RGB-D scene not found: {root} (no synthetic.json; set "
                                       f"depth.generate=true or point depth.data_dir to the data)")
        root = depth_pairs.prepare_dataset(sub, name, seed, int(conf.get("num_frames", 36)),
                                           float(conf.get("scale", 0.75)))
        pairs = depth_pairs.find_pairs(root, int(conf.get("pairs_per_scene", 60)),
                                       float(conf.get("min_overlap", 0.1)), float(conf.get("max_overlap", 0.9)))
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
