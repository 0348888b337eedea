"""Two-view matching of points and lines as a Python API.

>>> from gluestick_loc import Matcher
>>> m = Matcher()        # sift_gluestick; "weightfree", or "gluestick" when its weights are present
>>> res = m("a.jpg", "b.jpg")
>>> res.matched_points[0].shape, res.matched_lines[0].shape   # (K, 2), (M, 2, 2)
>>> res.matched_keypoints[0].shape   # (K', 2): without the junction nodes, for fitting geometry
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .config import DEFAULT_CONFIG, load_config, to_dict
from .models import build_extractor, build_matcher
from .utils.io import read_image
from .weights import check_model_finite

ImageLike = "str | os.PathLike | np.ndarray"


COLOR_ORDERS = ("rgb", "bgr")


def _as_gray(image, color_order: str = "rgb") -> np.ndarray:
    """A path or an array as the uint8 (H, W) grayscale image the extractors take.

    A path is decoded by :func:`~gluestick_loc.utils.io.read_image` (OpenCV's grayscale decode).
    An array is (H, W) grayscale or (H, W, 3|4) colour in ``color_order``: "rgb" (what
    ``read_image(path, grayscale=False)`` and PIL give) or "bgr" (what ``cv2.imread`` gives);
    a fourth (alpha) channel is dropped.
    """
    if color_order not in COLOR_ORDERS:
        raise ValueError(f"color_order must be 'rgb' or 'bgr', got {color_order!r}")
    if isinstance(image, (str, os.PathLike)):
        return read_image(image, grayscale=True)
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        import cv2

        code = cv2.COLOR_RGB2GRAY if color_order == "rgb" else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(np.ascontiguousarray(image[..., :3]), code)
    if image.ndim != 2 or image.dtype != np.uint8 or image.size == 0:
        raise ValueError(f"Expected a non-empty uint8 (H, W) or (H, W, 3) image, got {image.dtype} {image.shape}")
    return image


def rotate_coords(xy: np.ndarray, k: int, size_wh: Sequence[int]) -> np.ndarray:
    """Coordinates (..., 2) in an image of size (W, H) -> the same points after ``np.rot90(image, k)``.

    Pixel centres at integer coordinates, so the mapping is exact on the pixel grid.
    """
    xy = np.asarray(xy, dtype=np.float64).copy()
    w, h = size_wh
    for _ in range(k % 4):
        xy = np.stack([xy[..., 1], (w - 1) - xy[..., 0]], -1)
        w, h = h, w
    return xy


def unrotate_features(feats: dict, k: int) -> dict:
    """Features extracted on ``np.rot90(image, k)`` -> coordinates of the unrotated image."""
    if k % 4 == 0:
        return feats
    w_rot, h_rot = (int(v) for v in feats["image_size"])
    out = dict(feats)
    for key in ("keypoints", "lines", "orig_lines"):
        # undoing k quarter turns = (4 - k) more quarter turns of the rotated image
        out[key] = rotate_coords(feats[key], 4 - k % 4, (w_rot, h_rot)).astype(np.float32)
    out["image_size"] = np.array([w_rot, h_rot] if k % 2 == 0 else [h_rot, w_rot], dtype=np.int64)
    return out


@dataclass
class TwoViewMatches:
    """Features of both images (FeatureDicts, original-image pixels) and their MatchDict."""

    features0: dict
    features1: dict
    matches: dict
    rotation: int = 0  # quarter turns (counter-clockwise) applied to image 1 before matching
    info: dict = field(default_factory=dict)

    @property
    def point_matches(self) -> np.ndarray:
        """(K, 2) int64 node indices (i in image 0, j in image 1)."""
        m = self.matches["matches0"]
        i = np.nonzero(m >= 0)[0]
        return np.stack([i, m[i]], -1)

    @property
    def line_matches(self) -> np.ndarray:
        """(M, 2) int64 line indices."""
        m = self.matches["line_matches0"]
        i = np.nonzero(m >= 0)[0]
        return np.stack([i, m[i]], -1)

    @property
    def matched_points(self) -> tuple[np.ndarray, np.ndarray]:
        pm = self.point_matches
        return self.features0["keypoints"][pm[:, 0]], self.features1["keypoints"][pm[:, 1]]

    @property
    def keypoint_matches(self) -> np.ndarray:
        """(K', 2) the :attr:`point_matches` between detector keypoints: the wireframe's junction
        nodes (the first ``num_junctions`` nodes of an image) left out. A junction is where LSD
        stopped detecting an edge, about a pixel off along its line, against a fraction of a pixel
        for a detector keypoint (docs/model_card.md). A fit on these is more precise where matches
        are plenty and less robust where they are scarce (docs/matching_eval.md, "Junctions in
        geometry fitting")."""
        pm, j0, j1 = self.point_matches, self.features0.get("num_junctions", 0), self.features1.get("num_junctions", 0)
        return pm[(pm[:, 0] >= int(j0)) & (pm[:, 1] >= int(j1))]

    @property
    def matched_keypoints(self) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates (K', 2) in both images of :attr:`keypoint_matches`."""
        km = self.keypoint_matches
        return self.features0["keypoints"][km[:, 0]], self.features1["keypoints"][km[:, 1]]

    @property
    def matched_lines(self) -> tuple[np.ndarray, np.ndarray]:
        """Matched segments (M, 2, 2) in both images (junction-snapped, as the reference plots)."""
        lm = self.line_matches
        return self.features0["lines"][lm[:, 0]], self.features1["lines"][lm[:, 1]]

    @property
    def point_scores(self) -> np.ndarray:
        return self.matches["matching_scores0"][self.point_matches[:, 0]]

    @property
    def line_scores(self) -> np.ndarray:
        return self.matches["line_matching_scores0"][self.line_matches[:, 0]]

    def save(self, path: str | Path) -> None:
        """All features and matches as one .npz (keys suffixed 0/1)."""
        arrays = {f"{k}0": v for k, v in self.features0.items()}
        arrays.update({f"{k}1": v for k, v in self.features1.items()})
        arrays.update(self.matches)
        arrays["rotation"] = self.rotation
        np.savez_compressed(path, **arrays)


def match_rotations(extractor, matcher, feats0: dict, gray1: np.ndarray, rotations: int = 4,
                    upright1: dict | None = None) -> tuple[int, dict, dict]:
    """Match ``feats0`` against image 1 turned by 0, 90, ... degrees; keep the most matches.

    ``upright1`` are image 1's features at rotation 0 when already known. Returns the number
    of quarter turns k (counter-clockwise, ``np.rot90``), image 1's features in the
    coordinates of the unrotated image, and the MatchDict of that rotation (with
    ``matches_per_rotation``).
    """
    best, counts = None, {}
    for k in range(rotations):
        if k == 0 and upright1 is not None:
            feats1 = upright1
        else:
            feats1 = extractor(np.ascontiguousarray(np.rot90(gray1, k)))
        pred = matcher(feats0, feats1)
        n = int((pred["matches0"] >= 0).sum() + (pred["line_matches0"] >= 0).sum())
        counts[90 * k] = n
        if best is None or n > best[0]:
            best = (n, k, feats1, pred)
    _, k, feats1, pred = best
    return k, unrotate_features(feats1, k), {**pred, "matches_per_rotation": counts}


class Matcher:
    """Extract and match points and lines of two images.

    ``config`` names a file in ``configs/`` ("sift_gluestick", the default; "weightfree",
    "gluestick") or is a path or dict;
    ``overrides`` are ``key=value`` strings. With ``rotations=4``, image 1 is also matched
    rotated by 90, 180 and 270 degrees and the rotation with the most matches is kept
    (GlueStick is trained for in-plane rotations below 45 degrees).

    Images are paths or uint8 arrays, (H, W) grayscale or (H, W, 3) colour; ``color_order``
    says how a colour array's channels are ordered: "rgb" (the default; PIL,
    ``read_image(path, grayscale=False)``) or "bgr" (``cv2.imread``). Both are converted to
    grayscale before extraction, so passing BGR as RGB changes the matches.
    """

    def __init__(self, config=DEFAULT_CONFIG, overrides: Sequence[str] = (), rotations: int | None = None,
                 color_order: str = "rgb"):
        if color_order not in COLOR_ORDERS:
            raise ValueError(f"color_order must be 'rgb' or 'bgr', got {color_order!r}")
        self.color_order = color_order
        self.conf = load_config(config, overrides)
        self.extractor = build_extractor(self.conf.extractor)
        self.matcher = check_model_finite(build_matcher(self.conf.matcher), to_dict(self.conf.matcher))
        self.rotations = int(rotations if rotations is not None else self.conf.get("rotations", 1))
        if self.rotations not in (1, 4):
            raise ValueError(f"rotations must be 1 or 4, got {self.rotations}")

    def extract(self, image, color_order: str | None = None) -> dict:
        """Features of one image (a path or an array, see the class docstring)."""
        return self.extractor(_as_gray(image, color_order or self.color_order))

    def __call__(self, image0, image1, color_order: str | None = None) -> TwoViewMatches:
        """Match two images; ``color_order`` (default: the matcher's) applies to colour arrays."""
        order = color_order or self.color_order
        gray0, gray1 = _as_gray(image0, order), _as_gray(image1, order)
        feats0 = self.extractor(gray0)
        k, feats1, pred = match_rotations(self.extractor, self.matcher, feats0, gray1, self.rotations)
        counts = pred.pop("matches_per_rotation")
        return TwoViewMatches(feats0, feats1, pred, rotation=k, info={"matches_per_rotation": counts})
