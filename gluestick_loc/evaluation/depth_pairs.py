"""Evaluation 1: line matching precision/recall/AP on RGB-D pairs (the ETH3D protocol, Sec. 4.2).

Data. A synthetic RGB-D scene (:mod:`gluestick_loc.datasets.synthetic`, 7-Scenes layout, read
back with :mod:`gluestick_loc.datasets.sevenscenes`: pose.txt = world_from_cam, depth PNG in mm
with dropouts) plays the role of ETH3D's LiDAR-scanned scenes: every frame has depth and an
exact pose. GT line and point matches come from :mod:`gluestick_loc.gt` (line GT of Sec. 3.4,
point GT by reprojection within 3 px with the same occlusion test).

Pairs are chosen deterministically from all frame pairs by their image overlap
(:func:`pair_overlap`: the fraction of an image's valid-depth pixels, on a 16 px grid, that
reproject inside the other image with consistent depth; the minimum of both directions, as in the
paper's supplementary). Pairs with overlap in ``[min_overlap, max_overlap]`` are split into the
three overlap bins of :data:`~.matching.OVERLAP_BINS`; each bin contributes up to
``num_pairs / 3`` pairs evenly spaced in its overlap order (bins short of pairs hand their share
to the others), so the selection only depends on the dataset.

Metrics (:mod:`.matching`): the pooled line PR curve ordered by match score and its AP, line
precision/recall overall and split by line length (short < 50 px, medium, long >= 150 px, length
in image 0) and by pair overlap; point precision/recall. A pair whose depth has no valid pixel
or whose images have no overlap still counts: all its GT is missing, so it adds no correct match
and every prediction of it is ignored.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .. import gt as gtlib
from ..datasets import sevenscenes
from ..lifting import hloc_intrinsics
from .matching import OVERLAP_BINS, MatchRecord, line_lengths

GRID_STEP = 16  # px, overlap grid


def camera_matrix(camera: dict) -> np.ndarray:
    """(3, 3) K in the COLMAP convention from a PINHOLE / SIMPLE_PINHOLE camera dict."""
    p = list(camera["params"])
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if camera["model"] == "SIMPLE_PINHOLE" else p[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def prepare_dataset(data_dir: str | Path, scene: str = "room", seed: int = 0, num_frames: int = 36,
                    scale: float = 1.0, preset: str | None = None, textures: str | Path | None = None) -> Path:
    """Generate (or reuse, when ``synthetic.json`` records the same settings) the synthetic scene.

    Frames go to the database split (two sequences around the room) plus a third of them to the
    query split, so overlaps range from near-duplicates to none. ``preset``: the difficulty
    preset (None: default; ``hard``: the query third darker and beside the database's path, the
    database blurred). ``textures``: a folder of real images for the surfaces (None: procedural).
    Returns the scene root. A scene generated with other settings, or left
    unfinished by a stopped run, is generated again.
    """
    from ..datasets import difficulty, synthetic

    num_query = max(1, num_frames // 3)
    num_db = max(1, num_frames - num_query)
    root = Path(data_dir) / scene
    m = synthetic.finished_metadata(root)  # None: absent, or left unfinished by a stopped run
    diff = difficulty.resolve(preset).to_dict()
    if m is not None and (m.get("seed"), m.get("num_db"), m.get("num_query"), m.get("camera", {}).get("width"),
                          m.get("difficulty", difficulty.Difficulty().to_dict()),
            (m.get("textures") or {}).get("folder")) == (
            seed, num_db, num_query, int(round(synthetic.SEVENSCENES_SIZE[0] * scale)), diff,
            Path(textures).name if textures else None):
        return root
    return synthetic.generate("7scenes", scene, data_dir, seed=seed, num_db=num_db, num_query=num_query,
                              scale=scale, preset=preset, textures=textures)


def load_frames(root: str | Path) -> tuple[list[str], dict, dict[str, np.ndarray]]:
    """Frame names, the camera dict and world_from_cam poses of a generated scene."""
    root = Path(root)
    camera = json.loads((root / "synthetic.json").read_text())["camera"]
    names = sevenscenes.list_frames(root)
    return names, camera, sevenscenes.read_poses(root, names)


def read_depth_or_empty(root: Path, name: str, size_wh) -> np.ndarray:
    """Depth in metres (NaN = invalid); all-NaN when the file holds no valid pixel."""
    try:
        return sevenscenes.read_depth(name, scene_root=root)
    except sevenscenes.SevenScenesFormatError:
        return np.full((int(size_wh[1]), int(size_wh[0])), np.nan, np.float32)


def relative_pose(world_from_cam0: np.ndarray, world_from_cam1: np.ndarray) -> np.ndarray:
    """T_1_from_0 (4, 4): camera-0 coordinates -> camera-1 coordinates."""
    return sevenscenes.invert_pose(world_from_cam1) @ np.asarray(world_from_cam0, np.float64)


def _overlap_one_way(depth0, depth1, K0h, K1h, T, step) -> float:
    h, w = depth0.shape
    xs, ys = np.meshgrid(np.arange(step // 2, w, step), np.arange(step // 2, h, step))
    xy = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    _, has_depth = gtlib.reproject_depth(xy, depth0, depth0, K0h, K0h, np.eye(4), None)
    if not has_depth.any():
        return 0.0
    _, ok = gtlib.reproject_depth(xy, depth0, depth1, K0h, K1h, T, 0.1)
    return float(ok.sum() / has_depth.sum())


def pair_overlap(depth0: np.ndarray, depth1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                 T_1_from_0: np.ndarray, step: int = GRID_STEP) -> float:
    """Symmetric image overlap in [0, 1] (module docstring); K in the COLMAP convention."""
    K0h, K1h = hloc_intrinsics(K0), hloc_intrinsics(K1)
    T = np.asarray(T_1_from_0, np.float64)
    return min(_overlap_one_way(depth0, depth1, K0h, K1h, T, step),
               _overlap_one_way(depth1, depth0, K1h, K0h, np.linalg.inv(T), step))


def select_pairs(overlaps: dict[tuple[str, str], float], num_pairs: int, min_overlap: float = 0.1,
                 max_overlap: float = 0.9) -> list[tuple[str, str, float]]:
    """Deterministic pair choice balanced over the overlap bins (module docstring)."""
    cands = sorted(((o, a, b) for (a, b), o in overlaps.items() if min_overlap <= o <= max_overlap))
    bins = [[c for c in cands if lo <= c[0] < hi] for lo, hi in OVERLAP_BINS.values()]
    chosen: list[tuple[float, str, str]] = []
    remaining = num_pairs
    # Fill the smallest bins first so that their leftover quota goes to the larger ones.
    for k, b in enumerate(sorted(bins, key=len)):
        quota = remaining // (len(bins) - k)
        take = min(quota, len(b))
        if take:
            idx = np.unique(np.round(np.linspace(0, len(b) - 1, take)).astype(int))
            chosen += [b[i] for i in idx]
        remaining = num_pairs - len(chosen)
    return [(a, b, o) for o, a, b in sorted(chosen, key=lambda c: (c[1], c[2]))]


def find_pairs(root: str | Path, num_pairs: int, min_overlap: float = 0.1, max_overlap: float = 0.9
               ) -> list[tuple[str, str, float]]:
    """Overlap of every frame pair of a scene, then :func:`select_pairs`."""
    root = Path(root)
    names, camera, poses = load_frames(root)
    K = camera_matrix(camera)
    size = (camera["width"], camera["height"])
    depths = {n: read_depth_or_empty(root, n, size) for n in names}
    overlaps = {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            overlaps[(a, b)] = pair_overlap(depths[a], depths[b], K, K, relative_pose(poses[a], poses[b]))
    return select_pairs(overlaps, num_pairs, min_overlap, max_overlap)


def evaluate_pair(res, depth0, depth1, K0, K1, T_1_from_0, overlap: float, line_record: MatchRecord,
                  point_record: MatchRecord) -> dict:
    """GT labels of one matched pair (:class:`~gluestick_loc.api.TwoViewMatches`) into the records."""
    f0, f1 = res.features0, res.features1
    lg0, lg1 = gtlib.line_gt_depth(f0["lines"], f1["lines"], depth0, depth1, K0, K1, T_1_from_0)
    pg0, pg1 = gtlib.point_gt_depth(f0["keypoints"], f1["keypoints"], depth0, depth1, K0, K1, T_1_from_0,
                                    radius=3.0, t_occlusion=0.1)
    lines = line_record.add(res.matches["line_matches0"], res.matches["line_matching_scores0"], lg0, lg1,
                            overlap=overlap, lengths0=line_lengths(f0["lines"]))
    points = point_record.add(res.matches["matches0"], res.matches["matching_scores0"], pg0, pg1, overlap=overlap)
    return {"lines": lines, "points": points, "gt_lines": lg0, "gt_lines1": lg1}


def evaluate(matcher: Callable, root: str | Path, pairs: Sequence[tuple[str, str, float]],
             on_pair: Callable | None = None) -> dict:
    """Match the pairs and pool their GT statistics.

    Args:
        matcher: (image0, image1) -> TwoViewMatches.
        root: scene root from :func:`prepare_dataset`.
        pairs: (name0, name1, overlap) from :func:`find_pairs`.
        on_pair: optional callback (name0, name1, TwoViewMatches, per-pair info) for figures.
    Returns:
        ``{"lines": MatchRecord.splits(), "points": {precision, recall, ap, ...}, "line_record",
        "point_record", "per_pair", "num_pairs", "time_s"}``.
    """
    import cv2

    root = Path(root)
    _, camera, _ = load_frames(root)
    K = camera_matrix(camera)
    size = (camera["width"], camera["height"])
    line_record, point_record = MatchRecord(), MatchRecord()
    per_pair = []
    t0 = time.time()
    for a, b, overlap in pairs:
        imgs = []
        for n in (a, b):
            img = cv2.imread(str(sevenscenes.color_path(root, n)), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise FileNotFoundError(f"Could not read image {sevenscenes.color_path(root, n)}")
            imgs.append(img)
        d0, d1 = read_depth_or_empty(root, a, size), read_depth_or_empty(root, b, size)
        T = relative_pose(sevenscenes.read_pose(sevenscenes.pose_path(root, a)),
                          sevenscenes.read_pose(sevenscenes.pose_path(root, b)))
        res = matcher(imgs[0], imgs[1])
        info = evaluate_pair(res, d0, d1, K, K, T, overlap, line_record, point_record)
        info = {"pair": (a, b), "overlap": overlap, **info}
        if on_pair is not None:
            on_pair(imgs[0], imgs[1], res, info)
        info.pop("gt_lines"), info.pop("gt_lines1")
        per_pair.append(info)
    point_summary = point_record.summary()
    point_summary.pop("curve")
    return {"lines": line_record.splits(), "points": point_summary, "line_record": line_record,
            "point_record": point_record, "per_pair": per_pair, "num_pairs": len(pairs),
            "time_s": time.time() - t0}
