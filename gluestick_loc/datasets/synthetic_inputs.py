"""Small synthetic inputs for one model or solver, generated from a seed: the matcher's inputs
for one pair, a grayscale test image for the front-ends, and one localization query with
ground truth (2D-3D point and line correspondences). Tests and benchmarks share them.

Conventions: pixels (x, y); a query's pose is world-to-camera (``X_c = R X_w + t``); lines are
(M, 2, 2) pixel / (M, 2, 3) world endpoint pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

IMAGE_WH = (640, 480)  # the image random_pair's keypoints lie in


def random_pair(num_nodes: int, num_lines: int, dim: int = 256, seed: int = 0) -> dict[str, torch.Tensor]:
    """Inputs of ``GlueStick.forward`` for one synthetic pair (B = 1): ``num_nodes`` keypoints
    uniform in a 640x480 image, unit-norm random ``dim``-d descriptors [1, dim, N], ``num_lines``
    lines joining two distinct junction nodes among the first 2L (junctions first)."""
    if num_lines and 2 * num_lines > num_nodes:
        raise ValueError(f"{num_lines} lines need 2 * {num_lines} junction nodes, got {num_nodes} nodes")
    g = torch.Generator().manual_seed(seed)
    w, h = IMAGE_WH
    data: dict[str, torch.Tensor] = {}
    for i in range(2):
        kpts = torch.rand(1, num_nodes, 2, generator=g) * torch.tensor([w - 1.0, h - 1.0])
        desc = torch.nn.functional.normalize(torch.randn(1, dim, num_nodes, generator=g), dim=1)
        # each line joins two distinct junction nodes among the first 2L
        a = torch.randint(0, max(2 * num_lines, 1), (1, num_lines), generator=g)
        off = torch.randint(1, max(2 * num_lines, 2), (1, num_lines), generator=g)
        junc = torch.stack([a, (a + off) % max(2 * num_lines, 1)], -1)  # [1, L, 2]
        data.update({
            f"keypoints{i}": kpts,
            f"keypoint_scores{i}": torch.rand(1, num_nodes, generator=g),
            f"descriptors{i}": desc,
            f"lines{i}": kpts[0][junc],  # [1, L, 2, 2], endpoints on their junction nodes
            f"lines_junc_idx{i}": junc,
            f"line_scores{i}": torch.rand(1, num_lines, generator=g),
            f"image_size{i}": torch.tensor([[float(w), float(h)]]),
        })
    return data


def synthetic_image(width: int = 640, height: int = 480, seed: int = 0) -> np.ndarray:
    """Deterministic grayscale uint8 (H, W) test scene: textured background, polygons, bars."""
    rng = np.random.default_rng(seed)
    # Smooth texture: low-resolution noise upsampled, plus fine noise.
    coarse = rng.uniform(60, 190, size=(height // 16 + 1, width // 16 + 1)).astype(np.float32)
    image = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    for _ in range(40):
        centre = rng.uniform([0, 0], [width, height])
        n = int(rng.integers(3, 7))
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        radii = rng.uniform(15, 70, n)
        poly = centre + np.stack([np.cos(angles), np.sin(angles)], 1) * radii[:, None]
        cv2.fillPoly(image, [np.round(poly * 16).astype(np.int32)], float(rng.uniform(0, 255)),
                     lineType=cv2.LINE_AA, shift=4)
    for _ in range(25):
        p, q = rng.uniform([0, 0], [width, height], size=(2, 2))
        cv2.line(image, tuple(np.round(p * 16).astype(int)), tuple(np.round(q * 16).astype(int)),
                 float(rng.uniform(0, 255)), int(rng.integers(2, 6)), lineType=cv2.LINE_AA, shift=4)
    image += rng.normal(0, 3, size=image.shape).astype(np.float32)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


CAMERA = {"model": "PINHOLE", "width": 640, "height": 480, "params": [500.0, 500.0, 320.5, 240.5]}


@dataclass
class SyntheticQuery:
    """One synthetic query with ground truth.

    points2D (N,2) / lines2D (M,2,2) in pixels (COLMAP convention), points3D (N,3) /
    lines3D (M,2,3) in world metres, R_gt (3,3), t_gt (3,) world-to-camera, inlier_points (N,)
    / inlier_lines (M,) bool ground-truth inlier masks.
    """

    points2D: np.ndarray
    points3D: np.ndarray
    lines2D: np.ndarray
    lines3D: np.ndarray
    R_gt: np.ndarray
    t_gt: np.ndarray
    inlier_points: np.ndarray
    inlier_lines: np.ndarray
    camera: dict


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random rotation matrix (3,3) via a random unit quaternion."""
    qw, qx, qy, qz = rng.normal(size=4) / 1.0
    n = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    return np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )


def _project(Xc: np.ndarray, camera: dict) -> np.ndarray:
    fx, fy, cx, cy = camera["params"]
    return np.stack([fx * Xc[..., 0] / Xc[..., 2] + cx, fy * Xc[..., 1] / Xc[..., 2] + cy], axis=-1)


def _sample_in_view(rng: np.random.Generator, n: int, camera: dict, depth: tuple[float, float]) -> np.ndarray:
    """(n,3) camera-frame points whose projections fall inside the image."""
    fx, fy, cx, cy = camera["params"]
    u = rng.uniform(0, camera["width"], n)
    v = rng.uniform(0, camera["height"], n)
    z = rng.uniform(*depth, n)
    return np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)


def make_synthetic_query(
    rng: np.random.Generator,
    num_points: int = 1000,
    num_lines: int = 200,
    outlier_ratio: float = 0.5,
    noise_px: float = 1.0,
    depth: tuple[float, float] = (4.0, 6.0),
    camera: dict = CAMERA,
) -> SyntheticQuery:
    """Random scene (points and 0.5-2 m segments at ``depth``) seen by a random pose."""
    R = random_rotation(rng)
    t = rng.uniform(-2.0, 2.0, 3)
    W, H = camera["width"], camera["height"]

    Pc = _sample_in_view(rng, num_points, camera, depth)
    x = _project(Pc, camera) + rng.normal(scale=noise_px, size=(num_points, 2))
    out_p = rng.random(num_points) < outlier_ratio
    x[out_p] = rng.uniform([0, 0], [W, H], (int(out_p.sum()), 2))

    A = _sample_in_view(rng, num_lines, camera, depth)
    # Second endpoint: 0.5-2 m away in a random direction, resampled until it is in view.
    B = np.empty_like(A)
    todo = np.arange(num_lines)
    while len(todo):
        d = rng.normal(size=(len(todo), 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cand = A[todo] + d * rng.uniform(0.5, 2.0, (len(todo), 1))
        uv = _project(cand, camera) if len(todo) else np.zeros((0, 2))
        good = (cand[:, 2] > 1.0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        good &= np.linalg.norm(uv - _project(A[todo], camera), axis=1) > 20.0
        B[todo[good]] = cand[good]
        todo = todo[~good]
    Lc = np.stack([A, B], axis=1)
    l2d = _project(Lc, camera) + rng.normal(scale=noise_px, size=(num_lines, 2, 2))
    out_l = rng.random(num_lines) < outlier_ratio
    l2d[out_l] = rng.uniform([0, 0], [W, H], (int(out_l.sum()), 2, 2))

    # Camera -> world: X_w = R^T (X_c - t).
    Pw = (Pc - t) @ R
    Lw = (Lc - t) @ R
    return SyntheticQuery(x, Pw, l2d, Lw, R, t, ~out_p, ~out_l, camera)
