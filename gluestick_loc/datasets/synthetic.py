"""Synthetic RGB-D scenes with exact ground truth, written in the 7-Scenes or InLoc layout.

Two scenes, ``room`` (well textured) and ``stairs`` (hard for points, many straight edges), built
from textured planar quads by :mod:`.synthetic_scenes` and ray-cast by :mod:`.render`.

World frame: metres, z up. Cameras use OpenCV axes and COLMAP pixel centres (+0.5).

7-Scenes layout (``--layout 7scenes``), root ``{out}/{scene}``::

    seq-01/frame-000000.color.png   640x480 RGB, mild per-frame gain/gamma/white balance + noise
    seq-01/frame-000000.depth.png   uint16 z-depth in mm, registered to colour; 0 = no
                                    measurement (random blobs, depth edges), 65535 = beyond range
    seq-01/frame-000000.pose.txt    4x4 world_from_cam (camera-to-world), tab-separated
    TrainSplit.txt / TestSplit.txt  ``sequence1`` ... lines (database / query sequences)
    synthetic.json                  generator settings and the camera (PINHOLE f=525 c=(320,240))

and beside it, in ``{out}``, what hloc's 7-Scenes pipeline reads (``hloc=False`` skips them)::

    7scenes_sfm_triangulated/{scene}/triangulated/   COLMAP model (pycolmap binary): one PINHOLE
                                    camera, every frame with its known pose, 3D points lifted
                                    from the rendered depth with tracks over the database frames
                                    (:mod:`.colmap_points`)
    7scenes_sfm_triangulated/{scene}/triangulated/list_test.txt   the query frames, one name a line
    depth/7scenes_{scene}/train/depth/seq01_frame-000000.pose.depth.tiff   rendered z-depth of the
                                    database frames, uint16 mm, dense (0 = no surface)

InLoc layout (``--layout inloc``), root ``{out}``::

    database/cutouts/<floor>/<scan>/DUC_cutout_<scan>_<yaw>_<pitch>.jpg  perspective cutouts
    database/cutouts/<floor>/<scan>/DUC_cutout_<scan>_<yaw>_<pitch>.jpg.mat  ``XYZcut`` (H,W,3)
        float32 points in the SCAN frame, NaN = no return
    database/alignments/<floor>/transformations/DUC_trans_<scan>.txt  P_before/P_after_GICP
        (scan-to-world 4x4), P_after_GICP on lines 8-11
    query/iphone7/IMG_XXXX.JPG      1008x756 queries, SIMPLE_PINHOLE f = 4032*28/36/4, c = centre
    query_poses_gt.txt              ``name qw qx qy qz tx ty tz`` world-to-camera (hloc results format)
    synthetic.json                  generator settings and cameras

The floor is ``DUC1`` for ``room`` and ``DUC2`` for ``stairs``. Cutouts are taken from each scan
position at yaw 0, 30, ..., 330 degrees (pitch 0), with a 60 degree horizontal field of view
(:func:`gluestick_loc.datasets.inloc.cutout_camera`); in the scan frame the cutout at yaw ``a``
looks along ``(cos a, sin a, 0)``.

Everything is deterministic under ``seed``.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import cv2
import numpy as np
import scipy.io

from . import difficulty as difficulty_mod
from . import colmap_points, inloc, render, sevenscenes
from .difficulty import Difficulty
from .render import look_at
from .synthetic_scenes import SCENES, SceneSpec, build_room, build_scene, build_stairs  # noqa: F401
from ..cli import cli_errors

logger = logging.getLogger(__name__)

LAYOUTS = ("7scenes", "inloc")

SEVENSCENES_SIZE = (640, 480)
SEVENSCENES_FOCAL = 525.0
QUERY_SIZE_INLOC = (1008, 756)
CUTOUT_SIZE_INLOC = (640, 480)  # the real cutouts are 1600x1200; smaller keeps the .mat files small
MAX_DEPTH = {"room": 5.5, "stairs": 6.0}  # metres; farther depth pixels are written as 65535


# ----------------------------------------------------------------------------- sensor effects


def photometric(rgb: np.ndarray, rng: np.random.Generator, blur_sigma: float = 0.6, *, motion_blur: float = 0.0,
                exposure: float = 1.0, gamma: float = 1.0, noise: float = 1.5) -> np.ndarray:
    """Camera effects on a linear (H, W, 3) render: motion blur (px), optics blur, gain (times
    ``exposure``), white balance, gamma (times ``gamma``), noise (``noise`` 8-bit levels);
    returns uint8 RGB. The keyword defaults are the generator's ordinary frames
    (:class:`~gluestick_loc.datasets.difficulty.Difficulty` sets them per sequence)."""
    img = difficulty_mod.motion_blur(rgb, motion_blur, rng)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur_sigma) if blur_sigma > 0 else img
    gain = rng.uniform(0.85, 1.15) * exposure
    wb = rng.uniform(0.94, 1.06, 3).astype(np.float32)
    gam = rng.uniform(0.88, 1.12) * gamma
    img = np.clip(img * gain * wb, 0, 1) ** gam
    img = img + rng.normal(0, noise / 255, img.shape).astype(np.float32)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def _random_blobs(rng: np.random.Generator, h: int, w: int, count: int) -> np.ndarray:
    """(H, W) bool mask of ``count`` random filled ellipses (sensor dropouts)."""
    mask = np.zeros((h, w), np.uint8)
    scale = w / 640
    for _ in range(count):
        ctr = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (max(1, int(rng.uniform(4, 22) * scale)), max(1, int(rng.uniform(4, 22) * scale)))
        cv2.ellipse(mask, ctr, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return mask.astype(bool)


def depth_edges(depth: np.ndarray, rel: float = 0.06) -> np.ndarray:
    """(H, W) bool mask of depth discontinuities: 3x3 max - min above ``rel`` times the depth."""
    d = np.where(np.isfinite(depth), depth, 1e3).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    return (cv2.dilate(d, k) - cv2.erode(d, k)) > rel * d


def depth_to_png16(depth: np.ndarray, rng: np.random.Generator, max_depth: float) -> np.ndarray:
    """Kinect-like uint16 millimetre depth: 0 for blobs, depth edges and no hit, 65535 past range."""
    h, w = depth.shape
    mm = np.zeros((h, w), np.uint16)
    finite = np.isfinite(depth)
    mm[finite] = np.clip(np.round(depth[finite] * 1000), 1, 65534).astype(np.uint16)
    mm[finite & (depth > max_depth)] = 65535
    mm[depth_edges(depth) | _random_blobs(rng, h, w, int(rng.integers(3, 7)))] = 0
    return mm


# ----------------------------------------------------------------------------- writers


def format_pose_7scenes(world_from_cam: np.ndarray) -> str:
    """The 4x4 matrix as 7-Scenes writes it: rows of tab-separated ``%.7e`` values."""
    return "".join("\t".join(f"{x:.7e}" for x in row) + "\t\n" for row in np.asarray(world_from_cam))


def _frame_rng(seed: int, scene: str, *ids: int) -> np.random.Generator:
    """Per-frame noise, holes and photometric changes: distinct for every scene, frame and seed."""
    return np.random.default_rng([seed, 7919, SCENES.index(scene), *ids])


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n")


def hloc_model_dir(out_dir: str | Path, scene: str) -> Path:
    """hloc's ``7scenes_sfm_triangulated/{scene}/triangulated`` below a dataset folder."""
    return Path(out_dir) / "7scenes_sfm_triangulated" / scene / "triangulated"


def hloc_depth_dir(out_dir: str | Path, scene: str) -> Path:
    """hloc's ``depth/7scenes_{scene}`` (``train/depth/*.pose.depth.tiff`` below it)."""
    return Path(out_dir) / "depth" / f"7scenes_{scene}"


def write_rendered_depth(path: Path, depth: np.ndarray) -> None:
    """(H, W) z-depth in metres (inf = no surface) as hloc's rendered depth: uint16 mm TIFF, 0 invalid."""
    mm = np.zeros(depth.shape, np.uint16)
    finite = np.isfinite(depth)
    mm[finite] = np.clip(np.round(depth[finite] * 1000), 1, 65534).astype(np.uint16)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), mm):
        raise OSError(f"Could not write depth {path}")


def write_colmap_model(model_dir: Path, camera: tuple, frames: list[tuple[str, np.ndarray]]):
    """A COLMAP model (binary, written by pycolmap) of ``frames`` = [(name, world_from_cam 4x4)]
    with one PINHOLE ``camera`` = (w, h, fx, fy, cx, cy) (COLMAP pixel centres) and no 3D points.
    Image ids follow the order of ``frames`` from 1. Returns the pycolmap Reconstruction."""
    import pycolmap

    w, h, fx, fy, cx, cy = camera
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=int(w), height=int(h),
                                                    params=[fx, fy, cx, cy], camera_id=1))
    for image_id, (name, world_from_cam) in enumerate(frames, start=1):
        cam_from_world = np.linalg.inv(np.asarray(world_from_cam, np.float64))
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[:3, :3]), cam_from_world[:3, 3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=image_id), pose)
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(model_dir))
    return rec


def _sensor(diff: Difficulty, kind: str, scale: float) -> dict[str, float]:
    """``photometric``'s keyword arguments for a ``kind`` ("db" | "query") frame at ``scale``
    (motion blur is given in pixels of the full-size frames)."""
    out = diff.sequence(kind)
    out["motion_blur"] *= scale
    return out


def generate_7scenes(spec: SceneSpec, root: Path, seed: int, num_db: int, num_query: int,
                     scale: float = 1.0, *, hloc: bool = True) -> Path:
    """Write ``root`` = ``{out}/{scene}`` in the 7-Scenes layout (see the module docstring), and
    with ``hloc`` hloc's model, query list and rendered depth in ``{out}``."""
    w, h = int(round(SEVENSCENES_SIZE[0] * scale)), int(round(SEVENSCENES_SIZE[1] * scale))
    f = SEVENSCENES_FOCAL * scale
    cam = (w, h, f, f, w / 2, h / 2)
    sensor = {kind: _sensor(spec.difficulty, kind, scale) for kind in ("db", "query")}
    n_train_seq = 2 if num_db >= 2 else 1
    n_test_seq = 2 if num_query >= 2 else 1
    split = {"train": [], "test": []}
    frames: dict[str, list[tuple[str, np.ndarray]]] = {"train": [], "test": []}  # hloc's files
    seq_id = 0
    for kind, split_name, nseq, total in (("db", "train", n_train_seq, num_db),
                                          ("query", "test", n_test_seq, num_query)):
        counts = [total // nseq + (1 if i < total % nseq else 0) for i in range(nseq)]
        for k, n in enumerate(counts):
            seq_id += 1
            split[split_name].append(seq_id)
            seq_dir = root / f"seq-{seq_id:02d}"
            seq_dir.mkdir(parents=True, exist_ok=True)
            for i, T in enumerate(spec.paths(kind, k, n)):
                rng = _frame_rng(seed, spec.name, seq_id, i)
                view = render.render_view(spec.scene, T, *cam)
                stem = seq_dir / f"frame-{i:06d}"
                rgb = photometric(view.rgb, rng, blur_sigma=0.6 * max(scale, 0.5), **sensor[kind])
                cv2.imwrite(f"{stem}.color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                cv2.imwrite(f"{stem}.depth.png", depth_to_png16(view.depth, rng, MAX_DEPTH[spec.name]))
                Path(f"{stem}.pose.txt").write_text(format_pose_7scenes(T))
                name = f"seq-{seq_id:02d}/frame-{i:06d}.color.png"
                frames[split_name].append((name, T))
                if hloc and split_name == "train":
                    write_rendered_depth(sevenscenes.rendered_depth_path(hloc_depth_dir(root.parent, spec.name), name),
                                         view.depth)
    (root / "TrainSplit.txt").write_text("".join(f"sequence{i}\n" for i in split["train"]))
    (root / "TestSplit.txt").write_text("".join(f"sequence{i}\n" for i in split["test"]))
    if hloc:
        model = hloc_model_dir(root.parent, spec.name)
        write_colmap_model(model, cam, frames["train"] + frames["test"])
        colmap_points.add_depth_points(model, [name for name, _ in frames["train"]], lambda name: sevenscenes.read_depth(
            name, depth_root=hloc_depth_dir(root.parent, spec.name)))  # tracks over the database frames
        (model / "list_test.txt").write_text("".join(f"{name}\n" for name, _ in frames["test"]))
    _write_json(root / "synthetic.json", {
        "layout": "7scenes", "scene": spec.name, "seed": seed, "num_db": num_db, "num_query": num_query,
        "difficulty": spec.difficulty.to_dict(),
        **({"textures": spec.textures} if spec.textures else {}),
        "camera": {"model": "PINHOLE", "width": w, "height": h, "params": [f, f, w / 2, h / 2]},
        "depth": "uint16 mm z-depth registered to colour; 0 = invalid, 65535 = beyond max_depth",
        "max_depth": MAX_DEPTH[spec.name],
        "pose": "pose.txt holds world_from_cam (camera-to-world), metres, OpenCV camera axes",
    })
    return root


def _random_rotation_z(rng: np.random.Generator) -> np.ndarray:
    """4x4 rotation of a scan frame: a random angle about z and a small tilt."""
    a = rng.uniform(-np.pi, np.pi)
    tilt = rng.normal(0, 0.01, 2)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Rx = cv2.Rodrigues(np.array([tilt[0], tilt[1], 0.0]))[0]
    P = np.eye(4)
    P[:3, :3] = Rz @ Rx
    return P


def format_inloc_transformation(P_before: np.ndarray, P_after: np.ndarray, scan_name: str) -> str:
    """The InLoc alignment text file: a header line, the 4x4 P_before_GICP, a blank line, a header
    line and the 4x4 P_after_GICP on lines 8-11 (space-separated)."""
    def rows(P):
        return "".join(" ".join(f"{x:.10f}" for x in r) + "\n" for r in P)
    return f"{scan_name} P_before_GICP\n" + rows(P_before) + "\n" + "P_after_GICP\n" + rows(P_after)


def _savemat(path: Path, data: dict) -> None:
    """scipy.io.savemat (MATLAB 5, compressed) with a fixed header text: scipy writes the
    creation time into the 116-byte header, which would make repeated runs differ."""
    scipy.io.savemat(path, data, do_compression=True)
    text = b"MATLAB 5.0 MAT-file, written by gluestick_loc.datasets.synthetic"
    with open(path, "r+b") as f:
        f.write(text.ljust(116, b" "))


def _scan_from_cutout(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Cutout camera pose in the scan frame (z up): forward (cos yaw, sin yaw, 0) tilted by pitch."""
    a, p = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    fwd = np.array([np.cos(a) * np.cos(p), np.sin(a) * np.cos(p), np.sin(p)])
    return look_at(np.zeros(3), fwd)


def generate_inloc(spec: SceneSpec, root: Path, seed: int, num_db: int, num_query: int,
                   scale: float = 1.0, yaw_step: int = 30, pitches: Sequence[int] = (0,)) -> Path:
    """Write ``root`` = ``{out}`` in the InLoc layout (see the module docstring). Every scan gets
    the cutouts of yaws ``0, yaw_step, ...`` at each of ``pitches`` (degrees; the real InLoc uses
    yaw step 30 at pitches -30, 0, 30); as many scans as ``num_db`` needs."""
    floor = {"room": "DUC1", "stairs": "DUC2"}[spec.name]
    bldg = "DUC"
    views = [(yaw, int(p)) for p in pitches for yaw in range(0, 360, int(yaw_step))]
    sensor = {kind: _sensor(spec.difficulty, kind, scale) for kind in ("db", "query")}
    num_scans = max(1, -(-num_db // len(views)))
    cw, ch = int(round(CUTOUT_SIZE_INLOC[0] * scale)), int(round(CUTOUT_SIZE_INLOC[1] * scale))
    cut_cam = inloc.cutout_camera(cw, ch)
    cfx, cfy, ccx, ccy = cut_cam["params"]
    layout_rng = np.random.default_rng([seed, 31])
    written = 0
    for s, pos in enumerate(spec.scan_positions(num_scans)):
        scan = f"{s:03d}"
        # The scanner centre is the scan-frame origin, so world = P @ scan maps 0 to `pos`.
        P_after = _random_rotation_z(layout_rng)
        P_after[:3, 3] = pos
        P_before = P_after.copy()
        P_before[:3, 3] += layout_rng.normal(0, 0.05, 3)
        tdir = root / "database" / "alignments" / floor / "transformations"
        tdir.mkdir(parents=True, exist_ok=True)
        (tdir / f"{bldg}_trans_{scan}.txt").write_text(
            format_inloc_transformation(P_before, P_after, f"{bldg}_scan_{scan}.ptx"))
        cdir = root / "database" / "cutouts" / floor / scan
        cdir.mkdir(parents=True, exist_ok=True)
        scan_from_world = np.linalg.inv(P_after)
        for yaw, pitch in views:
            if written >= num_db:
                break
            T = P_after @ _scan_from_cutout(yaw, pitch)  # world_from_cam
            view = render.render_view(spec.scene, T, cw, ch, cfx, cfy, ccx, ccy)
            rng = _frame_rng(seed, spec.name, 1000 + s, yaw) if pitch == 0 else \
                _frame_rng(seed, spec.name, 1000 + s, yaw, 1000 + pitch)
            name = f"{bldg}_cutout_{scan}_{yaw}_{pitch}.jpg"
            rgb = photometric(view.rgb, rng, blur_sigma=0.5 * max(scale, 0.5), **sensor["db"])
            cv2.imwrite(str(cdir / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, 92])
            pts = view.points.reshape(-1, 3)
            xyz = pts @ scan_from_world[:3, :3].T + scan_from_world[:3, 3]
            xyz = xyz.reshape(ch, cw, 3).astype(np.float32)
            holes = _random_blobs(rng, ch, cw, int(rng.integers(2, 5))) | (view.depth > 15.0)
            xyz[holes] = np.nan
            _savemat(cdir / f"{name}.mat", {"XYZcut": xyz})
            written += 1

    qw, qh = int(round(QUERY_SIZE_INLOC[0] * scale)), int(round(QUERY_SIZE_INLOC[1] * scale))
    q_cam = inloc.query_camera(qw, qh)
    qf, qcx, qcy = q_cam["params"]
    qdir = root / "query" / "iphone7"
    qdir.mkdir(parents=True, exist_ok=True)
    n_seq = 2 if num_query >= 2 else 1
    counts = [num_query // n_seq + (1 if i < num_query % n_seq else 0) for i in range(n_seq)]
    gt = {}
    idx = 0
    for k, n in enumerate(counts):
        for T in spec.paths("query", k, n):
            name = f"IMG_{801 + idx:04d}.JPG"
            view = render.render_view(spec.scene, T, qw, qh, qf, qf, qcx, qcy)
            rgb = photometric(view.rgb, _frame_rng(seed, spec.name, 5000, idx), blur_sigma=0.7 * max(scale, 0.5),
                              **sensor["query"])
            cv2.imwrite(str(qdir / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
            gt[name] = np.linalg.inv(T)  # cam_from_world
            idx += 1
    inloc.write_poses(root / inloc.GT_POSES_FILE, gt)
    _write_json(root / "synthetic.json", {
        "layout": "inloc", "scene": spec.name, "seed": seed, "num_db": num_db, "num_query": num_query,
        "difficulty": spec.difficulty.to_dict(),
        **({"textures": spec.textures} if spec.textures else {}),
        "floor": floor, "cutout_camera": cut_cam, "query_camera": q_cam,
        "query_poses": "query_poses_gt.txt: name qw qx qy qz tx ty tz, world-to-camera",
        "cutouts": f"yaw 0..359 step {int(yaw_step)}, pitch {', '.join(map(str, pitches))}; XYZcut in the scan frame, "
                   "world = P_after_GICP @ scan",
    })
    return root


def finished_metadata(root: str | Path) -> dict | None:
    """The ``synthetic.json`` of a dataset root whose generation finished; None when there is
    none, the generation was stopped (INCOMPLETE) or the file cannot be parsed (cut short)."""
    root = Path(root)
    path = root / "synthetic.json"
    if (root / INCOMPLETE).exists() or not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError):
        return None
    return meta if isinstance(meta, dict) else None


def read_metadata(root: str | Path) -> dict:
    """The ``synthetic.json`` of a generated dataset root (cameras, seed, counts)."""
    path = Path(root) / "synthetic.json"
    if not path.is_file():
        raise FileNotFoundError(f"No synthetic dataset metadata: {path}")
    return json.loads(path.read_text())


def generate(layout: str, scene: str, out_dir: str | Path, seed: int = 0, num_db: int | None = None,
             num_query: int = 20, *, scale: float = 1.0, cutout_yaw_step: int = 30,
             cutout_pitches: Sequence[int] = (0,), hloc: bool = True, preset: str | None = None,
             difficulty: Mapping[str, Any] | None = None, textures: str | Path | None = None) -> Path:
    """Generate one synthetic dataset and return its root.

    Args:
        layout: "7scenes" (root ``{out_dir}/{scene}``) or "inloc" (root ``{out_dir}``).
        scene: "room" or "stairs".
        num_db: database frames (7-Scenes: split over 2 training sequences) or cutouts (InLoc:
            12 per scan position); None: the preset's (40; ``hard``: 24 frames, 36 cutouts).
        num_query: query frames (7-Scenes: split over 2 test sequences) or query images (InLoc).
        scale: image size factor (1.0 = 640x480 7-Scenes frames); intrinsics scale with it.
            Small values make miniature datasets for tests.
        cutout_yaw_step, cutout_pitches: InLoc only, the cutouts of each scan (degrees); the
            default 30 / (0,) gives 12 per scan, InLoc's own 30 / (-30, 0, 30) gives 36.
        hloc: 7-Scenes layout only: also write hloc's COLMAP model, ``list_test.txt`` and
            rendered depth in ``out_dir`` (see the module docstring).
        preset: a difficulty preset of :data:`gluestick_loc.datasets.difficulty.PRESETS`
            ("default" | "hard"; None: "default").
        difficulty: keys of :class:`~gluestick_loc.datasets.difficulty.Difficulty` over the preset's.
        textures: a folder of real images (a corpus folder) for every surface's texture; None:
            the procedural textures (see :mod:`gluestick_loc.datasets.textures`).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"Unknown layout {layout!r}; choose from {LAYOUTS}")
    diff = difficulty_mod.resolve(preset, difficulty)
    num_db = difficulty_mod.PRESETS[preset or "default"][1][layout] if num_db is None else num_db
    if num_db < 1 or num_query < 1:
        raise ValueError(f"num_db and num_query must be >= 1, got {num_db}, {num_query}")
    spec = build_scene(scene, seed, diff, textures)
    out_dir = Path(out_dir)
    root = out_dir / scene if layout == "7scenes" else out_dir
    if root.is_dir() and any(root.iterdir()):
        if not ((root / "synthetic.json").is_file() or (root / INCOMPLETE).exists()):
            raise FileExistsError(f"{root} is not empty and holds no generated dataset (no synthetic.json): "
                                  f"choose another folder")
        # an earlier generation (other settings, or unfinished): its extra frames would stay
        logger.info("Removing the dataset generated earlier in %s", root)
        shutil.rmtree(root)
    # Marked unfinished until the last file is written: a run stopped half-way leaves a folder
    # that ensure_dataset regenerates instead of trusting (see INCOMPLETE).
    root.mkdir(parents=True, exist_ok=True)
    (root / INCOMPLETE).write_text("generation started, not finished\n")
    if layout == "7scenes":
        generate_7scenes(spec, root, seed, num_db, num_query, scale, hloc=hloc)
    else:
        generate_inloc(spec, root, seed, num_db, num_query, scale, cutout_yaw_step, tuple(cutout_pitches))
    (root / INCOMPLETE).unlink()
    return root


# A dataset folder holding this file was being generated when its run stopped.
INCOMPLETE = ".generation-incomplete"


@dataclass
class GenerateConf:
    """The keys of a batch entry's ``generate`` section (checked by the batch config's schema);
    null: the default of :func:`generate`."""
    layout: Optional[str] = None  # 7scenes | inloc; null: the layout of the entry's type
    scenes: Optional[List[str]] = None  # room | stairs
    scene: Optional[str] = None  # one scene (when ``scenes`` is not given; default room)
    seed: Optional[int] = None
    num_db: Optional[int] = None
    num_query: Optional[int] = None
    scale: Optional[float] = None
    preset: Optional[str] = None  # difficulty preset: default | hard
    difficulty: Optional[Dict[str, Any]] = None  # Difficulty keys over the preset's
    textures: Optional[str] = None  # folder of real-image textures (a corpus folder); null: procedural


def ensure_dataset(path: str | Path, dataset_type: str, generate_conf: Mapping[str, Any] | None = None,
                   name: str = "") -> Path:
    """The dataset root ``path`` of a batch entry, its synthetic scenes generated first when
    ``generate_conf`` is given and they are absent.

    ``dataset_type``: "sevenscenes" | "inloc" (the default ``layout``); ``generate_conf``: the keys
    of :class:`GenerateConf`. A 7-Scenes scene already at ``path/<scene>`` (an InLoc dataset at
    ``path``) is kept as it is, unless a stopped generation left it unfinished (it holds
    ``INCOMPLETE``): that one is removed and generated again. Raises FileNotFoundError when
    ``path`` does not exist.
    """
    path = Path(path)
    if generate_conf:
        gen = dict(generate_conf)
        layout = gen.get("layout") or ("7scenes" if dataset_type == "sevenscenes" else "inloc")
        scenes = list(gen.get("scenes") or [gen.get("scene") or "room"])
        kw = {k: gen[k] for k in ("seed", "num_db", "num_query", "scale", "preset", "difficulty", "textures")
              if gen.get(k) is not None}
        for scene in scenes:
            target = path / scene if layout == "7scenes" else path
            if (target / INCOMPLETE).exists():  # generate() replaces it
                logger.warning("%s was left half-generated by a stopped run: generating it again", target)
                generate(layout, scene, path, **kw)
            elif not target.exists():
                logger.info("Generating synthetic %s scene %s in %s", layout, scene, target)
                generate(layout, scene, path, **kw)
    if not path.exists():
        raise FileNotFoundError(f"Dataset {name} not found: {path}")
    return path


@cli_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layout", choices=LAYOUTS, required=True)
    parser.add_argument("--scene", choices=SCENES, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-db", type=int, default=None, help="database frames (default: the preset's, 40 / hard 24)")
    parser.add_argument("--num-query", type=int, default=20)
    parser.add_argument("--scale", type=float, default=1.0, help="image size factor")
    parser.add_argument("--cutout-yaw-step", type=int, default=30, help="InLoc: degrees between cutout yaws")
    parser.add_argument("--cutout-pitches", type=int, nargs="+", default=[0], help="InLoc: cutout pitches (degrees)")
    parser.add_argument("--preset", choices=sorted(difficulty_mod.PRESETS), default="default",
                        help="difficulty: hard = motion-blurred database, darker noisier queries beside its "
                             "trajectory, weak repeated textures, 24 database frames (InLoc: 36 cutouts)")
    parser.add_argument("--difficulty", nargs="*", default=[], metavar="KEY=VALUE",
                        help="Difficulty keys over the preset's, e.g. query_exposure=0.4 db_motion_blur=9")
    parser.add_argument("--textures", type=Path, default=None,
                        help="folder of real images (a corpus folder) to texture walls, floors and objects with "
                             "(default: procedural textures)")
    parser.add_argument("--no-hloc", dest="hloc", action="store_false",
                        help="7-Scenes: skip hloc's COLMAP model, list_test.txt and rendered depth")
    args = parser.parse_args(argv)
    start = time.time()
    root = generate(args.layout, args.scene, args.out, args.seed, args.num_db, args.num_query,
                    scale=args.scale, cutout_yaw_step=args.cutout_yaw_step, cutout_pitches=args.cutout_pitches,
                    hloc=args.hloc, preset=args.preset, difficulty=difficulty_mod.parse_overrides(args.difficulty),
                    textures=args.textures)
    print(f"Wrote {args.layout} scene {args.scene!r} to {root} in {time.time() - start:.1f} s")


if __name__ == "__main__":
    main()
