"""Points + LSD lines -> wireframe FeatureDict (GlueStick Sec. 3.1), and the SuperPoint front-end.

Line endpoints closer than a radius are merged into junctions (single-linkage, i.e.
DBSCAN with min_samples 1), detector keypoints near line endpoints are dropped as
redundant, and the node list becomes ``junctions + surviving keypoints``. Lines keep
their order and both their original (sub-pixel LSD) and junction-snapped endpoints.

All coordinates are (x, y) pixels with pixel centres at integers (hloc convention).
"""

from __future__ import annotations

import os
from typing import Any, Callable, Mapping

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..config import merge_options
from ..utils.io import resize_max as _resize_max
from ..weights import resolve_weights
from .lsd import DEFAULT_SCALES, start_lsd_lines
from .superpoint import SuperPoint, sample_descriptors

DescriptorSampler = Callable[[np.ndarray], np.ndarray]
"""Maps junction positions (J, 2) float32 (x, y) to descriptors (D, J) float32."""


def merge_endpoints(lines: np.ndarray, line_scores: np.ndarray, radius: float = 3.0
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Merge line endpoints into junctions by single-linkage clustering.

    lines (L, 2, 2) float32 ((x1, y1), (x2, y2)); line_scores (L,) normalised scores.
    Endpoints are taken line-major (line0 end0, line0 end1, line1 end0, ...) and linked
    when their distance is <= radius (inclusive); connected components are junctions, so
    chains can merge points farther apart than radius. Junctions are numbered by first
    occurrence in that endpoint order.

    Returns junctions (J, 2) float32 (mean of member endpoints), junction_scores (J,)
    float32 (mean score of the lines of the member endpoints), lines_junc_idx (L, 2) int64
    and merged_lines (L, 2, 2) float32 = junctions[lines_junc_idx].
    """
    lines = np.asarray(lines, dtype=np.float32)
    line_scores = np.asarray(line_scores, dtype=np.float32)
    if lines.ndim != 3 or lines.shape[1:] != (2, 2):
        raise ValueError(f"lines must have shape (L, 2, 2), got {lines.shape}")
    if line_scores.shape != (len(lines),):
        raise ValueError(f"line_scores must have shape ({len(lines)},), got {line_scores.shape}")
    n_lines = len(lines)
    if n_lines == 0:
        return (np.zeros((0, 2), np.float32), np.zeros((0,), np.float32),
                np.zeros((0, 2), np.int64), np.zeros((0, 2, 2), np.float32))
    endpoints = lines.reshape(-1, 2)
    n = len(endpoints)
    pairs = cKDTree(endpoints.astype(np.float64)).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    n_junc, labels = connected_components(graph, directed=False)
    # Renumber the components by the first endpoint (line-major order) that belongs to each.
    first = np.full(n_junc, n, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(n))
    rank = np.empty(n_junc, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(n_junc)
    labels = rank[labels]

    counts = np.bincount(labels, minlength=n_junc).astype(np.float64)
    junctions = np.stack([np.bincount(labels, weights=endpoints[:, d].astype(np.float64), minlength=n_junc)
                          for d in range(2)], axis=1) / counts[:, None]
    endpoint_scores = np.repeat(line_scores.astype(np.float64), 2)
    junction_scores = np.bincount(labels, weights=endpoint_scores, minlength=n_junc) / counts
    junctions = junctions.astype(np.float32)
    lines_junc_idx = labels.reshape(n_lines, 2).astype(np.int64)
    return junctions, junction_scores.astype(np.float32), lines_junc_idx, junctions[lines_junc_idx]


def normalise_line_scores(raw_scores: np.ndarray) -> np.ndarray:
    """Divide scores by (max + 1e-8) in float32, as the reference (no-op for no lines)."""
    raw_scores = np.asarray(raw_scores, dtype=np.float32)
    if raw_scores.size == 0:
        return raw_scores.copy()
    return raw_scores / (raw_scores.max() + np.float32(1e-8))


def build_wireframe(keypoints: np.ndarray, scores: np.ndarray, descriptors: np.ndarray,
                    lines: np.ndarray, raw_line_scores: np.ndarray, sample_junction_descriptors: DescriptorSampler,
                    image_size: tuple[int, int], removal_radius: float = 4.0, merge_radius: float = 3.0
                    ) -> dict[str, Any]:
    """Assemble the wireframe FeatureDict from detector keypoints and LSD lines.

    keypoints (N, 2) float32 (x, y); scores (N,); descriptors (D, N); lines (L, 2, 2) and
    raw_line_scores (L,) from detect_lsd_lines; image_size (W, H).
    Keypoints strictly closer than ``removal_radius`` to an endpoint of the original lines
    are dropped (order of the others kept). Endpoints are merged with ``merge_radius``.
    Nodes = junctions (in label order) then surviving keypoints; junction descriptors come
    from ``sample_junction_descriptors``. With no lines the nodes are just the keypoints.

    Returns the project FeatureDict: keypoints (J+n, 2) float32, scores (J+n,) float32,
    descriptors (D, J+n) float32, image_size (2,) int64, lines / orig_lines (L, 2, 2)
    float32, line_scores (L,) float32 normalised, lines_junc_idx (L, 2) int64 (< J),
    num_junctions int.
    """
    keypoints = np.asarray(keypoints, dtype=np.float32).reshape(-1, 2)
    scores = np.asarray(scores, dtype=np.float32).reshape(-1)
    descriptors = np.asarray(descriptors, dtype=np.float32)
    lines = np.asarray(lines, dtype=np.float32).reshape(-1, 2, 2)
    if descriptors.ndim != 2 or descriptors.shape[1] != len(keypoints) or len(scores) != len(keypoints):
        raise ValueError(f"Inconsistent keypoints {keypoints.shape}, scores {scores.shape}, "
                         f"descriptors {descriptors.shape} (expected (D, N))")
    line_scores = normalise_line_scores(raw_line_scores)
    if line_scores.shape != (len(lines),):
        raise ValueError(f"raw_line_scores must have shape ({len(lines)},), got {line_scores.shape}")

    if len(lines) and len(keypoints):
        dist, _ = cKDTree(lines.reshape(-1, 2).astype(np.float64)).query(keypoints.astype(np.float64), k=1)
        keep = ~(dist < removal_radius)
        keypoints, scores, descriptors = keypoints[keep], scores[keep], descriptors[:, keep]

    junctions, junction_scores, lines_junc_idx, merged_lines = merge_endpoints(lines, line_scores, merge_radius)
    if len(junctions):
        junction_desc = np.asarray(sample_junction_descriptors(junctions), dtype=np.float32)
        if junction_desc.shape != (descriptors.shape[0], len(junctions)):
            raise ValueError(f"Junction descriptors have shape {junction_desc.shape}, "
                             f"expected {(descriptors.shape[0], len(junctions))}")
    else:
        junction_desc = np.zeros((descriptors.shape[0], 0), np.float32)
    return {
        "keypoints": np.ascontiguousarray(np.concatenate([junctions, keypoints]), dtype=np.float32),
        "scores": np.concatenate([junction_scores, scores]).astype(np.float32),
        "descriptors": np.ascontiguousarray(np.concatenate([junction_desc, descriptors], axis=1), dtype=np.float32),
        "image_size": np.asarray(image_size, dtype=np.int64).reshape(2),
        "lines": merged_lines.astype(np.float32),
        "orig_lines": lines.copy(),
        "line_scores": line_scores.astype(np.float32),
        "lines_junc_idx": lines_junc_idx.astype(np.int64),
        "num_junctions": int(len(junctions)),
    }


def check_image(image: np.ndarray) -> np.ndarray:
    """Validate a grayscale uint8 image (H, W); ValueError otherwise."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"Expected a numpy uint8 (H, W) image, got {type(image).__name__}")
    if image.ndim != 2:
        raise ValueError(f"Expected a grayscale (H, W) image, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"Expected a uint8 image, got dtype {image.dtype}")
    if image.size == 0:
        raise ValueError(f"Got an empty image of shape {image.shape}")
    return np.ascontiguousarray(image)


def rescale_features(feats: dict[str, Any], scale: np.ndarray, image_size: tuple[int, int]) -> dict[str, Any]:
    """Map coordinates found on a resized image back: (p + 0.5) * scale - 0.5, scale = (sx, sy)."""
    scale = np.asarray(scale, dtype=np.float64)
    if np.all(scale == 1):
        feats["image_size"] = np.asarray(image_size, dtype=np.int64)
        return feats
    for key in ("keypoints", "lines", "orig_lines"):
        feats[key] = ((feats[key].astype(np.float64) + 0.5) * scale - 0.5).astype(np.float32)
    feats["image_size"] = np.asarray(image_size, dtype=np.int64)
    return feats


class SuperPointWireframe:
    """SuperPoint + LSD wireframe front-end, matching the GlueStick reference (run.py settings).

    ``extractor(image_u8)`` with a grayscale uint8 (H, W) image returns a FeatureDict (see
    build_wireframe). Conf keys (defaults in ``default_conf``):
      sp.{nms_radius, detection_threshold, max_num_keypoints, remove_borders,
          force_num_keypoints, weights}; max_n_lines, min_length, merge_radius,
      removal_radius (None: sp.nms_radius, as the reference), lsd_scales, resize_max,
      device, seed (force_num_keypoints filling), allow_random_weights.
    Weights: sp.weights (or the top-level alias ``weights``) else the lookup of
    resolve_weights("superpoint_v1") (MissingWeightsError when absent). With
    allow_random_weights and no explicit path, no lookup is made and the network keeps a
    random init seeded by ``seed`` (benchmarks and tests only).
    """

    default_conf: dict[str, Any] = {
        "sp": {
            "nms_radius": 4,
            "detection_threshold": 0.005,
            "max_num_keypoints": 1000,
            "remove_borders": 4,
            "force_num_keypoints": False,
            "weights": None,
        },
        "weights": None,
        "max_n_lines": 300,
        "min_length": 15,
        "merge_radius": 3,
        "removal_radius": None,
        "lsd_scales": list(DEFAULT_SCALES),
        "resize_max": None,
        "device": "cpu",
        "seed": 0,
        "allow_random_weights": False,
    }

    def __init__(self, conf: Mapping[str, Any] | Any | None = None):
        self.conf = merge_options(self.default_conf, conf, "keys of the SuperPointWireframe conf", ignore=("name",))
        sp_conf = self.conf["sp"]
        if sp_conf["weights"] is not None and self.conf["weights"] is not None \
                and os.fspath(sp_conf["weights"]) != os.fspath(self.conf["weights"]):
            raise ValueError(f"Conflicting SuperPoint weights: sp.weights={sp_conf['weights']!r}, "
                             f"weights={self.conf['weights']!r}")
        weights = sp_conf["weights"] if sp_conf["weights"] is not None else self.conf["weights"]
        self.device = torch.device(self.conf["device"])
        # A seeded init keeps allow_random_weights runs (benchmarks) reproducible.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(self.conf["seed"]))
            self.superpoint = self._build_superpoint(sp_conf)
        if weights is None and self.conf["allow_random_weights"]:
            self.weights_path = None
        else:
            self.weights_path = resolve_weights("superpoint_v1", None if weights is None else os.fspath(weights))
            self.superpoint.load_weights(self.weights_path)
        self.superpoint.to(self.device).eval()

    @staticmethod
    def _build_superpoint(sp_conf: Mapping[str, Any]) -> SuperPoint:
        return SuperPoint({
            "nms_radius": sp_conf["nms_radius"],
            "detection_threshold": sp_conf["detection_threshold"],
            "max_num_keypoints": sp_conf["max_num_keypoints"],
            "remove_borders": sp_conf["remove_borders"],
            "force_num_keypoints": sp_conf["force_num_keypoints"],
            "return_all": True,
        })

    @torch.no_grad()
    def __call__(self, image: np.ndarray) -> dict[str, Any]:
        image = check_image(image)
        h, w = image.shape
        image_small, scale = _resize_max(image, self.conf["resize_max"])
        if min(image_small.shape) < 8:
            raise ValueError(f"SuperPointWireframe needs at least 8x8 pixels, got {image_small.shape}")
        # The reference converts through float64 before float32.
        tensor = torch.from_numpy((image_small.astype(np.float64) / 255.0).astype(np.float32))
        tensor = tensor[None, None].to(self.device)
        # LSD runs in its helper process while SuperPoint runs here.
        pending = start_lsd_lines(image_small, self.conf["max_n_lines"], self.conf["min_length"],
                                  tuple(self.conf["lsd_scales"]))
        generator = None
        if self.conf["sp"]["force_num_keypoints"]:
            generator = torch.Generator().manual_seed(int(self.conf["seed"]))
        pred = self.superpoint(tensor, generator=generator)
        dense = pred["dense_descriptors"]

        def sample(junctions: np.ndarray) -> np.ndarray:
            kp = torch.from_numpy(junctions).to(self.device)[None]
            return sample_descriptors(kp, dense, 8)[0].cpu().numpy()

        lines, raw_scores = pending.result()
        removal = self.conf["removal_radius"]
        feats = build_wireframe(
            pred["keypoints"][0].cpu().numpy(), pred["keypoint_scores"][0].cpu().numpy(),
            pred["descriptors"][0].cpu().numpy(), lines, raw_scores, sample, (w, h),
            removal_radius=self.conf["sp"]["nms_radius"] if removal is None else removal,
            merge_radius=self.conf["merge_radius"])
        return rescale_features(feats, scale, (w, h))
