"""The plain OpenCV baseline of the matching evaluations: SIFT + Lowe's ratio test, points only.

What a user without this project would run: ``cv2.SIFT_create`` (every keypoint, OpenCV's
default parameters, ``enable_precise_upscale`` so that keypoints sit in the hloc convention of
pixel centres at integers, see :mod:`gluestick_loc.models.sift`), plain SIFT descriptors (not
RootSIFT), brute-force L2 nearest neighbours of image 0 in image 1 and Lowe's ratio test
``d1 < ratio * d2`` (0.8, Lowe 2004); where several image-0 keypoints keep the same image-1
keypoint only the most distinctive one stays (matches are one-to-one). No mutual check, no lines. The score of a match is the
ratio margin ``1 - d1 / d2`` in [0, 1] (higher = more distinctive), so that thresholding the
score is a stricter ratio test.
"""

from __future__ import annotations

import cv2
import numpy as np

NAME = "opencv_sift"


def _features(kps, desc, size_wh) -> dict:
    n = len(kps)
    return {
        "keypoints": np.asarray(cv2.KeyPoint.convert(kps), np.float32).reshape(n, 2),
        "scores": np.array([k.response for k in kps], np.float32).reshape(n),
        "descriptors": (np.zeros((128, 0), np.float32) if desc is None else desc.T.astype(np.float32)),
        "lines": np.zeros((0, 2, 2), np.float32), "orig_lines": np.zeros((0, 2, 2), np.float32),
        "line_scores": np.zeros(0, np.float32), "lines_junc_idx": np.zeros((0, 2), np.int64),
        "num_junctions": 0, "image_size": np.array(size_wh, np.int64),
    }


class SIFTRatioMatcher:
    """``SIFTRatioMatcher()(image0, image1)`` -> :class:`gluestick_loc.api.TwoViewMatches` (no lines).

    Images: grayscale uint8 (H, W) arrays or paths. ``rotations`` is 1 (SIFT is rotation
    invariant; the attribute lets the evaluations treat it like a :class:`~gluestick_loc.api.Matcher`).
    """

    def __init__(self, ratio: float = 0.8):
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {ratio}")
        self.ratio = float(ratio)
        self.rotations = 1
        self.sift = cv2.SIFT_create(enable_precise_upscale=True)

    def extract(self, image) -> dict:
        from ..api import _as_gray

        gray = _as_gray(image)
        kps, desc = self.sift.detectAndCompute(gray, None)
        return _features(kps, desc, (gray.shape[1], gray.shape[0]))

    def __call__(self, image0, image1):
        from ..api import TwoViewMatches

        f0, f1 = self.extract(image0), self.extract(image1)
        n0, n1 = len(f0["keypoints"]), len(f1["keypoints"])
        m0, s0 = np.full(n0, -1, np.int64), np.zeros(n0, np.float32)
        m1, s1 = np.full(n1, -1, np.int64), np.zeros(n1, np.float32)
        if n0 and n1 >= 2:
            knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(np.ascontiguousarray(f0["descriptors"].T),
                                                      np.ascontiguousarray(f1["descriptors"].T), k=2)
            q = np.array([[m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance] for m in knn if len(m) == 2])
            if len(q):
                i, j = q[:, 0].astype(np.int64), q[:, 1].astype(np.int64)
                ratio = q[:, 2] / np.maximum(q[:, 3], 1e-12)
                keep = ratio < self.ratio
                # several image-0 keypoints may pick the same image-1 keypoint: keep the most distinctive
                order = np.argsort(ratio[keep], kind="stable")
                i, j, r = i[keep][order], j[keep][order], ratio[keep][order]
                _, first = np.unique(j, return_index=True)
                i, j, r = i[first], j[first], r[first]
                m0[i], s0[i] = j, 1.0 - r
                m1[j], s1[j] = i, 1.0 - r
        line_empty = (np.zeros(0, np.int64), np.zeros(0, np.float32))
        matches = {"matches0": m0, "matching_scores0": s0, "matches1": m1, "matching_scores1": s1,
                   "line_matches0": line_empty[0], "line_matching_scores0": line_empty[1],
                   "line_matches1": line_empty[0].copy(), "line_matching_scores1": line_empty[1].copy()}
        return TwoViewMatches(f0, f1, matches)
