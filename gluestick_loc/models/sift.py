"""Weight-free front-end: OpenCV SIFT keypoints with RootSIFT descriptors + the LSD wireframe.

Same wireframe as the SuperPoint front-end (LSD lines, endpoint merging, keypoints near
endpoints removed, junction nodes first), with SIFT in place of SuperPoint:

* keypoints: cv2.SIFT with ``enable_precise_upscale``. OpenCV's default upscaling of the
  first octave shifts every keypoint by +0.25 px in both axes with respect to pixel
  centres at integers; the precise mode maps upsampled index 2x to x, so the keypoints
  are already in the hloc convention (pixel centres at integers; checked on synthetic
  blobs at known sub-pixel positions, see tests/test_sift.py).
* descriptors: RootSIFT (L1-normalise, element-wise sqrt), so every column has L2 norm 1.
* junction descriptors: cv2 SIFT ``compute`` at the junction positions with upright
  KeyPoints (angle 0) of a fixed size ``junction_size`` (default 5 px, the KeyPoint
  diameter in pixels of the processed image; None: the median size of the image's SIFT
  keypoints). 5 px gave the most correct mutual junction matches among 4-12 px on a
  photo warped by homographies (scale 0.6-1.25, rotation up to 10 degrees); larger
  windows blur the junction's surroundings across scale changes. Upright because a
  junction has no detected orientation of its own and localisation imagery is mostly
  upright; set ``upright: True`` to make the plain keypoints upright as well.
* one keypoint per location (``one_per_location``): SIFT gives a location whose orientation
  histogram has several peaks one keypoint per peak, same position, size and response; on four
  of the project's photos at 512 px, 16-28 % of the wireframe's nodes have such a twin. Kept, a twin is a second node at
  the same pixel, whose correct match an evaluation with exact GT (mutual nearest within 3 px)
  counts as wrong and which gives pose estimation the same 2D point twice. The option keeps the
  first of each location (smallest angle among equal responses).
* scores: SIFT responses for keypoints, the wireframe's mean normalised line scores for
  junctions.

Output ordering is deterministic: keypoints are sorted by (-response, x, y, size, angle),
independent of OpenCV's threading.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor, wait
from typing import Any, Mapping

import cv2
import numpy as np

from ..config import merge_options
from ..utils.io import resize_max as _resize_max
from .lsd import DEFAULT_SCALES, PendingLines, overlap_enabled, start_lsd_lines
from .wireframe import (build_wireframe, check_image, merge_endpoints, normalise_line_scores,
                        rescale_features)

DEFAULT_JUNCTION_SIZE = 5.0  # px, see the module docstring


def root_sift(descriptors: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """SIFT (N, 128) -> RootSIFT (128, N) float32 with unit L2 norm per column.

    An all-zero SIFT descriptor (no gradient at all) becomes the constant unit vector,
    so that every node has a valid unit descriptor.
    """
    desc = np.asarray(descriptors, dtype=np.float32).reshape(-1, 128)
    l1 = np.abs(desc).sum(axis=1, keepdims=True)
    root = np.sqrt(np.abs(desc) / np.maximum(l1, eps))
    root[l1[:, 0] <= eps] = 1.0 / np.sqrt(128.0)
    return np.ascontiguousarray(root.T, dtype=np.float32)


def _keypoints_to_arrays(kps: tuple[cv2.KeyPoint, ...]) -> dict[str, np.ndarray]:
    # OpenCV's Python API only exposes KeyPoint attributes one object at a time.
    attrs = np.array([(k.response, k.size, k.angle) for k in kps], dtype=np.float32).reshape(-1, 3)
    return {
        "pt": np.asarray(cv2.KeyPoint.convert(kps), dtype=np.float32).reshape(-1, 2),
        "response": attrs[:, 0], "size": attrs[:, 1], "angle": attrs[:, 2],
    }


def _upright_keypoints(points: np.ndarray, sizes: np.ndarray, octaves: list[int] | None = None
                       ) -> list[cv2.KeyPoint]:
    # Angle 0 exactly: cv2.KeyPoint.convert would set angle -1, which SIFT reads as a 1 degree rotation.
    if octaves is None:
        octaves = [0] * len(points)
    return [cv2.KeyPoint(float(x), float(y), float(s), 0.0, 0.0, int(o))
            for (x, y), s, o in zip(points, sizes, octaves)]


class SIFTWireframe:
    """RootSIFT + LSD wireframe front-end (no learned weights).

    ``extractor(image_u8)`` with a grayscale uint8 (H, W) image returns the project
    FeatureDict (descriptors (128, N)). Conf keys (defaults in ``default_conf``):
      max_num_keypoints (keep the strongest by response; <= 0: no limit),
      n_octave_layers, contrast_threshold, edge_threshold, sigma (cv2.SIFT_create),
      upright, one_per_location (see the module docstring), junction_size (px; None: median
      keypoint size), max_n_lines, min_length,
      merge_radius, removal_radius, lsd_scales, resize_max.
    """

    default_conf: dict[str, Any] = {
        "max_num_keypoints": 2048,
        "n_octave_layers": 3,
        "contrast_threshold": 0.04,
        "edge_threshold": 10.0,
        "sigma": 1.6,
        "upright": False,
        "one_per_location": False,
        "junction_size": DEFAULT_JUNCTION_SIZE,
        "max_n_lines": 300,
        "min_length": 15,
        "merge_radius": 3,
        "removal_radius": 4,
        "lsd_scales": list(DEFAULT_SCALES),
        "resize_max": None,
    }

    def __init__(self, conf: Mapping[str, Any] | Any | None = None):
        self.conf = merge_options(self.default_conf, conf, "keys of the SIFTWireframe conf", ignore=("name",))
        c = self.conf
        self.sift = self._sift(0)
        # Describing only the strongest keypoints saves most of SIFT's descriptor time on large
        # images. OpenCV keeps every keypoint at least as strong as the cap-th (ties included), so
        # the max_num_keypoints strongest are among them; one_per_location needs more, since
        # orientation twins share a location's response (see detect).
        k = int(c["max_num_keypoints"])
        self.cap = 0 if k <= 0 or c["upright"] else (-(-3 * k // 2) if c["one_per_location"] else k)
        self.sift_capped = self._sift(self.cap) if self.cap else self.sift
        self.sift_junctions = self._sift(0)  # used by the junction thread only
        self._thread: ThreadPoolExecutor | None = None
        self._thread_pid = 0

    def _sift(self, nfeatures: int) -> cv2.SIFT:
        c = self.conf
        return cv2.SIFT_create(nfeatures, int(c["n_octave_layers"]), float(c["contrast_threshold"]),
                               float(c["edge_threshold"]), float(c["sigma"]), cv2.CV_32F, True)

    def _order(self, kps: tuple[cv2.KeyPoint, ...]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The keypoints as arrays and their indices strongest first, twins removed where asked
        (not yet cut to max_num_keypoints)."""
        arr = _keypoints_to_arrays(kps)
        # Deterministic order whatever OpenCV's thread scheduling: strongest first.
        order = np.lexsort((arr["angle"], arr["size"], arr["pt"][:, 1], arr["pt"][:, 0], -arr["response"]))
        if self.conf["upright"] or self.conf["one_per_location"]:
            # Keypoints with several orientations (same position and size): identical upright
            # descriptors, or twin nodes at one pixel (one_per_location keeps the first).
            key = np.stack([arr["pt"][order, 0], arr["pt"][order, 1], arr["size"][order]], axis=1)
            _, first = np.unique(key, axis=0, return_index=True)
            order = order[np.sort(first)]
        return arr, order

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """SIFT on a uint8 (H, W) image.

        Returns keypoints (N, 2) float32 (x, y) (pixel centres at integers), responses (N,)
        float32, RootSIFT descriptors (128, N) float32 and keypoint sizes (N,) float32,
        sorted by descending response and cut to max_num_keypoints.
        """
        if self.conf["upright"]:
            kps, desc = self.sift.detect(image, None), None
        else:  # one scale space for detection and description (detect, then compute, builds it twice)
            kps, desc = self.sift_capped.detectAndCompute(image, None)
        if len(kps) == 0:
            return (np.zeros((0, 2), np.float32), np.zeros((0,), np.float32),
                    np.zeros((128, 0), np.float32), np.zeros((0,), np.float32))
        arr, order = self._order(kps)
        k = int(self.conf["max_num_keypoints"])
        if self.cap and len(order) < k and len(kps) >= self.cap:
            # the cap may have cut locations among the k strongest: describe them all
            kps, desc = self.sift.detectAndCompute(image, None)
            arr, order = self._order(kps)
        if k > 0:
            order = order[:k]
        if desc is not None:
            return arr["pt"][order], arr["response"][order], root_sift(desc[order]), arr["size"][order]
        kps = _upright_keypoints(arr["pt"][order], arr["size"][order], [kps[i].octave for i in order])
        kps_out, desc = self.sift.compute(image, kps)
        if len(kps_out) != len(kps):  # compute keeps every provided keypoint; guard anyway
            raise RuntimeError(f"OpenCV SIFT returned {len(kps_out)} descriptors for {len(kps)} keypoints")
        return arr["pt"][order], arr["response"][order], root_sift(desc), arr["size"][order]

    def junction_descriptors(self, image: np.ndarray, junctions: np.ndarray, size: float,
                             sift: cv2.SIFT | None = None) -> np.ndarray:
        """Upright RootSIFT (128, J) at sub-pixel junctions (J, 2) (x, y), fixed keypoint size."""
        kps = _upright_keypoints(junctions, np.full(len(junctions), size, np.float32))
        kps_out, desc = (sift or self.sift).compute(image, kps)
        if len(kps_out) != len(kps):
            raise RuntimeError(f"OpenCV SIFT returned {len(kps_out)} descriptors for {len(kps)} junctions")
        return root_sift(desc)

    def _lines_and_junctions(self, pending: PendingLines, image: np.ndarray, size: float):
        """The LSD lines, their junctions (as build_wireframe merges them) and the junctions'
        descriptors; run in a second thread while SIFT runs (OpenCV releases the GIL)."""
        lines, raw_scores = pending.result()
        lines = np.asarray(lines, dtype=np.float32).reshape(-1, 2, 2)
        junctions = merge_endpoints(lines, normalise_line_scores(raw_scores), self.conf["merge_radius"])[0]
        desc = self.junction_descriptors(image, junctions, size, self.sift_junctions) if len(junctions) else None
        return lines, raw_scores, junctions, desc

    def __call__(self, image: np.ndarray) -> dict[str, Any]:
        image = check_image(image)
        h, w = image.shape
        image_small, scale = _resize_max(image, self.conf["resize_max"])
        # LSD runs in its helper process while SIFT runs here.
        pending = start_lsd_lines(image_small, self.conf["max_n_lines"], self.conf["min_length"],
                                  tuple(self.conf["lsd_scales"]))
        size = self.conf["junction_size"]
        early = None
        if size is not None and overlap_enabled():
            # The lines come back well before SIFT is done: a second thread describes their
            # junctions meanwhile, on a SIFT object of its own (same descriptors).
            if self._thread is None or self._thread_pid != os.getpid():  # none yet, or a fork's copy without its thread
                self._thread, self._thread_pid = ThreadPoolExecutor(1, thread_name_prefix="sift-junctions"), os.getpid()
            early = self._thread.submit(self._lines_and_junctions, pending, image_small, float(size))
        try:
            kpts, scores, desc, sizes = self.detect(image_small)
        except BaseException:
            if early is not None:  # the thread reads LSD's reply: no later call may read before it
                wait([early])
            raise
        if early is not None:
            lines, raw_scores, junctions, junction_desc = early.result()
        else:
            if size is None:
                size = float(np.median(sizes)) if len(sizes) else DEFAULT_JUNCTION_SIZE
            lines, raw_scores = pending.result()
            junctions = junction_desc = None

        def sample(at: np.ndarray) -> np.ndarray:
            if junction_desc is not None and np.array_equal(at, junctions):
                return junction_desc
            return self.junction_descriptors(image_small, at, size)

        feats = build_wireframe(kpts, scores, desc, lines, raw_scores, sample, (w, h),
                                removal_radius=self.conf["removal_radius"], merge_radius=self.conf["merge_radius"])
        return rescale_features(feats, scale, (w, h))
